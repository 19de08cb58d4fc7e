//! The SRIF pipeline stages: pure computation (the GPU only where a stage renders), no UI.

pub mod device;
pub mod export;
pub mod flow;
pub mod inputs;
pub mod morph;
pub mod refine;
pub mod register;
pub mod run_folder;
pub mod settings;
pub mod splats;
pub mod stages;
pub mod trajectory;
pub mod transfer;
pub mod views;

/// The device burn runs the networks on: burn's default, or the backend `BURN_DEVICE` names.
/// burn panics on a name this build has no backend for; this says so instead.
pub fn burn_device() -> Result<burn::prelude::Device, String> {
    if let Ok(name) = std::env::var("BURN_DEVICE") {
        let enabled: &[(&str, bool)] =
            &[("flex", true), ("cuda", cfg!(feature = "burn-cuda")), ("wgpu", cfg!(feature = "burn-wgpu"))];
        match enabled.iter().find(|(n, _)| name.eq_ignore_ascii_case(n)) {
            Some((_, true)) => {}
            Some((n, false)) => {
                return Err(format!(
                    "BURN_DEVICE={name}: this build has no {n} backend (build with --features burn-{n})"
                ));
            }
            None => {
                return Err(format!(
                    "BURN_DEVICE={name}: not a backend of this build (flex{}{})",
                    if cfg!(feature = "burn-cuda") { ", cuda" } else { "" },
                    if cfg!(feature = "burn-wgpu") { ", wgpu" } else { "" }
                ));
            }
        }
    }
    Ok(burn::prelude::Device::default())
}
