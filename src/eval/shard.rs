//! Sharded evaluation: a pair list split over independent tasks (a Slurm job array, or several
//! machines), each writing one result file per pair, and a merge that writes the same tables
//! and plots an unsharded run does. Pair i (0-based, in list order) belongs to shard
//! `i mod N + 1`: round robin, so long and short pairs spread evenly whatever the list's order.
//!
//! The evaluation folder: `plan.json` (the pair names in order and the key of the settings),
//! `pairs/<pair>.json` (that pair's scores and failures, written atomically when the pair is
//! done, so a requeued task skips it), `runs/<pair>/` (the registrations), and after the merge
//! `results.csv`, `results.md`, `curves.png`, `curves/<pair>.png`.

use super::EvalError;
use super::harness::{EvalSettings, MapScore, write_outputs};
use crate::geometry::io::atomic_write;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const PLAN_FORMAT: &str = "srif-eval-plan/1";
const PAIR_FORMAT: &str = "srif-eval-pair/1";

/// Which part of the list a task runs: `index` of `count`, 1-based.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    /// "K/N", or "slurm" (SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_COUNT).
    pub fn parse(text: &str, env: &dyn Fn(&str) -> Option<String>) -> Result<Shard, EvalError> {
        let bad = |m: String| EvalError::Bad(format!("--shard {text}: {m}"));
        if text == "slurm" {
            let get = |k: &str| -> Result<usize, EvalError> {
                env(k)
                    .ok_or_else(|| bad(format!("{k} is not set (not inside a Slurm array task?)")))?
                    .trim()
                    .parse()
                    .map_err(|_| bad(format!("{k} is not a number")))
            };
            let (id, count) = (get("SLURM_ARRAY_TASK_ID")?, get("SLURM_ARRAY_TASK_COUNT")?);
            let min = env("SLURM_ARRAY_TASK_MIN").and_then(|v| v.trim().parse().ok()).unwrap_or(1usize);
            return Shard::new(id + 1 - min.min(id + 1), count).map_err(|e| bad(e.to_string()));
        }
        let (k, n) = text.split_once('/').ok_or_else(|| bad("write K/N, e.g. 2/8, or slurm".into()))?;
        let (k, n) = (
            k.trim().parse().map_err(|_| bad("K is not a number".into()))?,
            n.trim().parse().map_err(|_| bad("N is not a number".into()))?,
        );
        Shard::new(k, n).map_err(|e| bad(e.to_string()))
    }
    pub fn new(index: usize, count: usize) -> Result<Shard, EvalError> {
        if count == 0 || index == 0 || index > count {
            return Err(EvalError::Bad(format!("shard {index} of {count}: K must be 1..=N")));
        }
        Ok(Shard { index, count })
    }
    /// Whether pair `i` (0-based, list order) is this shard's.
    pub fn owns(&self, i: usize) -> bool {
        i % self.count + 1 == self.index
    }
}

/// What every task of one evaluation agrees on.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Plan {
    pub format: String,
    /// SHA-256 of the settings (evaluation, registration, the other methods' map folders).
    pub key: String,
    pub pairs: Vec<String>,
    pub eval: EvalSettings,
    pub settings: serde_json::Value,
}

impl Plan {
    pub fn new(pairs: Vec<String>, eval: EvalSettings, settings: serde_json::Value) -> Plan {
        use sha2::Digest;
        let bytes = serde_json::to_vec(&(&eval, &settings, &pairs)).unwrap_or_default();
        let key = format!("{:x}", sha2::Sha256::digest(&bytes));
        Plan { format: PLAN_FORMAT.into(), key, pairs, eval, settings }
    }
}

/// One pair's outcome.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PairResult {
    pub format: String,
    pub key: String,
    pub pair: String,
    pub scores: Vec<MapScore>,
    /// Methods that failed on this pair, with why.
    pub failures: Vec<String>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Bad(format!("{}: {e}", path.display()))
}

fn pair_result_path(out: &Path, pair: &str) -> PathBuf {
    out.join("pairs").join(format!("{pair}.json"))
}

/// Record the plan, or check that the folder's plan is this one (tasks of one array all write
/// the same file; a folder made with other settings is refused rather than mixed).
pub fn write_plan(out: &Path, plan: &Plan) -> Result<(), EvalError> {
    let path = out.join("plan.json");
    if let Ok(text) = std::fs::read_to_string(&path)
        && let Ok(found) = serde_json::from_str::<Plan>(&text)
        && found.key != plan.key
    {
        return Err(io(
            &path,
            "holds an evaluation with other settings or another pair list; use another --out (or delete it)",
        ));
    }
    std::fs::create_dir_all(out.join("pairs")).map_err(|e| io(out, e))?;
    let text = serde_json::to_string_pretty(plan).map_err(|e| io(&path, e))?;
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(|e| io(&path, e))
}

fn read_plan(out: &Path) -> Result<Plan, EvalError> {
    let path = out.join("plan.json");
    let text = std::fs::read_to_string(&path).map_err(|e| io(&path, format!("{e} (no evaluation here?)")))?;
    let plan: Plan = serde_json::from_str(&text).map_err(|e| io(&path, e))?;
    if plan.format != PLAN_FORMAT {
        return Err(io(&path, "not an evaluation plan"));
    }
    Ok(plan)
}

pub fn write_pair_result(out: &Path, result: &PairResult) -> Result<(), EvalError> {
    let path = pair_result_path(out, &result.pair);
    let text = serde_json::to_string_pretty(result).map_err(|e| io(&path, e))?;
    atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes())).map_err(|e| io(&path, e))
}

/// A pair's result: Ok(None) when there is none yet (or it is unreadable, so the pair runs
/// again), an error when it was made with other settings.
pub fn read_pair_result(out: &Path, pair: &str, key: &str) -> Result<Option<PairResult>, EvalError> {
    let path = pair_result_path(out, pair);
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(None) };
    let Ok(r) = serde_json::from_str::<PairResult>(&text) else { return Ok(None) };
    if r.format != PAIR_FORMAT || r.pair != pair {
        return Ok(None);
    }
    if r.key != key {
        return Err(io(&path, "was made with other settings; it will not be merged with these"));
    }
    Ok(Some(r))
}

pub fn new_pair_result(plan: &Plan, pair: &str, scores: Vec<MapScore>, failures: Vec<String>) -> PairResult {
    PairResult { format: PAIR_FORMAT.into(), key: plan.key.clone(), pair: pair.into(), scores, failures }
}

/// What a merge found.
pub struct Merged {
    pub scores: usize,
    pub pairs_done: usize,
    /// Pairs of the plan without a result yet.
    pub missing: Vec<String>,
}

/// Write the tables and plots from every pair result in `out`, in the plan's order.
pub fn merge(out: &Path) -> Result<Merged, EvalError> {
    let plan = read_plan(out)?;
    let mut scores = Vec::new();
    let mut failures = Vec::new();
    let mut missing = Vec::new();
    let mut done = 0;
    for pair in &plan.pairs {
        match read_pair_result(out, pair, &plan.key)? {
            Some(r) => {
                done += 1;
                scores.extend(r.scores);
                failures.extend(r.failures);
            }
            None => missing.push(pair.clone()),
        }
    }
    if scores.is_empty() {
        return Err(EvalError::Bad(format!(
            "{}: no pair has a score yet ({} of {} pairs have results){}",
            out.display(),
            done,
            plan.pairs.len(),
            if failures.is_empty() { String::new() } else { format!(":\n{}", failures.join("\n")) }
        )));
    }
    let mut notes = failures;
    notes.extend(missing.iter().map(|p| format!("{p}: no result yet")));
    write_outputs(out, &scores, &plan.eval, &notes)?;
    Ok(Merged { scores: scores.len(), pairs_done: done, missing })
}
