//! Matching the two shapes' extremities (the tips of legs, tails, heads, horns: local maxima of
//! the average geodesic distance) to place the parts a first refinement left on the wrong limb.
//!
//! A closest-point pull carries a thin part to whatever surface is nearest: a cow's hanging tail
//! ends on a bull's hind leg when the bull's tail curls up over its back, and neither the flow
//! nor the morph moves it (BENCHMARKS.md, "Extremities", session 25). What the map does get right
//! are most extremities (the feet): those it takes to a target extremity that takes them back
//! are *anchors*, and every other extremity is then known by its geodesic distances to the
//! anchors, which a tail tip keeps however its tail is posed. A source extremity and a target
//! extremity whose distance profiles agree, clearly better than with any other, become a
//! landmark pair of a second refinement.

use crate::geometry::geodesic::EdgeGraph;
use crate::geometry::mesh::{component_labels, surface_area};
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// How extremities are found and matched (distances in multiples of the shape's
/// sqrt(surface area), so they do not depend on its scale).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExtremitySettings {
    /// An extremity has the largest average geodesic distance within this radius.
    pub radius: f32,
    /// A source extremity the map takes this close to a target extremity, and which that
    /// target extremity's preimage lies nearest, is an anchor.
    pub anchor_distance: f32,
    /// Fewer anchors than this and nothing is matched (the distance profiles would say little).
    pub min_anchors: usize,
    /// The largest relative difference of two extremities' distances to the anchors for a match.
    pub max_profile_difference: f32,
    /// A match's profile difference must be this many times smaller than the next best of
    /// either extremity (an ambiguous extremity, as one of a left-right pair, is left alone).
    pub ratio: f32,
}

impl Default for ExtremitySettings {
    /// Chosen on the semantic benchmark's eight pairs (BENCHMARKS.md, session 25).
    fn default() -> Self {
        ExtremitySettings {
            radius: 0.15,
            anchor_distance: 0.06,
            min_anchors: 3,
            max_profile_difference: 0.15,
            ratio: 1.5,
        }
    }
}

/// Average geodesic distances from this many spread sources stand in for the average over all
/// vertices (their maxima, the extremities, are stable long before).
const AVERAGE_SOURCES: usize = 24;

/// A shape's extremities with what matching them needs.
#[derive(Clone, Debug)]
pub struct ShapeExtremities {
    /// Vertex indices, the most extreme first.
    pub vertices: Vec<usize>,
    /// Geodesic distances from each extremity to every vertex, over the scale.
    distances: Vec<Vec<f32>>,
}

impl ShapeExtremities {
    /// The extremities of a mesh; empty for a point cloud or a shape without area.
    pub fn find(positions: &[Vec3], faces: &[[u32; 3]], radius: f32) -> ShapeExtremities {
        let empty = ShapeExtremities { vertices: Vec::new(), distances: Vec::new() };
        // (Validated meshes have no face out of range; one that had would find nothing.)
        if positions.is_empty() || faces.iter().flatten().any(|&i| i as usize >= positions.len()) {
            return empty;
        }
        let area = surface_area(positions, faces);
        if !(area.is_finite() && area > 0.0) {
            return empty;
        }
        let scale = area.sqrt();
        let graph = EdgeGraph::new(positions, faces);
        let average = average_geodesic_distance(&graph, &component_labels(positions.len(), faces));
        let mut ranked: Vec<usize> = (0..positions.len()).filter(|&v| average[v].is_finite()).collect();
        ranked.sort_by(|&a, &b| average[b].total_cmp(&average[a]));
        let Some(&median) = ranked.get(ranked.len() / 2) else { return empty };
        let median = average[median];
        let mut vertices: Vec<usize> = Vec::new();
        let mut covered = vec![f32::INFINITY; positions.len()];
        for &v in &ranked {
            if average[v] < median {
                break;
            }
            if covered[v] < radius * scale {
                continue;
            }
            // A local maximum over the radius (the 1-ring first: most vertices fail there).
            let higher = |u: usize| average[u] > average[v];
            if graph.ring(v).any(higher) {
                continue;
            }
            if graph.within(v, radius * scale).keys().any(|&u| higher(u)) {
                continue;
            }
            vertices.push(v);
            for (c, d) in covered.iter_mut().zip(graph.distances_from(&[v])) {
                *c = c.min(d);
            }
        }
        let distances =
            vertices.iter().map(|&v| graph.distances_from(&[v]).into_iter().map(|d| d / scale).collect()).collect();
        ShapeExtremities { vertices, distances }
    }
}

/// Mean geodesic distance of every vertex of the largest connected component from spread
/// sources in it (farthest point sampling along the surface); infinite elsewhere. The body
/// carries the limbs; the loose pieces of a scan (Wuson has 51: eyes, horns) would otherwise
/// each take a source and leave the body few.
fn average_geodesic_distance(graph: &EdgeGraph, components: &[usize]) -> Vec<f32> {
    let n = graph.vertex_count();
    let Some(start) = vertex_of_largest_component(components) else { return Vec::new() };
    let first = graph.distances_from(&[start]);
    let mut source = farthest(&first).unwrap_or(start);
    let mut nearest_source = vec![f32::INFINITY; n];
    let mut sum = vec![0.0f32; n];
    for _ in 0..AVERAGE_SOURCES.min(n) {
        let d = graph.distances_from(&[source]);
        for v in 0..n {
            sum[v] += d[v];
            nearest_source[v] = nearest_source[v].min(d[v]);
        }
        match farthest(&nearest_source) {
            Some(v) => source = v,
            None => break,
        }
    }
    // Vertices of other components summed infinities: they stay infinite.
    sum.iter().map(|&s| s / AVERAGE_SOURCES.min(n) as f32).collect()
}

/// The first vertex of the connected component with the most vertices (the first such
/// component on a tie; None for no vertices), from each vertex's component label.
fn vertex_of_largest_component(components: &[usize]) -> Option<usize> {
    let mut size = vec![0usize; components.iter().copied().max()? + 1];
    components.iter().for_each(|&c| size[c] += 1);
    let largest = (0..size.len()).max_by(|&a, &b| size[a].cmp(&size[b]).then(b.cmp(&a)))?;
    components.iter().position(|&c| c == largest)
}

fn farthest(distances: &[f32]) -> Option<usize> {
    distances.iter().enumerate().filter(|(_, d)| d.is_finite()).max_by(|a, b| a.1.total_cmp(b.1)).map(|(v, _)| v)
}

/// What matching found: extremity pairs (source vertex, target vertex).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExtremityMatches {
    pub source_extremities: usize,
    pub target_extremities: usize,
    /// Extremities the map already takes to each other.
    pub anchors: Vec<(usize, usize)>,
    /// Extremities matched by their distances to the anchors (the new landmarks), with their
    /// profile difference.
    pub matched: Vec<(usize, usize, f32)>,
}

impl ExtremityMatches {
    /// What was found, in one short line for `srif register` and the app's status line (the
    /// matched ones are the second pass's landmarks).
    pub fn describe(&self) -> String {
        format!(
            "{} on the source and {} on the target, {} anchored, {} matched",
            self.source_extremities,
            self.target_extremities,
            self.anchors.len(),
            self.matched.len()
        )
    }
}

/// Match the extremities of the two shapes given `s2t` (each source vertex's target vertex).
pub fn match_extremities(
    source: &ShapeExtremities,
    target: &ShapeExtremities,
    s2t: &[usize],
    settings: &ExtremitySettings,
) -> ExtremityMatches {
    let mut found = ExtremityMatches {
        source_extremities: source.vertices.len(),
        target_extremities: target.vertices.len(),
        ..Default::default()
    };
    let target_vertices = target.distances.first().map_or(0, Vec::len);
    if s2t.is_empty() || s2t.iter().any(|&j| j >= target_vertices) || source.vertices.iter().any(|&i| i >= s2t.len()) {
        return found;
    }
    // The source extremity nearest (on the source) to the preimage of each target extremity:
    // the source vertex the map takes nearest to it.
    let preimage_extremity: Vec<Option<usize>> = target
        .distances
        .iter()
        .map(|dt| {
            let preimage = (0..s2t.len()).min_by(|&a, &b| dt[s2t[a]].total_cmp(&dt[s2t[b]]))?;
            nearest(source.distances.iter().map(|ds| ds[preimage]))
        })
        .collect();
    // Anchors as (source extremity, target extremity) indices.
    let mut anchors: Vec<(usize, usize)> = Vec::new();
    for (e, &v) in source.vertices.iter().enumerate() {
        let Some(f) = nearest(target.distances.iter().map(|dt| dt[s2t[v]])) else { continue };
        if target.distances[f][s2t[v]] < settings.anchor_distance && preimage_extremity[f] == Some(e) {
            anchors.push((e, f));
        }
    }
    found.anchors = anchors.iter().map(|&(e, f)| (source.vertices[e], target.vertices[f])).collect();
    if anchors.len() < settings.min_anchors.max(1) {
        return found;
    }
    let free_s: Vec<usize> = (0..source.vertices.len()).filter(|&e| anchors.iter().all(|a| a.0 != e)).collect();
    let free_t: Vec<usize> = (0..target.vertices.len()).filter(|&f| anchors.iter().all(|a| a.1 != f)).collect();
    // Relative L1 difference of the two extremities' distances to the anchors.
    let difference = |e: usize, f: usize| -> f32 {
        let (mut diff, mut total) = (0.0f32, 0.0f32);
        for &(a, b) in &anchors {
            let (ds, dt) = (source.distances[e][source.vertices[a]], target.distances[f][target.vertices[b]]);
            diff += (ds - dt).abs();
            total += 0.5 * (ds + dt);
        }
        if total > 0.0 && diff.is_finite() { diff / total } else { f32::INFINITY }
    };
    let table: Vec<Vec<f32>> = free_s.iter().map(|&e| free_t.iter().map(|&f| difference(e, f)).collect()).collect();
    for (row, &e) in free_s.iter().enumerate() {
        let Some(col) = nearest(table[row].iter().copied()) else { continue };
        let best = table[row][col];
        // (Written so that a NaN setting matches nothing.)
        let close_enough = best <= settings.max_profile_difference;
        if !close_enough || nearest(table.iter().map(|r| r[col])) != Some(row) {
            continue;
        }
        let clear = |d: f32| d >= settings.ratio * best;
        let row_clear = table[row].iter().enumerate().filter(|&(c, _)| c != col).all(|(_, &d)| clear(d));
        let col_clear = table.iter().enumerate().filter(|&(r, _)| r != row).all(|(_, r)| clear(r[col]));
        if row_clear && col_clear {
            found.matched.push((source.vertices[e], target.vertices[free_t[col]], best));
        }
    }
    found
}

/// Index of the smallest finite value.
fn nearest(values: impl Iterator<Item = f32>) -> Option<usize> {
    values.enumerate().filter(|(_, d)| d.is_finite()).min_by(|a, b| a.1.total_cmp(&b.1)).map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::icosphere;

    /// A unit sphere with a narrow spike of each length along each direction: a body with limbs.
    fn spiky(spikes: &[(Vec3, f32)]) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let sphere = icosphere(4);
        let positions = sphere
            .positions
            .iter()
            .map(|&p| {
                let n = p.normalize();
                let grown: f32 = spikes
                    .iter()
                    .map(|&(d, length)| length * ((n.dot(d.normalize()) - 0.9) / 0.1).max(0.0).powf(1.5))
                    .sum();
                n * (1.0 + grown)
            })
            .collect();
        (positions, sphere.faces.clone())
    }

    fn tip(positions: &[Vec3], direction: Vec3) -> usize {
        let d = direction.normalize();
        (0..positions.len()).max_by(|&a, &b| positions[a].dot(d).total_cmp(&positions[b].dot(d))).unwrap_or(0)
    }

    const LEGS: [Vec3; 4] = [
        Vec3::new(1.0, -1.0, 0.6),
        Vec3::new(1.0, -1.0, -0.6),
        Vec3::new(-1.0, -1.0, 0.6),
        Vec3::new(-1.0, -1.0, -0.6),
    ];
    const HEAD: Vec3 = Vec3::new(1.0, 0.4, 0.0);

    fn animal(tails: &[Vec3]) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut spikes: Vec<(Vec3, f32)> = LEGS.iter().map(|&d| (d, 1.5)).collect();
        spikes.push((HEAD, 0.8));
        spikes.extend(tails.iter().map(|&d| (d, 1.1)));
        spiky(&spikes)
    }

    #[test]
    fn the_extremities_of_a_body_with_limbs_are_the_limbs_tips() {
        let tail = Vec3::new(-1.0, 0.3, 0.0);
        let (positions, faces) = animal(&[tail]);
        let found = ShapeExtremities::find(&positions, &faces, ExtremitySettings::default().radius);
        let tips: Vec<usize> = LEGS.iter().chain([&HEAD, &tail]).map(|&d| tip(&positions, d)).collect();
        // Every limb's tip is found, and they are the six most extreme.
        assert!(found.vertices.len() >= 6, "{:?}", found.vertices);
        for &t in &tips {
            assert!(found.vertices[..6].contains(&t), "tip {t} not among {:?}", found.vertices);
        }
        // A point cloud has none.
        assert!(ShapeExtremities::find(&positions, &[], 0.15).vertices.is_empty());
        // Loose pieces beside the body (a scan's eyes and horns) change nothing: the sources of
        // the average stay on the body, and the pieces have no extremities.
        let (mut loose, mut loose_faces) = (positions.clone(), faces.clone());
        for k in 0..40u32 {
            let base = loose.len() as u32;
            let at = Vec3::new(5.0 + k as f32, 0.0, 0.0);
            loose.extend([at, at + Vec3::X * 0.1, at + Vec3::Y * 0.1]);
            loose_faces.push([base, base + 1, base + 2]);
        }
        let with_pieces = ShapeExtremities::find(&loose, &loose_faces, ExtremitySettings::default().radius);
        assert!(with_pieces.vertices.iter().all(|&v| v < positions.len()), "{:?}", with_pieces.vertices);
        for &t in &tips {
            assert!(with_pieces.vertices[..6].contains(&t), "tip {t} not among {:?}", with_pieces.vertices);
        }
    }

    /// The map a refinement gives when it has pulled a part onto the wrong surface: the identity,
    /// except that every vertex of the spike around `direction` goes to `wrong`.
    fn map_losing(positions: &[Vec3], direction: Vec3, wrong: usize) -> Vec<usize> {
        let d = direction.normalize();
        (0..positions.len()).map(|v| if positions[v].normalize().dot(d) > 0.85 { wrong } else { v }).collect()
    }

    #[test]
    fn a_tail_the_map_lost_is_found_again_by_its_distances_to_the_feet() {
        let tail = Vec3::new(-1.0, 0.3, 0.0);
        let (positions, faces) = animal(&[tail]);
        let settings = ExtremitySettings::default();
        let shape = ShapeExtremities::find(&positions, &faces, settings.radius);
        let back = tip(&positions, Vec3::new(-0.3, 1.0, 0.0));
        let s2t = map_losing(&positions, tail, back);
        let found = match_extremities(&shape, &shape, &s2t, &settings);
        let tail_tip = tip(&positions, tail);
        // The feet and the head are anchors; the tail is matched to itself, and only it.
        assert!(found.anchors.len() >= 5, "{found:?}");
        assert!(!found.anchors.iter().any(|&(s, _)| s == tail_tip));
        assert_eq!(found.matched.iter().map(|&(s, t, _)| (s, t)).collect::<Vec<_>>(), [(tail_tip, tail_tip)]);
        // With the map right everywhere there is nothing to add.
        let identity: Vec<usize> = (0..positions.len()).collect();
        assert!(match_extremities(&shape, &shape, &identity, &settings).matched.is_empty());
        // A map that knows nothing has no anchors, so matches nothing.
        let nothing = match_extremities(&shape, &shape, &vec![0; positions.len()], &settings);
        assert!(nothing.anchors.len() < settings.min_anchors && nothing.matched.is_empty());
    }

    #[test]
    fn two_tails_alike_to_the_anchors_are_left_alone() {
        // Limbs in the body's plane of symmetry (z = 0) and two tails mirrored across it: their
        // distances to every anchor are the same, so which goes where is not the profiles' to
        // say. (Mirrored across a plane the anchors are not in, as left and right feet, they
        // would be told apart.)
        let limbs = [
            (Vec3::new(1.0, -1.0, 0.0), 1.5),
            (Vec3::new(-1.0, -1.0, 0.0), 1.5),
            (Vec3::new(0.0, -1.0, 0.0), 1.2),
            (HEAD, 0.8),
        ];
        let tails = [Vec3::new(-1.0, 0.3, 0.6), Vec3::new(-1.0, 0.3, -0.6)];
        let spikes: Vec<(Vec3, f32)> = limbs.iter().copied().chain(tails.iter().map(|&d| (d, 1.1))).collect();
        let (positions, faces) = spiky(&spikes);
        let settings = ExtremitySettings::default();
        let shape = ShapeExtremities::find(&positions, &faces, settings.radius);
        let back = tip(&positions, Vec3::new(0.3, 1.0, 0.0));
        let lost_one = map_losing(&positions, tails[0], back);
        let lost_both: Vec<usize> =
            map_losing(&positions, tails[1], back).iter().zip(&lost_one).map(|(&a, &b)| a.min(b)).collect();
        let found = match_extremities(&shape, &shape, &lost_both, &settings);
        assert!(found.anchors.len() >= 4, "{found:?}");
        let tips = tails.map(|d| tip(&positions, d));
        assert!(!found.matched.iter().any(|&(s, _, _)| tips.contains(&s)), "{found:?}");
        // One tail lost, the other anchored: the lost one has one candidate left and is found.
        let found = match_extremities(&shape, &shape, &lost_one, &settings);
        let on_the_lost_tail = |v: usize| positions[v].normalize().dot(tails[0].normalize()) > 0.97;
        assert!(matches!(found.matched[..], [(s, t, _)] if s == t && on_the_lost_tail(s)), "{found:?}");
        // A map of the wrong size matches nothing rather than reading out of range.
        assert_eq!(match_extremities(&shape, &shape, &lost_both[..10], &settings).matched, []);
    }
}
