// A stable least-significant-digit radix sort of (hi, lo) u32 key pairs with a u32 value, and the
// exclusive prefix sum it (and the splat binning) needs: the sort of `pipeline/splats/gpu_bin.rs`,
// which orders every (tile, Gaussian) pair by tile, then depth, then Gaussian as the CPU
// rasteriser's one integer key sort does.
//
// One pass sorts by one 8-bit digit of one key word: `histogram` counts each block's digits,
// `scan` turns the counts (digit-major, then block) into each block's first output slot per
// digit, and `scatter` writes every element to its slot plus its rank among the block's earlier
// elements of the same digit. That rank keeps equal digits in input order, so the passes
// compose into a sort by the whole key, ties in input order.

struct SortParams {
    // Elements to sort.
    n: u32,
    // Blocks of 256 elements: ceil(n / 256).
    blocks: u32,
    // The digit is (word >> shift) & 255 of `lo` (word 0) or `hi` (word 1).
    shift: u32,
    word: u32,
}

struct ScanParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<storage, read> src_hi: array<u32>;
@group(0) @binding(1) var<storage, read> src_lo: array<u32>;
@group(0) @binding(2) var<storage, read> src_val: array<u32>;
// 256 counts per block, digit-major: hist[digit * blocks + block]; then their exclusive sums.
@group(0) @binding(3) var<storage, read_write> hist: array<u32>;
@group(0) @binding(4) var<storage, read_write> dst_hi: array<u32>;
@group(0) @binding(5) var<storage, read_write> dst_lo: array<u32>;
@group(0) @binding(6) var<storage, read_write> dst_val: array<u32>;
@group(0) @binding(7) var<uniform> params: SortParams;
// `scan`'s array, n + 1 long: n values in, their exclusive sums out and the total at [n].
@group(0) @binding(8) var<storage, read_write> scan_data: array<u32>;
@group(0) @binding(9) var<uniform> scan_params: ScanParams;

const BLOCK: u32 = 256u;

var<workgroup> digit_counts: array<atomic<u32>, 256>;
var<workgroup> block_digits: array<u32, 256>;
var<workgroup> partial: array<u32, 256>;

fn digit_of(k: u32) -> u32 {
    var word = src_hi[k];
    if params.word == 0u {
        word = src_lo[k];
    }
    return (word >> params.shift) & 255u;
}

@compute @workgroup_size(256)
fn histogram(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    atomicStore(&digit_counts[li], 0u);
    workgroupBarrier();
    let k = wg.x * BLOCK + li;
    if k < params.n {
        atomicAdd(&digit_counts[digit_of(k)], 1u);
    }
    workgroupBarrier();
    hist[li * params.blocks + wg.x] = atomicLoad(&digit_counts[li]);
}

@compute @workgroup_size(256)
fn scatter(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let k = wg.x * BLOCK + li;
    let live = k < params.n;
    var d = 0xffffffffu;
    if live {
        d = digit_of(k);
    }
    block_digits[li] = d;
    workgroupBarrier();
    if live {
        // The rank among the block's earlier elements with this digit: what keeps the sort stable.
        var rank = 0u;
        for (var q = 0u; q < li; q = q + 1u) {
            rank = rank + select(0u, 1u, block_digits[q] == d);
        }
        let slot = hist[d * params.blocks + wg.x] + rank;
        dst_hi[slot] = src_hi[k];
        dst_lo[slot] = src_lo[k];
        dst_val[slot] = src_val[k];
    }
}

// Exclusive prefix sum of scan_data[0..n] in place, the total into scan_data[n]: one workgroup,
// each invocation summing a contiguous run, the 256 run sums scanned in workgroup memory.
@compute @workgroup_size(256)
fn scan(@builtin(local_invocation_index) li: u32) {
    let n = scan_params.n;
    let run = (n + 255u) / 256u;
    let begin = min(li * run, n);
    let end = min(begin + run, n);
    var sum = 0u;
    for (var i = begin; i < end; i = i + 1u) {
        sum = sum + scan_data[i];
    }
    partial[li] = sum;
    workgroupBarrier();
    for (var offset = 1u; offset < 256u; offset = offset * 2u) {
        var earlier = 0u;
        if li >= offset {
            earlier = partial[li - offset];
        }
        workgroupBarrier();
        partial[li] = partial[li] + earlier;
        workgroupBarrier();
    }
    var prefix = partial[li] - sum;
    for (var i = begin; i < end; i = i + 1u) {
        let v = scan_data[i];
        scan_data[i] = prefix;
        prefix = prefix + v;
    }
    if li == 255u {
        scan_data[n] = partial[255];
    }
}
