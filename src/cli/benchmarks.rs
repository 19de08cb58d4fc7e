//! Benchmarks printed by `srif bench` (in the binary, not the library: figures, not an API): mesh loading and viewport frame times on the adapter
//! at hand. Figures, not pass/fail: speed targets live here, not in unit tests.

use glam::{Mat4, Vec3};
use srif_studio::geometry::io::{LoadOptions, load_mesh, save_mesh};
use srif_studio::geometry::primitives::torus;
use srif_studio::render::camera::OrbitCamera;
use srif_studio::render::{DrawItem, DrawStyle, GpuContext, GpuMesh, MeshRenderer, Shading, wait_idle};
use std::time::Instant;

fn time<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let r = f();
    (r, t.elapsed().as_secs_f64())
}

/// Training step time of the flow for several point counts and widths (RK4, 8 steps, ARAP).
/// `rows`: (N, H) pairs to measure instead of the whole table (empty: all of it).
/// `torch_python`: run bench/torch_flow.py with it for each row in every round (alternating).
pub fn flow_steps(
    quick: bool,
    compare: Option<&std::path::Path>,
    torch_python: Option<&std::path::Path>,
    rounds: usize,
    rows: &[(usize, usize)],
    device: srif_studio::pipeline::device::DeviceChoice,
) -> anyhow::Result<()> {
    if device != srif_studio::pipeline::device::DeviceChoice::Cpu {
        return flow_steps_on_device(quick, rounds, rows, device);
    }
    // Timings of the same step in PyTorch (bench/torch_flow.py), keyed "N,H".
    let torch: Option<std::collections::HashMap<String, f64>> = match compare {
        Some(p) => Some(serde_json::from_str(&std::fs::read_to_string(p)?)?),
        None => None,
    };
    use srif_studio::pipeline::flow::FlowSettings;
    use srif_studio::pipeline::flow::gpu::FlowDevice;
    let target_mesh = torus(20_000);
    let source: Vec<Vec3> = target_mesh.positions.iter().map(|p| *p * 0.9).collect();
    let points: &[usize] = if quick { &[1000] } else { &[1000, 2000, 5000] };
    let hidden: &[usize] = if quick { &[128] } else { &[128, 256, 512] };
    use srif_studio::pipeline::flow::Trainer;
    let cpu = CpuPeak::here();
    let peak = cpu.gflops;
    let with_burn = std::env::var_os("SRIF_BENCH_BURN").is_some();
    println!(
        "== flow training step (RK4 8 steps = 32 evaluations, ARAP); fast path{}; nominal f32 peak {peak:.0} GFLOP/s ({} cores, {:.2} GHz, {})",
        if with_burn { " and burn flex" } else { "" },
        cpu.cores,
        cpu.ghz,
        cpu.isa
    );
    if rows.is_empty() {
        matmul_kernels(quick, &cpu);
    }
    use srif_studio::pipeline::flow::fast::amx;
    // This machine's timings move by 10-30 % from one minute to the next, so each row is
    // measured `rounds` times, alternating the default kernels with the f32-only ones where
    // the CPU has AMX, and the fastest of each is reported.
    // SRIF_BENCH_DEFAULT_ONLY: skip the f32-only runs (for profiling the default kernels alone).
    let ab = amx::available() && std::env::var_os("SRIF_BENCH_DEFAULT_ONLY").is_none();
    if ab {
        println!(
            "   each row: fastest of {rounds} rounds; 'default' uses AMX for widths >= {}, 'f32' the gemm crate only",
            srif_studio::pipeline::flow::fast::AMX_MIN_WIDTH
        );
    }
    let table: Vec<(usize, usize)> = if rows.is_empty() {
        points.iter().flat_map(|&n| hidden.iter().map(move |&h| (n, h))).collect()
    } else {
        rows.to_vec()
    };
    for &(n, h) in &table {
        let steps = if quick { 3 } else { 6 };
        let time_step = |trainer, steps: usize| -> anyhow::Result<f64> {
            let settings = FlowSettings { points: n, hidden: h, trainer, ..Default::default() };
            Ok(time_flow_steps(&source, &target_mesh.positions, settings, steps, &FlowDevice::Cpu)?.0)
        };
        let (mut best, mut best_f32, mut best_torch) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
        for _ in 0..rounds.max(1) {
            if let Some(python) = torch_python {
                best_torch = best_torch.min(torch_step(python, n, h)?);
            }
            best = best.min(time_step(Trainer::Fast, steps)?);
            if ab {
                amx::set_enabled(false);
                let t = time_step(Trainer::Fast, steps);
                amx::set_enabled(true);
                best_f32 = best_f32.min(t?);
            }
        }
        let ms = best;
        let gflops = flow_step_flops(n, h) / (ms * 1e-3) / 1e9;
        let burn = if with_burn { format!(", burn {:8.1} ms", time_step(Trainer::Burn, 2)?) } else { String::new() };
        let f32_only = if ab { format!(" (f32 only {best_f32:.1} ms)") } else { String::new() };
        let torch_ms = if best_torch.is_finite() {
            Some(best_torch)
        } else {
            torch.as_ref().and_then(|t| t.get(&format!("{n},{h}")).copied())
        };
        match torch_ms {
            Some(t) => println!(
                "   N = {n:5}, H = {h:3}: {ms:8.1} ms/step{f32_only}{burn}, PyTorch {t:8.1} ms/step, PyTorch / ours {:.2}, {gflops:.0} GFLOP/s ({:.0} % of f32 peak)",
                t / ms,
                100.0 * gflops / peak
            ),
            None => println!(
                "   N = {n:5}, H = {h:3}: {ms:8.1} ms/step{f32_only}{burn}, {gflops:.0} GFLOP/s ({:.0} % of f32 peak)",
                100.0 * gflops / peak
            ),
        }
    }
    Ok(())
}

/// Milliseconds a training step of `settings` takes on `on` (`steps` timed after one untimed
/// step, which pays for the first allocations), and the last step's loss: what both flow
/// benches time.
fn time_flow_steps(
    source: &[Vec3],
    target: &[Vec3],
    settings: srif_studio::pipeline::flow::FlowSettings,
    steps: usize,
    on: &srif_studio::pipeline::flow::gpu::FlowDevice,
) -> anyhow::Result<(f64, f32)> {
    let settings = srif_studio::pipeline::flow::FlowSettings { steps: steps + 1, preview_every: 0, ..settings };
    let never = std::sync::atomic::AtomicBool::new(false);
    let mut first = None;
    let started = std::time::Instant::now();
    let out = srif_studio::pipeline::flow::train_flow_with_landmarks(
        source,
        &[],
        target,
        &[],
        &[],
        &settings,
        on,
        &mut |p, _| {
            if p.step == 1 {
                first = Some(started.elapsed().as_secs_f64());
            }
        },
        &never,
    )?;
    let ms = (started.elapsed().as_secs_f64() - first.unwrap_or(0.0)) * 1000.0 / steps as f64;
    Ok((ms, out.history.last().map_or(f32::NAN, |p| p.total)))
}

/// Useful FLOPs of one training step at N points and width H (RK4, 8 steps = 32 evaluations
/// of the four layers' products, and the backward's two products per forward one).
fn flow_step_flops(n: usize, h: usize) -> f64 {
    let forward = 32.0 * 2.0 * n as f64 * (3.0 * h as f64 + 2.0 * (h * h) as f64 + 3.0 * h as f64);
    3.0 * forward
}

/// The nominal f32 (non-tensor-core) peak of a few data-centre and desktop GPUs by adapter
/// name, in GFLOP/s (vendors' figures); `SRIF_DEVICE_PEAK_GFLOPS` names any other.
fn device_peak_gflops(adapter: &str) -> Option<f64> {
    if let Some(v) = std::env::var("SRIF_DEVICE_PEAK_GFLOPS").ok().and_then(|v| v.trim().parse().ok()) {
        return Some(v);
    }
    let name = adapter.to_ascii_uppercase();
    let table: [(&str, f64); 7] = [
        ("H100 PCIE", 51_200.0),
        ("H100", 66_900.0),
        ("H200", 66_900.0),
        ("A100", 19_500.0),
        ("L40S", 91_600.0),
        ("RTX 4090", 82_600.0),
        ("RTX 3090", 35_600.0),
    ];
    table.iter().find(|(key, _)| name.contains(key)).map(|&(_, v)| v)
}

/// `srif bench --flow --device gpu|auto`: per row, a training step with the sweeps on the
/// device beside the CPU's, the device's useful GFLOP/s and its share of the device's f32 peak
/// where the adapter is known, and the two steps' losses (they must agree).
fn flow_steps_on_device(
    quick: bool,
    rounds: usize,
    rows: &[(usize, usize)],
    choice: srif_studio::pipeline::device::DeviceChoice,
) -> anyhow::Result<()> {
    use srif_studio::pipeline::flow::FlowSettings;
    use srif_studio::pipeline::flow::gpu::FlowDevice;
    let device = FlowDevice::resolve(choice, srif_studio::render::GpuContext::headless)?;
    let adapter = device.describe();
    let peak = device_peak_gflops(&adapter);
    let cpu = CpuPeak::here();
    println!(
        "== flow training step on {adapter} (RK4 8 steps = 32 evaluations, ARAP; the losses on the CPU); device f32 peak {}; CPU beside it: {} cores {}",
        peak.map_or("unknown (set SRIF_DEVICE_PEAK_GFLOPS)".to_string(), |p| format!("{p:.0} GFLOP/s")),
        cpu.cores,
        cpu.isa
    );
    let target_mesh = torus(20_000);
    let source: Vec<Vec3> = target_mesh.positions.iter().map(|p| *p * 0.9).collect();
    let table: Vec<(usize, usize)> = if !rows.is_empty() {
        rows.to_vec()
    } else if quick {
        vec![(1000, 128)]
    } else {
        vec![(1000, 128), (1000, 512), (2000, 512), (5000, 512)]
    };
    for &(n, h) in &table {
        let steps = if quick { 3 } else { 6 };
        let time_step = |on: &FlowDevice| {
            let settings = FlowSettings { points: n, hidden: h, ..Default::default() };
            time_flow_steps(&source, &target_mesh.positions, settings, steps, on)
        };
        let (mut best_gpu, mut best_cpu) = ((f64::INFINITY, f32::NAN), (f64::INFINITY, f32::NAN));
        for _ in 0..rounds.max(1) {
            let g = time_step(&device)?;
            if g.0 < best_gpu.0 {
                best_gpu = g;
            }
            let c = time_step(&FlowDevice::Cpu)?;
            if c.0 < best_cpu.0 {
                best_cpu = c;
            }
        }
        let gflops = flow_step_flops(n, h) / (best_gpu.0 * 1e-3) / 1e9;
        let share = peak.map_or(String::new(), |p| format!(" ({:.1} % of its f32 peak)", 100.0 * gflops / p));
        println!(
            "   N = {n:5}, H = {h:3}: device {:8.1} ms/step, {gflops:.0} GFLOP/s{share}; CPU {:8.1} ms/step; CPU / device {:.2}; loss after {steps} steps: device {:.6}, CPU {:.6}",
            best_gpu.0,
            best_cpu.0,
            best_cpu.0 / best_gpu.0,
            best_gpu.1,
            best_cpu.1
        );
    }
    Ok(())
}

/// The nominal f32 peak of the cores this process uses: cores x 2 FMA units x the vector
/// width's f32 lanes (16 with AVX-512, 8 with AVX2 + FMA, 4 otherwise) x 2 flops x the clock
/// /proc/cpuinfo reports. Nominal: an AVX-512 core that splits 512-bit work in two halves (AMD
/// Zen 4) reaches half of it.
#[derive(Clone, Debug, PartialEq)]
pub struct CpuPeak {
    pub cores: usize,
    pub ghz: f64,
    /// The widest f32 vector unit found: "AVX-512", "AVX2", or "SSE/NEON".
    pub isa: &'static str,
    pub lanes: usize,
    pub gflops: f64,
}

impl CpuPeak {
    pub fn here() -> CpuPeak {
        let cores = rayon::current_num_threads();
        let ghz = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|c| {
                c.lines()
                    .find(|l| l.starts_with("cpu MHz"))
                    .and_then(|l| l.split(':').nth(1)?.trim().parse::<f64>().ok())
            })
            .unwrap_or(2600.0)
            / 1000.0;
        let (isa, lanes) = vector_unit();
        CpuPeak { cores, ghz, isa, lanes, gflops: cores as f64 * 2.0 * lanes as f64 * 2.0 * ghz }
    }
}

#[cfg(target_arch = "x86_64")]
fn vector_unit() -> (&'static str, usize) {
    if std::arch::is_x86_feature_detected!("avx512f") {
        ("AVX-512", 16)
    } else if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        ("AVX2", 8)
    } else {
        ("SSE/NEON", 4)
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn vector_unit() -> (&'static str, usize) {
    ("SSE/NEON", 4)
}

/// One row of bench/torch_flow.py (PyTorch's step on the same problem), in ms a step.
fn torch_step(python: &std::path::Path, n: usize, h: usize) -> anyhow::Result<f64> {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/torch_flow.py");
    let out = std::env::temp_dir().join(format!("srif-torch-row-{}.json", std::process::id()));
    let _ = std::fs::remove_file(&out);
    let status = std::process::Command::new(python)
        .arg(&script)
        .arg("--row")
        .arg(format!("{n},{h}"))
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .map_err(|e| anyhow::anyhow!("could not run {} {}: {e}", python.display(), script.display()))?;
    anyhow::ensure!(status.success(), "{} {} --row {n},{h} failed ({status})", python.display(), script.display());
    let rows: std::collections::HashMap<String, f64> = serde_json::from_str(&std::fs::read_to_string(&out)?)?;
    let _ = std::fs::remove_file(&out);
    rows.get(&format!("{n},{h}")).copied().ok_or_else(|| anyhow::anyhow!("bench/torch_flow.py wrote no row {n},{h}"))
}

/// The hidden layers' product (512 points x H by H x H, the shape of one block's forward) on
/// the f32 kernel (`gemm`) and on the AMX bf16x3 kernel, one core, in GFLOP/s.
fn matmul_kernels(quick: bool, cpu: &CpuPeak) {
    let peak = cpu.gflops;
    use srif_studio::pipeline::flow::fast::amx;
    let widths: &[usize] = if quick { &[128] } else { &[128, 256, 512] };
    let one_core = peak / rayon::current_num_threads().max(1) as f64;
    println!("   matrix kernel, 512 x H by H x H on one core (f32 {} peak {one_core:.0} GFLOP/s):", cpu.isa);
    for &h in widths {
        let n = 512;
        let a: Vec<f32> = (0..n * h).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
        let b: Vec<f32> = (0..h * h).map(|i| ((i * 104_729) % 1000) as f32 / 1000.0 - 0.5).collect();
        let mut c = vec![0.0f32; n * h];
        let reps = if quick { 5 } else { 40 };
        let flops = 2.0 * (n * h * h) as f64 * reps as f64;
        let (_, f32_s) = time(|| {
            for _ in 0..reps {
                // SAFETY: row-major n x h, h x h and n x h buffers of the lengths above.
                unsafe {
                    gemm::gemm(
                        n,
                        h,
                        h,
                        c.as_mut_ptr(),
                        1,
                        h as isize,
                        false,
                        a.as_ptr(),
                        1,
                        h as isize,
                        b.as_ptr(),
                        1,
                        h as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            }
        });
        let amx_line = if amx::available() {
            let (_, amx_s) = time(|| {
                for _ in 0..reps {
                    amx::matmul(
                        n,
                        h,
                        h,
                        amx::Left::Plain(amx::MatRef { data: &a, rs: h, cs: 1 }),
                        amx::Right::Data(amx::MatRef { data: &b, rs: h, cs: 1 }),
                        &mut c,
                        h,
                        false,
                    );
                }
            });
            format!("AMX bf16x3 {:.0} GFLOP/s ({:.2}x)", flops / amx_s / 1e9, f32_s / amx_s)
        } else {
            "AMX: not on this CPU".to_string()
        };
        println!("     H = {h:3}: f32 {:.0} GFLOP/s, {amx_line}", flops / f32_s / 1e9);
    }
}

/// Run the benchmarks and print a table. `quick` uses smaller sizes (for smoke runs).
/// Scrubbing a large mesh: one Hermite sample of the trajectory cache against an exact
/// integration of the flow to the same t (what the app does per frame, and once playback stops).
pub fn scrubbing(quick: bool) -> anyhow::Result<()> {
    use srif_studio::pipeline::flow::net::FlowNet;
    use srif_studio::pipeline::trajectory::TrajectoryCache;
    // torus(k) has about k / 2 vertices.
    let mesh = torus(if quick { 20_000 } else { 100_000 });
    let points = &mesh.positions;
    let weights = FlowNet::new(128, 4, 1, &burn::prelude::Device::default()).snapshot();
    println!("== scrubbing {} vertices (flow H = 128, 4 layers)", points.len());
    let (cache, build) = time(|| TrajectoryCache::build(&weights, points, 33, 32));
    println!("   trajectory cache, 33 samples: {build:.2} s (once per trained flow, on a worker)");
    let times: Vec<f32> = (0..50).map(|k| (k as f32 * 0.618_034).fract()).collect();
    let (_, hermite) = time(|| {
        for &t in &times {
            std::hint::black_box(cache.sample(t));
        }
    });
    let hermite_ms = hermite * 1000.0 / times.len() as f64;
    let (_, exact) = time(|| {
        for &t in &times[..5] {
            std::hint::black_box(weights.deform(points, t, 16));
        }
    });
    let exact_ms = exact * 1000.0 / 5.0;
    println!(
        "   per frame: Hermite sample {hermite_ms:.2} ms, exact RK4 (16 steps per unit) {exact_ms:.1} ms; ratio {:.0}x; 60 Hz budget 16.7 ms: {}",
        exact_ms / hermite_ms.max(1e-9),
        if hermite_ms < 16.7 { "met" } else { "missed" }
    );
    Ok(())
}

pub fn run(quick: bool) -> anyhow::Result<()> {
    scrubbing(quick)?;
    let dir = tempfile_dir()?;
    let big = if quick { 100_000 } else { 1_000_000 };
    println!("== mesh loading ({big}-triangle torus)");
    let mesh = torus(big);
    println!("   {} vertices, {} triangles", mesh.vertex_count(), mesh.face_count());
    for ext in ["obj", "ply", "off", "glb"] {
        let path = dir.join(format!("bench.{ext}"));
        let (written, w) = time(|| save_mesh(&mesh, &path));
        written?;
        let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        let (loaded, r) = time(|| load_mesh(&path, &LoadOptions::default()));
        let loaded = loaded?;
        println!(
            "   {ext:>4}: write {:7.3} s, load+validate {:7.3} s ({:.1} MB, {:.2} M tri/s)",
            w,
            r,
            size as f64 / 1e6,
            loaded.mesh.face_count() as f64 / r / 1e6
        );
    }
    let ctx = GpuContext::headless()?;
    println!("== viewport frame time on {}", ctx.adapter_summary());
    let renderer = MeshRenderer::new(&ctx, wgpu::TextureFormat::Rgba8UnormSrgb, 4);
    let target = renderer.create_target(&ctx, 1280, 800)?;
    let sizes: &[usize] = if quick { &[10_000, 100_000] } else { &[100_000, 1_000_000] };
    for &tris in sizes {
        let m = torus(tris);
        let (gpu_mesh, upload) = time(|| GpuMesh::new(&ctx, &m));
        let gpu_mesh = gpu_mesh?;
        let mut camera = OrbitCamera::default();
        let frames = if quick { 5 } else { 20 };
        for wire in [false, true] {
            let style = DrawStyle { shading: Shading::Lit, wireframe: wire, ..Default::default() };
            // Warm-up frame: pipeline and driver start-up costs are not frame time.
            let items = [DrawItem { mesh: &gpu_mesh, world_from_model: Mat4::IDENTITY, style, texture: None }];
            renderer.render(&ctx, &target, &camera.matrices(1.6), &items, [0.0, 0.0, 0.0, 1.0]);
            wait_idle(&ctx);
            let ((), secs) = time(|| {
                for _ in 0..frames {
                    camera.orbit(5.0, 0.0);
                    renderer.render(&ctx, &target, &camera.matrices(1.6), &items, [0.0, 0.0, 0.0, 1.0]);
                    wait_idle(&ctx);
                }
            });
            println!(
                "   {:>9} triangles{}: {:7.1} ms/frame at 1280x800 MSAA4 (upload {:.0} ms)",
                gpu_mesh.triangle_count(),
                if wire { " + wireframe" } else { "" },
                secs * 1000.0 / frames as f64,
                upload * 1000.0
            );
        }
    }
    // Stage 1 on the bundled pair.
    if let Some((a, b)) = srif_studio::app::demo_pair() {
        let src = srif_studio::pipeline::inputs::load_shape(&a, true).map_err(anyhow::Error::msg)?;
        let tgt = srif_studio::pipeline::inputs::load_shape(&b, true).map_err(anyhow::Error::msg)?;
        let settings = srif_studio::pipeline::views::ViewsSettings::default();
        let never = std::sync::atomic::AtomicBool::new(false);
        let run = || {
            srif_studio::pipeline::views::render_views(
                &ctx,
                &src.normalized.mesh,
                &tgt.normalized.mesh,
                &settings,
                &mut |_, _| {},
                &never,
            )
        };
        run()?; // warm-up: shader compilation
        let (r, secs) = time(run);
        r?;
        println!(
            "== stage 1: {} views x 2 shapes at {}px (colour + depth, read back): {:.2} s",
            settings.views, settings.size, secs
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("srif-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// The demo pair loaded and welded, and a headless device for its views.
fn demo_inputs()
-> anyhow::Result<(srif_studio::pipeline::inputs::Shape, srif_studio::pipeline::inputs::Shape, GpuContext)> {
    let (a, b) =
        srif_studio::app::demo_pair().ok_or_else(|| anyhow::anyhow!("the demo pair is not found (set SRIF_ASSETS)"))?;
    let src = srif_studio::pipeline::inputs::load_shape(&a, true).map_err(anyhow::Error::msg)?;
    let tgt = srif_studio::pipeline::inputs::load_shape(&b, true).map_err(anyhow::Error::msg)?;
    Ok((src, tgt, GpuContext::headless()?))
}

/// Stage 2: the classical morpher on the bundled pair (the cow and the bull), 16 views x 10 frames at 256² and 512²
/// (views rendered first on the adapter at hand; only the morph is timed).
pub fn morph(quick: bool) -> anyhow::Result<()> {
    use srif_studio::pipeline::morph::classical::ClassicalMorpher;
    use srif_studio::pipeline::morph::morph_views;
    use srif_studio::pipeline::views::{ViewsSettings, render_views};
    let (src, tgt, gpu) = demo_inputs()?;
    let never = std::sync::atomic::AtomicBool::new(false);
    println!("== stage 2, classical morpher: 16 views x 10 frames, {} threads", rayon::current_num_threads());
    let sizes: &[u32] = if quick { &[128] } else { &[256, 512] };
    for &size in sizes {
        let settings = ViewsSettings { views: 16, size, ..Default::default() };
        let views = render_views(
            &gpu,
            &src.normalized.mesh,
            &tgt.aligned(&Default::default()),
            &settings,
            &mut |_, _| {},
            &never,
        )?;
        let (result, seconds) = time(|| morph_views(&views, &ClassicalMorpher::default(), 10, &|_, _| {}, &never));
        let result = result?;
        let goal = if size == 256 { "  (goal: under 20 s)" } else { "" };
        println!(
            "{size}x{size}: {seconds:.2} s for {} views x {} frames{goal}",
            result.views.len(),
            result.frame_count()
        );
    }
    Ok(())
}

/// Stage 3: the splat rasteriser's forward + backward for one view at 128² with 10k Gaussians
/// (goal: under 80 ms on 2 cores), then the demo-sized reconstruction end to end (16 views x 10
/// frames at 128², 10k Gaussians; goal: under 10 minutes).
pub fn splats(quick: bool) -> anyhow::Result<()> {
    use srif_studio::pipeline::morph::classical::ClassicalMorpher;
    use srif_studio::pipeline::morph::morph_views;
    use srif_studio::pipeline::splats::extract::ExtractSettings;
    use srif_studio::pipeline::splats::loss::image_loss;
    use srif_studio::pipeline::splats::raster::{RasterSettings, backward, render};
    use srif_studio::pipeline::splats::train::{FitTargets, SplatSettings, init_model, initial_points};
    use srif_studio::pipeline::views::{ViewsSettings, render_views};
    let (src, tgt, gpu) = demo_inputs()?;
    let never = std::sync::atomic::AtomicBool::new(false);
    let views = render_views(
        &gpu,
        &src.normalized.mesh,
        &tgt.aligned(&Default::default()),
        &ViewsSettings { views: 16, size: 256, ..Default::default() },
        &mut |_, _| {},
        &never,
    )?;
    let morph = morph_views(&views, &ClassicalMorpher::default(), 10, &|_, _| {}, &never)?;
    println!("== stage 3, splats: {} threads", rayon::current_num_threads());
    let settings = SplatSettings {
        gaussians: 10_000,
        size: 128,
        iterations: if quick { 200 } else { SplatSettings::default().iterations },
        ..Default::default()
    };
    let targets = FitTargets::new(&morph, settings.size);
    let m = &src.normalized.mesh;
    let model = init_model(&initial_points(&m.positions, &m.faces, settings.gaussians, 0), &targets, &settings)?;
    let (splats, _) = model.splats(Some(0.5));
    let raster = RasterSettings::default();
    let reps = if quick { 5 } else { 30 };
    let mut fwd = Vec::new();
    let mut bwd = Vec::new();
    for r in 0..reps {
        let v = r % targets.cameras.len();
        let cam = &targets.cameras[v];
        let t0 = std::time::Instant::now();
        let out = render(cam, &splats, &raster);
        fwd.push(t0.elapsed().as_secs_f64());
        let loss = image_loss(&out.color, &out.alpha, &targets.images[v][5], &targets.masks[v][5], &settings.loss);
        let t1 = std::time::Instant::now();
        let _ = backward(cam, &splats, &raster, &out, &loss.d_color, &loss.d_alpha);
        bwd.push(t1.elapsed().as_secs_f64());
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2] * 1e3
    };
    let (f, b) = (median(&mut fwd), median(&mut bwd));
    println!(
        "rasteriser at 128², {} Gaussians: forward {f:.1} ms + backward {b:.1} ms = {:.1} ms per view (goal: under 80 ms)",
        model.len(),
        f + b
    );
    // The rasteriser on the device (issue #29): projection, binning, the radix sort, the per-pixel
    // loops forward and backward and the projection's chain rule as compute shaders (the CPU's
    // binning alone timed beside them). On lavapipe the "device" is these cores.
    use srif_studio::pipeline::splats::gpu::{BackwardReduction, GpuRasteriser};
    let device = GpuRasteriser::new(&gpu)?;
    // Every backward reduction the device has, timed side by side.
    let mut others = Vec::new();
    for r in [BackwardReduction::Workgroup, BackwardReduction::Subgroups] {
        if r != device.reduction() && r.is_available(&gpu) {
            others.push(GpuRasteriser::with_reduction(&gpu, r)?);
        }
    }
    for size in [128u32, 256] {
        let cam = srif_studio::pipeline::splats::raster::RasterCamera::from_view(&morph.views[0].camera, size, size);
        let n = (size * size) as usize;
        let (d_color, d_alpha) = (vec![[1e-3f32; 3]; n], vec![1e-3f32; n]);
        let (mut cpu_f, mut cpu_b, mut bin_ms, mut dev_f, mut dev_b) = (vec![], vec![], vec![], vec![], vec![]);
        let mut other_b: Vec<Vec<f64>> = vec![Vec::new(); others.len()];
        for _ in 0..reps.min(10) {
            let t = std::time::Instant::now();
            let out = render(&cam, &splats, &raster);
            cpu_f.push(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let _ = backward(&cam, &splats, &raster, &out, &d_color, &d_alpha);
            cpu_b.push(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let _ = srif_studio::pipeline::splats::raster::composite_inputs(&cam, &splats, &raster);
            bin_ms.push(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let out = device.render(&gpu, &cam, &splats, &raster)?;
            dev_f.push(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            device.backward(&gpu, &cam, &splats, &raster, &out, &d_color, &d_alpha)?;
            dev_b.push(t.elapsed().as_secs_f64());
            for (other, times) in others.iter().zip(&mut other_b) {
                let t = std::time::Instant::now();
                other.backward(&gpu, &cam, &splats, &raster, &out, &d_color, &d_alpha)?;
                times.push(t.elapsed().as_secs_f64());
            }
        }
        let (cf, cb, bn) = (median(&mut cpu_f), median(&mut cpu_b), median(&mut bin_ms));
        let (df, db) = (median(&mut dev_f), median(&mut dev_b));
        println!(
            "rasteriser at {size}², {} Gaussians: CPU {cf:.1} + {cb:.1} ms; on {}: {df:.1} + {db:.1} ms (forward + backward with the {:?} reduction; the CPU's binning alone {bn:.1} ms): {:.2}x",
            model.len(),
            gpu.adapter_summary(),
            device.reduction(),
            (cf + cb) / (df + db).max(1e-9)
        );
        for (other, times) in others.iter().zip(&mut other_b) {
            println!("   backward with the {:?} reduction: {:.1} ms", other.reduction(), median(times));
        }
    }
    let (result, seconds) = time(|| {
        srif_studio::pipeline::splats::run_splats(
            &morph,
            &m.positions,
            &m.faces,
            &settings,
            &ExtractSettings::default(),
            None,
            &mut |_, _| {},
            &never,
        )
    });
    let result = result?;
    let per = result.report.seconds.per_iteration * 1e3;
    println!(
        "reconstruction, 16 views x 10 frames at 128², {} iterations (+{} warm-up): {seconds:.1} s ({per:.0} ms an iteration, everything included), mean PSNR {:.2} dB{}",
        settings.iterations,
        settings.warmup,
        result.report.psnr_mean,
        if quick { "" } else { " (goal: under 10 minutes)" }
    );
    Ok(())
}

/// A disc (`square` false) or a square with a height ramp on black, like the views' renders.
fn synthetic_render(square: bool, side: u32) -> image::RgbaImage {
    image::RgbaImage::from_fn(side, side, |x, y| {
        let (u, v) = (x as f32 / side as f32 - 0.5, y as f32 / side as f32 - 0.5);
        let inside = if square { u.abs() < 0.3 && v.abs() < 0.3 } else { u * u + v * v < 0.12 };
        let level = (255.0 * (0.3 + y as f32 / side as f32 * 0.7)) as u8;
        image::Rgba(if inside { [level, level, 255 - level, 255] } else { [0, 0, 0, 255] })
    })
}

/// The diffusion morpher (issue #13) on `model` (default: the tiny random model the tests use,
/// written to a temporary folder): one UNet call, one LoRA training step, and a whole view
/// pair at DiffMorpher's settings (10 frames), on the device burn runs on here.
pub fn diffusion(model: Option<&std::path::Path>, sd21_shaped: bool, quick: bool) -> anyhow::Result<()> {
    use srif_studio::pipeline::morph::diffusion::morpher::{DiffusionMorpher, DiffusionSettings, calls_per_pair};
    use srif_studio::pipeline::morph::diffusion::sd::unet::AttnControl;
    use srif_studio::pipeline::morph::{Morpher, ViewPair};
    let tiny_dir = std::env::temp_dir().join(format!("srif-bench-tiny-sd-{}", std::process::id()));
    let (root, label) = match model {
        Some(m) => (m.to_path_buf(), m.display().to_string()),
        None if sd21_shaped => {
            println!("writing a random model shaped like SD 2.1-base to {} (about 5 GB)", tiny_dir.display());
            srif_studio::pipeline::morph::diffusion::sd::tiny::write_sd21_shaped_model(&tiny_dir, 0)?;
            (tiny_dir.clone(), "a random model with SD 2.1-base's configuration".to_string())
        }
        None => {
            srif_studio::pipeline::morph::diffusion::sd::tiny::write_tiny_model(
                &tiny_dir,
                srif_studio::pipeline::morph::diffusion::sd::tiny::TINY_SEED,
            )?;
            (tiny_dir.clone(), "the tiny test model".to_string())
        }
    };
    let (m, load_s) = time(|| DiffusionMorpher::load(DiffusionSettings { model: root.clone(), ..Default::default() }));
    let m = m?;
    let side = m.image_size() as u32;
    println!(
        "== diffusion morpher: {label}, {side}x{side} images, burn device {:?}, {} threads; loaded in {load_s:.2} s",
        srif_studio::pipeline::burn_device().map_err(anyhow::Error::msg)?,
        rayon::current_num_threads()
    );
    let never = std::sync::atomic::AtomicBool::new(false);
    let source = synthetic_render(false, side);
    let image = m.image_tensor(&source);
    let embedding = m.text_embedding("")?;
    let latent = m.latent_of(&image);
    let lora = m.fresh_lora(16);
    let reps = if quick { 2 } else { 5 };
    let (_, unet_s) =
        time(|| m.sample(latent.clone(), &embedding, &lora, &mut AttnControl::Plain, reps, &mut || Ok(())));
    let unet_call = unet_s / reps as f64;
    println!("one UNet call (guidance 1, batch 1): {:.1} ms", unet_call * 1e3);
    let trainer =
        DiffusionMorpher::load(DiffusionSettings { model: root.clone(), lora_steps: reps, ..Default::default() })?;
    let (_, lora_s) = time(|| trainer.train_lora(&image, &embedding, 0, &mut || Ok(())));
    let lora_step = lora_s / reps as f64;
    println!("one LoRA step (rank 16, forward + backward + AdamW): {:.1} ms", lora_step * 1e3);
    let settings = DiffusionSettings::default();
    let calls = calls_per_pair(&settings, 8);
    let estimate = 2.0 * settings.lora_steps as f64 * lora_step + (calls - 2 * settings.lora_steps) as f64 * unet_call;
    println!(
        "a view pair at DiffMorpher's settings (10 frames: {calls} UNet calls, 400 of them LoRA steps): {estimate:.1} s estimated from these"
    );
    if !quick {
        // Hours on a CPU at SD's size (the estimate above says how long); --quick skips it.
        let pair = ViewPair {
            camera: srif_studio::pipeline::views::ViewCamera::fibonacci(0, side, side),
            source,
            target: synthetic_render(true, side),
        };
        let alphas: Vec<f32> = (0..10).map(|j| j as f32 / 9.0).collect();
        let (frames, pair_s) = time(|| m.morph(std::slice::from_ref(&pair), &alphas, &|_, _| {}, &never));
        frames?;
        println!("a view pair measured end to end: {pair_s:.1} s; 16 views: {:.0} s", 16.0 * pair_s);
    } else {
        println!("16 views: {:.0} s estimated ({:.1} h)", 16.0 * estimate, 16.0 * estimate / 3600.0);
    }
    let _ = std::fs::remove_dir_all(&tiny_dir);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::CpuPeak;

    /// `srif bench --flow` names the vector unit this CPU has (an AVX2-only AMD EPYC was once
    /// called AVX-512 with twice its peak), and the peak follows from it.
    #[test]
    fn the_flow_benchmark_names_this_cpus_vector_unit_and_peak() {
        let cpu = CpuPeak::here();
        #[cfg(target_arch = "x86_64")]
        {
            let expected = if std::arch::is_x86_feature_detected!("avx512f") {
                ("AVX-512", 16)
            } else if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                ("AVX2", 8)
            } else {
                ("SSE/NEON", 4)
            };
            assert_eq!((cpu.isa, cpu.lanes), expected);
        }
        let nominal = cpu.cores as f64 * 2.0 * cpu.lanes as f64 * 2.0 * cpu.ghz;
        assert!((cpu.gflops - nominal).abs() < 1e-9 && cpu.gflops > 0.0 && cpu.ghz > 0.1, "{cpu:?}");
    }
}
