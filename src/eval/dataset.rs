//! Benchmark inputs: pair lists and landmark files (SHREC'07 style).
//!
//! A pair list is a text file with one pair per line, paths relative to the list:
//!
//! ```text
//! # comment
//! source.obj target.obj                      # same vertex order: the truth is the identity
//! source.obj target.obj truth.txt            # truth.txt: target vertex of every source vertex
//! 1.off 2.off 1.vts 2.vts                    # landmarks: line k of one file matches line k of the other
//! ```

use super::EvalError;
use crate::geometry::Mesh;
use std::path::{Path, PathBuf};

/// Where the ground truth of a pair comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum GroundTruth {
    /// The meshes share their vertex order.
    Identity,
    /// A file of target vertex indices, one per source vertex.
    Map(PathBuf),
    /// Two landmark files with matching lines.
    Landmarks { source: PathBuf, target: PathBuf },
}

#[derive(Clone, Debug, PartialEq)]
pub struct PairSpec {
    pub source: PathBuf,
    pub target: PathBuf,
    pub truth: GroundTruth,
}

fn stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into())
}

impl PairSpec {
    /// "source__target" from the file stems: the name of the pair's output folders (the peers
    /// script uses the same rule).
    pub fn name(&self) -> String {
        format!("{}__{}", stem(&self.source), stem(&self.target))
    }
}

/// Read a pair list; relative paths are taken from the list's folder.
pub fn read_pair_list(path: &Path) -> Result<Vec<PairSpec>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::Bad(format!("{}: {e}", path.display())))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let resolve = |p: &str| -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() { p.to_path_buf() } else { base.join(p) }
    };
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        let truth = match parts.len() {
            2 => GroundTruth::Identity,
            3 => GroundTruth::Map(resolve(parts[2])),
            4 => GroundTruth::Landmarks { source: resolve(parts[2]), target: resolve(parts[3]) },
            k => {
                return Err(EvalError::Bad(format!(
                    "{}:{}: expected 'source target [gt-map | source-landmarks target-landmarks]', found {k} fields",
                    path.display(),
                    n + 1
                )));
            }
        };
        pairs.push(PairSpec { source: resolve(parts[0]), target: resolve(parts[1]), truth });
    }
    if pairs.is_empty() {
        return Err(EvalError::Bad(format!("{}: no pairs in the list", path.display())));
    }
    Ok(pairs)
}

/// Read a landmark file (see [`crate::geometry::io::landmarks::read_landmarks`]).
pub fn read_landmarks(path: &Path, mesh: &Mesh, one_based: bool) -> Result<Vec<usize>, EvalError> {
    crate::geometry::io::landmarks::read_landmarks(path, mesh, one_based).map_err(EvalError::Bad)
}
