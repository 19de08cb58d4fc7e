"""Parity fixture for the burn port of Stable Diffusion (issue #13).

Runs the tiny random model that `srif bench --write-tiny-model DIR` writes (the same one the
Rust tests write, from one seed) through diffusers' UNet2DConditionModel and AutoencoderKL and
transformers' CLIPTextModel, at the diffusers version DiffMorpher pins (0.17.1); loads the
parity LoRA with diffusers' own `load_attn_procs`; steps diffusers' PNDM and DDIM schedulers
from the model's scheduler config; and applies DiffMorpher's latent interpolation (slerp in
float64 with the cosine clamped to +-(1 - 1e-7), then AdaIN to the lerp of the endpoints'
channel statistics, std from the unbiased variance + 1e-5, instance norm with the biased one;
written here from that description). Everything is stored, with the SHA-256 of the weight
files, as one safetensors file that tests/diffusion_parity.rs compares against.

Regenerate (from the repository root):

    python3 -m venv bench/.venv-diffusion
    bench/.venv-diffusion/bin/pip install -r bench/diffusion_requirements.txt
    cargo run --release -- bench --write-tiny-model /tmp/tiny-sd
    bench/.venv-diffusion/bin/python bench/diffusion_parity.py /tmp/tiny-sd \
        --out tests/data/diffusion_parity.safetensors

(torch from PyPI is the CUDA build, about 5.5 GB with its dependencies; it runs on the CPU.)
"""

import argparse
import hashlib
import os

import torch
from safetensors.torch import load_file, save_file
from diffusers import AutoencoderKL, DDIMScheduler, PNDMScheduler, UNet2DConditionModel
from transformers import CLIPTextModel, CLIPTokenizer

WEIGHT_FILES = [
    "unet/diffusion_pytorch_model.safetensors",
    "vae/diffusion_pytorch_model.safetensors",
    "text_encoder/model.safetensors",
    "parity/lora.safetensors",
]


PROMPTS = [
    "a photo of a cow",
    "  The  SHAPE,   of a cow!  ",
    "photos: shapes & cows 42 times, the shape's outline",
    "",
    " ".join(["cow shape"] * 50),
]


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def check_keys(model, path):
    """diffusers and transformers only warn about missing or unused weights: fail instead."""
    file_keys = set(load_file(path).keys())
    model_keys = set(model.state_dict().keys())
    missing, unused = sorted(model_keys - file_keys), sorted(file_keys - model_keys)
    if missing or unused:
        raise SystemExit(f"{path}: missing {missing[:5]}, unused {unused[:5]}")


def slerp(p0, p1, alpha):
    """Spherical interpolation in float64 over the whole latent."""
    a, b = p0.double(), p1.double()
    cos = (a * b).sum() / (a.norm() * b.norm())
    cos = cos.clamp(-(1 - 1e-7), 1 - 1e-7)
    theta = torch.acos(cos)
    out = (torch.sin((1 - alpha) * theta) * a + torch.sin(alpha * theta) * b) / torch.sin(theta)
    return out.float()


def channel_stats(x):
    flat = x.reshape(x.shape[0], x.shape[1], -1)
    return flat.mean(dim=2), (flat.var(dim=2, unbiased=True) + 1e-5).sqrt()


def slerp_adain(p0, p1, alpha):
    m0, s0 = channel_stats(p0)
    m1, s1 = channel_stats(p1)
    mean = (1 - alpha) * m0 + alpha * m1
    std = (1 - alpha) * s0 + alpha * s1
    z = torch.nn.functional.instance_norm(slerp(p0, p1, alpha))
    return z * std[:, :, None, None] + mean[:, :, None, None]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("model", help="folder written by `srif bench --write-tiny-model`")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    torch.manual_seed(0)
    torch.set_grad_enabled(False)
    root = args.model
    inputs = load_file(os.path.join(root, "parity", "inputs.safetensors"))
    latent, latent_b, context = inputs["latent"], inputs["latent_b"], inputs["context"]
    out = {}

    unet = UNet2DConditionModel.from_pretrained(os.path.join(root, "unet")).eval()
    check_keys(unet, os.path.join(root, WEIGHT_FILES[0]))
    for t in (500, 21):
        out[f"unet_t{t}"] = unet(latent, t, encoder_hidden_states=context).sample
    unet.load_attn_procs(os.path.join(root, "parity", "lora.safetensors"))
    out["unet_lora_t500"] = unet(latent, 500, encoder_hidden_states=context).sample

    vae = AutoencoderKL.from_pretrained(os.path.join(root, "vae")).eval()
    check_keys(vae, os.path.join(root, WEIGHT_FILES[1]))
    scaling = vae.config.scaling_factor
    out["vae_latent"] = vae.encode(inputs["image"]).latent_dist.mean * scaling
    out["vae_decoded"] = vae.decode(latent / scaling).sample

    text = CLIPTextModel.from_pretrained(os.path.join(root, "text_encoder")).eval()
    check_keys(text, os.path.join(root, WEIGHT_FILES[2]))
    out["text_hidden"] = text(inputs["ids"].long())[0]

    # Prompts through the slow CLIPTokenizer, as DiffMorpher calls it (padding to 77); the
    # long one also with truncation, which DiffMorpher does not ask for (it would fail).
    tokenizer = CLIPTokenizer.from_pretrained(os.path.join(root, "tokenizer"))
    for i, prompt in enumerate(PROMPTS):
        ids = tokenizer(prompt, padding="max_length", max_length=77, truncation=True).input_ids
        out[f"tokens_{i}"] = torch.tensor(ids, dtype=torch.float32)
        out[f"tokens_raw_{i}"] = torch.tensor(tokenizer(prompt).input_ids, dtype=torch.float32)

    config_dir = os.path.join(root, "scheduler")
    for name, cls in (("pndm", PNDMScheduler), ("ddim", DDIMScheduler)):
        scheduler = cls.from_pretrained(config_dir)
        scheduler.set_timesteps(50)
        out[f"{name}_timesteps"] = scheduler.timesteps.float()
        x = latent.clone()
        for k in range(4):
            x = scheduler.step(inputs[f"eps_{k}"], scheduler.timesteps[k], x).prev_sample
        out[f"{name}_after_4"] = x

    for alpha in (0.3, 0.5):
        out[f"slerp_adain_{int(alpha * 10)}"] = slerp_adain(latent, latent_b, alpha)

    # The inputs and the LoRA travel with the fixture (they are made with sin, cos and log,
    # whose last bits may differ between C libraries); the weights are checked by hash.
    for k, v in inputs.items():
        out[f"input.{k}"] = v
    for k, v in load_file(os.path.join(root, "parity", "lora.safetensors")).items():
        out[f"lora.{k}"] = v
    metadata = {path: sha256(os.path.join(root, path)) for path in WEIGHT_FILES[:3]}
    metadata["prompts"] = "\n".join(PROMPTS)
    metadata["diffusers"] = __import__("diffusers").__version__
    metadata["transformers"] = __import__("transformers").__version__
    metadata["torch"] = torch.__version__
    save_file({k: v.contiguous() for k, v in out.items()}, args.out, metadata=metadata)
    for k, v in out.items():
        if k.startswith("lora.") or k.startswith("input."):
            continue
        print(f"{k}: {tuple(v.shape)} max |.| {v.abs().max().item():.4g}")


if __name__ == "__main__":
    main()
