//! Normalisation into the unit sphere and the manual/automatic alignment transform.

use super::mesh::{Aabb, Mesh};
use glam::{Affine3A, EulerRot, Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};

/// x' = scale * rotation * x + translation. Invertible as long as scale != 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Similarity {
    pub scale: f32,
    pub rotation: Quat,
    pub translation: Vec3,
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity { scale: 1.0, rotation: Quat::IDENTITY, translation: Vec3::ZERO }
    }
}

impl Similarity {
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.scale * (self.rotation * p) + self.translation
    }
    pub(crate) fn apply_normal(&self, n: Vec3) -> Vec3 {
        (self.rotation * n).normalize_or(Vec3::Z)
    }
    pub(crate) fn inverse(&self) -> Similarity {
        let inv_rot = self.rotation.inverse();
        let inv_scale = 1.0 / self.scale;
        Similarity { scale: inv_scale, rotation: inv_rot, translation: -(inv_scale * (inv_rot * self.translation)) }
    }
    pub(crate) fn to_affine(self) -> Affine3A {
        Affine3A::from_scale_rotation_translation(Vec3::splat(self.scale), self.rotation, self.translation)
    }
    /// self after other: x -> self(other(x)).
    pub fn compose(&self, other: &Similarity) -> Similarity {
        Similarity {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.apply(other.translation),
        }
    }
}

/// How a shape's centre is chosen before scaling into the unit sphere.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum CenterMode {
    /// Centre of the axis-aligned bounding box (the method's pre-processing).
    #[default]
    BoundingBox,
    /// Mean of the vertex positions.
    Centroid,
}

/// The transform that moves a shape into the unit sphere: centre at the origin, farthest
/// vertex at distance 1. Its inverse writes results back into the original frame.
pub fn unit_sphere_normalization(positions: &[Vec3], mode: CenterMode) -> Option<Similarity> {
    let center = match mode {
        CenterMode::BoundingBox => Aabb::from_points(positions)?.center(),
        CenterMode::Centroid => {
            if positions.is_empty() {
                return None;
            }
            // Sum in f64: a million f32 additions drift visibly.
            let s = positions.iter().fold(glam::DVec3::ZERO, |acc, p| acc + p.as_dvec3());
            (s / positions.len() as f64).as_vec3()
        }
    };
    let radius = positions.iter().map(|p| p.distance(center)).fold(0.0f32, f32::max);
    if !(radius.is_finite() && radius > 0.0) {
        return None;
    }
    let scale = 1.0 / radius;
    Some(Similarity { scale, rotation: Quat::IDENTITY, translation: -scale * center })
}

/// A shape brought into the unit sphere, remembering how to go back.
#[derive(Clone, Debug)]
pub struct NormalizedMesh {
    /// The mesh in normalised coordinates.
    pub mesh: Mesh,
    /// normalised_from_original.
    pub normalization: Similarity,
}

impl NormalizedMesh {
    pub fn new(original: &Mesh, mode: CenterMode) -> Option<NormalizedMesh> {
        let normalization = unit_sphere_normalization(&original.positions, mode)?;
        Some(NormalizedMesh { mesh: original.transformed(&normalization), normalization })
    }
    pub fn original_from_normalized(&self) -> Similarity {
        self.normalization.inverse()
    }
}

/// The user's alignment of the target relative to the source, in normalised space:
/// first the axis flips (in the target's own frame), then uniform scale, then the
/// rotation (intrinsic X, then Y, then Z, in degrees), then the translation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Alignment {
    pub euler_deg: [f32; 3],
    pub flip: [bool; 3],
    pub translation: [f32; 3],
    pub scale: f32,
}

impl Default for Alignment {
    fn default() -> Self {
        Alignment { euler_deg: [0.0; 3], flip: [false; 3], translation: [0.0; 3], scale: 1.0 }
    }
}

impl Alignment {
    pub fn is_identity(&self) -> bool {
        *self == Alignment::default()
    }
    pub fn rotation(&self) -> Quat {
        let [x, y, z] = self.euler_deg.map(f32::to_radians);
        Quat::from_euler(EulerRot::XYZ, x, y, z)
    }
    fn flip_matrix(&self) -> Mat3 {
        let s = |b: bool| if b { -1.0 } else { 1.0 };
        Mat3::from_diagonal(Vec3::new(s(self.flip[0]), s(self.flip[1]), s(self.flip[2])))
    }
    /// aligned_from_target (target in normalised coordinates).
    pub(crate) fn to_affine(self) -> Affine3A {
        let linear = Mat3::from_quat(self.rotation()) * (self.scale * self.flip_matrix());
        Affine3A::from_mat3_translation(linear, Vec3::from(self.translation))
    }
    /// Whether the transform mirrors (odd number of flips): triangle winding then flips too.
    pub fn mirrors(&self) -> bool {
        self.flip.iter().filter(|&&f| f).count() % 2 == 1
    }
    /// Rotate by a quarter turn about one world axis (0 = X, 1 = Y, 2 = Z), composing with
    /// the current rotation rather than adding to one Euler angle, so snaps do what they say
    /// whatever the other angles are.
    pub fn snap_quarter_turn(&mut self, axis: usize, positive: bool) {
        let angle = if positive { 90f32 } else { -90f32 }.to_radians();
        let q = Quat::from_axis_angle(Vec3::AXES[axis], angle) * self.rotation();
        self.set_rotation(q);
        // Round away float noise so a snap shows 90.0, not 89.99999.
        self.euler_deg = self.euler_deg.map(|d| {
            let r = (d * 1000.0).round() / 1000.0;
            if r <= -180.0 { r + 360.0 } else { r }
        });
    }
    pub(crate) fn set_rotation(&mut self, q: Quat) {
        let (x, y, z) = q.normalize().to_euler(EulerRot::XYZ);
        self.euler_deg = [x.to_degrees(), y.to_degrees(), z.to_degrees()];
    }
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.to_affine().transform_point3(p)
    }
    /// This alignment with its scale and translation chosen so that the aligned target has
    /// the source's surface area and area-weighted centroid (rotation and flips kept). Each
    /// shape is normalised into the unit sphere by its own bounding box, so two poses of one
    /// shape (a bent and a straight tube) come out at different scales; matching the areas
    /// undoes that for isometric pairs. Rotations and flips keep areas, and a similarity moves
    /// the area-weighted centroid with the points, so the target's own area and centroid
    /// suffice: no transformed copy of the mesh is needed.
    pub fn with_matched_area(&self, source: &Mesh, target: &Mesh) -> Option<Alignment> {
        let (source_area, source_centroid) = source.area_and_centroid()?;
        let (target_area, target_centroid) = target.area_and_centroid()?;
        let scale = (source_area / target_area).sqrt();
        let scaled = Alignment { scale, translation: [0.0; 3], ..*self };
        let translation = source_centroid - scaled.apply(target_centroid);
        scale.is_finite().then(|| Alignment { scale, translation: translation.to_array(), ..*self })
    }

    /// Apply to a mesh: positions and normals (inverse transpose), and winding when mirrored.
    pub fn apply_to_mesh(&self, mesh: &Mesh) -> Mesh {
        let affine = self.to_affine();
        let normal_matrix = Mat3::from(affine.matrix3).inverse().transpose();
        let mut out = mesh.clone();
        out.positions = mesh.positions.iter().map(|&p| affine.transform_point3(p)).collect();
        if let Some(n) = &mesh.normals {
            out.normals = Some(n.iter().map(|&v| (normal_matrix * v).normalize_or(Vec3::Z)).collect());
        }
        if self.mirrors() {
            for f in &mut out.faces {
                f.swap(1, 2);
            }
        }
        out
    }
}

// Beside the similarity it applies, so the mesh type needs nothing from here.
impl Mesh {
    /// A copy with every position mapped through `sim` (normals rotated accordingly).
    pub(crate) fn transformed(&self, sim: &Similarity) -> Mesh {
        let mut out = self.clone();
        out.positions = self.positions.iter().map(|&p| sim.apply(p)).collect();
        if let Some(n) = &self.normals {
            out.normals = Some(n.iter().map(|&v| sim.apply_normal(v)).collect());
        }
        out
    }
}
