//! The flow's training sweeps on a wgpu device (issue #29) against the CPU's, the reference:
//! the same loss and every parameter's gradient on the same weights and batch, on every backend
//! here (lavapipe's Vulkan, llvmpipe's GL), and a short fit that follows the CPU's curve.

mod common;

use glam::Vec3;
use srif_studio::pipeline::device::DeviceChoice;
use srif_studio::pipeline::flow::gpu::FlowDevice;
use srif_studio::pipeline::flow::ode::Solver;
use srif_studio::pipeline::flow::{
    FlowError, FlowSettings, Regulariser, loss_and_gradient_on, train_flow_with_landmarks,
};
use srif_studio::render::GpuContext;
use std::sync::atomic::AtomicBool;

/// Every device the backends here give (at least one, or the test fails where GPUs are required).
fn devices() -> Vec<(String, FlowDevice)> {
    let mut out = Vec::new();
    for backends in [wgpu::Backends::VULKAN, wgpu::Backends::GL, wgpu::Backends::METAL, wgpu::Backends::DX12] {
        if let Ok(ctx) = GpuContext::headless_on(backends) {
            match FlowDevice::gpu(&ctx) {
                Ok(d) => out.push((ctx.adapter_summary(), d)),
                Err(e) => panic!("{}: the flow's pipelines did not build: {e}", ctx.adapter_summary()),
            }
        }
    }
    if out.is_empty() && std::env::var_os("SRIF_REQUIRE_GPU").is_some() {
        panic!("no GPU adapter on any backend, and SRIF_REQUIRE_GPU is set");
    }
    out
}

use common::{bent_sphere as shapes, offset_flow_weights as weights};

fn same_loss_and_gradient(settings: &FlowSettings, layers: usize, what: &str) {
    let (source, faces, target, guidance) = shapes();
    let w = weights(settings.hidden, layers);
    let landmarks = [(5usize, Vec3::new(0.9, 0.1, 0.0)), (40, Vec3::new(-0.5, 0.6, 0.2))];
    let run = |on: &FlowDevice| {
        loss_and_gradient_on(on, &w, &source, &faces, &target, &guidance, &landmarks, settings).expect("loss")
    };
    let cpu = run(&FlowDevice::Cpu);
    let devices = devices();
    for (name, device) in &devices {
        let gpu = run(device);
        let rel = |a: f32, b: f32| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
        for (term, a, b) in [
            ("total", cpu.total, gpu.total),
            ("source Chamfer", cpu.chamfer_source, gpu.chamfer_source),
            ("target Chamfer", cpu.chamfer_target, gpu.chamfer_target),
            ("intermediate Chamfer", cpu.chamfer_intermediate, gpu.chamfer_intermediate),
            ("regulariser", cpu.regulariser, gpu.regulariser),
            ("landmarks", cpu.landmarks, gpu.landmarks),
        ] {
            assert!(rel(a, b) < 1e-4, "{what} on {name}: {term} {a} (CPU) vs {b} (device)");
        }
        assert_eq!(cpu.gradient.len(), gpu.gradient.len());
        // Every entry against the CPU's, relative to the largest entry (entries near zero carry
        // only rounding): the layers' weights, biases, gates and time terms, the affines, T.
        let scale = cpu.gradient.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0, "{what}: a zero gradient tests nothing");
        let worst = common::worst_gradient_entry(&cpu.gradient, &gpu.gradient);
        assert!(
            worst.0 < 1e-3,
            "{what} on {name}: gradient entry {} CPU {} device {} (relative {})",
            worst.1,
            cpu.gradient[worst.1],
            gpu.gradient[worst.1],
            worst.0
        );
        // The end time's gradient (the last entry) is summed from per-column parts on the device.
        let (a, b) = (cpu.gradient[cpu.gradient.len() - 1], gpu.gradient[gpu.gradient.len() - 1]);
        assert!(a != 0.0 && rel(a, b) < 1e-3, "{what} on {name}: dL/dlog T {a} (CPU) vs {b} (device)");
        println!(
            "{what} on {name}: loss {} vs {}, worst gradient entry relative {:.2e}",
            cpu.total, gpu.total, worst.0
        );
    }
}

#[test]
fn the_device_sweeps_give_the_cpu_loss_and_every_gradient_on_every_backend() {
    // 100 training points (not a whole number of 64-point tiles), width 40 (nor of 16-wide
    // columns), ARAP, an intermediate cloud, landmarks and a learnt end time.
    let settings = FlowSettings { hidden: 40, points: 100, preview_every: 0, ..Default::default() };
    same_loss_and_gradient(&settings, 4, "4 layers, ARAP");
    // More layers, the edge energy, a finer RK4 grid.
    let settings = FlowSettings {
        hidden: 24,
        points: 70,
        regulariser: Regulariser::Edge,
        solver: Solver::Rk4 { steps_per_unit: 5 },
        preview_every: 0,
        ..Default::default()
    };
    same_loss_and_gradient(&settings, 6, "6 layers, edge energy, 5 steps a unit");
}

#[test]
fn a_short_fit_on_the_device_follows_the_cpu_curve() {
    let (source, faces, target, guidance) = shapes();
    let settings = FlowSettings { hidden: 32, points: 100, steps: 20, preview_every: 0, seed: 4, ..Default::default() };
    let never = AtomicBool::new(false);
    let fit = |on: &FlowDevice| {
        train_flow_with_landmarks(&source, &faces, &target, &guidance, &[], &settings, on, &mut |_, _| {}, &never)
            .expect("fit")
    };
    let cpu = fit(&FlowDevice::Cpu);
    let first = cpu.history[0].total;
    let last = cpu.history.last().map(|p| p.total).unwrap_or(f32::NAN);
    assert!(last < 0.9 * first, "the CPU fit itself must learn: {first} -> {last}");
    for (name, device) in devices() {
        let gpu = fit(&device);
        assert_eq!(gpu.history.len(), cpu.history.len());
        for (a, b) in cpu.history.iter().zip(&gpu.history) {
            let rel = (a.total - b.total).abs() / a.total.abs().max(1e-12);
            assert!(rel < 1e-2, "{name}: step {} loss {} (CPU) vs {} (device)", a.step, a.total, b.total);
        }
        // The learnt networks move the source to nearly the same place.
        let ends = |w: &srif_studio::pipeline::flow::weights::FlowWeights| {
            w.trajectory(&source, &[1.0], 16).pop().unwrap_or_default()
        };
        let (a, b) = (ends(&cpu.weights), ends(&gpu.weights));
        let worst = a.iter().zip(&b).map(|(p, q)| p.distance(*q)).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "{name}: the fitted flows' ends differ by up to {worst}");
        println!(
            "{name}: {} steps, final loss {} (CPU) vs {} (device), ends within {worst:.2e}",
            settings.steps,
            last,
            gpu.history.last().map_or(f32::NAN, |p| p.total)
        );
    }
}

#[test]
fn auto_trains_on_the_cpu_on_a_software_adapter_and_the_gpu_on_a_real_one() {
    let Ok(ctx) = GpuContext::headless() else {
        assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "no adapter, and SRIF_REQUIRE_GPU is set");
        return;
    };
    let software = ctx.adapter_info.device_type == wgpu::DeviceType::Cpu;
    let device = FlowDevice::resolve(DeviceChoice::Auto, || Ok(ctx.clone())).expect("auto never fails");
    assert_eq!(
        matches!(device, FlowDevice::Cpu),
        software,
        "auto on {} gave {}",
        ctx.adapter_summary(),
        device.describe()
    );
    // An explicit gpu takes the adapter whatever it is; cpu never asks for one.
    let explicit = FlowDevice::resolve(DeviceChoice::Gpu, || Ok(ctx.clone())).expect("gpu");
    assert!(explicit.is_gpu() && !explicit.falls_back(), "an explicit gpu fails where its device fails");
    let asked = std::cell::Cell::new(false);
    let cpu = FlowDevice::resolve(DeviceChoice::Cpu, || {
        asked.set(true);
        Ok(ctx.clone())
    })
    .expect("cpu");
    assert!(matches!(cpu, FlowDevice::Cpu) && !asked.get());
    // No adapter: auto falls back to the CPU, gpu fails with the reason.
    let none = || Err(srif_studio::render::RenderError::NoAdapter("none here".into()));
    assert!(matches!(FlowDevice::resolve(DeviceChoice::Auto, none).expect("auto"), FlowDevice::Cpu));
    let refused = FlowDevice::resolve(DeviceChoice::Gpu, none).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(refused.contains("none here"), "{refused}");
}

#[test]
fn the_device_refuses_what_it_cannot_train_with_a_clear_error() {
    let (source, faces, target, _) = shapes();
    let never = AtomicBool::new(false);
    for (name, device) in devices() {
        let settings = FlowSettings {
            hidden: 16,
            points: 50,
            steps: 2,
            solver: Solver::Dopri5 { atol: 1e-5, rtol: 1e-5, max_steps: 100 },
            ..Default::default()
        };
        let err =
            train_flow_with_landmarks(&source, &faces, &target, &[], &[], &settings, &device, &mut |_, _| {}, &never)
                .err();
        assert!(
            matches!(&err, Some(FlowError::BadInput(m)) if m.contains("RK4")),
            "{name}: Dormand-Prince on the device gave {err:?}"
        );
        // `auto` keeps such settings on the CPU rather than failing on a real GPU.
        assert_eq!(FlowDevice::choice_for(DeviceChoice::Auto, &settings), DeviceChoice::Cpu);
        assert_eq!(FlowDevice::choice_for(DeviceChoice::Gpu, &settings), DeviceChoice::Gpu);
        assert_eq!(FlowDevice::choice_for(DeviceChoice::Auto, &FlowSettings::default()), DeviceChoice::Auto);
    }
}

#[test]
fn a_device_lost_mid_training_fails_the_fit_with_the_reason_and_the_cpu_still_trains() {
    let Ok(ctx) = GpuContext::headless() else {
        assert!(std::env::var_os("SRIF_REQUIRE_GPU").is_none(), "no adapter, and SRIF_REQUIRE_GPU is set");
        return;
    };
    let (source, faces, target, guidance) = shapes();
    let settings = FlowSettings { hidden: 16, points: 60, steps: 6, preview_every: 0, ..Default::default() };
    let never = AtomicBool::new(false);
    let train = |device: &FlowDevice, on_step: &mut dyn FnMut(usize)| {
        train_flow_with_landmarks(
            &source,
            &faces,
            &target,
            &guidance,
            &[],
            &settings,
            device,
            &mut |p, _| on_step(p.step),
            &never,
        )
    };
    // The device goes away after the second step it reports: the training fails at the next,
    // naming the loss; every step it reported, in order.
    let losing = |ctx: GpuContext, device: FlowDevice| {
        let mut steps = Vec::new();
        let trained = train(&device, &mut |step| {
            steps.push(step);
            if steps.len() == 2 {
                ctx.device.destroy();
            }
        });
        (trained, steps)
    };
    let (err, seen) = losing(ctx.clone(), FlowDevice::gpu(&ctx).expect("pipelines"));
    let err = err.err();
    assert!(
        matches!(&err, Some(FlowError::Device(m)) if m.contains("device was lost")),
        "a lost device gave {err:?} after {seen:?}"
    );
    assert_eq!(seen, [1, 2], "no step reported after the loss");
    let cpu = train(&FlowDevice::Cpu, &mut |_| {}).expect("the CPU trains on");
    assert_eq!(cpu.history.len(), settings.steps);
    assert_eq!(cpu.device, "cpu");

    // The device `auto` takes: the same loss, and the training runs again from the start on the
    // CPU, to the CPU's very weights, saying where it ran.
    let ctx = GpuContext::headless().expect("a second device");
    let auto = FlowDevice::gpu(&ctx).expect("pipelines").or_cpu_on_failure();
    assert!(auto.falls_back());
    let (fell_back, steps) = losing(ctx, auto);
    let fell_back = fell_back.expect("auto trains on on the CPU");
    assert_eq!(fell_back.device, "cpu", "the outcome says where it trained");
    assert_eq!(steps.len(), 2 + settings.steps, "two steps on the device, then all again: {steps:?}");
    assert_eq!(steps[2], 1, "the CPU starts from the first step");
    assert_eq!(fell_back.weights, cpu.weights, "the same flow as the CPU's from the start");
}
