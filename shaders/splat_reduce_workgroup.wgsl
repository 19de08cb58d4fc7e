// Appended to splat_backward.wgsl: one entry's nine gradients summed over the workgroup as a
// tree in workgroup memory (256 -> 1 in eight halvings), for any device.

var<workgroup> partial: array<f32, 2304>;

fn store_entry_sums(li: u32, lane: Lane, out: u32, g: array<f32, 9>) {
    for (var j = 0u; j < GRADS; j = j + 1u) {
        partial[li * GRADS + j] = g[j];
    }
    workgroupBarrier();
    for (var stride = 128u; stride > 0u; stride = stride / 2u) {
        if li < stride {
            for (var j = 0u; j < GRADS; j = j + 1u) {
                partial[li * GRADS + j] = partial[li * GRADS + j] + partial[(li + stride) * GRADS + j];
            }
        }
        workgroupBarrier();
    }
    if li == 0u {
        for (var j = 0u; j < GRADS; j = j + 1u) {
            entry_grads[out + j] = partial[j];
        }
    }
    workgroupBarrier();
}

@compute @workgroup_size(16, 16)
fn backward(
    @builtin(workgroup_id) tile: vec3<u32>,
    @builtin(local_invocation_id) local: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    walk(tile, local, li, Lane(0u, 0u, 1u));
}
