//! Reading a diffusers model folder: one component's `config.json` and its safetensors file,
//! with every tensor taken by name exactly once. Building a network takes each parameter by its
//! diffusers key and checks its shape; [`Weights::finish`] then refuses a file with tensors no
//! parameter took, so weights of another model (or a config that does not match its weights)
//! fail with the first offending key named instead of loading half a network.

use super::error::SdError;
use crate::pipeline::flow::net::SeededRng;
use burn::prelude::*;
use burn::tensor::TensorData;
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The file names diffusers writes, in the order they are tried.
const WEIGHT_FILES: [&str; 2] = ["diffusion_pytorch_model.safetensors", "model.safetensors"];

/// A component's `config.json` as JSON, with readers that name the file and the field on error.
pub(crate) struct ComponentConfig {
    pub path: PathBuf,
    pub json: serde_json::Value,
}

impl ComponentConfig {
    pub fn load(dir: &Path) -> Result<ComponentConfig, SdError> {
        let path = dir.join("config.json");
        let text =
            std::fs::read_to_string(&path).map_err(|e| SdError::File { path: path.clone(), message: e.to_string() })?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| SdError::File { path: path.clone(), message: format!("not JSON: {e}") })?;
        if !json.is_object() {
            return Err(SdError::File { path, message: "not a JSON object".into() });
        }
        Ok(ComponentConfig { path, json })
    }

    fn bad(&self, key: &str, message: impl Into<String>) -> SdError {
        SdError::Config { path: self.path.clone(), key: key.into(), message: message.into() }
    }

    fn field(&self, key: &str) -> Option<&serde_json::Value> {
        self.json.get(key).filter(|v| !v.is_null())
    }

    pub fn usize(&self, key: &str, default: Option<usize>) -> Result<usize, SdError> {
        match self.field(key) {
            None => default.ok_or_else(|| self.bad(key, "missing")),
            Some(v) => v
                .as_u64()
                .map(|n| n as usize)
                .filter(|&n| n > 0)
                .ok_or_else(|| self.bad(key, format!("{v}: expected a positive integer"))),
        }
    }

    pub fn f64(&self, key: &str, default: Option<f64>) -> Result<f64, SdError> {
        match self.field(key) {
            None => default.ok_or_else(|| self.bad(key, "missing")),
            Some(v) => {
                v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| self.bad(key, format!("{v}: expected a number")))
            }
        }
    }

    pub fn bool(&self, key: &str, default: bool) -> Result<bool, SdError> {
        match self.field(key) {
            None => Ok(default),
            Some(v) => v.as_bool().ok_or_else(|| self.bad(key, format!("{v}: expected true or false"))),
        }
    }

    pub(crate) fn string(&self, key: &str, default: Option<&str>) -> Result<String, SdError> {
        match self.field(key) {
            None => default.map(str::to_string).ok_or_else(|| self.bad(key, "missing")),
            Some(v) => v.as_str().map(str::to_string).ok_or_else(|| self.bad(key, format!("{v}: expected a string"))),
        }
    }

    pub(crate) fn strings(&self, key: &str) -> Result<Vec<String>, SdError> {
        let list = self.field(key).and_then(|v| v.as_array()).ok_or_else(|| self.bad(key, "missing or not a list"))?;
        list.iter()
            .map(|v| v.as_str().map(str::to_string).ok_or_else(|| self.bad(key, format!("{v}: expected a string"))))
            .collect()
    }

    /// A non-empty list of positive integers.
    pub(crate) fn usizes(&self, key: &str) -> Result<Vec<usize>, SdError> {
        let list = self
            .field(key)
            .and_then(|v| v.as_array())
            .filter(|l| !l.is_empty())
            .ok_or_else(|| self.bad(key, "missing, empty or not a list"))?;
        list.iter()
            .map(|v| {
                v.as_u64()
                    .map(|n| n as usize)
                    .filter(|&n| n > 0)
                    .ok_or_else(|| self.bad(key, format!("{v}: expected a positive integer")))
            })
            .collect()
    }

    /// A field that is either one integer for every block or a list with one per block.
    pub(crate) fn per_block(&self, key: &str, blocks: usize) -> Result<Option<Vec<usize>>, SdError> {
        match self.field(key) {
            None => Ok(None),
            Some(v) if v.is_u64() => Ok(Some(vec![self.usize(key, None)?; blocks])),
            Some(_) => {
                let list = self.usizes(key)?;
                if list.len() != blocks {
                    return Err(self.bad(key, format!("{} entries for {blocks} blocks", list.len())));
                }
                Ok(Some(list))
            }
        }
    }

    /// Fails when a field is present with a value other than the ones this port implements.
    pub(crate) fn require(&self, key: &str, allowed: &[serde_json::Value], what: &str) -> Result<(), SdError> {
        match self.field(key) {
            Some(v) if !allowed.contains(v) => Err(self.bad(key, format!("{v} is not supported ({what})"))),
            _ => Ok(()),
        }
    }
}

/// One tensor of the file, as f32 on the host until a layer takes it.
struct Entry {
    shape: Vec<usize>,
    values: Vec<f32>,
}

/// A tensor as written: name, shape, row-major values.
pub(crate) type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// The tensors of one safetensors file, taken by name.
pub struct Weights {
    path: PathBuf,
    entries: BTreeMap<String, Entry>,
    device: Device,
    /// When set, `take` makes up every tensor it is asked for (seeded) and keeps a copy: how
    /// the tiny test models get the exact keys and shapes the networks read.
    random: Option<(SeededRng, Vec<NamedTensor>)>,
}

impl Weights {
    /// The weight file of a component folder (`diffusion_pytorch_model.safetensors` or
    /// `model.safetensors`); f32, f16 and bf16 tensors are read as f32.
    pub fn load(dir: &Path, device: &Device) -> Result<Weights, SdError> {
        let path =
            WEIGHT_FILES.iter().map(|name| dir.join(name)).find(|p| p.is_file()).ok_or_else(|| SdError::File {
                path: dir.to_path_buf(),
                message: format!(
                    "no weights: expected {} (safetensors; .bin checkpoints are not read)",
                    WEIGHT_FILES.join(" or ")
                ),
            })?;
        let bytes = std::fs::read(&path).map_err(|e| SdError::File { path: path.clone(), message: e.to_string() })?;
        Self::from_bytes(&bytes, path, device)
    }

    pub(crate) fn from_bytes(bytes: &[u8], path: PathBuf, device: &Device) -> Result<Weights, SdError> {
        let file = SafeTensors::deserialize(bytes)
            .map_err(|e| SdError::File { path: path.clone(), message: format!("not a safetensors file: {e}") })?;
        let mut entries = BTreeMap::new();
        for (name, view) in file.tensors() {
            let data = view.data();
            let values: Vec<f32> = match view.dtype() {
                Dtype::F32 => data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
                Dtype::F16 => data.chunks_exact(2).map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect(),
                Dtype::BF16 => data
                    .chunks_exact(2)
                    .map(|b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16))
                    .collect(),
                // Integer buffers (CLIP's position_ids) carry no weights; they are accepted and ignored.
                Dtype::I64 | Dtype::I32 => Vec::new(),
                other => {
                    return Err(SdError::File {
                        path: path.clone(),
                        message: format!("tensor {name}: dtype {other:?} is not read"),
                    });
                }
            };
            if values.iter().any(|v| !v.is_finite()) {
                return Err(SdError::File {
                    path: path.clone(),
                    message: format!("tensor {name} holds NaN or infinite values"),
                });
            }
            entries.insert(name, Entry { shape: view.shape().to_vec(), values });
        }
        Ok(Weights { path, entries, device: device.clone(), random: None })
    }

    /// A source that invents each requested tensor: norm scales near 1, biases and embeddings
    /// small, other weights uniform with variance 1 / fan-in (so activations stay of order 1).
    pub fn random(seed: u64, device: &Device) -> Weights {
        Weights {
            path: PathBuf::from("<random>"),
            entries: BTreeMap::new(),
            device: device.clone(),
            random: Some((SeededRng::new(seed), Vec::new())),
        }
    }

    /// The tensors a random source handed out, in request order.
    pub(crate) fn into_invented(self) -> Vec<NamedTensor> {
        self.random.map(|(_, made)| made).unwrap_or_default()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The shape of a tensor not yet taken.
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.entries.get(key).map(|e| e.shape.as_slice())
    }

    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// Takes a tensor with exactly this shape.
    pub fn take<const D: usize>(&mut self, key: &str, shape: [usize; D]) -> Result<Tensor<D>, SdError> {
        if let Some((rng, made)) = &mut self.random {
            let values = invent(rng, key, &shape);
            made.push((key.to_string(), shape.to_vec(), values.clone()));
            return Ok(Tensor::<D>::from_data(TensorData::new(values, shape), &self.device));
        }
        let entry =
            self.entries.remove(key).ok_or_else(|| SdError::MissingKey { path: self.path.clone(), key: key.into() })?;
        if entry.shape != shape {
            return Err(SdError::Shape {
                path: self.path.clone(),
                key: key.into(),
                expected: shape.to_vec(),
                found: entry.shape,
            });
        }
        Ok(Tensor::<D>::from_data(TensorData::new(entry.values, shape), &self.device))
    }

    /// Removes a buffer that carries no parameter (e.g. `position_ids`), if present.
    pub fn skip(&mut self, key: &str) {
        self.entries.remove(key);
    }

    /// Fails on the first tensor no layer took.
    pub fn finish(self) -> Result<(), SdError> {
        match self.entries.into_keys().next() {
            Some(key) => Err(SdError::UnexpectedKey { path: self.path, key }),
            None => Ok(()),
        }
    }
}

/// A network from a component folder: its config, then its weights, every tensor used.
pub(crate) fn load_component<C, T>(
    dir: &Path,
    device: &Device,
    config: impl FnOnce(&Path) -> Result<C, SdError>,
    build: impl FnOnce(C, &mut Weights) -> Result<T, SdError>,
) -> Result<T, SdError> {
    let config = config(dir)?;
    let mut weights = Weights::load(dir, device)?;
    let network = build(config, &mut weights)?;
    weights.finish()?;
    Ok(network)
}

/// Writes f32 tensors (name, shape, row-major values) as one safetensors file, atomically.
pub fn write_safetensors(path: &Path, tensors: &[NamedTensor]) -> Result<(), SdError> {
    let fail = |message: String| SdError::File { path: path.to_path_buf(), message };
    let bytes: Vec<Vec<u8>> =
        tensors.iter().map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| fail(e.to_string()))?;
    // transformers refuses safetensors files without this marker.
    let metadata = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
    let file = safetensors::serialize(views, Some(metadata)).map_err(|e| fail(e.to_string()))?;
    crate::geometry::io::atomic_write(path, |f| std::io::Write::write_all(f, &file)).map_err(|e| fail(e.to_string()))
}

fn invent(rng: &mut SeededRng, key: &str, shape: &[usize]) -> Vec<f32> {
    let count: usize = shape.iter().product();
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let is_norm = key.contains("norm") && shape.len() == 1;
    (0..count)
        .map(|_| {
            let u = rng.uniform(1.0);
            if is_norm && key.ends_with(".weight") {
                1.0 + 0.1 * u
            } else if shape.len() == 1 {
                0.1 * u
            } else if key.contains("embedding") {
                0.5 * u
            } else {
                u * (3.0 / fan_in as f32).sqrt()
            }
        })
        .collect()
}

/// IEEE half to single precision (subnormals included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exponent = ((h >> 10) & 0x1f) as u32;
    let mantissa = (h & 0x3ff) as u32;
    let bits = match (exponent, mantissa) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value = m * 2^-24.
            let value = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -value } else { value };
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    #[test]
    fn half_precision_values() {
        assert_eq!(super::f16_to_f32(0x3c00), 1.0);
        assert_eq!(super::f16_to_f32(0xc000), -2.0);
        assert_eq!(super::f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(super::f16_to_f32(0x0001), 5.960_464_5e-8);
        assert!(super::f16_to_f32(0x7c00).is_infinite());
    }
}
