//! Automatic rigid pre-alignment of the target onto the source: PCA axes (with the sign
//! choice that best matches) or ICP from the current alignment.

use super::spatial::{PointIndex, chamfer_squared, stride_subsample};
use super::transform::Alignment;
use glam::{Mat3, Quat, Vec3};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Enough points to pin down a rigid transform; more only costs time.
const SAMPLE: usize = 3000;

fn to_na(v: Vec3) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

fn mat_from_na(m: &Matrix3<f64>) -> Mat3 {
    Mat3::from_cols(
        Vec3::new(m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32),
        Vec3::new(m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32),
        Vec3::new(m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32),
    )
}

fn centroid(p: &[Vec3]) -> Vec3 {
    let s = p.iter().fold(glam::DVec3::ZERO, |a, v| a + v.as_dvec3());
    (s / p.len().max(1) as f64).as_vec3()
}

/// Principal axes as columns, by decreasing variance (a right-handed frame).
fn principal_axes(points: &[Vec3]) -> Matrix3<f64> {
    let c = to_na(centroid(points));
    let mut cov = Matrix3::<f64>::zeros();
    for p in points {
        let d = to_na(*p) - c;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / points.len().max(1) as f64);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Matrix3::<f64>::zeros();
    for (k, &i) in order.iter().enumerate() {
        axes.set_column(k, &eig.eigenvectors.column(i));
    }
    if axes.determinant() < 0.0 {
        let c2 = -axes.column(2);
        axes.set_column(2, &c2);
    }
    axes
}

/// Align the target's principal axes with the source's. Of the four proper rotations that
/// do so, keep the one with the lowest Chamfer distance. Keeps the alignment's flips and
/// scale; replaces its rotation and translation.
pub fn pca_align(source: &[Vec3], target: &[Vec3], current: &Alignment) -> Option<Alignment> {
    if source.len() < 3 || target.len() < 3 {
        return None;
    }
    let src = stride_subsample(source, SAMPLE);
    // The target as flipped and scaled by the user, before rotation and translation.
    let base = Alignment { euler_deg: [0.0; 3], translation: [0.0; 3], ..*current };
    let tgt: Vec<Vec3> = stride_subsample(target, SAMPLE).iter().map(|&p| base.apply(p)).collect();
    let (cs, ct) = (centroid(&src), centroid(&tgt));
    let (es, et) = (principal_axes(&src), principal_axes(&tgt));
    let mut best: Option<(f32, Alignment)> = None;
    for (sx, sy) in [(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)] {
        let signs = Matrix3::from_diagonal(&Vector3::new(sx, sy, sx * sy));
        let r = mat_from_na(&(es * signs * et.transpose()));
        let q = Quat::from_mat3(&r);
        let mut cand = base;
        cand.set_rotation(q);
        let rot = cand.rotation();
        cand.translation = (cs - rot * ct).to_array();
        let moved: Vec<Vec3> = tgt.iter().map(|&p| rot * p + Vec3::from(cand.translation)).collect();
        let cost = chamfer_squared(&src, &moved)?;
        if best.as_ref().is_none_or(|(c, _)| cost < *c) {
            best = Some((cost, cand));
        }
    }
    best.map(|(_, a)| a)
}

/// Result of [`icp_align`].
#[derive(Clone, Debug)]
pub struct IcpResult {
    pub alignment: Alignment,
    pub iterations: usize,
    /// Root-mean-square nearest distance before and after.
    pub rms_before: f32,
    pub rms_after: f32,
}

/// Point-to-point ICP: the aligned target's points are pulled onto their nearest source
/// points; each step solves the best rotation + translation (+ uniform scale when
/// `with_scale`) in closed form (Umeyama). Starts from `current`.
pub fn icp_align(
    source: &[Vec3],
    target: &[Vec3],
    current: &Alignment,
    iterations: usize,
    with_scale: bool,
) -> Option<IcpResult> {
    let src = stride_subsample(source, SAMPLE * 4);
    let index = PointIndex::new(&src)?;
    let tgt = stride_subsample(target, SAMPLE);
    if tgt.len() < 3 {
        return None;
    }
    let mut align = *current;
    let rms = |a: &Alignment| -> f32 {
        let moved: Vec<Vec3> = tgt.iter().map(|&p| a.apply(p)).collect();
        let s: f64 = index.nearest_all(&moved).iter().map(|&(_, d)| d as f64).sum();
        (s / moved.len() as f64).sqrt() as f32
    };
    let rms_before = rms(&align);
    let mut done = 0;
    for it in 0..iterations {
        done = it + 1;
        let moved: Vec<Vec3> = tgt.iter().map(|&p| align.apply(p)).collect();
        let matches: Vec<Vec3> = index.nearest_all(&moved).iter().map(|&(i, _)| src[i]).collect();
        let (mc, sc) = (centroid(&moved), centroid(&matches));
        let mut cov = Matrix3::<f64>::zeros();
        let mut var = 0.0f64;
        for (m, s) in moved.iter().zip(&matches) {
            let (dm, ds) = (to_na(*m - mc), to_na(*s - sc));
            cov += ds * dm.transpose();
            var += dm.norm_squared();
        }
        let n = moved.len() as f64;
        let (cov, var) = (cov / n, var / n);
        let svd = cov.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { break };
        let d = if (u * vt).determinant() < 0.0 { -1.0 } else { 1.0 };
        let dmat = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
        let r = u * dmat * vt;
        let s = if with_scale && var > 0.0 {
            (svd.singular_values[0] + svd.singular_values[1] + d * svd.singular_values[2]) / var
        } else {
            1.0
        };
        let rot = Quat::from_mat3(&mat_from_na(&r)).normalize();
        let s = s as f32;
        let t = sc - s * (rot * mc);
        // Compose the step with the current alignment (flips stay in the target's frame).
        let old_t = Vec3::from(align.translation);
        let new_rot = rot * align.rotation();
        align.scale *= s;
        align.translation = (s * (rot * old_t) + t).to_array();
        align.set_rotation(new_rot);
        let step = (rot.angle_between(Quat::IDENTITY)).abs() + t.length() + (s - 1.0).abs();
        if step < 1e-6 {
            break;
        }
    }
    let rms_after = rms(&align);
    Some(IcpResult { alignment: align, iterations: done, rms_before, rms_after })
}

/// The rotation nearest to `m` (Kabsch: U V^T from its SVD, with the last column of U flipped
/// when that would be a reflection); the identity when the SVD fails. ARAP's local step.
pub(crate) fn nearest_rotation<T: nalgebra::RealField + Copy>(m: &Matrix3<T>) -> Matrix3<T> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { return Matrix3::identity() };
    let r = u * vt;
    if r.determinant() >= T::zero() {
        return r;
    }
    let mut flipped = u;
    let c = -flipped.column(2);
    flipped.set_column(2, &c);
    flipped * vt
}
