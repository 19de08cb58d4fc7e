//! The flow's training sweeps on a wgpu device (issue #29): the forward RK4 sweep through the
//! ConcatSquash network and its backward (the vector-Jacobian products, the RK4 adjoint),
//! as compute shaders (`shaders/flow.wgsl`); the losses (Chamfer with k-d trees, ARAP) and
//! Adam stay on the CPU between the sweeps ([`super::fast::train`]). The CPU sweeps stay the
//! reference: the tests hold these to them on lavapipe.
//!
//! One training step is two submissions: the forward sweep, whose states at the output times
//! come back for the losses, and the backward sweep from the losses' gradients, whose
//! parameter gradient, start adjoint and end-time gradient come back for Adam. Each is one
//! compute pass of a few hundred small dispatches, every one reading its shapes and offsets
//! from a table of records made once per problem shape (a dynamic offset picks the record), so a
//! step uploads only the parameters and the losses' gradients. The backward recomputes each RK4
//! step's stage activations from the step's start state (the forward keeps only the starts):
//! memory stays four stages' activations however many steps there are.

use super::FlowError;
use super::fast::train::{SweepGradient, Sweeps};
use super::fast::{FastNet, LayerSlots};
use crate::render::{GpuContext, RenderError, gpu_scope, read_ranges, storage_entry as storage};
use std::sync::Arc;

/// Bytes of one dispatch record in the table (the dynamic-offset alignment every device
/// accepts).
const OP_BYTES: u64 = 256;
/// Invocations of the one-dimensional kernels' workgroups.
const GROUP: u32 = 256;
/// Output tile of the matrix-product kernel.
const TILE: u32 = 64;

// Flags and sources as `shaders/flow.wgsl` reads them.
const ACCUMULATE: u32 = 1;
const TANH_BACKWARD: u32 = 2;
const LAST_LAYER: u32 = 4;
const FROM_WORK: u32 = 0;
const FROM_PARAMS: u32 = 1;
const INTO_WORK: u32 = 0;
const INTO_GRADS: u32 = 1;

/// One dispatch's record, laid out as the shader's `Op` (uniform layout: the vectors at
/// 16-byte boundaries), padded to [`OP_BYTES`].
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Op {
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
    src: [u32; 4],
    coef: [f32; 4],
    coef4: f32,
    pad: [u32; 27],
}

const _: () = assert!(std::mem::size_of::<Op>() as u64 == OP_BYTES);

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kernel {
    Matmul = 0,
    Activate = 1,
    Combine = 2,
    GateBackward = 3,
}

/// The kernels' entry points, in the order of [`Kernel`]'s values.
const KERNELS: [&str; 4] = ["matmul", "activate", "combine", "gate_backward"];

/// One dispatch: its kernel, its record and its workgroup grid.
#[derive(Clone, Copy, Debug)]
struct Dispatch {
    kernel: Kernel,
    op: u32,
    groups: [u32; 2],
}

/// The sweeps' pipelines, made once per device.
pub struct GpuFlow {
    pipelines: Vec<wgpu::ComputePipeline>,
    layout: wgpu::BindGroupLayout,
}

impl GpuFlow {
    /// Whether `ctx`'s limits let the sweeps run: four storage buffers a stage, 256-invocation
    /// (16 x 16) workgroups and 8.3 KiB of workgroup memory (the product's two padded tiles).
    pub(crate) fn can_run_on(ctx: &GpuContext) -> Result<(), String> {
        let l = ctx.device.limits();
        if l.max_storage_buffers_per_shader_stage < 4
            || l.max_compute_invocations_per_workgroup < 256
            || l.max_compute_workgroup_size_x < 256
            || l.max_compute_workgroup_size_y < 16
            || l.max_compute_workgroup_storage_size < 8512
            || l.max_uniform_buffer_binding_size < OP_BYTES
        {
            return Err(format!(
                "{} was made without what the flow's compute passes need ({} storage buffers a stage, {} invocations a workgroup, {} bytes of workgroup memory)",
                ctx.adapter_summary(),
                l.max_storage_buffers_per_shader_stage,
                l.max_compute_invocations_per_workgroup,
                l.max_compute_workgroup_storage_size
            ));
        }
        Ok(())
    }

    pub fn new(ctx: &GpuContext) -> Result<GpuFlow, RenderError> {
        Self::can_run_on(ctx).map_err(RenderError::Gpu)?;
        gpu_scope(ctx, || {
            let device = &ctx.device;
            let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("flow.wgsl"),
                source: wgpu::ShaderSource::Wgsl(include_str!("../../../shaders/flow.wgsl").into()),
            });
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("flow sweeps"),
                entries: &[
                    storage(0, true),
                    storage(1, false),
                    storage(2, false),
                    storage(3, false),
                    wgpu::BindGroupLayoutEntry {
                        binding: 4,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: wgpu::BindingType::Buffer {
                            ty: wgpu::BufferBindingType::Uniform,
                            has_dynamic_offset: true,
                            min_binding_size: wgpu::BufferSize::new(OP_BYTES),
                        },
                        count: None,
                    },
                ],
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("flow sweeps"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let pipelines = KERNELS
                .iter()
                .map(|&entry| {
                    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(entry),
                        layout: Some(&pipeline_layout),
                        module: &shader,
                        entry_point: Some(entry),
                        compilation_options: Default::default(),
                        cache: None,
                    })
                })
                .collect();
            Ok(GpuFlow { pipelines, layout })
        })
    }
}

/// Where one RK4 stage's arrays live in the work buffer (offsets in floats).
#[derive(Clone, Debug)]
struct StageSlots {
    /// Each layer's input (the first layer's: the stage's input state).
    inputs: Vec<u32>,
    /// Each layer's product with its bias, kept for the backward.
    linear: Vec<u32>,
    /// f(x, t) before the multiplication by T.
    f: u32,
    /// The stage's derivative T f.
    k: u32,
}

/// What a plan was made for: the point count, the layer widths and the RK4 grid.
type PlanKey = (usize, Vec<(usize, usize)>, Vec<(f32, usize, f32)>);

/// The dispatch table and buffers of one problem shape.
struct Plan {
    key: PlanKey,
    n: usize,
    /// ys[i]: the state after i RK4 steps (ys[0] the start), flat n x 3 each.
    ys: u32,
    /// Per output time, which ys it is.
    state_index: Vec<u32>,
    /// The losses' gradients at the output times, flat n x 3 each.
    state_grads: u32,
    adjoint: u32,
    forward: Vec<Dispatch>,
    backward: Vec<Dispatch>,
    time_slots: usize,
    params: wgpu::Buffer,
    grads: wgpu::Buffer,
    work: wgpu::Buffer,
    time_grad: wgpu::Buffer,
    group: wgpu::BindGroup,
    params_len: usize,
}

/// Builds the op table: the records and the dispatch lists.
struct Table<'a> {
    ops: Vec<Op>,
    n: u32,
    log_end_time: u32,
    layers: &'a [LayerSlots],
    max_groups: u32,
}

fn blank() -> Op {
    bytemuck::Zeroable::zeroed()
}

impl Table<'_> {
    fn push(&mut self, kernel: Kernel, op: Op, groups: [u32; 2], list: &mut Vec<Dispatch>) {
        list.push(Dispatch { kernel, op: self.ops.len() as u32, groups });
        self.ops.push(Op { log_end_time: self.log_end_time, ..op });
    }

    /// A one-dimensional grid over `items`, folded into two dimensions past the device's limit.
    fn linear_groups(&self, items: u32) -> [u32; 2] {
        let groups = items.div_ceil(GROUP).max(1);
        let x = groups.min(self.max_groups);
        [x, groups.div_ceil(x)]
    }

    /// C (rows x cols) (+)= A (rows x inner) B (inner x cols), each read through (offset, row
    /// stride, column stride).
    #[allow(clippy::too_many_arguments)]
    fn matmul(
        &mut self,
        list: &mut Vec<Dispatch>,
        (rows, cols, inner): (u32, u32, u32),
        (a_src, a_off, a_rs, a_cs): (u32, u32, u32, u32),
        (b_src, b_off, b_rs, b_cs): (u32, u32, u32, u32),
        (c_dst, c_off, c_rs): (u32, u32, u32),
        flags: u32,
        aux_off: u32,
    ) {
        let op = Op {
            rows,
            cols,
            inner,
            flags,
            a_src,
            a_off,
            a_rs,
            a_cs,
            b_src,
            b_off,
            b_rs,
            b_cs,
            c_dst,
            c_off,
            c_rs,
            aux_off,
            ..blank()
        };
        self.push(Kernel::Matmul, op, [cols.div_ceil(TILE), rows.div_ceil(TILE)], list);
    }

    /// out = sum of coefficient x array, over n x 3 values.
    fn combine(&mut self, list: &mut Vec<Dispatch>, out: u32, terms: &[(u32, f32)]) {
        let mut op = Op { c_off: out, count: self.n * 3, sources: terms.len() as u32, ..blank() };
        for (q, &(at, c)) in terms.iter().enumerate() {
            if q < 4 {
                op.src[q] = at;
                op.coef[q] = c;
            } else {
                op.src4 = at;
                op.coef4 = c;
            }
        }
        let groups = self.linear_groups(self.n * 3);
        self.push(Kernel::Combine, op, groups, list);
    }

    fn layer_op(l: &LayerSlots, s: f32) -> Op {
        Op {
            w_off: l.w as u32,
            bias_off: l.b as u32,
            gate_w: l.gate_w as u32,
            gate_b: l.gate_b as u32,
            hyper_w: l.hyper_w as u32,
            s,
            ..blank()
        }
    }

    /// One evaluation F(x, s) = T f(x, sT) of the stage's input, keeping its activations.
    fn evaluate(&mut self, list: &mut Vec<Dispatch>, st: &StageSlots, s: f32) {
        let n = self.n;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let (ins, outs) = (l.inputs as u32, l.outputs as u32);
            self.matmul(
                list,
                (n, outs, ins),
                (FROM_WORK, st.inputs[i], ins, 1),
                (FROM_PARAMS, l.w as u32, outs, 1),
                (INTO_WORK, st.linear[i], outs),
                0,
                0,
            );
            let (aux, flags) = if i == last { (st.f, LAST_LAYER) } else { (st.inputs[i + 1], 0) };
            let op = Op {
                rows: n,
                cols: outs,
                c_off: st.linear[i],
                aux_off: aux,
                aux2_off: st.k,
                flags,
                ..Self::layer_op(l, s)
            };
            let groups = self.linear_groups(n * outs);
            self.push(Kernel::Activate, op, groups, list);
        }
    }

    /// One RK4 step from ys `y_in` (into `y_out`, or only the stages' activations when None).
    fn rk4_step(
        &mut self,
        list: &mut Vec<Dispatch>,
        stages: &[StageSlots; 4],
        y_in: u32,
        y_out: Option<u32>,
        s: f32,
        h: f32,
    ) {
        let offsets = [0.0, 0.5 * h, 0.5 * h, h];
        for q in 0..4 {
            if q == 0 {
                self.combine(list, stages[0].inputs[0], &[(y_in, 1.0)]);
            } else {
                self.combine(list, stages[q].inputs[0], &[(y_in, 1.0), (stages[q - 1].k, offsets[q])]);
            }
            self.evaluate(list, &stages[q], s + offsets[q]);
        }
        if let Some(out) = y_out {
            let k: Vec<u32> = stages.iter().map(|st| st.k).collect();
            self.combine(list, out, &[(y_in, 1.0), (k[0], h / 6.0), (k[1], h / 3.0), (k[2], h / 3.0), (k[3], h / 6.0)]);
        }
    }

    /// The vector-Jacobian product of one evaluation: dL/dF at `g_out` gives dL/dx at `gx`
    /// (written), the parameters' gradients (added) and dL/dT's parts into the time slots
    /// from `slot` on.
    #[allow(clippy::too_many_arguments)]
    fn evaluate_backward(
        &mut self,
        list: &mut Vec<Dispatch>,
        st: &StageSlots,
        s: f32,
        g_out: u32,
        gx: u32,
        scratch: [u32; 2],
        slot: u32,
    ) {
        let n = self.n;
        let last = self.layers.len() - 1;
        let (mut cur, mut other) = (scratch[0], scratch[1]);
        let mut column = 0u32;
        let columns: Vec<u32> = self
            .layers
            .iter()
            .map(|l| {
                let at = column;
                column += l.outputs as u32;
                at
            })
            .collect();
        for i in (0..=last).rev() {
            let l = self.layers[i];
            let (ins, outs) = (l.inputs as u32, l.outputs as u32);
            let op = Op {
                rows: n,
                cols: outs,
                a_off: cur,
                aux_off: st.linear[i],
                b_off: g_out,
                aux2_off: st.f,
                slot: slot + columns[i],
                flags: if i == last { LAST_LAYER } else { 0 },
                ..Self::layer_op(&l, s)
            };
            self.push(Kernel::GateBackward, op, [outs.div_ceil(16), 1], list);
            // dW += inputᵀ d linear.
            self.matmul(
                list,
                (ins, outs, n),
                (FROM_WORK, st.inputs[i], 1, ins),
                (FROM_WORK, cur, outs, 1),
                (INTO_GRADS, l.w as u32, outs),
                ACCUMULATE,
                0,
            );
            // d input = d linear Wᵀ, through the tanh that made the input (none for the first).
            let (into, flags) = if i > 0 { (other, TANH_BACKWARD) } else { (gx, 0) };
            self.matmul(
                list,
                (n, ins, outs),
                (FROM_WORK, cur, outs, 1),
                (FROM_PARAMS, l.w as u32, 1, outs),
                (INTO_WORK, into, ins),
                flags,
                st.inputs[i],
            );
            std::mem::swap(&mut cur, &mut other);
        }
    }
}

/// The device's sweeps for one trainer: the pipelines and the plan of the last problem shape.
pub(crate) struct GpuSweeps {
    device: Arc<(GpuContext, GpuFlow)>,
    plan: Option<Plan>,
}

fn device_error(e: RenderError) -> String {
    e.to_string()
}

impl GpuSweeps {
    pub(crate) fn new(device: Arc<(GpuContext, GpuFlow)>) -> GpuSweeps {
        GpuSweeps { device, plan: None }
    }

    fn plan_for(&mut self, net: &FastNet, n: usize, grid: &[(f32, usize, f32)]) -> Result<&Plan, RenderError> {
        let widths: Vec<(usize, usize)> = net.layout.layers.iter().map(|l| (l.inputs, l.outputs)).collect();
        let key: PlanKey = (n, widths, grid.to_vec());
        if self.plan.as_ref().is_none_or(|p| p.key != key || p.params_len != net.params.len()) {
            self.plan = None;
            self.plan = Some(make_plan(&self.device.0, &self.device.1, net, key)?);
        }
        self.plan.as_ref().ok_or_else(|| RenderError::Gpu("no plan".into()))
    }
}

/// Lay out the work buffer and the dispatch table for `key`'s shape.
fn make_plan(ctx: &GpuContext, flow: &GpuFlow, net: &FastNet, key: PlanKey) -> Result<Plan, RenderError> {
    let (n, _, grid) = &key;
    let n = *n;
    let layers = &net.layout.layers;
    if layers.is_empty() || n == 0 {
        return Err(RenderError::Gpu("a flow with no layers or no points".into()));
    }
    let n3 = n as u64 * 3;
    let widest = layers.iter().map(|l| l.inputs.max(l.outputs)).max().unwrap_or(3) as u64;
    let total_steps: usize = grid.iter().map(|g| g.1).sum();
    let mut at = 0u64;
    let mut take = |floats: u64| {
        let here = at;
        at += floats;
        here
    };
    let ys = take((total_steps as u64 + 1) * n3) as u32;
    let mut stage = || StageSlots {
        inputs: layers.iter().map(|l| take(n as u64 * l.inputs as u64) as u32).collect(),
        linear: layers.iter().map(|l| take(n as u64 * l.outputs as u64) as u32).collect(),
        f: take(n3) as u32,
        k: take(n3) as u32,
    };
    let stages: [StageSlots; 4] = [stage(), stage(), stage(), stage()];
    let scratch = [take(n as u64 * widest) as u32, take(n as u64 * widest) as u32];
    let adjoint = take(n3) as u32;
    let dy = take(n3) as u32;
    let dk = take(n3) as u32;
    let dx = [take(n3) as u32, take(n3) as u32];
    let state_grads = take(grid.len() as u64 * n3) as u32;
    let work_bytes = at * 4;
    let limits = ctx.device.limits();
    let most = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
    if work_bytes > most || at > u32::MAX as u64 {
        return Err(RenderError::TooLarge {
            what: format!("the flow's sweeps over {n} points ({total_steps} RK4 steps)"),
            needed: work_bytes,
            limit: most,
        });
    }
    let mut table = Table {
        ops: Vec::new(),
        n: n as u32,
        log_end_time: net.layout.log_end_time as u32,
        layers,
        max_groups: limits.max_compute_workgroups_per_dimension.max(1),
    };
    // The forward sweep.
    let ys_at = |i: usize| (ys as u64 + i as u64 * n3) as u32;
    let mut forward = Vec::new();
    let mut state_index = Vec::with_capacity(grid.len());
    let mut step_at = Vec::with_capacity(grid.len());
    let mut si = 0usize;
    for &(s0, steps, h) in grid {
        step_at.push(si);
        for k in 0..steps {
            table.rk4_step(&mut forward, &stages, ys_at(si), Some(ys_at(si + 1)), s0 + k as f32 * h, h);
            si += 1;
        }
        state_index.push(si as u32);
    }
    // The backward sweep: per output time, latest first, its gradient joins the adjoint, then
    // the segment's steps backwards (each recomputed from its start, then its stages' VJPs).
    let sum_outs: usize = layers.iter().map(|l| l.outputs).sum();
    let weights = |h: f32| [h / 6.0, h / 3.0, h / 3.0, h / 6.0];
    let mut backward = Vec::new();
    let mut slot = 0usize;
    for (k, &(s0, steps, h)) in grid.iter().enumerate().rev() {
        let grad_k = state_grads + (k as u64 * n3) as u32;
        if k == grid.len() - 1 {
            table.combine(&mut backward, adjoint, &[(grad_k, 1.0)]);
        } else {
            table.combine(&mut backward, adjoint, &[(adjoint, 1.0), (grad_k, 1.0)]);
        }
        for step in (0..steps).rev() {
            let s = s0 + step as f32 * h;
            let y_in = ys_at(step_at[k] + step);
            table.rk4_step(&mut backward, &stages, y_in, None, s, h);
            let offsets = [0.0, 0.5 * h, 0.5 * h, h];
            let into_next = [0.5 * h, 0.5 * h, h];
            table.combine(&mut backward, dy, &[(adjoint, 1.0)]);
            for q in (0..4).rev() {
                let w = weights(h)[q];
                if q == 3 {
                    table.combine(&mut backward, dk, &[(adjoint, w)]);
                } else {
                    table.combine(&mut backward, dk, &[(adjoint, w), (dx[(q + 1) % 2], into_next[q])]);
                }
                table.evaluate_backward(&mut backward, &stages[q], s + offsets[q], dk, dx[q % 2], scratch, slot as u32);
                slot += sum_outs;
                table.combine(&mut backward, dy, &[(dy, 1.0), (dx[q % 2], 1.0)]);
            }
            table.combine(&mut backward, adjoint, &[(dy, 1.0)]);
        }
    }
    let device = &ctx.device;
    let buffer = |label: &str, bytes: u64, usage: wgpu::BufferUsages| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4),
            usage,
            mapped_at_creation: false,
        })
    };
    let rw = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
    let params = buffer("flow parameters", net.params.len() as u64 * 4, rw);
    let grads = buffer("flow gradients", net.params.len() as u64 * 4, rw);
    let work = buffer("flow work", work_bytes, rw);
    let time_grad = buffer("flow end-time gradient parts", slot as u64 * 4, rw);
    let ops = buffer(
        "flow op table",
        table.ops.len() as u64 * OP_BYTES,
        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    );
    ctx.queue.write_buffer(&ops, 0, bytemuck::cast_slice(&table.ops));
    let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("flow sweeps"),
        layout: &flow.layout,
        entries: &[
            whole(&params, 0),
            whole(&grads, 1),
            whole(&work, 2),
            whole(&time_grad, 3),
            wgpu::BindGroupEntry {
                binding: 4,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &ops,
                    offset: 0,
                    size: wgpu::BufferSize::new(OP_BYTES),
                }),
            },
        ],
    });
    Ok(Plan {
        key,
        n,
        ys,
        state_index,
        state_grads,
        adjoint,
        forward,
        backward,
        time_slots: slot,
        params,
        grads,
        work,
        time_grad,
        group,
        params_len: net.params.len(),
    })
}

fn whole(buffer: &wgpu::Buffer, binding: u32) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource: buffer.as_entire_binding() }
}

/// Encode a dispatch list as one compute pass.
fn encode(flow: &GpuFlow, plan: &Plan, list: &[Dispatch], encoder: &mut wgpu::CommandEncoder) {
    let mut pass =
        encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("flow sweep"), timestamp_writes: None });
    let mut bound: Option<Kernel> = None;
    for d in list {
        if bound != Some(d.kernel) {
            pass.set_pipeline(&flow.pipelines[d.kernel as usize]);
            bound = Some(d.kernel);
        }
        pass.set_bind_group(0, &plan.group, &[(d.op as u64 * OP_BYTES) as u32]);
        pass.dispatch_workgroups(d.groups[0], d.groups[1], 1);
    }
}

impl Sweeps for GpuSweeps {
    fn forward(&mut self, net: &FastNet, x0: &[f32], grid: &[(f32, usize, f32)]) -> Result<Vec<Vec<f32>>, String> {
        let device = self.device.clone();
        let ctx = &device.0;
        gpu_scope(ctx, || {
            let n = x0.len() / 3;
            let plan = self.plan_for(net, n, grid)?;
            ctx.queue.write_buffer(&plan.params, 0, bytemuck::cast_slice(&net.params));
            ctx.queue.write_buffer(&plan.work, plan.ys as u64 * 4, bytemuck::cast_slice(x0));
            let mut encoder =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("flow forward") });
            encode(&device.1, plan, &plan.forward, &mut encoder);
            ctx.queue.submit([encoder.finish()]);
            let n3 = plan.n as u64 * 3;
            let ranges: Vec<(&wgpu::Buffer, u64, u64)> =
                plan.state_index.iter().map(|&i| (&plan.work, (plan.ys as u64 + i as u64 * n3) * 4, n3 * 4)).collect();
            Ok(read_ranges(ctx, &ranges)?.iter().map(|b| bytemuck::pod_collect_to_vec(b)).collect())
        })
        .map_err(device_error)
    }

    fn backward(
        &mut self,
        net: &FastNet,
        grid: &[(f32, usize, f32)],
        state_grads: &[Vec<f32>],
    ) -> Result<SweepGradient, String> {
        let device = self.device.clone();
        let ctx = &device.0;
        gpu_scope(ctx, || {
            let n = state_grads.first().map_or(0, |g| g.len() / 3);
            let plan = self.plan_for(net, n, grid)?;
            if state_grads.len() != plan.state_index.len() || state_grads.iter().any(|g| g.len() != n * 3) {
                return Err(RenderError::Gpu("the state gradients do not match the forward sweep".into()));
            }
            let flat: Vec<f32> = state_grads.iter().flatten().copied().collect();
            ctx.queue.write_buffer(&plan.work, plan.state_grads as u64 * 4, bytemuck::cast_slice(&flat));
            let mut encoder =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("flow backward") });
            encoder.clear_buffer(&plan.grads, 0, None);
            encode(&device.1, plan, &plan.backward, &mut encoder);
            ctx.queue.submit([encoder.finish()]);
            let read = read_ranges(
                ctx,
                &[
                    (&plan.grads, 0, plan.params_len as u64 * 4),
                    (&plan.work, plan.adjoint as u64 * 4, n as u64 * 12),
                    (&plan.time_grad, 0, plan.time_slots as u64 * 4),
                ],
            )?;
            let parts: Vec<f32> = bytemuck::pod_collect_to_vec(&read[2]);
            Ok(SweepGradient {
                params: bytemuck::pod_collect_to_vec(&read[0]),
                start: bytemuck::pod_collect_to_vec(&read[1]),
                end_time: parts.iter().map(|&v| v as f64).sum::<f64>() as f32,
            })
        })
        .map_err(device_error)
    }
}

/// Where the flow trains: the CPU sweeps (the reference) or the compute shaders on a device.
pub type FlowDevice = crate::pipeline::device::Compute<GpuFlow>;

impl FlowDevice {
    /// The sweeps' pipelines built on `ctx`.
    pub fn gpu(ctx: &GpuContext) -> Result<FlowDevice, FlowError> {
        let flow = GpuFlow::new(ctx).map_err(|e| FlowError::Device(e.to_string()))?;
        Ok(FlowDevice::on(ctx, flow))
    }

    /// The sweeps a trainer runs on this device.
    pub(crate) fn sweeps(&self) -> Box<dyn Sweeps> {
        match self {
            FlowDevice::Cpu => Box::new(super::fast::Workspace::default()),
            FlowDevice::Gpu { device, .. } => Box::new(GpuSweeps::new(device.clone())),
        }
    }

    /// Where `choice` trains a flow with `settings`: `auto` keeps to the CPU when the settings
    /// need a trainer the device does not run (Dormand-Prince, the burn trainer; an explicit
    /// `gpu` is then refused by the training, saying so).
    pub fn choice_for(
        choice: crate::pipeline::device::DeviceChoice,
        settings: &super::FlowSettings,
    ) -> crate::pipeline::device::DeviceChoice {
        use crate::pipeline::device::DeviceChoice;
        let on_device = settings.trainer == super::Trainer::Fast && super::fast::supports(&settings.solver).is_some();
        match choice {
            DeviceChoice::Auto if !on_device => DeviceChoice::Cpu,
            other => other,
        }
    }

    /// The device `choice` names (`gpu` is asked for a device only when the choice needs one):
    /// `auto` takes a real adapter whose pipelines build and the CPU otherwise (a software
    /// adapter such as lavapipe, none, one made without room for compute), said in the log, and
    /// should that device fail part-way, the training runs again on the CPU.
    pub fn resolve(
        choice: crate::pipeline::device::DeviceChoice,
        gpu: impl FnOnce() -> Result<GpuContext, RenderError>,
    ) -> Result<FlowDevice, FlowError> {
        use crate::pipeline::device::DeviceChoice;
        match choice {
            DeviceChoice::Cpu => Ok(FlowDevice::Cpu),
            DeviceChoice::Gpu => FlowDevice::gpu(&gpu().map_err(|e| FlowError::Device(e.to_string()))?),
            DeviceChoice::Auto => {
                Ok(FlowDevice::auto("flow", gpu(), crate::pipeline::device::is_real_gpu, FlowDevice::gpu))
            }
        }
    }
}
