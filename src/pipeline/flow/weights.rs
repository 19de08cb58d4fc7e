//! The flow's weights as plain arrays, and a CPU evaluator for them: inference on every
//! source vertex, previews while training, the timeline's cache. Independent of the training
//! framework, so a saved flow loads without it.

use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// One ConcatSquash layer: out = (W x + b) ⊙ sigmoid(w_g t + b_g) + w_b t.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerWeights {
    pub inputs: usize,
    pub outputs: usize,
    /// Row-major [inputs][outputs] (x W).
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub gate_w: Vec<f32>,
    pub gate_b: Vec<f32>,
    pub hyper_w: Vec<f32>,
}

/// Architecture and fixed settings saved next to the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct FlowConfig {
    pub hidden: usize,
    /// Number of ConcatSquash layers (3 -> H -> ... -> 3).
    pub layers: usize,
    pub format: String,
}

/// A trained (or training) flow, evaluable without the training framework.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowWeights {
    pub layers: Vec<LayerWeights>,
    /// Per-axis affine before the flow: x = (y - in_shift) * exp(-in_log_scale).
    pub in_log_scale: [f32; 3],
    pub in_shift: [f32; 3],
    /// Per-axis affine after the flow: y = x * exp(out_log_scale) + out_shift.
    pub out_log_scale: [f32; 3],
    pub out_shift: [f32; 3],
    /// End time T of the flow (the morph parameter s in [0, 1] maps to t = s T).
    pub end_time: f32,
}

/// Errors reading or writing weights.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{}: {message}", path.display())]
    File { path: std::path::PathBuf, message: String },
}

impl FlowWeights {
    pub fn hidden(&self) -> usize {
        self.layers.first().map_or(0, |l| l.outputs)
    }

    pub fn to_flow_space(&self, y: Vec3) -> Vec3 {
        let s = Vec3::from(self.in_log_scale);
        (y - Vec3::from(self.in_shift)) * (-s).exp()
    }
    pub fn from_flow_space(&self, x: Vec3) -> Vec3 {
        x * Vec3::from(self.out_log_scale).exp() + Vec3::from(self.out_shift)
    }

    // `integrate_flow_space` lives with the kernels it runs on (`super::fast`), so this file,
    // the weights' format, depends on nothing above it.

    /// Where the flow carries `points` (source space) at each of `times` (s in [0, 1],
    /// ascending), with `steps_per_unit` RK4 steps per unit of s.
    pub fn trajectory(&self, points: &[Vec3], times: &[f32], steps_per_unit: usize) -> Vec<Vec<Vec3>> {
        let mut x: Vec<Vec3> = points.iter().map(|&p| self.to_flow_space(p)).collect();
        let mut s = 0.0f32;
        let mut out = Vec::with_capacity(times.len());
        for &t in times {
            if t > s {
                let n = ((t - s) * steps_per_unit as f32).ceil() as usize;
                self.integrate_flow_space(&mut x, s, t, n);
                s = t;
            }
            out.push(x.iter().map(|&p| self.from_flow_space(p)).collect());
        }
        out
    }

    /// Points at morph time s (0 = source, 1 = target).
    pub fn deform(&self, points: &[Vec3], s: f32, steps_per_unit: usize) -> Vec<Vec3> {
        self.trajectory(points, &[s], steps_per_unit).pop().unwrap_or_default()
    }

    /// Save as safetensors (weights) and JSON (config) side by side.
    pub fn save(&self, weights_path: &Path, config_path: &Path) -> Result<(), WeightsError> {
        let err = |path: &Path, e: String| WeightsError::File { path: path.to_path_buf(), message: e };
        let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut push = |name: String, shape: Vec<usize>, data: &[f32]| {
            tensors.push((name, shape, bytemuck::cast_slice(data).to_vec()))
        };
        for (i, l) in self.layers.iter().enumerate() {
            push(format!("layers.{i}.weight"), vec![l.inputs, l.outputs], &l.w);
            push(format!("layers.{i}.bias"), vec![l.outputs], &l.b);
            push(format!("layers.{i}.gate_weight"), vec![l.outputs], &l.gate_w);
            push(format!("layers.{i}.gate_bias"), vec![l.outputs], &l.gate_b);
            push(format!("layers.{i}.hyper_weight"), vec![l.outputs], &l.hyper_w);
        }
        push("in.log_scale".into(), vec![3], &self.in_log_scale);
        push("in.shift".into(), vec![3], &self.in_shift);
        push("out.log_scale".into(), vec![3], &self.out_log_scale);
        push("out.shift".into(), vec![3], &self.out_shift);
        push("end_time".into(), vec![1], &[self.end_time]);
        let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
            .iter()
            .map(|(n, s, d)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d).map(|v| (n.clone(), v))
            })
            .collect::<Result<_, _>>()
            .map_err(|e| err(weights_path, e.to_string()))?;
        let bytes = safetensors::serialize(views, None).map_err(|e| err(weights_path, e.to_string()))?;
        crate::geometry::io::atomic_write(weights_path, |w| std::io::Write::write_all(w, &bytes))
            .map_err(|e| err(weights_path, e.to_string()))?;
        let config = FlowConfig {
            hidden: self.hidden(),
            layers: self.layers.len(),
            format: "srif-flow/1 (ConcatSquash, tanh, per-axis affine in/out, learnable T)".into(),
        };
        let json = serde_json::to_string_pretty(&config).map_err(|e| err(config_path, e.to_string()))?;
        crate::geometry::io::atomic_write(config_path, |w| std::io::Write::write_all(w, json.as_bytes()))
            .map_err(|e| err(config_path, e.to_string()))
    }

    /// Load what [`save`](Self::save) wrote.
    pub fn load(weights_path: &Path) -> Result<FlowWeights, WeightsError> {
        let err = |e: String| WeightsError::File { path: weights_path.to_path_buf(), message: e };
        let bytes = std::fs::read(weights_path).map_err(|e| err(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let mut map: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(err(format!("{name}: expected f32, found {:?}", view.dtype())));
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            map.insert(name, (view.shape().to_vec(), data));
        }
        let take = |map: &mut HashMap<String, (Vec<usize>, Vec<f32>)>,
                    name: &str,
                    len: Option<usize>|
         -> Result<(Vec<usize>, Vec<f32>), WeightsError> {
            let (shape, data) = map.remove(name).ok_or_else(|| err(format!("missing tensor {name}")))?;
            if let Some(n) = len
                && data.len() != n
            {
                return Err(err(format!("{name}: {} values, expected {n}", data.len())));
            }
            if data.iter().any(|v| !v.is_finite()) {
                return Err(err(format!("{name}: non-finite values")));
            }
            Ok((shape, data))
        };
        let mut layers = Vec::new();
        let mut prev_out = 3usize;
        for i in 0.. {
            if !map.contains_key(&format!("layers.{i}.weight")) {
                break;
            }
            let (shape, w) = take(&mut map, &format!("layers.{i}.weight"), None)?;
            let [inputs, outputs] = shape[..] else { return Err(err(format!("layers.{i}.weight: shape {shape:?}"))) };
            if inputs != prev_out || w.len() != inputs * outputs {
                return Err(err(format!("layers.{i}.weight: shape {shape:?} does not follow the previous layer")));
            }
            prev_out = outputs;
            let get =
                |map: &mut HashMap<_, _>, n: &str| take(map, &format!("layers.{i}.{n}"), Some(outputs)).map(|(_, d)| d);
            layers.push(LayerWeights {
                inputs,
                outputs,
                w,
                b: get(&mut map, "bias")?,
                gate_w: get(&mut map, "gate_weight")?,
                gate_b: get(&mut map, "gate_bias")?,
                hyper_w: get(&mut map, "hyper_weight")?,
            });
        }
        if layers.is_empty() || prev_out != 3 {
            return Err(err("no layers, or the last layer does not output 3 values".into()));
        }
        let v3 = |map: &mut HashMap<_, _>, n: &str| -> Result<[f32; 3], WeightsError> {
            let (_, d) = take(map, n, Some(3))?;
            Ok([d[0], d[1], d[2]])
        };
        let in_log_scale = v3(&mut map, "in.log_scale")?;
        let in_shift = v3(&mut map, "in.shift")?;
        let out_log_scale = v3(&mut map, "out.log_scale")?;
        let out_shift = v3(&mut map, "out.shift")?;
        let (_, t) = take(&mut map, "end_time", Some(1))?;
        if t[0] <= 0.0 {
            return Err(err("end_time must be positive".into()));
        }
        Ok(FlowWeights { layers, in_log_scale, in_shift, out_log_scale, out_shift, end_time: t[0] })
    }
}

/// The same tanh as the training graph's (see `net::tanh_via_exp`), and for the same reason:
/// `f32::tanh` is glibc's scalar `tanhf`, several times slower than `f32::exp`.
#[inline]
pub fn tanh_via_exp(x: f32) -> f32 {
    // 2 sigmoid(2x) - 1, with the sigmoid written so that exp never overflows.
    let s = if x >= 0.0 {
        1.0 / (1.0 + (-2.0 * x).exp())
    } else {
        let e = (2.0 * x).exp();
        e / (1.0 + e)
    };
    2.0 * s - 1.0
}
