// Mesh and point shading for the SRIF Studio viewport and offscreen renders.
//
// Triangles are drawn unindexed (three vertices per face) so the vertex index gives each
// corner its barycentric coordinate: the wireframe overlay needs no geometry shader and no
// line polygon mode, which is not portable.

struct DrawUniforms {
    clip_from_world: mat4x4<f32>,
    world_from_model: mat4x4<f32>,
    // Inverse transpose of world_from_model's linear part (columns in xyz).
    normal_from_model: mat4x4<f32>,
    eye_world: vec4<f32>,
    // rgb multiplies the base colour; a is the opacity.
    tint: vec4<f32>,
    // x: shading mode, y: wireframe on (>0.5), z: height minimum, w: height maximum.
    params: vec4<f32>,
    // x, y: target size in pixels; z: point radius in pixels; w: wireframe width in pixels.
    viewport: vec4<f32>,
};

@group(0) @binding(0) var<uniform> u: DrawUniforms;
// The surface texture of MODE_TEXTURED (a 1x1 white image otherwise).
@group(1) @binding(0) var surface_texture: texture_2d<f32>;
@group(1) @binding(1) var surface_sampler: sampler;

const MODE_LIT: u32 = 0u;
const MODE_FLAT: u32 = 1u;
const MODE_HEIGHT: u32 = 2u;
const MODE_NORMALS: u32 = 3u;
const MODE_UNLIT: u32 = 4u;
// Base colour times a plain head-light diffuse term: the lit variant of SRIF's colour-coded views.
const MODE_DIFFUSE: u32 = 5u;
// The vertex colour's r, g carry a UV: a checkerboard (MODE_CHECKER) or the texture
// (MODE_TEXTURED) at that UV is the albedo, lit like MODE_LIT.
const MODE_CHECKER: u32 = 6u;
const MODE_TEXTURED: u32 = 7u;
const CHECKER_CELLS: f32 = 10.0;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world_pos: vec3<f32>,
    @location(1) world_normal: vec3<f32>,
    @location(2) color: vec3<f32>,
    @location(3) bary: vec3<f32>,
    @location(4) corner: vec2<f32>,
    // Distance along the camera's viewing axis (clip w of a perspective projection).
    @location(5) view_depth: f32,
};

@vertex
fn vs_triangles(v: VertexIn, @builtin(vertex_index) vertex_index: u32) -> VertexOut {
    var out: VertexOut;
    let world = u.world_from_model * vec4<f32>(v.position, 1.0);
    out.clip = u.clip_from_world * world;
    out.world_pos = world.xyz;
    out.world_normal = (u.normal_from_model * vec4<f32>(v.normal, 0.0)).xyz;
    out.color = v.color;
    let k = vertex_index % 3u;
    out.bary = vec3<f32>(f32(k == 0u), f32(k == 1u), f32(k == 2u));
    out.corner = vec2<f32>(0.0);
    out.view_depth = out.clip.w;
    return out;
}

// One screen-aligned quad (two triangles) per point, sized in pixels.
@vertex
fn vs_points(v: VertexIn, @builtin(vertex_index) vertex_index: u32) -> VertexOut {
    var corners = array<vec2<f32>, 6>(
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, -1.0), vec2<f32>(1.0, 1.0),
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, 1.0), vec2<f32>(-1.0, 1.0),
    );
    let c = corners[vertex_index % 6u];
    var out: VertexOut;
    let world = u.world_from_model * vec4<f32>(v.position, 1.0);
    var clip = u.clip_from_world * world;
    let pixel_to_ndc = 2.0 / max(u.viewport.xy, vec2<f32>(1.0));
    clip = vec4<f32>(clip.xy + c * u.viewport.z * pixel_to_ndc * clip.w, clip.zw);
    out.clip = clip;
    out.world_pos = world.xyz;
    out.world_normal = (u.normal_from_model * vec4<f32>(v.normal, 0.0)).xyz;
    out.color = v.color;
    out.bary = vec3<f32>(1.0);
    out.corner = c;
    out.view_depth = clip.w;
    return out;
}

// Turbo colour map (polynomial fit by Google, 2019), t in [0, 1].
fn turbo(t_in: f32) -> vec3<f32> {
    let t = clamp(t_in, 0.0, 1.0);
    let r = vec4<f32>(0.13572138, 4.61539260, -42.66032258, 132.13108234);
    let g = vec4<f32>(0.09140261, 2.19418839, 4.84296658, -14.18503333);
    let b = vec4<f32>(0.10667330, 12.64194608, -60.58204836, 110.36276771);
    let r2 = vec2<f32>(-152.94239396, 59.28637943);
    let g2 = vec2<f32>(4.27729857, 2.82956604);
    let b2 = vec2<f32>(-89.90310912, 27.34824973);
    let v4 = vec4<f32>(1.0, t, t * t, t * t * t);
    let v2 = v4.zw * v4.z;
    return vec3<f32>(dot(v4, r) + dot(v2, r2), dot(v4, g) + dot(v2, g2), dot(v4, b) + dot(v2, b2));
}

fn shade(mode: u32, base: vec3<f32>, n_in: vec3<f32>, world_pos: vec3<f32>) -> vec3<f32> {
    let view_dir = normalize(u.eye_world.xyz - world_pos);
    // Two-sided: a back face is lit as if it faced the viewer.
    var n = normalize(n_in);
    if (dot(n, view_dir) < 0.0) {
        n = -n;
    }
    if (mode == MODE_NORMALS) {
        return n * 0.5 + vec3<f32>(0.5);
    }
    if (mode == MODE_UNLIT) {
        return base;
    }
    if (mode == MODE_DIFFUSE) {
        return base * (0.3 + 0.7 * max(dot(n, view_dir), 0.0));
    }
    var albedo = base;
    if (mode == MODE_HEIGHT) {
        let range = max(u.params.w - u.params.z, 1e-12);
        // turbo() gives display (sRGB) values; lighting happens in linear space.
        albedo = pow(turbo((world_pos.z - u.params.z) / range), vec3<f32>(2.2));
    }
    // A head light slightly above the eye, plus a weak fill: shapes read well from any side.
    let key = normalize(view_dir + vec3<f32>(0.0, 0.35, 0.0));
    let diffuse = max(dot(n, key), 0.0);
    let half_vec = normalize(key + view_dir);
    let spec = pow(max(dot(n, half_vec), 0.0), 48.0) * 0.18;
    return albedo * (0.22 + 0.78 * diffuse) + vec3<f32>(spec);
}

@fragment
fn fs_triangles(in: VertexOut) -> @location(0) vec4<f32> {
    // Derivatives first, in uniform control flow, as WGSL requires.
    let dpx = dpdx(in.world_pos);
    let dpy = dpdy(in.world_pos);
    let bary_width = fwidth(in.bary);
    // Texture lookups need uniform control flow too (implicit derivatives); the image's row 0
    // is its top, UV v = 0 its bottom.
    let uv = in.color.xy;
    let texel = textureSample(surface_texture, surface_sampler, vec2<f32>(uv.x, 1.0 - uv.y)).rgb;
    let mode = u32(u.params.x + 0.5);
    var n = in.world_normal;
    if (mode == MODE_FLAT) {
        n = cross(dpx, dpy);
    }
    var base = in.color;
    if (mode == MODE_CHECKER) {
        let cell = floor(uv * CHECKER_CELLS);
        let odd = (i32(cell.x) + i32(cell.y)) % 2 != 0;
        // Linear-space values of the checkerboard image in pipeline/transfer.rs.
        base = select(vec3<f32>(0.80, 0.79, 0.73), vec3<f32>(0.019, 0.089, 0.51), odd);
    } else if (mode == MODE_TEXTURED) {
        base = texel;
    }
    var rgb = shade(mode, base * u.tint.rgb, n, in.world_pos);
    if (u.params.y > 0.5) {
        // Distance to the nearest edge in pixels, from the barycentric coordinates.
        let d = in.bary / max(bary_width, vec3<f32>(1e-6));
        let edge = min(min(d.x, d.y), d.z);
        let line = 1.0 - smoothstep(u.viewport.w - 0.5, u.viewport.w + 0.5, edge);
        rgb = mix(rgb, vec3<f32>(0.05, 0.05, 0.07), line * 0.85);
    }
    return vec4<f32>(rgb, u.tint.a);
}

@fragment
fn fs_points(in: VertexOut) -> @location(0) vec4<f32> {
    let r2 = dot(in.corner, in.corner);
    if (r2 > 1.0) {
        discard;
    }
    let mode = u32(u.params.x + 0.5);
    // Shade the disc as a small sphere facing the viewer when the point has no useful normal.
    var rgb = shade(select(mode, MODE_LIT, mode == MODE_FLAT), in.color * u.tint.rgb, in.world_normal, in.world_pos);
    rgb = rgb * (1.0 - 0.35 * r2);
    return vec4<f32>(rgb, u.tint.a);
}

// Depth maps: the viewing-axis distance of the nearest surface, 0 where nothing was hit
// (the target is cleared to 0).
@fragment
fn fs_depth(in: VertexOut) -> @location(0) vec4<f32> {
    return vec4<f32>(in.view_depth, 0.0, 0.0, 1.0);
}

// Where R32Float is not renderable (OpenGL): the depth as 32-bit fixed point over 0..32, one
// byte per RGBA8 channel (least significant in r), each an exact multiple of 1/255.
const DEPTH_PACK_RANGE: f32 = 32.0;

@fragment
fn fs_depth_packed(in: VertexOut) -> @location(0) vec4<f32> {
    let unit = clamp(in.view_depth / DEPTH_PACK_RANGE, 0.0, 1.0);
    // 24 significant bits are all f32 carries; the low byte stays 0.
    let v = u32(unit * 16777215.0) << 8u;
    return vec4<f32>(f32(v & 255u), f32((v >> 8u) & 255u), f32((v >> 16u) & 255u), f32(v >> 24u)) / 255.0;
}
