// The splat rasteriser's work before and after the per-pixel passes, on the device: each
// Gaussian's EWA projection and the tiles it can reach (`project`), the (tile, depth) keys of
// every Gaussian-tile pair (`emit`, after `radix_sort.wgsl`'s scan of the counts), each tile's
// range of the sorted pairs (`ranges`), the entries the compositing reads (`gather`), and, after
// the backward walk, each Gaussian's gradient through its projection (`gaussian_grads`).
// The structs `Entry` and `Dims` come from splat_entry.wgsl, put before this file.
// It follows `pipeline/splats/raster.rs` (`project`, `tile_reach`, `backward_projection`): the
// same clamps, low-pass, culling and alpha floor; the CPU rasteriser is the reference the tests
// hold this to.

struct SplatIn {
    mx: f32, my: f32, mz: f32,
    sx: f32, sy: f32, sz: f32,
    // World from Gaussian axes, column by column.
    r00: f32, r10: f32, r20: f32,
    r01: f32, r11: f32, r21: f32,
    r02: f32, r12: f32, r22: f32,
    opacity: f32,
    cr: f32, cg: f32, cb: f32,
    pad: f32,
}

struct Camera {
    // camera_from_world's columns (w unused), the translation and the focal length (w).
    col0: vec4<f32>,
    col1: vec4<f32>,
    col2: vec4<f32>,
    translation_focal: vec4<f32>,
    // cx, cy, tan(half fov x), tan(half fov y).
    principal: vec4<f32>,
    // alpha_min, sigma_cutoff, near, dilation.
    settings: vec4<f32>,
    // width, height, tiles_x, tiles_y.
    dims: vec4<u32>,
    // Gaussians, tiles, pairs, 0.
    counts: vec4<u32>,
}

@group(0) @binding(0) var<storage, read> splats_in: array<SplatIn>;
@group(0) @binding(1) var<storage, read_write> projected: array<Entry>;
// Per Gaussian its tile rectangle [x0, x1) x [y0, y1); all zero where it was culled.
@group(0) @binding(2) var<storage, read_write> rects: array<vec4<u32>>;
// Per Gaussian the tiles it reaches; scanned in place into each one's first pair (and the total).
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<uniform> camera: Camera;
@group(0) @binding(6) var<storage, read_write> keys_hi: array<u32>;
@group(0) @binding(7) var<storage, read_write> keys_lo: array<u32>;
@group(0) @binding(8) var<storage, read_write> keys_val: array<u32>;
@group(0) @binding(9) var<storage, read_write> pair_gaussian: array<u32>;
@group(0) @binding(10) var<storage, read> sorted_hi: array<u32>;
@group(0) @binding(11) var<storage, read_write> tile_start: array<u32>;
@group(0) @binding(13) var<storage, read> sorted_val: array<u32>;
@group(0) @binding(14) var<storage, read_write> entries: array<Entry>;
// Per pair (in `emit`'s order) its place in the sorted order.
@group(0) @binding(15) var<storage, read_write> pair_slot: array<u32>;
// Per sorted entry the backward walk's nine sums: centre (2), conic (3), opacity, colour (3).
@group(0) @binding(16) var<storage, read> entry_grads: array<f32>;
// Per Gaussian: mean (3), scale (3), rotation (9, column by column), opacity, colour (3),
// screen position (2), 3 unused.
@group(0) @binding(17) var<storage, read_write> splat_grads: array<f32>;

const TILE: u32 = 16u;
const SPLAT_GRADS: u32 = 24u;

fn finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) != 0x7f800000u;
}

fn camera_from_world() -> mat3x3<f32> {
    return mat3x3<f32>(camera.col0.xyz, camera.col1.xyz, camera.col2.xyz);
}

fn splat_rotation(s: SplatIn) -> mat3x3<f32> {
    return mat3x3<f32>(vec3<f32>(s.r00, s.r10, s.r20), vec3<f32>(s.r01, s.r11, s.r21), vec3<f32>(s.r02, s.r12, s.r22));
}

// The projection's Jacobian rows in camera space, with the clamped ratios and whether each
// was clamped (as 3DGS clamps the direction of Gaussians far outside the frustum).
struct Jacobian {
    r0: vec3<f32>,
    r1: vec3<f32>,
    ratio: vec2<f32>,
    clamped: vec2<bool>,
}

fn jacobian(t: vec3<f32>) -> Jacobian {
    let lim = 1.3 * camera.principal.zw;
    let raw = vec2<f32>(t.x / t.z, t.y / t.z);
    let ratio = clamp(raw, -lim, lim);
    let f = camera.translation_focal.w;
    var j: Jacobian;
    j.r0 = vec3<f32>(f / t.z, 0.0, -f * ratio.x / t.z);
    j.r1 = vec3<f32>(0.0, f / t.z, -f * ratio.y / t.z);
    j.ratio = ratio;
    j.clamped = vec2<bool>(raw.x != ratio.x, raw.y != ratio.y);
    return j;
}

struct Footprint {
    t: vec3<f32>,
    j: Jacobian,
    t0: vec3<f32>,
    t1: vec3<f32>,
    sigma: mat3x3<f32>,
    x: f32,
    y: f32,
    z: f32,
}

fn footprint(s: SplatIn) -> Footprint {
    let w = camera_from_world();
    var fp: Footprint;
    fp.t = w * vec3<f32>(s.mx, s.my, s.mz) + camera.translation_focal.xyz;
    fp.j = jacobian(fp.t);
    let wt = transpose(w);
    fp.t0 = wt * fp.j.r0;
    fp.t1 = wt * fp.j.r1;
    let m = splat_rotation(s) * mat3x3<f32>(vec3<f32>(s.sx, 0.0, 0.0), vec3<f32>(0.0, s.sy, 0.0), vec3<f32>(0.0, 0.0, s.sz));
    fp.sigma = m * transpose(m);
    let dilation = camera.settings.w;
    fp.x = dot(fp.t0, fp.sigma * fp.t0) + dilation;
    fp.y = dot(fp.t0, fp.sigma * fp.t1);
    fp.z = dot(fp.t1, fp.sigma * fp.t1) + dilation;
    return fp;
}

// Whether a Gaussian (centre, conic, power floor) can pass the per-pixel alpha test anywhere in
// the tile's pixel centres: `raster::tile_reach` in f32 with a wider margin (the CPU's is f64),
// so the device lists every pair the CPU does and perhaps a few more that reach no pixel.
fn tile_reaches(e: Entry, tile: vec2<u32>) -> bool {
    let a = e.a;
    let b = e.b;
    let c = e.c;
    let det = a * c - b * b;
    if !(e.power_min > -1e29 && a > 0.0 && c > 0.0 && det > 0.0) {
        return true;
    }
    let x0 = f32(tile.x * TILE);
    let x1 = f32(min((tile.x + 1u) * TILE, camera.dims.x));
    let y0 = f32(tile.y * TILE);
    let y1 = f32(min((tile.y + 1u) * TILE, camera.dims.y));
    let dx = vec2<f32>(x0 + 0.5 - e.cx, x1 - 0.5 - e.cx);
    let dy = vec2<f32>(y0 + 0.5 - e.cy, y1 - 0.5 - e.cy);
    let mx = max(abs(dx.x), abs(dx.y));
    let my = max(abs(dy.x), abs(dy.y));
    let magnitude = a * mx * mx + c * my * my + 2.0 * abs(b) * mx * my;
    let margin = 0.05 + 1e-4 * magnitude;
    let reach = 2.0 * (margin - e.power_min);
    if reach <= 0.0 {
        return false;
    }
    if dx.x <= 0.0 && dx.y >= 0.0 && dy.x <= 0.0 && dy.y >= 0.0 {
        return true;
    }
    // The convex form's least value over the rectangle lies on an edge.
    var least = 3.4e38;
    for (var k = 0u; k < 2u; k = k + 1u) {
        let x = dx[k];
        let yx = clamp(-b * x / c, dy.x, dy.y);
        least = min(least, a * x * x + 2.0 * b * x * yx + c * yx * yx);
        let y = dy[k];
        let xy = clamp(-b * y / a, dx.x, dx.y);
        least = min(least, a * xy * xy + 2.0 * b * xy * y + c * y * y);
    }
    return least <= reach;
}

fn reached_tiles(e: Entry, rect: vec4<u32>) -> u32 {
    var n = 0u;
    for (var ty = rect.z; ty < rect.w; ty = ty + 1u) {
        for (var tx = rect.x; tx < rect.y; tx = tx + 1u) {
            n = n + select(0u, 1u, tile_reaches(e, vec2<u32>(tx, ty)));
        }
    }
    return n;
}

// The order `f32::total_cmp` gives, as an unsigned integer.
fn ordered_bits(v: f32) -> u32 {
    let b = bitcast<u32>(v);
    if (b >> 31u) == 1u {
        return ~b;
    }
    return b | 0x80000000u;
}

@compute @workgroup_size(256)
fn project(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= camera.counts.x {
        return;
    }
    let s = splats_in[i];
    let fp = footprint(s);
    rects[i] = vec4<u32>(0u);
    counts[i] = 0u;
    let t = fp.t;
    if t.z < camera.settings.z || !(finite(t.x) && finite(t.y) && finite(t.z)) {
        return;
    }
    let det = fp.x * fp.z - fp.y * fp.y;
    if det <= 0.0 || !finite(det) {
        return;
    }
    let conic = vec3<f32>(fp.z / det, -fp.y / det, fp.x / det);
    let mid = 0.5 * (fp.x + fp.z);
    let lambda = mid + sqrt(max(mid * mid - det, 0.1));
    let radius = ceil(camera.settings.y * sqrt(lambda));
    let f = camera.translation_focal.w;
    let u = f * t.x / t.z + camera.principal.x;
    let v = f * t.y / t.z + camera.principal.y;
    let tiles = vec2<f32>(f32(camera.dims.z), f32(camera.dims.w));
    let x0 = u32(clamp(floor((u - radius) / f32(TILE)), 0.0, tiles.x));
    let x1 = u32(clamp(ceil((u + radius) / f32(TILE)), 0.0, tiles.x));
    let y0 = u32(clamp(floor((v - radius) / f32(TILE)), 0.0, tiles.y));
    let y1 = u32(clamp(ceil((v + radius) / f32(TILE)), 0.0, tiles.y));
    if x0 >= x1 || y0 >= y1 {
        return;
    }
    var power_min = -1e30;
    let alpha_min = camera.settings.x;
    if alpha_min > 0.0 && s.opacity > 0.0 {
        power_min = log(alpha_min / s.opacity);
    }
    var e: Entry;
    e.cx = u;
    e.cy = v;
    e.a = conic.x;
    e.b = conic.y;
    e.c = conic.z;
    e.opacity = s.opacity;
    e.power_min = power_min;
    e.depth = t.z;
    e.r = s.cr;
    e.g = s.cg;
    e.bl = s.cb;
    e.index = i;
    projected[i] = e;
    let rect = vec4<u32>(x0, x1, y0, y1);
    rects[i] = rect;
    counts[i] = reached_tiles(e, rect);
}

// Every pair of a Gaussian and a tile it reaches, at the Gaussian's scanned offset, tiles in
// row-major order: the key (tile, depth) and the pair's own index as the value, so the stable
// sort breaks ties by Gaussian as the CPU's does.
@compute @workgroup_size(256)
fn emit(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= camera.counts.x {
        return;
    }
    let rect = rects[i];
    if rect.x >= rect.y {
        return;
    }
    let e = projected[i];
    let depth_key = ordered_bits(e.depth);
    var slot = counts[i];
    for (var ty = rect.z; ty < rect.w; ty = ty + 1u) {
        for (var tx = rect.x; tx < rect.y; tx = tx + 1u) {
            if tile_reaches(e, vec2<u32>(tx, ty)) {
                keys_hi[slot] = ty * camera.dims.z + tx;
                keys_lo[slot] = depth_key;
                keys_val[slot] = slot;
                pair_gaussian[slot] = i;
                slot = slot + 1u;
            }
        }
    }
}

// Each tile's first sorted pair: tile_start[t] for every tile from the one before this pair's
// (exclusive) up to this one, and past the last pair the pair count for the rest.
@compute @workgroup_size(256)
fn ranges(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    let pairs = camera.counts.z;
    let tiles = camera.counts.y;
    if k >= pairs {
        return;
    }
    let tile = sorted_hi[k];
    var first = 0u;
    if k > 0u {
        first = sorted_hi[k - 1u] + 1u;
    }
    for (var t = first; t <= tile; t = t + 1u) {
        tile_start[t] = k;
    }
    if k + 1u == pairs {
        for (var t = tile + 1u; t <= tiles; t = t + 1u) {
            tile_start[t] = pairs;
        }
    }
}

@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    if k >= camera.counts.z {
        return;
    }
    let pair = sorted_val[k];
    entries[k] = projected[pair_gaussian[pair]];
    pair_slot[pair] = k;
}

fn outer(a: vec3<f32>, b: vec3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(a * b.x, a * b.y, a * b.z);
}

// Each Gaussian's entries summed (in tile order, as the CPU sums them), then through its EWA
// projection (`raster::backward_projection`); zero for a Gaussian that reached no tile.
@compute @workgroup_size(256)
fn gaussian_grads(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= camera.counts.x {
        return;
    }
    let out = i * SPLAT_GRADS;
    for (var q = 0u; q < SPLAT_GRADS; q = q + 1u) {
        splat_grads[out + q] = 0.0;
    }
    let first = counts[i];
    let end = counts[i + 1u];
    if first >= end {
        return;
    }
    var center = vec2<f32>(0.0);
    var conic = vec3<f32>(0.0);
    var opacity = 0.0;
    var colour = vec3<f32>(0.0);
    for (var pair = first; pair < end; pair = pair + 1u) {
        let g = pair_slot[pair] * 9u;
        center = center + vec2<f32>(entry_grads[g], entry_grads[g + 1u]);
        conic = conic + vec3<f32>(entry_grads[g + 2u], entry_grads[g + 3u], entry_grads[g + 4u]);
        opacity = opacity + entry_grads[g + 5u];
        colour = colour + vec3<f32>(entry_grads[g + 6u], entry_grads[g + 7u], entry_grads[g + 8u]);
    }
    let s = splats_in[i];
    let w = camera_from_world();
    let wt = transpose(w);
    let fp = footprint(s);
    let t = fp.t;
    let det = fp.x * fp.z - fp.y * fp.y;
    let qa = fp.z / det;
    let qb = -fp.y / det;
    let qc = fp.x / det;
    // The conic's gradient as a symmetric matrix (b is counted twice in dᵀQd), dΣ2 = -Q dQ Q.
    let ga = conic.x;
    let gb = 0.5 * conic.y;
    let gc = conic.z;
    let m00 = qa * ga + qb * gb;
    let m01 = qa * gb + qb * gc;
    let m10 = qb * ga + qc * gb;
    let m11 = qb * gb + qc * gc;
    let s00 = -(m00 * qa + m01 * qb);
    let s01 = -(m00 * qb + m01 * qc);
    let s11 = -(m10 * qb + m11 * qc);
    let t0 = fp.t0;
    let t1 = fp.t1;
    let d_sigma3 = s00 * outer(t0, t0) + s01 * (outer(t0, t1) + outer(t1, t0)) + s11 * outer(t1, t1);
    let sigma_t0 = fp.sigma * t0;
    let sigma_t1 = fp.sigma * t1;
    let d_t0 = 2.0 * (s00 * sigma_t0 + s01 * sigma_t1);
    let d_t1 = 2.0 * (s01 * sigma_t0 + s11 * sigma_t1);
    let d_j0 = w * d_t0;
    let d_j1 = w * d_t1;
    let f = camera.translation_focal.w;
    let z2 = t.z * t.z;
    var d_cam = vec3<f32>(0.0);
    d_cam.z = d_cam.z + d_j0.x * (-f / z2) + d_j1.y * (-f / z2);
    if fp.j.clamped.x {
        d_cam.z = d_cam.z + d_j0.z * f * fp.j.ratio.x / z2;
    } else {
        d_cam.x = d_cam.x + d_j0.z * (-f / z2);
        d_cam.z = d_cam.z + d_j0.z * 2.0 * f * t.x / (z2 * t.z);
    }
    if fp.j.clamped.y {
        d_cam.z = d_cam.z + d_j1.z * f * fp.j.ratio.y / z2;
    } else {
        d_cam.y = d_cam.y + d_j1.z * (-f / z2);
        d_cam.z = d_cam.z + d_j1.z * 2.0 * f * t.y / (z2 * t.z);
    }
    d_cam.x = d_cam.x + center.x * f / t.z;
    d_cam.y = d_cam.y + center.y * f / t.z;
    d_cam.z = d_cam.z - (center.x * f * t.x + center.y * f * t.y) / z2;
    let d_mean = wt * d_cam;
    let rotation = splat_rotation(s);
    let scale = vec3<f32>(s.sx, s.sy, s.sz);
    let m = rotation * mat3x3<f32>(vec3<f32>(scale.x, 0.0, 0.0), vec3<f32>(0.0, scale.y, 0.0), vec3<f32>(0.0, 0.0, scale.z));
    let d_m = 2.0 * d_sigma3 * m;
    splat_grads[out] = d_mean.x;
    splat_grads[out + 1u] = d_mean.y;
    splat_grads[out + 2u] = d_mean.z;
    // dM = 2 dΣ3 M with M = R diag(s): per axis k, d scale_k = dM_k · R_k and dR_k = dM_k s_k.
    var axes = array<vec3<f32>, 3>(d_m[0], d_m[1], d_m[2]);
    var columns = array<vec3<f32>, 3>(rotation[0], rotation[1], rotation[2]);
    var scales = array<f32, 3>(scale.x, scale.y, scale.z);
    for (var k = 0u; k < 3u; k = k + 1u) {
        splat_grads[out + 3u + k] = dot(axes[k], columns[k]);
        let col = axes[k] * scales[k];
        splat_grads[out + 6u + 3u * k] = col.x;
        splat_grads[out + 7u + 3u * k] = col.y;
        splat_grads[out + 8u + 3u * k] = col.z;
    }
    splat_grads[out + 15u] = opacity;
    splat_grads[out + 16u] = colour.x;
    splat_grads[out + 17u] = colour.y;
    splat_grads[out + 18u] = colour.z;
    splat_grads[out + 19u] = center.x;
    splat_grads[out + 20u] = center.y;
}
