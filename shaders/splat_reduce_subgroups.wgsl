// Appended to splat_backward.wgsl, on devices with wgpu's SUBGROUP feature: one entry's nine
// gradients summed by each subgroup in hardware, the subgroups' sums then added by nine
// invocations, in subgroup order so the result does not depend on scheduling.

// A subgroup has at least 4 invocations: at most 64 subgroups of nine sums.
var<workgroup> partial: array<f32, 576>;

fn store_entry_sums(li: u32, lane: Lane, out: u32, g: array<f32, 9>) {
    let s0 = subgroupAdd(vec4<f32>(g[0], g[1], g[2], g[3]));
    let s1 = subgroupAdd(vec4<f32>(g[4], g[5], g[6], g[7]));
    let s2 = subgroupAdd(g[8]);
    if lane.index == 0u {
        let base = lane.subgroup * GRADS;
        partial[base + 0u] = s0.x;
        partial[base + 1u] = s0.y;
        partial[base + 2u] = s0.z;
        partial[base + 3u] = s0.w;
        partial[base + 4u] = s1.x;
        partial[base + 5u] = s1.y;
        partial[base + 6u] = s1.z;
        partial[base + 7u] = s1.w;
        partial[base + 8u] = s2;
    }
    workgroupBarrier();
    if li < GRADS {
        var sum = 0.0;
        for (var s = 0u; s < lane.subgroups; s = s + 1u) {
            sum = sum + partial[s * GRADS + li];
        }
        entry_grads[out + li] = sum;
    }
    workgroupBarrier();
}

// One-dimensional (Naga takes subgroup ids only there): invocation li is the tile's pixel
// (li mod 16, li / 16), as in the 16 x 16 layout of the other entry point.
@compute @workgroup_size(256)
fn backward(
    @builtin(workgroup_id) tile: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(subgroup_id) subgroup: u32,
    @builtin(subgroup_invocation_id) index: u32,
    @builtin(num_subgroups) subgroups: u32,
) {
    walk(tile, vec3<u32>(li % 16u, li / 16u, 0u), li, Lane(subgroup, index, subgroups));
}
