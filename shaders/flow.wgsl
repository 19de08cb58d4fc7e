// The flow's training sweeps on the device (issue #29): the ConcatSquash MLP's evaluation, its
// vector-Jacobian product and the RK4 combinations, as src/pipeline/flow/fast/mod.rs computes
// them on the CPU (which stays the reference). Every dispatch reads its shapes and offsets from
// one `Op` record (a dynamic offset into the op table); all the sweep's arrays live in `work`,
// at offsets the host lays out, so one bind group serves every dispatch.
//
// Layout conventions (as the CPU's): row-major, one row per point; a layer's weight matrix is
// inputs x outputs; the time the layers see is t = s T, T = exp(log end time).

struct Op {
    // Matrix products: C (rows x cols) = A (rows x inner) . B (inner x cols).
    rows: u32,
    cols: u32,
    inner: u32,
    flags: u32,
    a_off: u32,
    a_rs: u32,
    a_cs: u32,
    a_src: u32,
    b_off: u32,
    b_rs: u32,
    b_cs: u32,
    b_src: u32,
    c_off: u32,
    c_rs: u32,
    c_dst: u32,
    count: u32,
    // A layer's parameters (offsets into `params`) and its extra arrays (offsets into `work`).
    w_off: u32,
    bias_off: u32,
    gate_w: u32,
    gate_b: u32,
    hyper_w: u32,
    aux_off: u32,
    aux2_off: u32,
    slot: u32,
    s: f32,
    log_end_time: u32,
    sources: u32,
    src4: u32,
    src: vec4<u32>,
    coef: vec4<f32>,
    coef4: f32,
}

// flags
const ACCUMULATE: u32 = 1u;      // matmul: C += A B
const TANH_BACKWARD: u32 = 2u;   // matmul: C *= 1 - aux^2 (aux: the tanh's output, C's shape)
const LAST_LAYER: u32 = 4u;      // activate / gate_backward: the 3-wide output layer

// a_src / b_src: 0 work, 1 params. c_dst: 0 work, 1 grads.

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read_write> grads: array<f32>;
@group(0) @binding(2) var<storage, read_write> work: array<f32>;
@group(0) @binding(3) var<storage, read_write> time_grad: array<f32>;
@group(0) @binding(4) var<uniform> op: Op;

fn read_a(i: u32) -> f32 {
    if op.a_src == 1u {
        return params[i];
    }
    return work[i];
}

fn read_b(i: u32) -> f32 {
    if op.b_src == 1u {
        return params[i];
    }
    return work[i];
}

// tanh as the CPU path computes it (1 - 2 / (e^{2x} + 1)), exact at the limits on every backend
// (some backends' tanh builtin overflows for large arguments).
fn tanh_stable(x: f32) -> f32 {
    return 1.0 - 2.0 / (exp(clamp(2.0 * x, -87.0, 88.0)) + 1.0);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(clamp(-x, -87.0, 88.0)));
}

fn end_time() -> f32 {
    return exp(params[op.log_end_time]);
}

// 64 x 64 output tiles, 16 x 16 invocations of 4 x 4 outputs each, the inner dimension in steps
// of 16 through workgroup memory.
const TILE: u32 = 64u;
const KSTEP: u32 = 16u;
// Rows padded by one (17 and 65 floats) so that neither the loads below, whichever way they walk
// a tile, nor the products' reads fall on one memory bank.
const A_STRIDE: u32 = 17u;
const B_STRIDE: u32 = 65u;
var<workgroup> tile_a: array<f32, 1088>; // 64 rows x 16 (+1)
var<workgroup> tile_b: array<f32, 1040>; // 16 x 64 columns (+1)

@compute @workgroup_size(16, 16)
fn matmul(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = wg.y * TILE;
    let col0 = wg.x * TILE;
    let flat = lid.y * 16u + lid.x;
    var acc: array<f32, 16>;
    for (var q = 0u; q < 16u; q++) {
        acc[q] = 0.0;
    }
    for (var k0 = 0u; k0 < op.inner; k0 += KSTEP) {
        // Each invocation loads four elements of each tile (zero outside the matrices),
        // neighbouring invocations along whichever index is contiguous in memory (the
        // transposed operands of the backward's products walk the other way), so a
        // subgroup's loads coalesce.
        for (var q = 0u; q < 4u; q++) {
            let e = flat + q * 256u;
            var ar = e / KSTEP;
            var ak = e % KSTEP;
            if op.a_cs != 1u {
                ar = e % TILE;
                ak = e / TILE;
            }
            var va = 0.0;
            if row0 + ar < op.rows && k0 + ak < op.inner {
                va = read_a(op.a_off + (row0 + ar) * op.a_rs + (k0 + ak) * op.a_cs);
            }
            tile_a[ar * A_STRIDE + ak] = va;
            var bk = e / TILE;
            var bc = e % TILE;
            if op.b_cs != 1u {
                bk = e % KSTEP;
                bc = e / KSTEP;
            }
            var vb = 0.0;
            if k0 + bk < op.inner && col0 + bc < op.cols {
                vb = read_b(op.b_off + (k0 + bk) * op.b_rs + (col0 + bc) * op.b_cs);
            }
            tile_b[bk * B_STRIDE + bc] = vb;
        }
        workgroupBarrier();
        for (var k = 0u; k < KSTEP; k++) {
            var bv: array<f32, 4>;
            for (var c = 0u; c < 4u; c++) {
                bv[c] = tile_b[k * B_STRIDE + lid.x + c * 16u];
            }
            for (var r = 0u; r < 4u; r++) {
                let av = tile_a[(lid.y + r * 16u) * A_STRIDE + k];
                for (var c = 0u; c < 4u; c++) {
                    acc[r * 4u + c] = fma(av, bv[c], acc[r * 4u + c]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var r = 0u; r < 4u; r++) {
        let row = row0 + lid.y + r * 16u;
        if row >= op.rows {
            continue;
        }
        for (var c = 0u; c < 4u; c++) {
            let col = col0 + lid.x + c * 16u;
            if col >= op.cols {
                continue;
            }
            let at = op.c_off + row * op.c_rs + col;
            var v = acc[r * 4u + c];
            if (op.flags & TANH_BACKWARD) != 0u {
                let h = work[op.aux_off + row * op.c_rs + col];
                v *= 1.0 - h * h;
            }
            if op.c_dst == 1u {
                if (op.flags & ACCUMULATE) != 0u {
                    v += grads[at];
                }
                grads[at] = v;
            } else {
                if (op.flags & ACCUMULATE) != 0u {
                    v += work[at];
                }
                work[at] = v;
            }
        }
    }
}

// One layer's elementwise part: the kept product gets its bias (z = x W + b), and the layer's
// output is tanh(z gate(t) + hyper t) (hidden layers, into the next layer's input at aux_off) or
// f = z gate + hyper t (the last: f at aux_off, T f at aux2_off, the stage's derivative).
@compute @workgroup_size(256)
fn activate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= op.rows * op.cols {
        return;
    }
    let j = i % op.cols;
    let big_t = end_time();
    let t = op.s * big_t;
    let z = work[op.c_off + i] + params[op.bias_off + j];
    work[op.c_off + i] = z;
    let gate = sigmoid(params[op.gate_w + j] * t + params[op.gate_b + j]);
    let v = z * gate + params[op.hyper_w + j] * t;
    if (op.flags & LAST_LAYER) != 0u {
        work[op.aux_off + i] = v;
        work[op.aux2_off + i] = big_t * v;
    } else {
        work[op.aux_off + i] = tanh_stable(v);
    }
}

// out = sum of up to five scaled arrays (stage inputs, the RK4 update, the adjoint's sums).
@compute @workgroup_size(256)
fn combine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= op.count {
        return;
    }
    var v = 0.0;
    for (var q = 0u; q < min(op.sources, 4u); q++) {
        v += op.coef[q] * work[op.src[q] + i];
    }
    if op.sources > 4u {
        v += op.coef4 * work[op.src4 + i];
    }
    work[op.c_off + i] = v;
}

var<workgroup> sum_gate: array<f32, 256>;
var<workgroup> sum_hyper: array<f32, 256>;
var<workgroup> sum_f: array<f32, 256>;

// The gate's backward for 16 columns of a layer (one workgroup of 16 x 16: x the column, y a
// lane of rows, so neighbouring invocations read neighbouring columns of a row): with u the
// upstream gradient of the layer's output (the last layer: T dL/dF, read from b_off), the gate's
// and the time term's gradients summed over the points, the bias's (gate x the hyper's), d z =
// u gate written back in place at a_off, and each column's share of dL/dT into its
// time-gradient slot (s (d pre-gate w_gate + d hyper w_hyper), plus dL/dF . f for the last layer).
@compute @workgroup_size(16, 16)
fn gate_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let j = wg.x * 16u + lid.x;
    let outs = op.cols;
    let big_t = end_time();
    let t = op.s * big_t;
    let last = (op.flags & LAST_LAYER) != 0u;
    var dg = 0.0;
    var dh = 0.0;
    var df = 0.0;
    var gate = 0.0;
    if j < outs {
        gate = sigmoid(params[op.gate_w + j] * t + params[op.gate_b + j]);
        for (var r = lid.y; r < op.rows; r += 16u) {
            let idx = r * outs + j;
            var u: f32;
            if last {
                let g = work[op.b_off + idx];
                df += g * work[op.aux2_off + idx];
                u = g * big_t;
            } else {
                u = work[op.a_off + idx];
            }
            dg += u * work[op.aux_off + idx];
            dh += u;
            work[op.a_off + idx] = u * gate;
        }
    }
    let at = lid.y * 16u + lid.x;
    sum_gate[at] = dg;
    sum_hyper[at] = dh;
    sum_f[at] = df;
    workgroupBarrier();
    for (var half = 8u; half > 0u; half >>= 1u) {
        if lid.y < half {
            sum_gate[at] += sum_gate[at + half * 16u];
            sum_hyper[at] += sum_hyper[at + half * 16u];
            sum_f[at] += sum_f[at + half * 16u];
        }
        workgroupBarrier();
    }
    if lid.y == 0u && j < outs {
        let gw = params[op.gate_w + j];
        let hw = params[op.hyper_w + j];
        let d_gate = sum_gate[lid.x];
        let d_hyper = sum_hyper[lid.x];
        let d_pre = d_gate * gate * (1.0 - gate);
        grads[op.gate_w + j] += d_pre * t;
        grads[op.gate_b + j] += d_pre;
        grads[op.hyper_w + j] += d_hyper * t;
        grads[op.bias_off + j] += gate * d_hyper;
        time_grad[op.slot + j] = op.s * (d_pre * gw + d_hyper * hw) + sum_f[lid.x];
    }
}
