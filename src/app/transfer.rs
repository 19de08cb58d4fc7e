//! Texture transfer, matches and ground truth: the nearest-vertex maps of the flow's end state,
//! the meshes coloured for the transfer views (memoised by what they depend on), and picking
//! a vertex with its match.

use super::document::{Document, Pick};
use super::stages::flow::FlowStage;
use super::view::{Layout, Surface, ViewShading, error_rgb};
use std::path::Path;
use std::sync::Arc;

pub use super::document::{TransferDisplay, TransferKey};

impl Document {
    /// The maps of the flow's end state (None without a flow).
    pub fn transfer_maps(&mut self) -> Option<Arc<(Vec<usize>, Vec<usize>)>> {
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        // A flow of another source (reloaded since) has no maps for this one.
        let flow = self.slot::<FlowStage>()?;
        if flow.cache.as_ref()?.vertex_count() != s.normalized.mesh.vertex_count() {
            return None;
        }
        let key = (flow.result_generation(), s.generation * 1_000_003 + t.generation, self.state.alignment);
        if let Some((k, m)) = &self.transfer_maps
            && *k == key
        {
            return Some(m.clone());
        }
        let deformed = flow.end_positions()?;
        let maps = Arc::new(crate::pipeline::register::correspondence(
            &deformed,
            &t.aligned(&self.state.alignment).positions,
        )?);
        self.transfer_maps = Some((key, maps.clone()));
        Some(maps)
    }

    /// The coloured meshes of the current transfer view (None in the other views).
    pub fn transfer_display(&mut self) -> Option<Arc<TransferDisplay>> {
        use crate::pipeline::transfer::{position_colors, pull_back, source_uvs, target_errors};
        use std::hash::{Hash, Hasher};
        let mode = self.state.view.shading;
        if !mode.is_transfer() {
            return None;
        }
        let maps = self.transfer_maps();
        let (s, t) = (self.source.as_ref()?, self.target.as_ref()?);
        let mut h = std::collections::hash_map::DefaultHasher::new();
        let maps_key = maps.as_ref().and(self.transfer_maps.as_ref().map(|(k, _)| k.0));
        (mode as u8, s.generation, t.generation, maps_key, self.ground_truth.as_ref().map(|g| g.0.clone()))
            .hash(&mut h);
        // High bit set: never equal to a plain shape generation.
        let key = h.finish() | (1 << 63);
        if let Some((k, d)) = &self.transfer_display
            && *k == key
        {
            return Some(d.clone());
        }
        let src = &s.normalized.mesh;
        let tgt = &t.normalized.mesh;
        let grey = [0.55f32; 3];
        let with_colors =
            |m: &crate::geometry::Mesh, c: Vec<[f32; 3]>| crate::geometry::Mesh { colors: Some(c), ..m.clone() };
        let (t2s, s2t) = match &maps {
            Some(m) => (Some(&m.1), Some(&m.0)),
            None => (None, None),
        };
        let no_map = "Target: train the flow to see the transfer".to_string();
        let display = match mode {
            ViewShading::TextureTransfer => {
                let (uvs, own) = source_uvs(src);
                let texture = if own { s.loaded.mesh.texture.as_ref().map(|t| t.image.clone()) } else { None };
                let surface = if texture.is_some() { Surface::Textured } else { Surface::Checker };
                let as_color = |uv: &[glam::Vec2]| uv.iter().map(|u| [u.x, u.y, 0.0]).collect::<Vec<_>>();
                let target_uv = t2s.map(|m| pull_back(m, &uvs, glam::Vec2::new(-1.0, -1.0)));
                TransferDisplay {
                    source: with_colors(src, as_color(&uvs)),
                    target: with_colors(
                        tgt,
                        target_uv.as_deref().map_or_else(|| vec![[0.05, 0.05, 0.0]; tgt.vertex_count()], as_color),
                    ),
                    surface,
                    texture,
                    source_caption: format!(
                        "Source: {}",
                        if own { "its own UVs" } else { "checker on principal-axis UVs" }
                    ),
                    target_caption: if t2s.is_some() { "Target: pulled back through T->S".into() } else { no_map },
                    error_max: None,
                    mean_error: None,
                }
            }
            ViewShading::PositionTransfer => {
                let colors = position_colors(&src.positions);
                TransferDisplay {
                    target: with_colors(
                        tgt,
                        t2s.map_or_else(|| vec![grey; tgt.vertex_count()], |m| pull_back(m, &colors, grey)),
                    ),
                    source: with_colors(src, colors),
                    surface: Surface::Colors,
                    texture: None,
                    source_caption: "Source: colour by position".into(),
                    target_caption: if t2s.is_some() { "Target: pulled back through T->S".into() } else { no_map },
                    error_max: None,
                    mean_error: None,
                }
            }
            _ => {
                let to_color = |e: f32, max: f32| {
                    if e.is_finite() { error_rgb(e / max).map(|v| (v as f32 / 255.0).powf(2.2)) } else { grey }
                };
                let gt = self.ground_truth.as_ref().map(|g| &g.1);
                let (target_colors, source_colors, mean, caption, error_max) = match (gt, t2s, s2t) {
                    (Some(gt), Some(t2s), Some(s2t)) => {
                        let aligned = t.aligned(&self.state.alignment);
                        let e = target_errors(&aligned, t2s, gt);
                        // The source's own view of it: where each source vertex's match lands vs its truth.
                        let norm = aligned.area().sqrt().max(1e-30);
                        let es: Vec<f32> = s2t
                            .iter()
                            .zip(gt)
                            .map(|(&a, &b)| match (aligned.positions.get(a), aligned.positions.get(b)) {
                                (Some(p), Some(q)) => p.distance(*q) / norm,
                                _ => f32::NAN,
                            })
                            .collect();
                        let mut finite: Vec<f32> = e.iter().copied().filter(|v| v.is_finite()).collect();
                        let mean = finite.iter().sum::<f32>() / finite.len().max(1) as f32;
                        // The colour bar spans a round number just above the 98th percentile, so
                        // the usual errors spread over the colours and outliers saturate.
                        finite.sort_by(f32::total_cmp);
                        let p98 = finite.get(finite.len() * 98 / 100).copied().unwrap_or(0.0);
                        let max =
                            [0.01f32, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0].into_iter().find(|&m| m >= p98).unwrap_or(1.0);
                        (
                            e.into_iter().map(|v| to_color(v, max)).collect(),
                            es.into_iter().map(|v| to_color(v, max)).collect(),
                            Some(mean),
                            format!("Target: error vs ground truth (mean {mean:.4})"),
                            max,
                        )
                    }
                    (None, _, _) => (
                        vec![grey; tgt.vertex_count()],
                        vec![grey; src.vertex_count()],
                        None,
                        "Load a ground-truth map (File menu)".to_string(),
                        0.25,
                    ),
                    _ => (vec![grey; tgt.vertex_count()], vec![grey; src.vertex_count()], None, no_map, 0.25),
                };
                TransferDisplay {
                    source: with_colors(src, source_colors),
                    target: with_colors(tgt, target_colors),
                    surface: Surface::Colors,
                    texture: None,
                    source_caption: "Source: error of its match".into(),
                    target_caption: caption,
                    error_max: Some(error_max),
                    mean_error: mean,
                }
            }
        };
        let d = Arc::new(display);
        self.transfer_display = Some((key, d.clone()));
        Some(d)
    }

    /// The key of the shown transfer display (0: none), for the viewport's upload cache.
    pub(crate) fn transfer_display_key(&self) -> u64 {
        self.transfer_display.as_ref().map_or(0, |(k, _)| *k)
    }

    /// A click in the viewport: `ndc` in the clicked pane, that pane's aspect ratio, and whether
    /// it is the right (target) pane of the side-by-side layout. Marks the nearest vertex of
    /// the surface under it and its match on the other shape through the current maps.
    pub fn pick(&mut self, ndc: glam::Vec2, aspect: f32, in_right: bool) {
        let maps = self.transfer_maps();
        if maps.is_none() && !self.landmark_picking {
            self.info("train the flow to see matches");
            return;
        }
        let (Some(s), Some(t)) = (&self.source, &self.target) else { return };
        let side = self.state.view.layout == Layout::SideBySide;
        let cam = self.state.camera.matrices(aspect);
        let world_from_clip = cam.clip_from_world.inverse();
        let near = world_from_clip.project_point3(ndc.extend(0.0));
        let far = world_from_clip.project_point3(ndc.extend(1.0));
        let dir = (far - near).normalize_or_zero();
        let source_positions = self.shown_source.clone().unwrap_or_else(|| s.normalized.mesh.positions.clone());
        let target_positions = t.aligned(&self.state.alignment).positions;
        let hit_source =
            (!in_right).then(|| ray_nearest_vertex(near, dir, &source_positions, &s.normalized.mesh.faces)).flatten();
        let hit_target = (in_right || !side)
            .then(|| ray_nearest_vertex(near, dir, &target_positions, &t.normalized.mesh.faces))
            .flatten();
        if self.landmark_picking {
            // The nearer hit decides which side was clicked.
            let (on_source, on_target) = match (hit_source, hit_target) {
                (Some((ds, i)), Some((dt, _))) if ds <= dt => (Some(i), None),
                (Some((_, i)), None) => (Some(i), None),
                (_, Some((_, j))) => (None, Some(j)),
                (None, None) => (None, None),
            };
            self.landmark_click(on_source, on_target);
            return;
        }
        let Some(maps) = maps else { return };
        let from_source =
            |i: usize| maps.0.get(i).map(|&j| Pick { on_source: true, source_vertex: i, target_vertex: j });
        let from_target =
            |j: usize| maps.1.get(j).map(|&i| Pick { on_source: false, source_vertex: i, target_vertex: j });
        let pick = match (hit_source, hit_target) {
            (Some((ds, i)), Some((dt, _))) if ds <= dt => from_source(i),
            (Some((_, i)), None) => from_source(i),
            (_, Some((_, j))) => from_target(j),
            (None, None) => None,
        };
        self.picked = pick;
        if let Some(p) = pick {
            self.info(format!(
                "picked {} vertex {}: matches {} vertex {}",
                if p.on_source { "source" } else { "target" },
                if p.on_source { p.source_vertex } else { p.target_vertex },
                if p.on_source { "target" } else { "source" },
                if p.on_source { p.target_vertex } else { p.source_vertex }
            ));
        }
    }

    /// Read a ground-truth map (target vertex of every source vertex) for the error view.
    pub fn load_ground_truth(&mut self, path: &Path) -> Result<(), String> {
        let (Some(s), Some(t)) = (&self.source, &self.target) else {
            return Err("load both shapes before a ground-truth map".into());
        };
        let map =
            crate::pipeline::register::read_map(path, t.normalized.mesh.vertex_count()).map_err(|e| e.to_string())?;
        if map.len() != s.normalized.mesh.vertex_count() {
            return Err(format!(
                "{}: {} entries, but the source has {} vertices{}",
                path.display(),
                map.len(),
                s.normalized.mesh.vertex_count(),
                if self.state.weld {
                    " (welding changed the vertex count: turn welding off for ground-truth work)"
                } else {
                    ""
                }
            ));
        }
        self.info(format!("ground truth: {} ({} entries)", path.display(), map.len()));
        self.ground_truth = Some((path.to_path_buf(), map));
        self.state.view.shading = ViewShading::GroundTruthError;
        Ok(())
    }
}

/// The vertex nearest to where a ray first hits the mesh: (distance along the ray, vertex).
/// Brute force over the faces (Moller-Trumbore): a click is rare, and this stays well under a
/// frame for meshes of a few hundred thousand faces.
pub fn ray_nearest_vertex(
    origin: glam::Vec3,
    dir: glam::Vec3,
    positions: &[glam::Vec3],
    faces: &[[u32; 3]],
) -> Option<(f32, usize)> {
    let mut best: Option<(f32, [u32; 3], f32, f32)> = None;
    for f in faces {
        let (Some(&a), Some(&b), Some(&c)) =
            (positions.get(f[0] as usize), positions.get(f[1] as usize), positions.get(f[2] as usize))
        else {
            continue;
        };
        let (e1, e2) = (b - a, c - a);
        let p = dir.cross(e2);
        let det = e1.dot(p);
        if det.abs() < 1e-12 {
            continue;
        }
        let inv = 1.0 / det;
        let s = origin - a;
        let u = s.dot(p) * inv;
        if !(0.0..=1.0).contains(&u) {
            continue;
        }
        let q = s.cross(e1);
        let v = dir.dot(q) * inv;
        if v < 0.0 || u + v > 1.0 {
            continue;
        }
        let d = e2.dot(q) * inv;
        if d > 0.0 && best.is_none_or(|(bd, ..)| d < bd) {
            best = Some((d, *f, u, v));
        }
    }
    let (d, f, u, v) = best?;
    // The corner with the largest barycentric weight.
    let w = [1.0 - u - v, u, v];
    let k = (0..3).max_by(|&i, &j| w[i].total_cmp(&w[j])).unwrap_or(0);
    Some((d, f[k] as usize))
}
