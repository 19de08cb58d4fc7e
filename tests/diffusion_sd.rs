//! Stable Diffusion's networks in burn (issue #13) on a tiny random model written in the exact
//! diffusers layout: loading with every key accounted for, clear errors for a wrong folder,
//! config or file, LoRA (zero LoRA = base model, blends reproduce their ends, gradients
//! against finite differences, save and load), the self-attention record and injection, the
//! VAE's and the text encoder's shapes and the text encoder's causality.

use burn::prelude::*;
use burn::tensor::{Distribution, TensorData};
use srif_studio::pipeline::morph::diffusion::sd::lora::UnetLora;
use srif_studio::pipeline::morph::diffusion::sd::tiny::{TINY_VOCAB, write_tiny_model};
use srif_studio::pipeline::morph::diffusion::sd::unet::{AttnControl, Unet};
use srif_studio::pipeline::morph::diffusion::sd::weights::write_safetensors;
use srif_studio::pipeline::morph::diffusion::sd::{SdError, StableDiffusion};
use std::path::Path;
use std::sync::Arc;

fn tiny() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_tiny_model(dir.path(), srif_studio::pipeline::morph::diffusion::sd::tiny::TINY_SEED).unwrap();
    dir
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn seeded<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|i| ((i as f64 * 0.618 + seed as f64 * 1.7).sin() * 1.3) as f32).collect();
    Tensor::<D>::from_data(TensorData::new(data, shape), device)
}

fn random_lora(unet: &Unet, seed: u64, device: &Device) -> UnetLora {
    UnetLora::random(unet, 4, seed, 0.05, device)
}

#[test]
fn tiny_model_loads_with_every_key_used() {
    let dir = tiny();
    let device = Device::default();
    let sd = StableDiffusion::load(dir.path(), &device).unwrap();
    assert_eq!(sd.unet.config.block_out_channels, vec![32, 64]);
    assert_eq!(sd.unet.config.heads, vec![2, 4]);
    // Attentions: down block 0 has 2 transformers, the mid block 1, up block 1 has 3; two
    // attentions each. Only up-block self-attentions are recorded.
    assert_eq!(sd.unet.attention_names.len(), 12);
    assert_eq!(sd.unet.record_slots, 3);
    assert!(
        sd.unet
            .attention_names
            .iter()
            .any(|(n, _, kv)| n == "up_blocks.1.attentions.2.transformer_blocks.0.attn2" && *kv == 32)
    );

    let latent = seeded([1, 4, 8, 8], 1, &device);
    let ids: Vec<u32> = (0..77).map(|i| (i * 13 % TINY_VOCAB) as u32).collect();
    let context = sd.text_encoder.forward(&[ids]).unwrap();
    assert_eq!(context.dims(), [1, 77, 32]);
    let eps = sd.unet.forward(latent.clone(), 500.0, &context, None, &mut AttnControl::Plain);
    assert_eq!(eps.dims(), [1, 4, 8, 8]);
    let eps = values(eps);
    assert!(eps.iter().all(|v| v.is_finite()) && eps.iter().any(|v| v.abs() > 1e-3));
    // The timestep matters.
    let other = values(sd.unet.forward(latent, 20.0, &context, None, &mut AttnControl::Plain));
    assert!(max_abs_diff(&eps, &other) > 1e-4);

    let image = seeded([1, 3, 16, 16], 2, &device).mul_scalar(0.7);
    let z = sd.vae.encode(image);
    assert_eq!(z.dims(), [1, 4, 8, 8]);
    let back = sd.vae.decode(z);
    assert_eq!(back.dims(), [1, 3, 16, 16]);
    assert!(values(back).iter().all(|v| v.is_finite()));
}

#[test]
fn text_encoder_is_causal() {
    let dir = tiny();
    let device = Device::default();
    let sd = StableDiffusion::load(dir.path(), &device).unwrap();
    let mut a: Vec<u32> = (0..77).map(|i| (i * 7 % 900) as u32).collect();
    let first = values(sd.text_encoder.forward(&[a.clone()]).unwrap());
    a[40] = 999;
    let second = values(sd.text_encoder.forward(&[a]).unwrap());
    let width = 32;
    // Positions before the change see nothing of it; the changed one and later do.
    assert_eq!(max_abs_diff(&first[..40 * width], &second[..40 * width]), 0.0);
    assert!(max_abs_diff(&first[40 * width..41 * width], &second[40 * width..41 * width]) > 1e-3);
    assert!(max_abs_diff(&first[76 * width..], &second[76 * width..]) > 1e-5);
    assert!(matches!(sd.text_encoder.forward(&[vec![TINY_VOCAB as u32]]), Err(SdError::Unsupported(_))));
    assert!(sd.text_encoder.forward(&[vec![1; 78]]).is_err());
}

#[test]
fn zero_lora_is_the_base_model_and_blends_reproduce_their_ends() {
    let dir = tiny();
    let device = Device::default();
    let unet = Unet::load(&dir.path().join("unet"), &device).unwrap();
    let latent = seeded([1, 4, 8, 8], 3, &device);
    let context = seeded([1, 77, 32], 4, &device);
    let run =
        |lora: Option<&UnetLora>| values(unet.forward(latent.clone(), 301.0, &context, lora, &mut AttnControl::Plain));
    let base = run(None);
    let fresh = UnetLora::new(&unet, 16, 0, &device);
    assert_eq!(fresh.rank(), 16);
    assert_eq!(max_abs_diff(&base, &run(Some(&fresh))), 0.0, "up factors start at zero");

    let a = random_lora(&unet, 1, &device);
    let b = random_lora(&unet, 2, &device);
    let with_a = run(Some(&a));
    let with_b = run(Some(&b));
    assert!(max_abs_diff(&base, &with_a) > 1e-4, "a non-zero LoRA changes the output");
    assert_eq!(max_abs_diff(&with_a, &run(Some(&UnetLora::lerp(&a, &b, 0.0)))), 0.0);
    assert_eq!(max_abs_diff(&with_b, &run(Some(&UnetLora::lerp(&a, &b, 1.0)))), 0.0);
    let middle = run(Some(&UnetLora::lerp(&a, &b, 0.5)));
    assert!(max_abs_diff(&middle, &with_a) > 1e-5 && max_abs_diff(&middle, &with_b) > 1e-5);

    // Saved in diffusers' attention-processor layout and read back exactly.
    let path = dir.path().join("lora.safetensors");
    a.save(&unet, &path).unwrap();
    let read = UnetLora::load(&unet, &path, &device).unwrap();
    assert_eq!(max_abs_diff(&with_a, &run(Some(&read))), 0.0);
}

#[test]
fn recorded_attention_injected_at_alpha_zero_reproduces_the_plain_run() {
    let dir = tiny();
    let device = Device::default();
    let unet = Unet::load(&dir.path().join("unet"), &device).unwrap();
    let context = seeded([1, 77, 32], 5, &device);
    let (x0, x1) = (seeded([1, 4, 8, 8], 6, &device), seeded([1, 4, 8, 8], 7, &device));
    let steps = [901.0, 601.0, 301.0];
    // Two "endpoint" runs of three calls each, recorded (the limit keeps only two calls).
    let mut records = Vec::new();
    let mut plain_outputs = Vec::new();
    for x in [&x0, &x1] {
        let mut control = AttnControl::record(2);
        let mut outs = Vec::new();
        for &t in &steps {
            outs.push(values(unet.forward(x.clone(), t, &context, None, &mut control)));
            assert_eq!(
                max_abs_diff(
                    outs.last().unwrap(),
                    &values(unet.forward(x.clone(), t, &context, None, &mut AttnControl::Plain))
                ),
                0.0,
                "recording changes nothing"
            );
        }
        let record = control.into_record().unwrap();
        assert_eq!(record.calls.len(), 2);
        assert!(record.calls.iter().all(|c| c.len() == 3 && c.iter().all(Option::is_some)));
        records.push(Arc::new(record));
        plain_outputs.push(outs);
    }
    for (alpha, x, expected) in [(0.0, &x0, &plain_outputs[0]), (1.0, &x1, &plain_outputs[1])] {
        let mut control = AttnControl::inject(records[0].clone(), records[1].clone(), alpha);
        for (call, &t) in steps.iter().enumerate() {
            let out = values(unet.forward(x.clone(), t, &context, None, &mut control));
            assert_eq!(max_abs_diff(&out, &expected[call]), 0.0, "alpha {alpha}, call {call}");
        }
    }
    // Injection has an effect: at alpha 0.5 the first calls differ from the plain run on the
    // same input, the third (past the record) does not.
    let mid = x0.clone().mul_scalar(0.5) + x1.clone().mul_scalar(0.5);
    let mut control = AttnControl::inject(records[0].clone(), records[1].clone(), 0.5);
    for (call, &t) in steps.iter().enumerate() {
        let injected = values(unet.forward(mid.clone(), t, &context, None, &mut control));
        let plain = values(unet.forward(mid.clone(), t, &context, None, &mut AttnControl::Plain));
        if call < 2 {
            assert!(max_abs_diff(&injected, &plain) > 1e-5, "call {call}");
        } else {
            assert_eq!(max_abs_diff(&injected, &plain), 0.0);
        }
    }
}

#[test]
fn lora_gradients_match_finite_differences() {
    let dir = tiny();
    let device = Device::default().autodiff();
    let unet = Unet::load(&dir.path().join("unet"), &device).unwrap();
    let latent = seeded([1, 4, 8, 8], 8, &device);
    let context = seeded([1, 77, 32], 9, &device);
    let weights = Tensor::<4>::random([1, 4, 8, 8], Distribution::Normal(0.0, 1.0), &device).detach();
    let loss_of = |lora: &UnetLora| {
        (unet.forward(latent.clone(), 400.0, &context, Some(lora), &mut AttnControl::Plain) * weights.clone()).sum()
    };
    let lora = random_lora(&unet, 3, &device);
    let grads = loss_of(&lora).backward();
    // Entries of a down-block, the mid-block and an up-block attention, down and up factors.
    let mut checked = 0;
    for (attention, up) in [(0usize, false), (0, true), (5, true), (9, false), (11, true)] {
        let layer = |l: &UnetLora| {
            if up { l.attentions[attention].to_v.up.val() } else { l.attentions[attention].to_v.down.val() }
        };
        let grad = values(layer(&lora).grad(&grads).expect("a LoRA factor gets a gradient"));
        // The entry with the largest gradient, where f32 differences are meaningful.
        let (index, &g) = grad.iter().enumerate().max_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).unwrap();
        let shift = |delta: f32| {
            let mut moved = random_lora(&unet, 3, &device);
            let target =
                if up { &mut moved.attentions[attention].to_v.up } else { &mut moved.attentions[attention].to_v.down };
            let mut v = values(target.val());
            v[index] += delta;
            let dims = target.val().dims();
            *target = burn::module::Param::from_tensor(Tensor::<2>::from_data(TensorData::new(v, dims), &device));
            loss_of(&moved).into_scalar::<f32>() as f64
        };
        let h = 1e-2;
        let numeric = (shift(h) - shift(-h)) / (2.0 * h as f64);
        assert!(
            (numeric - g as f64).abs() <= 0.02 * (g as f64).abs() + 1e-3,
            "attention {attention} up {up}: autodiff {g}, finite difference {numeric}"
        );
        checked += 1;
    }
    assert_eq!(checked, 5);
}

fn expect_err(dir: &Path) -> String {
    match StableDiffusion::load(dir, &Device::default()) {
        Ok(_) => panic!("loaded a broken model"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_folders_give_clear_errors() {
    let dir = tiny();
    let root = dir.path();
    // Not a model folder.
    let empty = tempfile::tempdir().unwrap();
    assert!(expect_err(empty.path()).contains("no 'unet/' folder"));
    // A missing weight file.
    let unet_weights = root.join("unet/diffusion_pytorch_model.safetensors");
    let saved = std::fs::read(&unet_weights).unwrap();
    std::fs::remove_file(&unet_weights).unwrap();
    assert!(expect_err(root).contains("no weights"));
    // Not a safetensors file.
    std::fs::write(&unet_weights, b"not tensors").unwrap();
    assert!(expect_err(root).contains("not a safetensors file"));
    // Weights of another model: the VAE's file in the UNet's folder.
    std::fs::copy(root.join("vae/diffusion_pytorch_model.safetensors"), &unet_weights).unwrap();
    let message = expect_err(root);
    assert!(
        message.contains("no tensor 'conv_in.weight'") || message.contains("tensor 'conv_in.weight' has shape"),
        "{message}"
    );
    std::fs::write(&unet_weights, &saved).unwrap();
    assert!(StableDiffusion::load(root, &Device::default()).is_ok());

    // A config that does not match the weights: the shape error names the first tensor.
    let config_path = root.join("unet/config.json");
    let config = std::fs::read_to_string(&config_path).unwrap();
    std::fs::write(&config_path, config.replace("\"cross_attention_dim\": 32", "\"cross_attention_dim\": 48")).unwrap();
    let message = expect_err(root);
    assert!(message.contains("attn2.to_k.weight") && message.contains("[32, 48]"), "{message}");
    // A config this port does not implement, named by field.
    std::fs::write(&config_path, config.replace("\"UpBlock2D\"", "\"AttnUpBlock2D\"")).unwrap();
    assert!(expect_err(root).contains("'up_block_types'"));
    std::fs::write(
        &config_path,
        config.replace("\"block_out_channels\": [\n    32,\n    64\n  ]", "\"block_out_channels\": []"),
    )
    .unwrap();
    assert!(expect_err(root).contains("'block_out_channels': missing, empty"), "{}", expect_err(root));
    std::fs::write(&config_path, "{ not json").unwrap();
    assert!(expect_err(root).contains("not JSON"));
    std::fs::write(&config_path, &config).unwrap();

    // An extra tensor and a missing one, each named.
    let text_weights = root.join("text_encoder/model.safetensors");
    let extra = vec![("text_model.encoder.layers.2.mlp.fc1.weight".to_string(), vec![2, 2], vec![0.0; 4])];
    let mut tensors = read_all(&text_weights);
    tensors.extend(extra);
    write_safetensors(&text_weights, &tensors).unwrap();
    assert!(expect_err(root).contains("'text_model.encoder.layers.2.mlp.fc1.weight' is not used"));
    let tensors: Vec<_> = read_all(&text_weights)
        .into_iter()
        .filter(|(k, _, _)| k != "text_model.final_layer_norm.bias" && !k.contains("layers.2"))
        .collect();
    write_safetensors(&text_weights, &tensors).unwrap();
    assert!(expect_err(root).contains("no tensor 'text_model.final_layer_norm.bias'"));
    // NaN weights.
    let mut tensors = tensors;
    tensors[0].2[0] = f32::NAN;
    write_safetensors(&text_weights, &tensors).unwrap();
    assert!(expect_err(root).contains("NaN"));
}

fn read_all(path: &Path) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = file
        .tensors()
        .into_iter()
        .map(|(k, v)| {
            (
                k,
                v.shape().to_vec(),
                v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn vae_reads_the_older_attention_key_names() {
    // SD 2.1's own VAE file names the mid-block attention query/key/value/proj_attn.
    let dir = tiny();
    let device = Device::default();
    let vae_dir = dir.path().join("vae");
    let image = seeded([1, 3, 16, 16], 11, &device).mul_scalar(0.5);
    let before = values(
        srif_studio::pipeline::morph::diffusion::sd::vae::Vae::load(&vae_dir, &device).unwrap().encode(image.clone()),
    );
    let path = vae_dir.join("diffusion_pytorch_model.safetensors");
    let renamed: Vec<_> = read_all(&path)
        .into_iter()
        .map(|(k, s, v)| {
            let k = k
                .replace("attentions.0.to_q.", "attentions.0.query.")
                .replace("attentions.0.to_k.", "attentions.0.key.");
            let k = k
                .replace("attentions.0.to_v.", "attentions.0.value.")
                .replace("attentions.0.to_out.0.", "attentions.0.proj_attn.");
            (k, s, v)
        })
        .collect();
    assert!(renamed.iter().any(|(k, _, _)| k == "encoder.mid_block.attentions.0.proj_attn.weight"));
    write_safetensors(&path, &renamed).unwrap();
    let after =
        values(srif_studio::pipeline::morph::diffusion::sd::vae::Vae::load(&vae_dir, &device).unwrap().encode(image));
    assert_eq!(max_abs_diff(&before, &after), 0.0);
}
