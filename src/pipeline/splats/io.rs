//! Files of the splat stage: Gaussians as the standard 3DGS PLY (what splat viewers open) and
//! the whole dynamic model as safetensors.

use super::error::SplatError;
use super::model::{DeformNet, Dense, SplatModel};
use super::raster::normalize_quat;
use crate::geometry::io::atomic_write;
use glam::Vec3;
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

/// The attributes of the 3DGS PLY layout, in the order written.
pub const GAUSSIAN_PLY_PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];

/// Gaussians in file form: logit opacity, log scale, quaternion (w, x, y, z), SH degree 0.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianCloud {
    pub means: Vec<Vec3>,
    pub f_dc: Vec<Vec3>,
    pub opacity_logits: Vec<f32>,
    pub log_scales: Vec<Vec3>,
    pub rotations: Vec<[f32; 4]>,
}

impl GaussianCloud {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
    /// The model's Gaussians at time t (None: canonical).
    #[cfg(test)]
    pub(crate) fn from_model(model: &SplatModel, t: Option<f32>) -> GaussianCloud {
        Self::from_splats(model, &model.splats(t).0)
    }
    /// The model's Gaussians as already evaluated (`splats` from [`SplatModel::splats`]).
    pub(crate) fn from_splats(model: &SplatModel, splats: &[super::raster::Splat]) -> GaussianCloud {
        GaussianCloud {
            means: splats.iter().map(|s| s.mean).collect(),
            // The colour as evaluated (it changes over t when the model has a colour rate).
            f_dc: splats.iter().map(|s| (s.color - glam::Vec3::splat(0.5)) / super::model::SH_C0).collect(),
            // The opacity as evaluated (it changes over t when the model has an opacity over time).
            opacity_logits: splats
                .iter()
                .map(|s| {
                    let o = s.opacity.clamp(1e-7, 1.0 - 1e-7);
                    (o / (1.0 - o)).ln()
                })
                .collect(),
            log_scales: model.log_scales.clone(),
            rotations: splats
                .iter()
                .map(|s| {
                    let q = glam::Quat::from_mat3(&s.rotation).normalize();
                    [q.w, q.x, q.y, q.z]
                })
                .collect(),
        }
    }
}

/// Write binary little-endian 3DGS PLY.
pub fn write_gaussian_ply(cloud: &GaussianCloud, path: &Path) -> Result<(), SplatError> {
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment SRIF Studio splats (3DGS layout: logit opacity, log scale, rotation wxyz)\nelement vertex {}\n",
        cloud.len()
    );
    for p in GAUSSIAN_PLY_PROPERTIES {
        header.push_str(&format!("property float {p}\n"));
    }
    header.push_str("end_header\n");
    atomic_write(path, |w| {
        w.write_all(header.as_bytes())?;
        for i in 0..cloud.len() {
            let m = cloud.means[i];
            let c = cloud.f_dc[i];
            let s = cloud.log_scales[i];
            let q = normalize_quat(cloud.rotations[i]);
            let row = [
                m.x,
                m.y,
                m.z,
                0.0,
                0.0,
                0.0,
                c.x,
                c.y,
                c.z,
                cloud.opacity_logits[i],
                s.x,
                s.y,
                s.z,
                q[0],
                q[1],
                q[2],
                q[3],
            ];
            for v in row {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        Ok(())
    })
    .map_err(|e| SplatError::file(path, e.to_string()))
}

/// Read a 3DGS PLY (binary little endian, float vertex properties in any order; extra ones such
/// as f_rest_* are skipped).
pub fn read_gaussian_ply(path: &Path) -> Result<GaussianCloud, SplatError> {
    let bytes = std::fs::read(path).map_err(|e| SplatError::file(path, e.to_string()))?;
    let bad = |m: String| SplatError::file(path, m);
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or_else(|| bad("not a PLY file (no end_header)".into()))?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("header is not text".into()))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(bad("not a PLY file".into()));
    }
    let mut count: Option<usize> = None;
    let mut props: Vec<String> = Vec::new();
    let mut in_vertex = false;
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _] if *f != "binary_little_endian" => {
                return Err(bad(format!("format {f}: only binary_little_endian splat files are read")));
            }
            ["element", "vertex", n] => {
                if count.is_some() {
                    return Err(bad("two vertex elements".into()));
                }
                count = Some(n.parse().map_err(|_| bad(format!("vertex count {n}")))?);
                in_vertex = true;
            }
            ["element", ..] if (in_vertex || count.is_none()) => {
                return Err(bad("the vertex element must come first".into()));
            }
            ["property", ty, name] if in_vertex => {
                if *ty != "float" && *ty != "float32" {
                    return Err(bad(format!("property {name} is {ty}; splat properties are float")));
                }
                props.push(name.to_string());
            }
            _ => {}
        }
    }
    let n = count.ok_or_else(|| bad("no vertex element".into()))?;
    let index: HashMap<&str, usize> = props.iter().enumerate().map(|(i, p)| (p.as_str(), i)).collect();
    let col = |name: &str| index.get(name).copied().ok_or_else(|| bad(format!("missing property {name}")));
    let need: Vec<usize> = [
        "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1",
        "rot_2", "rot_3",
    ]
    .iter()
    .map(|p| col(p))
    .collect::<Result<_, _>>()?;
    let stride = props.len() * 4;
    let body = &bytes[end + 11..];
    if body.len() < n.saturating_mul(stride) {
        return Err(bad(format!("truncated: {n} splats need {} bytes, found {}", n * stride, body.len())));
    }
    let mut cloud = GaussianCloud::default();
    for i in 0..n {
        let row = &body[i * stride..(i + 1) * stride];
        let v = |k: usize| {
            let o = need[k] * 4;
            f32::from_le_bytes([row[o], row[o + 1], row[o + 2], row[o + 3]])
        };
        let vals: Vec<f32> = (0..14).map(v).collect();
        if vals.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("splat {i} has a non-finite value")));
        }
        cloud.means.push(Vec3::new(vals[0], vals[1], vals[2]));
        cloud.f_dc.push(Vec3::new(vals[3], vals[4], vals[5]));
        cloud.opacity_logits.push(vals[6]);
        cloud.log_scales.push(Vec3::new(vals[7], vals[8], vals[9]));
        cloud.rotations.push([vals[10], vals[11], vals[12], vals[13]]);
    }
    Ok(cloud)
}

const MODEL_FORMAT: &str = "srif-splats/1";

fn vec3s(v: &[Vec3]) -> Vec<f32> {
    v.iter().flat_map(|p| p.to_array()).collect()
}

/// Save the whole model (canonical Gaussians, nodes, binding, network) as safetensors.
pub(crate) fn save_model(model: &SplatModel, path: &Path) -> Result<(), SplatError> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let n = model.len();
    let m = model.nodes.len();
    tensors.push(("gaussians.means".into(), vec![n, 3], vec3s(&model.means)));
    tensors.push(("gaussians.log_scales".into(), vec![n, 3], vec3s(&model.log_scales)));
    tensors.push(("gaussians.rotations".into(), vec![n, 4], model.rotations.iter().flatten().copied().collect()));
    tensors.push(("gaussians.opacity_logits".into(), vec![n], model.opacity_logits.clone()));
    tensors.push(("gaussians.f_dc".into(), vec![n, 3], vec3s(&model.f_dc)));
    if let Some(rate) = &model.f_dc_rate {
        tensors.push(("gaussians.f_dc_rate".into(), vec![n, 3], vec3s(rate)));
    }
    if let Some(time) = &model.opacity_time {
        tensors.push(("gaussians.opacity_time".into(), vec![n, 2], time.iter().flatten().copied().collect()));
    }
    tensors.push(("gaussians.binding".into(), vec![n, 3], model.binding.iter().flatten().map(|&i| i as f32).collect()));
    tensors.push(("nodes.positions".into(), vec![m, 3], vec3s(&model.nodes)));
    tensors.push(("nodes.log_radius".into(), vec![m], model.node_log_radius.clone()));
    let k = model.node_neighbours.iter().map(|v| v.len()).max().unwrap_or(0);
    tensors.push((
        "nodes.neighbours".into(),
        vec![m, k],
        model.node_neighbours.iter().flat_map(|v| (0..k).map(|j| v.get(j).map_or(-1.0, |&i| i as f32))).collect(),
    ));
    for (i, l) in model.net.layers.iter().enumerate() {
        tensors.push((format!("net.{i}.weight"), vec![l.outputs, l.inputs], l.weight.clone()));
        tensors.push((format!("net.{i}.bias"), vec![l.outputs], l.bias.clone()));
    }
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.into_iter().map(|(name, shape, data)| (name, shape, bytemuck::cast_slice(&data).to_vec())).collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(name, shape, data)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)
                .map(|v| (name.clone(), v))
        })
        .collect::<Result<_, _>>()
        .map_err(|e| SplatError::file(path, e.to_string()))?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), MODEL_FORMAT.to_string());
    meta.insert("position_frequencies".to_string(), model.net.position_frequencies.to_string());
    meta.insert("time_frequencies".to_string(), model.net.time_frequencies.to_string());
    // Written only when not 1, as models before it were.
    if model.net.time_scale != 1.0 {
        meta.insert("time_scale".to_string(), model.net.time_scale.to_string());
    }
    if let Some(t0) = model.net.anchor_time {
        meta.insert("anchor_time".to_string(), t0.to_string());
    }
    meta.insert("layout".to_string(), "rotations wxyz unnormalised; colour = 0.5 + 0.2820948 (f_dc + t f_dc_rate); opacity = sigmoid(logit + rise t + bump 4t(1-t)) with (rise, bump) = opacity_time when present; scale = exp(log); warp x' = sum_k w_k (R_k (x - p_k) + p_k + T_k) with the net's [PE(p_k), PE(t)] -> (dq, T), minus its output at anchor_time when that is set".to_string());
    let out = safetensors::serialize(views, Some(meta)).map_err(|e| SplatError::file(path, e.to_string()))?;
    atomic_write(path, |w| w.write_all(&out)).map_err(|e| SplatError::file(path, e.to_string()))
}

/// Load what [`save_model`] wrote; every shape and index is checked.
pub fn load_model(path: &Path) -> Result<SplatModel, SplatError> {
    let bytes = std::fs::read(path).map_err(|e| SplatError::file(path, e.to_string()))?;
    let bad = |m: String| SplatError::file(path, m);
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(MODEL_FORMAT) {
        return Err(bad(format!("not a {MODEL_FORMAT} model")));
    }
    let freq = |k: &str| {
        meta.get(k)
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&f| f <= 16)
            .ok_or_else(|| bad(format!("{k} missing")))
    };
    let (pf, tf) = (freq("position_frequencies")?, freq("time_frequencies")?);
    // Models written before the anchor existed have none (their warp is the net's output).
    let anchor_time = match meta.get("anchor_time") {
        None => None,
        Some(v) => Some(
            v.parse::<f32>()
                .ok()
                .filter(|t| t.is_finite())
                .ok_or_else(|| bad(format!("anchor_time {v:?} is not a number")))?,
        ),
    };
    let time_scale = match meta.get("time_scale") {
        None => 1.0,
        Some(v) => v
            .parse::<f32>()
            .ok()
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| bad(format!("time_scale {v:?} is not a positive number")))?,
    };
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let get = |name: &str, cols: Option<usize>| -> Result<(Vec<usize>, Vec<f32>), SplatError> {
        let view = st.tensor(name).map_err(|_| bad(format!("missing tensor {name}")))?;
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(bad(format!("{name}: expected f32")));
        }
        let data: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if data.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("{name}: non-finite values")));
        }
        let shape = view.shape().to_vec();
        if let Some(c) = cols
            && shape.get(1) != Some(&c)
        {
            return Err(bad(format!("{name}: shape {shape:?}")));
        }
        Ok((shape, data))
    };
    let v3 = |d: Vec<f32>| d.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect::<Vec<_>>();
    let (shape, means) = get("gaussians.means", Some(3))?;
    let n = shape[0];
    let m_shape = get("nodes.positions", Some(3))?;
    let m = m_shape.0[0];
    let check = |name: &str, d: &[f32], want: usize| {
        if d.len() == want { Ok(()) } else { Err(bad(format!("{name}: {} values, expected {want}", d.len()))) }
    };
    let log_scales = get("gaussians.log_scales", Some(3))?.1;
    check("gaussians.log_scales", &log_scales, 3 * n)?;
    let rotations = get("gaussians.rotations", Some(4))?.1;
    check("gaussians.rotations", &rotations, 4 * n)?;
    let opacity = get("gaussians.opacity_logits", None)?.1;
    check("gaussians.opacity_logits", &opacity, n)?;
    let f_dc = get("gaussians.f_dc", Some(3))?.1;
    check("gaussians.f_dc", &f_dc, 3 * n)?;
    // Models written before the colour rate existed have constant colours.
    let f_dc_rate = match st.tensor("gaussians.f_dc_rate") {
        Ok(_) => {
            let rate = get("gaussians.f_dc_rate", Some(3))?.1;
            check("gaussians.f_dc_rate", &rate, 3 * n)?;
            Some(v3(rate))
        }
        Err(_) => None,
    };
    // Nor had models before the opacity over time.
    let opacity_time = match st.tensor("gaussians.opacity_time") {
        Ok(_) => {
            let time = get("gaussians.opacity_time", Some(2))?.1;
            check("gaussians.opacity_time", &time, 2 * n)?;
            Some(time.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
        }
        Err(_) => None,
    };
    let binding = get("gaussians.binding", Some(3))?.1;
    check("gaussians.binding", &binding, 3 * n)?;
    if binding.iter().any(|&b| b < 0.0 || b as usize >= m || b.fract() != 0.0) {
        return Err(bad("gaussians.binding: node index out of range".into()));
    }
    let radius = get("nodes.log_radius", None)?.1;
    check("nodes.log_radius", &radius, m)?;
    let (nshape, nbrs) = get("nodes.neighbours", None)?;
    let k = nshape.get(1).copied().unwrap_or(0);
    check("nodes.neighbours", &nbrs, m * k)?;
    if nbrs.iter().any(|&b| b >= m as f32) {
        return Err(bad("nodes.neighbours: index out of range".into()));
    }
    let mut layers = Vec::new();
    let mut width = 3 * (1 + 2 * pf) + (1 + 2 * tf);
    for i in 0.. {
        let name = format!("net.{i}.weight");
        if st.tensor(&name).is_err() {
            break;
        }
        let (shape, weight) = get(&name, Some(width))?;
        let outputs = shape[0];
        let bias = get(&format!("net.{i}.bias"), None)?.1;
        check(&format!("net.{i}.bias"), &bias, outputs)?;
        layers.push(Dense { inputs: width, outputs, weight, bias });
        width = outputs;
    }
    if layers.is_empty() || width != 7 {
        return Err(bad("the network must end in 7 outputs".into()));
    }
    Ok(SplatModel {
        means: v3(means),
        log_scales: v3(log_scales),
        rotations: rotations.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        opacity_logits: opacity,
        f_dc: v3(f_dc),
        f_dc_rate,
        opacity_time,
        nodes: v3(m_shape.1),
        node_log_radius: radius,
        binding: binding.chunks_exact(3).map(|c| [c[0] as u32, c[1] as u32, c[2] as u32]).collect(),
        node_neighbours: if k == 0 {
            vec![Vec::new(); m]
        } else {
            nbrs.chunks(k).map(|c| c.iter().filter(|&&v| v >= 0.0).map(|&v| v as u32).collect()).collect()
        },
        net: DeformNet { position_frequencies: pf, time_frequencies: tf, layers, anchor_time, time_scale },
    })
}
