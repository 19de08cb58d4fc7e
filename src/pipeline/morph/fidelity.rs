//! Known answers for stages 2 and 3: pairs of shapes whose in-between shapes are known (an
//! ellipsoid scaled, a shape moved or turned, a same-topology pair whose vertex lerp is a sensible
//! in-between), rendered by stage 1 at every morph time. A morph is scored frame by frame against
//! the true in-between renders (silhouette IoU, mask pieces, stray area, colour error), and a
//! surface cloud against the true in-between mesh (cloud to surface, surface to cloud).
//!
//! Used by the tests at small sizes and by `srif bench --morph-fidelity` at full size.

use super::{MorphError, MorphFrames, MorphResult, Morpher, mask_of, view_pairs};
use crate::geometry::Mesh;
use crate::geometry::spatial::{PointIndex, SurfaceIndex};
use crate::pipeline::views::{ShapeViews, ViewsError, ViewsResult, ViewsSettings, render_shape_views, render_views};
use crate::render::GpuContext;
use glam::{Quat, Vec3};
use serde::Serialize;
use std::sync::atomic::AtomicBool;

#[derive(Debug, thiserror::Error)]
pub enum FidelityError {
    #[error("views: {0}")]
    Views(#[from] ViewsError),
    #[error("morph: {0}")]
    Morph(#[from] MorphError),
    #[error("{0}")]
    Invalid(String),
}

/// How the known pair's shape moves from source (alpha 0) to target (alpha 1).
#[derive(Clone, Debug)]
enum Motion {
    /// The base mesh scaled per axis, the scale lerped.
    Scale { from: Vec3, to: Vec3 },
    /// The base mesh moved, the offset lerped.
    Translate { from: Vec3, to: Vec3 },
    /// The base mesh turned about an axis through the origin, the angle lerped.
    Rotate { axis: Vec3, angle: f32 },
    /// Vertex i lerped from the base mesh to this mesh's vertex i (same faces).
    Lerp { target: Vec<Vec3> },
}

/// A pair of shapes (in the views' space: normalised, aligned) with known in-betweens.
#[derive(Clone, Debug)]
pub struct KnownPair {
    pub name: String,
    base: Mesh,
    motion: Motion,
}

impl KnownPair {
    /// A unit sphere and the same sphere scaled to (1, 0.45, 0.45): the in-between at alpha is
    /// the sphere scaled to (1, 1 - 0.55 alpha, 1 - 0.55 alpha).
    pub fn ellipsoids(subdivisions: u32) -> KnownPair {
        let base = crate::geometry::primitives::icosphere(subdivisions);
        KnownPair {
            name: "ellipsoids".into(),
            base,
            motion: Motion::Scale { from: Vec3::ONE, to: Vec3::new(1.0, 0.45, 0.45) },
        }
    }

    /// An ellipsoid (0.55, 0.35, 0.3) moved from x = -0.3 to x = +0.3 and up by 0.1.
    pub fn translated(subdivisions: u32) -> KnownPair {
        let base = scaled(&crate::geometry::primitives::icosphere(subdivisions), Vec3::new(0.55, 0.35, 0.3));
        KnownPair {
            name: "translated".into(),
            base,
            motion: Motion::Translate { from: Vec3::new(-0.3, -0.05, 0.0), to: Vec3::new(0.3, 0.05, 0.0) },
        }
    }

    /// An ellipsoid (0.85, 0.45, 0.3) turned by 50 degrees about an oblique axis.
    pub fn rotated(subdivisions: u32) -> KnownPair {
        let base = scaled(&crate::geometry::primitives::icosphere(subdivisions), Vec3::new(0.85, 0.45, 0.3));
        KnownPair {
            name: "rotated".into(),
            base,
            motion: Motion::Rotate { axis: Vec3::new(0.3, 1.0, 0.2).normalize(), angle: 50f32.to_radians() },
        }
    }

    /// Two meshes with the same faces and vertex order (both in the views' space): the in-between
    /// is the vertex lerp.
    pub fn lerp(name: &str, source: &Mesh, target: &Mesh) -> Result<KnownPair, FidelityError> {
        if source.positions.len() != target.positions.len() || source.faces != target.faces {
            return Err(FidelityError::Invalid(format!(
                "{name}: a lerp pair needs the same vertices and faces ({} vs {} vertices)",
                source.positions.len(),
                target.positions.len()
            )));
        }
        let base = Mesh {
            name: source.name.clone(),
            positions: source.positions.clone(),
            faces: source.faces.clone(),
            ..Default::default()
        };
        Ok(KnownPair { name: name.into(), base, motion: Motion::Lerp { target: target.positions.clone() } })
    }

    /// The true shape at `alpha` (0: source, 1: target).
    pub fn at(&self, alpha: f32) -> Mesh {
        let positions: Vec<Vec3> = match &self.motion {
            Motion::Scale { from, to } => {
                let s = from.lerp(*to, alpha);
                self.base.positions.iter().map(|&p| p * s).collect()
            }
            Motion::Translate { from, to } => {
                let d = from.lerp(*to, alpha);
                self.base.positions.iter().map(|&p| p + d).collect()
            }
            Motion::Rotate { axis, angle } => {
                let q = Quat::from_axis_angle(*axis, angle * alpha);
                self.base.positions.iter().map(|&p| q * p).collect()
            }
            Motion::Lerp { target } => {
                self.base.positions.iter().zip(target).map(|(&a, &b)| a.lerp(b, alpha)).collect()
            }
        };
        Mesh {
            name: format!("{} at {alpha:.2}", self.name),
            positions,
            faces: self.base.faces.clone(),
            ..Default::default()
        }
    }

    pub fn source(&self) -> Mesh {
        self.at(0.0)
    }

    pub fn target(&self) -> Mesh {
        self.at(1.0)
    }
}

fn scaled(mesh: &Mesh, s: Vec3) -> Mesh {
    Mesh { positions: mesh.positions.iter().map(|&p| p * s).collect(), ..mesh.clone() }
}

/// The pair's stage-1 views, and the true in-between renders at every alpha (frame j of view v:
/// `truth[j].color[v]`; the first and last are the source's and target's renders).
pub struct KnownRenders {
    pub views: ViewsResult,
    pub truth: Vec<ShapeViews>,
    pub alphas: Vec<f32>,
}

/// Render a known pair by stage 1 at every alpha.
pub fn render_known(
    ctx: &GpuContext,
    pair: &KnownPair,
    settings: &ViewsSettings,
    alphas: &[f32],
) -> Result<KnownRenders, FidelityError> {
    let never = AtomicBool::new(false);
    let views = render_views(ctx, &pair.source(), &pair.target(), settings, &mut |_, _| {}, &never)?;
    let mut truth = Vec::with_capacity(alphas.len());
    for &alpha in alphas {
        truth.push(render_shape_views(ctx, &pair.at(alpha), settings, &never)?);
    }
    Ok(KnownRenders { views, truth, alphas: alphas.to_vec() })
}

impl KnownRenders {
    /// A "perfect" morph: every frame the true in-between render (for stage 3 on known input).
    pub fn perfect_morph(&self) -> MorphResult {
        let size = self.views.settings.size;
        let views = self
            .views
            .cameras
            .iter()
            .enumerate()
            .map(|(v, cam)| MorphFrames {
                camera: *cam,
                frames: self.truth.iter().map(|t| t.color[v].clone()).collect(),
                masks: self.truth.iter().map(|t| mask_of(&t.color[v])).collect(),
            })
            .collect();
        MorphResult {
            views,
            alphas: self.alphas.clone(),
            morpher: "known".into(),
            settings: serde_json::json!({}),
            size: [size, size],
        }
    }

    /// Run a morpher on the pair's views at the known alphas.
    pub fn morph(&self, morpher: &dyn Morpher) -> Result<MorphResult, FidelityError> {
        let pairs = view_pairs(&self.views);
        let out = morpher.morph(&pairs, &self.alphas, &|_, _| {}, &AtomicBool::new(false))?;
        let size = self.views.settings.size;
        Ok(MorphResult {
            views: out,
            alphas: self.alphas.clone(),
            morpher: morpher.name().into(),
            settings: morpher.settings(),
            size: [size, size],
        })
    }

    /// Every view and frame of `morph` scored against the truth.
    pub fn score(&self, morph: &MorphResult) -> Result<Vec<FrameFidelity>, FidelityError> {
        if morph.views.len() != self.views.cameras.len() || morph.alphas.len() != self.alphas.len() {
            return Err(FidelityError::Invalid(format!(
                "the morph has {} views x {} frames, the truth {} x {}",
                morph.views.len(),
                morph.alphas.len(),
                self.views.cameras.len(),
                self.alphas.len()
            )));
        }
        let mut out = Vec::new();
        for (v, view) in morph.views.iter().enumerate() {
            for (j, (frame, mask)) in view.frames.iter().zip(&view.masks).enumerate() {
                let truth = &self.truth[j].color[v];
                let m = frame_fidelity(frame, mask, truth, &mask_of(truth));
                out.push(FrameFidelity { view: view.camera.index, frame: j, alpha: self.alphas[j], ..m });
            }
        }
        Ok(out)
    }
}

/// One morph frame against the true in-between render.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct FrameFidelity {
    /// Camera index (of 32).
    pub view: usize,
    pub frame: usize,
    pub alpha: f32,
    /// Intersection over union of the frame's mask and the true silhouette.
    pub iou: f32,
    /// 8-connected pieces of the frame's mask.
    pub components: usize,
    /// Pixels outside the mask's largest piece, as a share of the true silhouette's area.
    pub stray: f32,
    /// The frame's mask area over the true silhouette's (above 1: too big).
    pub area_ratio: f32,
    /// Mean absolute RGB difference inside the true silhouette, in [0, 1] (the frame's background
    /// counts as black, so a missing part costs its colour).
    pub colour_error: f32,
}

/// Score one frame (`mask`: the frame's foreground) against the truth.
pub fn frame_fidelity(
    frame: &image::RgbaImage,
    mask: &image::GrayImage,
    truth: &image::RgbaImage,
    truth_mask: &image::GrayImage,
) -> FrameFidelity {
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let on: Vec<bool> = mask.pixels().map(|p| p.0[0] > 127).collect();
    let true_on: Vec<bool> = truth_mask.pixels().map(|p| p.0[0] > 127).collect();
    let inter = on.iter().zip(&true_on).filter(|(a, b)| **a && **b).count();
    let union = on.iter().zip(&true_on).filter(|(a, b)| **a || **b).count();
    let (_, areas) = super::classical::mask_components(&on, w, h);
    let total: usize = areas.iter().sum();
    let largest = areas.iter().copied().max().unwrap_or(0);
    let true_area = true_on.iter().filter(|&&b| b).count();
    let mut colour = 0.0f64;
    for (i, _) in true_on.iter().enumerate().filter(|(_, b)| **b) {
        let (x, y) = ((i % w) as u32, (i / w) as u32);
        let (p, q) = (frame.get_pixel(x, y).0, truth.get_pixel(x, y).0);
        let p = if on[i] { p } else { [0, 0, 0, 255] };
        colour += (0..3).map(|k| (p[k] as f64 - q[k] as f64).abs()).sum::<f64>() / (3.0 * 255.0);
    }
    FrameFidelity {
        iou: if union == 0 { 1.0 } else { inter as f32 / union as f32 },
        components: areas.len(),
        stray: (total - largest) as f32 / true_area.max(1) as f32,
        area_ratio: total as f32 / true_area.max(1) as f32,
        colour_error: (colour / true_area.max(1) as f64) as f32,
        ..Default::default()
    }
}

/// A surface cloud against the true surface (normalised units).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct CloudFidelity {
    pub points: usize,
    /// Mean distance from a cloud point to the true surface (accuracy).
    pub to_surface: f32,
    /// Mean distance from a true vertex to the nearest cloud point (coverage).
    pub from_surface: f32,
    /// The largest distance from a true vertex to the cloud: the worst uncovered part.
    pub from_surface_max: f32,
}

pub fn cloud_fidelity(cloud: &[Vec3], truth: &Mesh) -> Result<CloudFidelity, FidelityError> {
    let surface = SurfaceIndex::new(&truth.positions, &truth.faces)
        .ok_or_else(|| FidelityError::Invalid("the true mesh has no vertices".into()))?;
    let points = PointIndex::new(cloud).ok_or_else(|| FidelityError::Invalid("the cloud is empty".into()))?;
    let to: f64 = surface.closest_all(cloud).iter().zip(cloud).map(|(s, &p)| s.point.distance(p) as f64).sum();
    let from: Vec<f32> = points.nearest_all(&truth.positions).iter().map(|&(_, d2)| d2.sqrt()).collect();
    Ok(CloudFidelity {
        points: cloud.len(),
        to_surface: (to / cloud.len() as f64) as f32,
        from_surface: from.iter().map(|&d| d as f64).sum::<f64>() as f32 / from.len() as f32,
        from_surface_max: from.iter().copied().fold(0.0, f32::max),
    })
}

/// Mean and worst figures of one frame over its views.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct FrameSummary {
    pub frame: usize,
    pub alpha: f32,
    pub iou_mean: f32,
    pub iou_min: f32,
    pub components_max: usize,
    pub stray_max: f32,
    pub area_ratio_mean: f32,
    pub colour_error_mean: f32,
}

pub fn summarize(scores: &[FrameFidelity]) -> Vec<FrameSummary> {
    let frames = scores.iter().map(|s| s.frame + 1).max().unwrap_or(0);
    (0..frames)
        .map(|j| {
            let of: Vec<&FrameFidelity> = scores.iter().filter(|s| s.frame == j).collect();
            let n = of.len().max(1) as f32;
            FrameSummary {
                frame: j,
                alpha: of.first().map_or(0.0, |s| s.alpha),
                iou_mean: of.iter().map(|s| s.iou).sum::<f32>() / n,
                iou_min: of.iter().map(|s| s.iou).fold(1.0, f32::min),
                components_max: of.iter().map(|s| s.components).max().unwrap_or(0),
                stray_max: of.iter().map(|s| s.stray).fold(0.0, f32::max),
                area_ratio_mean: of.iter().map(|s| s.area_ratio).sum::<f32>() / n,
                colour_error_mean: of.iter().map(|s| s.colour_error).sum::<f32>() / n,
            }
        })
        .collect()
}
