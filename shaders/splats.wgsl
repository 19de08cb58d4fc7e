// Gaussian splats for the viewport: one instanced quad per Gaussian, sized to its projected
// (EWA) footprint, composited back to front with premultiplied "over" blending. The CPU sorts
// the instances by depth each frame; no depth test.

struct SplatUniforms {
    view_from_world: mat4x4<f32>,
    clip_from_view: mat4x4<f32>,
    // x, y: focal lengths in pixels; z, w: target size in pixels.
    lens: vec4<f32>,
    // x: near plane distance; y: footprint radius in standard deviations; z: 2-D dilation (px²);
    // w: 1 when the target is sRGB (colours are converted to linear first).
    params: vec4<f32>,
};

@group(0) @binding(0) var<uniform> u: SplatUniforms;

struct SplatIn {
    @location(0) mean_opacity: vec4<f32>,
    @location(1) color: vec4<f32>,
    // World covariance, upper triangle: (xx, xy, xz) and (yy, yz, zz).
    @location(2) cov_a: vec4<f32>,
    @location(3) cov_b: vec4<f32>,
};

struct SplatOut {
    @builtin(position) clip: vec4<f32>,
    // Offset from the footprint's centre in pixels (x right, y up).
    @location(0) offset: vec2<f32>,
    @location(1) conic: vec3<f32>,
    @location(2) color: vec4<f32>,
};

fn to_linear(c: vec3<f32>) -> vec3<f32> {
    // The target is sRGB; the Gaussians' colours are display values like the images they fit.
    let x = clamp(c, vec3<f32>(0.0), vec3<f32>(1.0));
    return select(pow((x + 0.055) / 1.055, vec3<f32>(2.4)), x / 12.92, x <= vec3<f32>(0.04045));
}

@vertex
fn vs_splat(s: SplatIn, @builtin(vertex_index) vi: u32) -> SplatOut {
    var out: SplatOut;
    let t = (u.view_from_world * vec4<f32>(s.mean_opacity.xyz, 1.0)).xyz;
    let depth = -t.z;
    // Culled: a degenerate triangle outside the clip volume.
    out.clip = vec4<f32>(0.0, 0.0, 2.0, 1.0);
    if (depth < u.params.x) {
        return out;
    }
    let fx = u.lens.x;
    let fy = u.lens.y;
    // Jacobian of (fx x / d, fy y / d) with d = -z, in view space.
    let j0 = vec3<f32>(fx / depth, 0.0, fx * t.x / (depth * depth));
    let j1 = vec3<f32>(0.0, fy / depth, fy * t.y / (depth * depth));
    let w = mat3x3<f32>(u.view_from_world[0].xyz, u.view_from_world[1].xyz, u.view_from_world[2].xyz);
    let sigma = mat3x3<f32>(
        vec3<f32>(s.cov_a.x, s.cov_a.y, s.cov_a.z),
        vec3<f32>(s.cov_a.y, s.cov_b.x, s.cov_b.y),
        vec3<f32>(s.cov_a.z, s.cov_b.y, s.cov_b.z),
    );
    let view_sigma = w * sigma * transpose(w);
    let a = dot(j0, view_sigma * j0) + u.params.z;
    let b = dot(j0, view_sigma * j1);
    let c = dot(j1, view_sigma * j1) + u.params.z;
    let det = a * c - b * b;
    if (det <= 0.0) {
        return out;
    }
    let mid = 0.5 * (a + c);
    let lambda = mid + sqrt(max(0.1, mid * mid - det));
    let radius = ceil(u.params.y * sqrt(lambda));
    let corners = array<vec2<f32>, 6>(vec2(-1.0, -1.0), vec2(1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, 1.0));
    let offset = corners[vi] * radius;
    let centre = u.clip_from_view * vec4<f32>(t, 1.0);
    let ndc = centre.xy / centre.w + offset * 2.0 / u.lens.zw;
    out.clip = vec4<f32>(ndc, 0.5, 1.0);
    out.offset = offset;
    out.conic = vec3<f32>(c, -b, a) / det;
    out.color = vec4<f32>(select(clamp(s.color.rgb, vec3<f32>(0.0), vec3<f32>(1.0)), to_linear(s.color.rgb), u.params.w > 0.5), s.mean_opacity.w);
    return out;
}

@fragment
fn fs_splat(v: SplatOut) -> @location(0) vec4<f32> {
    let d = v.offset;
    let power = -0.5 * (v.conic.x * d.x * d.x + v.conic.z * d.y * d.y) - v.conic.y * d.x * d.y;
    if (power > 0.0) {
        discard;
    }
    let alpha = min(0.99, v.color.a * exp(power));
    if (alpha < 1.0 / 255.0) {
        discard;
    }
    return vec4<f32>(v.color.rgb * alpha, alpha);
}
