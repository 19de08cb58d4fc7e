//! Evaluation metrics: heat-method geodesics against analytic distances, and metrics of maps
//! with known values.

use glam::Vec3;
use srif_studio::eval::*;
use srif_studio::geometry::primitives::{grid, icosphere};

#[test]
fn heat_geodesics_on_a_plane_match_euclidean_distance() {
    let m = grid(41);
    let g = HeatGeodesics::new(&m, 1.0).unwrap();
    let source = 20 * 41 + 20; // the centre
    let d = g.distances_from(source);
    let c = m.positions[source];
    let (mut sum, mut count) = (0.0, 0);
    for (i, p) in m.positions.iter().enumerate() {
        let truth = p.distance(c) as f64;
        if truth > 0.1 && truth < 0.45 {
            sum += (d[i] - truth).abs() / truth;
            count += 1;
        }
    }
    let rel = sum / count as f64;
    eprintln!("plane: mean relative error {:.3}% over {count} vertices", rel * 100.0);
    assert!(rel < 0.03, "mean relative error {rel}");
    assert_eq!(d[source], 0.0);
}

#[test]
fn heat_geodesics_on_a_sphere_match_great_circle_distance() {
    let m = icosphere(4);
    let g = HeatGeodesics::new(&m, 1.0).unwrap();
    let d = g.distances_from(0);
    let p0 = m.positions[0];
    let err: f64 = m.positions.iter().zip(&d).map(|(p, &di)| (di - (p.dot(p0).clamp(-1.0, 1.0) as f64).acos()).abs()).sum::<f64>() / m.positions.len() as f64;
    eprintln!("sphere: mean absolute error {err:.4} (of distances up to pi)");
    assert!(err / std::f64::consts::PI < 0.02, "mean error {err}");
    assert!((g.area() - 4.0 * std::f64::consts::PI).abs() < 0.05 * 4.0 * std::f64::consts::PI);
}

#[test]
fn metrics_of_known_maps() {
    let m = icosphere(2);
    let n = m.positions.len();
    let identity: Vec<usize> = (0..n).collect();
    let g = HeatGeodesics::new(&m, 1.0).unwrap();
    let pairs: Vec<(usize, usize)> = (0..n).step_by(17).map(|i| (i, i)).collect();
    let errors = geodesic_errors(&g, &identity, &pairs);
    assert!(errors.iter().all(|&e| e == 0.0), "identity map: zero error");
    assert_eq!(coverage(&identity, n), 1.0);
    assert_eq!(bijectivity(&m, &m, &identity, &identity), 0.0);
    // The cotangent formula gives the Dirichlet energy of the identity exactly: the area.
    assert!((dirichlet_energy(&m, &m, &identity) - 1.0).abs() < 1e-5);
    let constant = vec![3usize; n];
    assert_eq!(coverage(&constant, n), 1.0 / n as f64);
    assert_eq!(dirichlet_energy(&m, &m, &constant), 0.0);
    assert!(bijectivity(&m, &m, &constant, &constant) > 0.1);
    // A map onto the antipode: every error is half the great circle over sqrt(area).
    let antipode: Vec<usize> = m.positions.iter().map(|p| m.positions.iter().enumerate().min_by(|a, b| a.1.distance(-*p).total_cmp(&b.1.distance(-*p))).unwrap().0).collect();
    let e = geodesic_errors(&g, &antipode, &pairs);
    let expected = std::f64::consts::PI / (4.0 * std::f64::consts::PI).sqrt();
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    assert!((mean - expected).abs() < 0.05 * expected, "{mean} vs {expected}");
    let curve = cumulative_curve(&[0.0, 0.1, 0.2, 0.3], &[0.05, 0.15, 0.25, 1.0]);
    assert_eq!(curve, vec![0.25, 0.5, 0.75, 1.0]);
    let _ = Vec3::ZERO;
}
