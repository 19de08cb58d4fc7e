// What the splat compute passes share (`pipeline/splats/gpu.rs` puts it before each of
// splat_bin.wgsl, splat_composite.wgsl and splat_backward.wgsl).

// One Gaussian as the compositing passes read it, twelve words (`raster::CompositeEntry`): its
// projected centre and conic, opacity, alpha floor, camera depth, colour and index.
struct Entry {
    cx: f32,
    cy: f32,
    a: f32,
    b: f32,
    c: f32,
    opacity: f32,
    // Below this power the Gaussian's alpha is under the floor: skipped.
    power_min: f32,
    depth: f32,
    r: f32,
    g: f32,
    bl: f32,
    index: u32,
}

// The render's size and tiles to a row, for the per-pixel passes.
struct Dims {
    width: u32,
    height: u32,
    tiles_x: u32,
    pad: u32,
}
