// The backward pass of the per-pixel compositing (`pipeline/splats/raster.rs::backward`): each
// pixel walks its contributors back to front from its final transmittance, and every tile
// entry's image-space gradient (centre, conic, opacity, colour) is the sum over the tile's
// pixels (WGSL has no float atomics). One workgroup per tile; the walk over entries is in step
// across the workgroup so that every invocation reaches the barriers.
//
// This file is the walk. How a gradient is summed over the workgroup, `store_entry_sums`, and
// the entry point come from one of two files appended to it (`pipeline/splats/gpu.rs`):
// splat_reduce_workgroup.wgsl (a tree in workgroup memory, 9 barriers an entry, any device) or
// splat_reduce_subgroups.wgsl (subgroup sums, 2 barriers an entry, where the device has
// subgroups). The structs `Entry` and `Dims` come from splat_entry.wgsl, put before it.

/// Where an invocation sits among the workgroup's subgroups (zeros without subgroups).
struct Lane {
    subgroup: u32,
    index: u32,
    subgroups: u32,
}

@group(0) @binding(0) var<storage, read> entries: array<Entry>;
@group(0) @binding(1) var<storage, read> tile_start: array<u32>;
// Per pixel: dLoss/d(r, g, b) and dLoss/d(alpha).
@group(0) @binding(2) var<storage, read> d_pixel: array<vec4<f32>>;
// The forward pass's outputs: per pixel colour and final transmittance, and (median depth,
// median Gaussian, entries walked, 0).
@group(0) @binding(3) var<storage, read> color_t: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> median: array<vec4<u32>>;
// Per entry: nine gradient sums.
@group(0) @binding(4) var<storage, read_write> entry_grads: array<f32>;
@group(0) @binding(5) var<uniform> dims: Dims;

const ALPHA_MAX: f32 = 0.99;
const GRADS: u32 = 9u;

var<workgroup> longest: atomic<u32>;
var<workgroup> longest_plain: u32;

fn walk(tile: vec3<u32>, local: vec3<u32>, li: u32, lane: Lane) {
    let x = tile.x * 16u + local.x;
    let y = tile.y * 16u + local.y;
    let inside = x < dims.width && y < dims.height;
    let t_index = tile.y * dims.tiles_x + tile.x;
    let start = tile_start[t_index];
    var last = 0u;
    var t = 1.0;
    var t_final = 1.0;
    var dc = vec3<f32>(0.0);
    var da = 0.0;
    if inside {
        let pix = y * dims.width + x;
        t_final = color_t[pix].w;
        t = t_final;
        last = median[pix].z;
        let d = d_pixel[pix];
        dc = d.xyz;
        da = d.w;
    }
    if li == 0u {
        atomicStore(&longest, 0u);
    }
    workgroupBarrier();
    atomicMax(&longest, last);
    workgroupBarrier();
    if li == 0u {
        longest_plain = atomicLoad(&longest);
    }
    let n = workgroupUniformLoad(&longest_plain);
    let px = f32(x) + 0.5;
    let py = f32(y) + 0.5;
    // Σ over the contributors behind the current one of colour × weight.
    var behind = vec3<f32>(0.0);
    for (var step = 0u; step < n; step = step + 1u) {
        let k = n - 1u - step;
        var g = array<f32, 9>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        if inside && k < last {
            let e = entries[start + k];
            let dx = px - e.cx;
            let dy = py - e.cy;
            let power = -0.5 * (e.a * dx * dx + e.c * dy * dy) - e.b * dx * dy;
            if !(power > 0.0 || power < e.power_min) {
                let gauss = exp(power);
                let raw = e.opacity * gauss;
                let alpha = min(raw, ALPHA_MAX);
                t = t / (1.0 - alpha);
                let weight = alpha * t;
                let colour = vec3<f32>(e.r, e.g, e.bl);
                g[6] = dc.x * weight;
                g[7] = dc.y * weight;
                g[8] = dc.z * weight;
                let d_alpha = dot(dc, colour * t - behind / (1.0 - alpha)) + da * t_final / (1.0 - alpha);
                behind = behind + colour * weight;
                if raw < ALPHA_MAX {
                    g[5] = d_alpha * gauss;
                    let d_power = d_alpha * e.opacity * gauss;
                    g[0] = d_power * (e.a * dx + e.b * dy);
                    g[1] = d_power * (e.b * dx + e.c * dy);
                    g[2] = d_power * (-0.5 * dx * dx);
                    g[3] = d_power * (-dx * dy);
                    g[4] = d_power * (-0.5 * dy * dy);
                }
            }
        }
        store_entry_sums(li, lane, (start + k) * GRADS, g);
    }
}
