//! Simple meshes with known geometry, for tests, benchmarks and demos.

use super::mesh::Mesh;
use glam::Vec3;

/// A unit icosphere: the icosahedron with each triangle split in four `subdivisions` times.
pub fn icosphere(subdivisions: u32) -> Mesh {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut pos: Vec<Vec3> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Vec3::new(x, y, z).normalize())
    .collect();
    let mut faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut cache = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        for [a, b, c] in faces {
            let mut mid = |x: u32, y: u32| {
                *cache.entry((x.min(y), x.max(y))).or_insert_with(|| {
                    pos.push(((pos[x as usize] + pos[y as usize]) * 0.5).normalize());
                    pos.len() as u32 - 1
                })
            };
            let (ab, bc, ca) = (mid(a, b), mid(b, c), mid(c, a));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    Mesh { name: format!("icosphere{subdivisions}"), positions: pos, faces, ..Default::default() }
}

/// A flat n × n vertex grid over [0, 1]² in the z = 0 plane.
pub fn grid(n: usize) -> Mesh {
    let n = n.max(2);
    let mut m = Mesh { name: format!("grid{n}"), ..Default::default() };
    for y in 0..n {
        for x in 0..n {
            m.positions.push(Vec3::new(x as f32 / (n - 1) as f32, y as f32 / (n - 1) as f32, 0.0));
        }
    }
    for y in 0..n - 1 {
        for x in 0..n - 1 {
            let i = (y * n + x) as u32;
            let n32 = n as u32;
            m.faces.push([i, i + 1, i + n32 + 1]);
            m.faces.push([i, i + n32 + 1, i + n32]);
        }
    }
    m
}

/// A torus with about `triangles` triangles (a closed, smooth surface with both curvatures).
pub fn torus(triangles: usize) -> Mesh {
    let n = ((triangles as f64 / 2.0).sqrt() as usize).max(3);
    let (rings, sides) = (n * 2, n.div_ceil(2).max(3));
    let (big, small) = (0.7f32, 0.3f32);
    let mut m = Mesh { name: format!("torus{triangles}"), ..Default::default() };
    for i in 0..rings {
        let u = i as f32 / rings as f32 * std::f32::consts::TAU;
        for j in 0..sides {
            let v = j as f32 / sides as f32 * std::f32::consts::TAU;
            let r = big + small * v.cos();
            m.positions.push(Vec3::new(r * u.cos(), small * v.sin(), r * u.sin()));
        }
    }
    for i in 0..rings {
        for j in 0..sides {
            let a = (i * sides + j) as u32;
            let b = (((i + 1) % rings) * sides + j) as u32;
            let c = (((i + 1) % rings) * sides + (j + 1) % sides) as u32;
            let d = (i * sides + (j + 1) % sides) as u32;
            m.faces.push([a, b, c]);
            m.faces.push([a, c, d]);
        }
    }
    m
}
