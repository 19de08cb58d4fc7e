//! The mesh type every layer shares, and the order of a file's vertices kept through welding.

use glam::{Vec2, Vec3};
use std::path::PathBuf;

/// An RGBA8 texture image, with the file it came from when there is one.
#[derive(Clone, Debug)]
pub struct Texture {
    pub source_path: Option<PathBuf>,
    pub image: image::RgbaImage,
}

/// A triangle mesh (or a point cloud when `faces` is empty).
///
/// Attributes are per vertex; `None` means the file carried none.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub name: String,
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub uvs: Option<Vec<Vec2>>,
    /// Linear RGB in [0, 1].
    pub colors: Option<Vec<[f32; 3]>>,
    pub faces: Vec<[u32; 3]>,
    pub texture: Option<Texture>,
}

/// How a welded mesh's vertices relate to the file's, so every per-vertex result (positions,
/// correspondence maps) can be written in the file's own vertex order: a user's map, texture or
/// ground truth is indexed by the file, not by our welding.
#[derive(Clone, Debug)]
pub struct FileOrder {
    /// For each vertex of the file, its vertex in the welded mesh.
    pub welded_of: Vec<u32>,
    /// For each welded vertex, the first file vertex merged into it.
    pub first_file_vertex: Vec<u32>,
    /// The mesh as the file has it (its faces, UVs and seams).
    pub file: Mesh,
}

impl FileOrder {
    pub fn file_vertices(&self) -> usize {
        self.welded_of.len()
    }
    /// Per-vertex values of the welded mesh, one per file vertex (a repeated vertex gets its
    /// twin's value).
    pub fn to_file<T: Copy>(&self, welded: &[T]) -> Vec<T> {
        self.welded_of.iter().filter_map(|&w| welded.get(w as usize).copied()).collect()
    }
    /// Per-vertex values of the file, one per welded vertex (the first file vertex's).
    pub fn to_welded<T: Copy>(&self, file: &[T]) -> Vec<T> {
        self.first_file_vertex.iter().filter_map(|&i| file.get(i as usize).copied()).collect()
    }
    /// A welded index as a file index (the first file vertex merged into it).
    pub fn file_index(&self, welded: usize) -> usize {
        self.first_file_vertex.get(welded).map_or(welded, |&i| i as usize)
    }
    /// The file's mesh with the welded mesh's per-vertex `positions` (faces, UVs, texture of the
    /// file; normals and colours dropped, as they belonged to the old positions).
    pub fn file_mesh(&self, name: &str, positions: &[Vec3]) -> Mesh {
        Mesh {
            name: name.to_string(),
            positions: self.to_file(positions),
            faces: self.file.faces.clone(),
            uvs: self.file.uvs.clone(),
            texture: self.file.texture.clone(),
            ..Default::default()
        }
    }
}

/// A map between two welded meshes (`map[i]` = the vertex of `to` that vertex i of `from` goes
/// to), rewritten between the files' own vertex orders; `None` stands for a mesh not welded.
pub fn map_in_file_order(map: &[usize], from: Option<&FileOrder>, to: Option<&FileOrder>) -> Vec<usize> {
    let to_file = |w: usize| to.map_or(w, |o| o.file_index(w));
    match from {
        Some(o) => o.welded_of.iter().map(|&w| map.get(w as usize).map_or(0, |&j| to_file(j))).collect(),
        None => map.iter().map(|&j| to_file(j)).collect(),
    }
}

/// Axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub(crate) fn from_points(points: &[Vec3]) -> Option<Aabb> {
        let first = *points.first()?;
        let mut bb = Aabb { min: first, max: first };
        for p in points {
            bb.min = bb.min.min(*p);
            bb.max = bb.max.max(*p);
        }
        Some(bb)
    }
    pub fn center(&self) -> Vec3 {
        0.5 * (self.min + self.max)
    }
    pub fn size(&self) -> Vec3 {
        self.max - self.min
    }
    pub fn union(&self, other: &Aabb) -> Aabb {
        Aabb { min: self.min.min(other.min), max: self.max.max(other.max) }
    }
}

impl Mesh {
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }
    pub fn face_count(&self) -> usize {
        self.faces.len()
    }
    pub fn is_point_cloud(&self) -> bool {
        self.faces.is_empty()
    }
    pub fn bbox(&self) -> Option<Aabb> {
        Aabb::from_points(&self.positions)
    }

    /// Area-weighted vertex normals (zero-area faces contribute nothing).
    pub fn compute_vertex_normals(&self) -> Vec<Vec3> {
        vertex_normals(&self.positions, &self.faces)
    }

    /// Normals from the file when present and consistent, else computed ones.
    pub(crate) fn normals_or_computed(&self) -> Vec<Vec3> {
        match &self.normals {
            Some(n) if n.len() == self.positions.len() => n.clone(),
            _ => self.compute_vertex_normals(),
        }
    }

    /// Surface area and area-weighted centroid (summed in f64); None without area.
    pub fn area_and_centroid(&self) -> Option<(f32, Vec3)> {
        let (mut area, mut moment) = (0.0f64, glam::DVec3::ZERO);
        for f in &self.faces {
            let [a, b, c] = f.map(|i| self.positions[i as usize].as_dvec3());
            let w = 0.5 * (b - a).cross(c - a).length();
            area += w;
            moment += w * (a + b + c) / 3.0;
        }
        (area > 0.0 && area.is_finite()).then(|| (area as f32, (moment / area).as_vec3()))
    }

    /// Total surface area.
    pub fn area(&self) -> f32 {
        surface_area(&self.positions, &self.faces)
    }

    /// Number of connected components (vertices joined by faces; isolated vertices count
    /// as their own component, so a point cloud has one component per point).
    pub(crate) fn connected_components(&self) -> usize {
        let labels = self.component_labels();
        labels.iter().copied().max().map_or(0, |m| m + 1)
    }

    /// Component label of every vertex, 0..components, numbered in order of first vertex.
    pub(crate) fn component_labels(&self) -> Vec<usize> {
        component_labels(self.positions.len(), &self.faces)
    }

    /// Merge vertices whose positions are within `tolerance` of each other (0 merges only
    /// bit-identical positions). Faces are re-indexed; faces that collapse are removed.
    /// Per-vertex attributes keep the first vertex's value, so UV seams are lost: welding
    /// is what the registration wants (one vertex per surface point), not what texturing wants.
    pub fn weld(&mut self, tolerance: f32) -> usize {
        self.weld_keeping_file_order(tolerance).map_or(0, |order| order.file_vertices() - self.positions.len())
    }

    /// [`Mesh::weld`], returning how the file's vertices map to the welded ones (None when
    /// nothing merged), so per-vertex results can be written back in the file's own order.
    pub fn weld_keeping_file_order(&mut self, tolerance: f32) -> Option<FileOrder> {
        use std::collections::HashMap;
        let file = self.clone();
        let cell = if tolerance > 0.0 { tolerance } else { f32::MIN_POSITIVE };
        let key = |p: Vec3| -> (i64, i64, i64) {
            if tolerance > 0.0 {
                let q = (p / cell).floor();
                (q.x as i64, q.y as i64, q.z as i64)
            } else {
                (p.x.to_bits() as i64, p.y.to_bits() as i64, p.z.to_bits() as i64)
            }
        };
        let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        let mut remap = vec![0u32; self.positions.len()];
        let mut kept: Vec<usize> = Vec::new();
        for (i, &p) in self.positions.iter().enumerate() {
            let k = key(p);
            let mut found = None;
            if tolerance > 0.0 {
                'search: for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            if let Some(list) = grid.get(&(k.0 + dx, k.1 + dy, k.2 + dz)) {
                                for &j in list {
                                    if self.positions[kept[j as usize]].distance(p) <= tolerance {
                                        found = Some(j);
                                        break 'search;
                                    }
                                }
                            }
                        }
                    }
                }
            } else if let Some(list) = grid.get(&k) {
                found = list.first().copied();
            }
            match found {
                Some(j) => remap[i] = j,
                None => {
                    let j = kept.len() as u32;
                    kept.push(i);
                    grid.entry(k).or_default().push(j);
                    remap[i] = j;
                }
            }
        }
        let removed = self.positions.len() - kept.len();
        if removed == 0 {
            return None;
        }
        self.positions = kept.iter().map(|&i| self.positions[i]).collect();
        if let Some(n) = &self.normals {
            // Average the normals of merged vertices so welded creases stay smooth.
            let mut acc = vec![Vec3::ZERO; kept.len()];
            for (i, &j) in remap.iter().enumerate() {
                acc[j as usize] += n[i];
            }
            self.normals = Some(acc.into_iter().map(|v| v.normalize_or(Vec3::Z)).collect());
        }
        if let Some(uv) = &self.uvs {
            self.uvs = Some(kept.iter().map(|&i| uv[i]).collect());
        }
        if let Some(c) = &self.colors {
            self.colors = Some(kept.iter().map(|&i| c[i]).collect());
        }
        self.faces = self
            .faces
            .iter()
            .map(|f| f.map(|i| remap[i as usize]))
            .filter(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2])
            .collect();
        Some(FileOrder { welded_of: remap, first_file_vertex: kept.iter().map(|&i| i as u32).collect(), file })
    }
}

/// Area-weighted vertex normals of a triangle soup over `positions` (faces naming a vertex out of
/// range are skipped; a vertex no face touches gets +z).
pub fn vertex_normals(positions: &[Vec3], faces: &[[u32; 3]]) -> Vec<Vec3> {
    let n = positions.len();
    let mut normals = vec![Vec3::ZERO; n];
    for f in faces.iter().filter(|f| f.iter().all(|&i| (i as usize) < n)) {
        let [a, b, c] = f.map(|i| positions[i as usize]);
        // Unnormalised cross product = 2 * area * unit normal, i.e. area weighting for free.
        let face_normal = (b - a).cross(c - a);
        for &i in f {
            normals[i as usize] += face_normal;
        }
    }
    normals.iter().map(|v| v.normalize_or(Vec3::Z)).collect()
}

/// Six times the signed volume the faces enclose (summed in f64): positive when the winding
/// makes the normals point out of a closed surface. Open or messy meshes still give the sign
/// most of their surface agrees on.
pub fn signed_volume6(positions: &[Vec3], faces: &[[u32; 3]]) -> f64 {
    let n = positions.len();
    faces
        .iter()
        .filter(|f| f.iter().all(|&i| (i as usize) < n))
        .map(|f| {
            let [a, b, c] = f.map(|i| positions[i as usize].as_dvec3());
            a.dot(b.cross(c))
        })
        .sum()
}

/// Total area of the triangles `faces` over `positions` (summed in f32, face by face).
pub fn surface_area(positions: &[Vec3], faces: &[[u32; 3]]) -> f32 {
    faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| positions[i as usize]);
            0.5 * (b - a).cross(c - a).length()
        })
        .sum()
}

/// Component label of each of `vertex_count` vertices joined by `faces` (an isolated vertex is
/// a component of its own), 0..components, numbered in order of first vertex.
pub(crate) fn component_labels(vertex_count: usize, faces: &[[u32; 3]]) -> Vec<usize> {
    let n = vertex_count;
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            let up = parent[parent[x as usize] as usize];
            parent[x as usize] = up;
            x = up;
        }
        x
    }
    for f in faces {
        for k in 1..3 {
            let (ra, rb) = (find(&mut parent, f[0]), find(&mut parent, f[k]));
            if ra != rb {
                parent[ra as usize] = rb;
            }
        }
    }
    let mut label_of_root = vec![usize::MAX; n];
    let mut next = 0;
    (0..n as u32)
        .map(|i| {
            let r = find(&mut parent, i) as usize;
            if label_of_root[r] == usize::MAX {
                label_of_root[r] = next;
                next += 1;
            }
            label_of_root[r]
        })
        .collect()
}
