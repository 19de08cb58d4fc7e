//! Geodesic distances along a mesh's edges (Dijkstra on the edge graph): an upper bound of the
//! surface distance that is exact enough to find and compare a shape's extremities, and cheap
//! (no factorisation; the heat method of `eval` is the accurate one for scoring).

use glam::Vec3;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// A mesh's vertices and edges, each edge with its length.
#[derive(Clone, Debug)]
pub struct EdgeGraph {
    neighbours: Vec<Vec<(u32, f32)>>,
}

/// A heap entry ordered so that `BinaryHeap` pops the nearest first.
#[derive(Clone, Copy, PartialEq)]
struct Frontier {
    distance: f32,
    vertex: u32,
}

impl Eq for Frontier {}

impl Ord for Frontier {
    fn cmp(&self, other: &Self) -> Ordering {
        other.distance.total_cmp(&self.distance).then_with(|| other.vertex.cmp(&self.vertex))
    }
}

impl PartialOrd for Frontier {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl EdgeGraph {
    /// The edge graph of `faces` over `positions`; faces naming a vertex out of range are
    /// skipped (validation refuses such meshes before they get here).
    pub fn new(positions: &[Vec3], faces: &[[u32; 3]]) -> EdgeGraph {
        let n = positions.len();
        let mut neighbours: Vec<Vec<(u32, f32)>> = vec![Vec::new(); n];
        for f in faces.iter().filter(|f| f.iter().all(|&i| (i as usize) < n)) {
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                if a == b || neighbours[a as usize].iter().any(|&(j, _)| j == b) {
                    continue;
                }
                let length = positions[a as usize].distance(positions[b as usize]);
                neighbours[a as usize].push((b, length));
                neighbours[b as usize].push((a, length));
            }
        }
        EdgeGraph { neighbours }
    }

    pub fn vertex_count(&self) -> usize {
        self.neighbours.len()
    }

    /// The vertices one edge from `v`.
    pub fn ring(&self, v: usize) -> impl Iterator<Item = usize> + '_ {
        self.neighbours.get(v).into_iter().flatten().map(|&(u, _)| u as usize)
    }

    /// Distance of every vertex from the nearest of `sources` (infinite where no edge path
    /// reaches; sources out of range are ignored).
    pub fn distances_from(&self, sources: &[usize]) -> Vec<f32> {
        let mut distance = vec![f32::INFINITY; self.neighbours.len()];
        let mut heap = BinaryHeap::new();
        for &s in sources.iter().filter(|&&s| s < self.neighbours.len()) {
            distance[s] = 0.0;
            heap.push(Frontier { distance: 0.0, vertex: s as u32 });
        }
        while let Some(Frontier { distance: d, vertex }) = heap.pop() {
            if d > distance[vertex as usize] {
                continue;
            }
            for &(next, length) in &self.neighbours[vertex as usize] {
                let through = d + length;
                if through < distance[next as usize] {
                    distance[next as usize] = through;
                    heap.push(Frontier { distance: through, vertex: next });
                }
            }
        }
        distance
    }

    /// The vertices closer than `radius` to `source`, with their distances (the source
    /// included), visiting only that neighbourhood.
    pub fn within(&self, source: usize, radius: f32) -> HashMap<usize, f32> {
        let mut distance = HashMap::new();
        if source >= self.neighbours.len() {
            return distance;
        }
        distance.insert(source, 0.0f32);
        let mut heap = BinaryHeap::from([Frontier { distance: 0.0, vertex: source as u32 }]);
        while let Some(Frontier { distance: d, vertex }) = heap.pop() {
            if distance.get(&(vertex as usize)).is_some_and(|&best| d > best) {
                continue;
            }
            for &(next, length) in &self.neighbours[vertex as usize] {
                let through = d + length;
                if through < radius && distance.get(&(next as usize)).is_none_or(|&best| through < best) {
                    distance.insert(next as usize, through);
                    heap.push(Frontier { distance: through, vertex: next });
                }
            }
        }
        distance
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A strip of unit squares along x, two triangles each.
    fn strip(squares: usize) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut positions = Vec::new();
        for i in 0..=squares {
            positions.push(Vec3::new(i as f32, 0.0, 0.0));
            positions.push(Vec3::new(i as f32, 1.0, 0.0));
        }
        let mut faces = Vec::new();
        for i in 0..squares as u32 {
            let (a, b, c, d) = (2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3);
            faces.push([a, c, b]);
            faces.push([b, c, d]);
        }
        (positions, faces)
    }

    #[test]
    fn distances_follow_the_edges_and_stop_at_other_components() {
        let (mut positions, mut faces) = strip(4);
        // A separate triangle that no edge path reaches.
        let base = positions.len() as u32;
        positions.extend([Vec3::new(10.0, 0.0, 0.0), Vec3::new(11.0, 0.0, 0.0), Vec3::new(10.0, 1.0, 0.0)]);
        faces.push([base, base + 1, base + 2]);
        let graph = EdgeGraph::new(&positions, &faces);
        let d = graph.distances_from(&[0]);
        // Along the bottom edge, one unit per square.
        for i in 0..=4 {
            assert!((d[2 * i] - i as f32).abs() < 1e-5, "vertex {}: {}", 2 * i, d[2 * i]);
        }
        // From the first top corner to the last bottom one, one diagonal cuts a corner.
        let from_top = graph.distances_from(&[1]);
        assert!((from_top[8] - (3.0 + 2f32.sqrt())).abs() < 1e-5, "{}", from_top[8]);
        assert!(d[base as usize].is_infinite());
        // Two sources: each vertex takes the nearer.
        let two = graph.distances_from(&[0, 8]);
        assert!((two[4] - 2.0).abs() < 1e-5 && (two[6] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn within_agrees_with_the_full_search_inside_its_radius() {
        let (positions, faces) = strip(6);
        let graph = EdgeGraph::new(&positions, &faces);
        let full = graph.distances_from(&[5]);
        let near = graph.within(5, 2.5);
        for (v, &d) in full.iter().enumerate() {
            match near.get(&v) {
                Some(&dn) => assert!((dn - d).abs() < 1e-5),
                None => assert!(d >= 2.5, "vertex {v} at {d} should be within"),
            }
        }
        assert!(graph.within(999, 1.0).is_empty());
    }
}
