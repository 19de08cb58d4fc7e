// Front-to-back compositing of binned, depth-sorted Gaussians: the per-pixel loop of
// `pipeline/splats/raster.rs::render`, one workgroup of 16x16 invocations per 16x16 tile.
// Projection, binning and the sort happen before (splat_bin.wgsl, radix_sort.wgsl); the same
// constants, the same skip and stop rules and the same median rule keep the two in step.
// The structs `Entry` and `Dims` come from splat_entry.wgsl, put before this file.

@group(0) @binding(0) var<storage, read> entries: array<Entry>;
@group(0) @binding(1) var<storage, read> tile_start: array<u32>;
// Per pixel: r, g, b, final transmittance.
@group(0) @binding(2) var<storage, read_write> color_t: array<vec4<f32>>;
// Per pixel: the median depth's bits (0.0: never reached), the median Gaussian's index (u32
// max: none) and how many of the tile's entries the pixel walked (what the backward pass walks
// back), as integers so that nothing is changed on the way back.
@group(0) @binding(3) var<storage, read_write> median: array<vec4<u32>>;
@group(0) @binding(4) var<uniform> dims: Dims;

// Composited alpha never exceeds this (the backward pass divides by 1 - alpha).
const ALPHA_MAX: f32 = 0.99;
// A pixel stops when its transmittance would fall below this.
const T_MIN: f32 = 1e-4;

// Entries are read a batch at a time into workgroup memory, each invocation fetching one, so a
// tile's 256 pixels read each entry once between them (as 3DGS rasterisers do); each pixel then
// walks the batch in order exactly as before. The workgroup stops when every pixel has.
const BATCH: u32 = 256u;
var<workgroup> batch: array<Entry, 256>;
var<workgroup> open_pixels: atomic<u32>;
var<workgroup> open_plain: u32;

@compute @workgroup_size(16, 16)
fn composite(
    @builtin(workgroup_id) tile: vec3<u32>,
    @builtin(local_invocation_id) local: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let x = tile.x * 16u + local.x;
    let y = tile.y * 16u + local.y;
    let inside = x < dims.width && y < dims.height;
    let t_index = tile.y * dims.tiles_x + tile.x;
    let px = f32(x) + 0.5;
    let py = f32(y) + 0.5;
    var t = 1.0;
    var c = vec3<f32>(0.0);
    var median_depth = 0.0;
    var median_index = 0xffffffffu;
    var last = 0u;
    var done = !inside;
    let start = tile_start[t_index];
    let end = tile_start[t_index + 1u];
    for (var base = start; base < end; base = base + BATCH) {
        // Stop once no pixel of the tile is still open.
        if li == 0u {
            atomicStore(&open_pixels, 0u);
        }
        workgroupBarrier();
        if !done {
            atomicAdd(&open_pixels, 1u);
        }
        workgroupBarrier();
        if li == 0u {
            open_plain = atomicLoad(&open_pixels);
        }
        if workgroupUniformLoad(&open_plain) == 0u {
            break;
        }
        if base + li < end {
            batch[li] = entries[base + li];
        }
        workgroupBarrier();
        let count = min(BATCH, end - base);
        for (var j = 0u; j < count && !done; j = j + 1u) {
            let e = batch[j];
            let dx = px - e.cx;
            let dy = py - e.cy;
            let power = -0.5 * (e.a * dx * dx + e.c * dy * dy) - e.b * dx * dy;
            if power > 0.0 || power < e.power_min {
                continue;
            }
            let alpha = min(e.opacity * exp(power), ALPHA_MAX);
            let next_t = t * (1.0 - alpha);
            if next_t < T_MIN {
                done = true;
                break;
            }
            c = c + alpha * t * vec3<f32>(e.r, e.g, e.bl);
            if t >= 0.5 && next_t < 0.5 {
                median_depth = e.depth;
                median_index = e.index;
            }
            t = next_t;
            last = base + j - start + 1u;
        }
        // The batch is read by every pixel before the next one overwrites it.
        workgroupBarrier();
    }
    if !inside {
        return;
    }
    let i = y * dims.width + x;
    color_t[i] = vec4<f32>(c, t);
    median[i] = vec4<u32>(bitcast<u32>(median_depth), median_index, last, 0u);
}
