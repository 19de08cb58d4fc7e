//! f32 matrix products on Intel AMX, accurate to about 1e-5 relative: the "bf16x3" split.
//!
//! Why: the flow's step is mostly H x H products, and two cores' AVX-512 f32 peak (333 GFLOP/s
//! here) is below what beating PyTorch 2x at H 256-512 needs. AMX's tile unit multiplies bf16
//! at about 15x that rate (a `tdpbf16ps` loop measured 2.4 TFLOP/s on one core of this
//! machine). bf16 alone keeps 8 bits of mantissa, too few for gradients that must match an f32
//! reference to 1e-4; so each f32 value x is split into hi = bf16(x) and lo = bf16(x - hi)
//! (16 bits together), and a·b is computed as hi·hi + hi·lo + lo·hi with f32 accumulation (the
//! dropped lo·lo term is 2^-16 of the product). That is one bf16 product with K three times as
//! long: A' = [A_hi | A_hi | A_lo] times B' = [B_hi ; B_lo ; B_hi], which the tiles run as-is.
//!
//! The kernel is inline assembly (stable Rust; the AMX intrinsics are not): eight tiles, four
//! accumulators for a 32 x 32 block of C and two tiles each of A' and B'. Linux hands out the
//! tile registers only to a process that asks (`arch_prctl(ARCH_REQ_XCOMP_PERM)`), once;
//! [`available`] asks and says whether the path can run. `SRIF_FLOW_GEMM=f32` turns it off.

/// A read-only matrix view: element (i, j) at `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub struct MatRef<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

/// Where A comes from.
pub enum Left<'a> {
    Plain(MatRef<'a>),
    /// Xᵀ for X (k x m) row-major with row stride `ld`.
    Transposed {
        x: &'a [f32],
        ld: usize,
    },
}

/// The right-hand side, and whether it is a weight matrix worth keeping packed.
#[derive(Clone, Copy)]
pub enum Right<'a> {
    Data(MatRef<'a>),
    Weights(MatRef<'a>),
}

// Only the AMX path copies (the other platform has no kernel to feed).
#[cfg_attr(not(all(target_arch = "x86_64", target_os = "linux")), allow(dead_code))]
impl MatRef<'_> {
    /// The k x n matrix this view shows, row-major, into `out` (a 16 x 16 block at a time, so
    /// both sides stay in cache when the view is transposed).
    fn copy_row_major(&self, k: usize, n: usize, out: &mut Vec<f32>) {
        out.clear();
        out.resize(k * n, 0.0);
        for r0 in (0..k).step_by(16) {
            for j0 in (0..n).step_by(16) {
                for j in j0..(j0 + 16).min(n) {
                    for r in r0..(r0 + 16).min(k) {
                        out[r * n + j] = self.data[r * self.rs + j * self.cs];
                    }
                }
            }
        }
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod imp {
    use super::{Left, MatRef, Right};
    use std::arch::asm;
    use std::cell::RefCell;
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicBool, Ordering};

    static TURNED_OFF: AtomicBool = AtomicBool::new(false);

    /// Turn the AMX path off or back on for this process (the benchmark's A/B runs; results
    /// agree to about 1e-5 either way, so switching between steps is harmless).
    pub fn set_enabled(on: bool) {
        TURNED_OFF.store(!on, Ordering::Relaxed);
    }

    /// Whether this CPU and kernel run AMX-BF16, and the user did not turn it off.
    pub fn available() -> bool {
        supported() && !TURNED_OFF.load(Ordering::Relaxed)
    }

    fn supported() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            if std::env::var("SRIF_FLOW_GEMM").is_ok_and(|v| v.eq_ignore_ascii_case("f32")) {
                return false;
            }
            // CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE.
            // SAFETY: CPUID leaf 7 exists on every x86-64 CPU that has AVX-512 (checked first).
            let has_cpu =
                std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bw") && {
                    let r = std::arch::x86_64::__cpuid_count(7, 0);
                    (r.edx >> 22) & 1 == 1 && (r.edx >> 24) & 1 == 1
                };
            if !has_cpu {
                return false;
            }
            const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
            const XFEATURE_XTILEDATA: libc::c_long = 18;
            // SAFETY: arch_prctl with these arguments only changes the process's permission to
            // use the tile state; a kernel without AMX support answers with an error.
            unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
        })
    }

    use std::arch::x86_64::*;

    /// f32 lanes rounded to bf16 (nearest, ties to even), kept as f32 bit patterns with the
    /// low 16 bits cleared: hi, and lo = bf16(x - hi).
    #[inline(always)]
    fn split16(x: __m512) -> (__m512i, __m512i) {
        // SAFETY (all intrinsics here): the callers run with AVX-512F/BW enabled.
        unsafe {
            let round = |v: __m512| {
                let b = _mm512_castps_si512(v);
                let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
                let r = _mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
                _mm512_and_si512(r, _mm512_set1_epi32(0xFFFF_0000u32 as i32))
            };
            let hi = round(x);
            let lo = round(_mm512_sub_ps(x, _mm512_castsi512_ps(hi)));
            (hi, lo)
        }
    }

    /// 16 lanes of [`split16`] output as 16 bf16 values.
    #[inline(always)]
    fn narrow(v: __m512i) -> __m256i {
        // SAFETY: AVX-512F in the callers.
        unsafe { _mm512_cvtepi32_epi16(_mm512_srli_epi32::<16>(v)) }
    }

    /// Pair words from two rows' lanes: the even row's bf16 in the low half.
    #[inline(always)]
    fn pair(even: __m512i, odd: __m512i) -> __m512i {
        // SAFETY: AVX-512F in the callers.
        unsafe { _mm512_or_si512(_mm512_srli_epi32::<16>(even), odd) }
    }

    /// Up to 16 floats from `src` (zeros past its end).
    #[inline(always)]
    fn load16(src: &[f32]) -> __m512 {
        let n = src.len().min(16);
        // SAFETY: the mask covers only the n readable floats; AVX-512F in the callers.
        unsafe { _mm512_maskz_loadu_ps(((1u32 << n) - 1) as u16, src.as_ptr()) }
    }

    /// A'' from A (m x k), row-major (cs = 1); rows m..mp and columns k..kp zero.
    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    fn pack_a(m: usize, k: usize, a: &[f32], rs: usize, mp: usize, kp: usize, out: &mut [u16]) {
        let sections = kp / 32;
        let chunks = 2 * sections;
        for i in 0..mp {
            let (g, r) = (i / 16, i % 16);
            for c in 0..sections {
                for half in 0..2 {
                    let j = c * 32 + half * 16;
                    let x = if i < m && j < k { load16(&a[i * rs + j..i * rs + k]) } else { _mm512_setzero_ps() };
                    let (hi, lo) = split16(x);
                    let at = |chunk: usize| ((g * chunks + chunk) * 16 + r) * 32 + half * 16;
                    let (h, l) = (narrow(hi), narrow(lo));
                    // SAFETY: each destination is 16 u16 inside `out` (sized by the caller).
                    unsafe {
                        _mm256_storeu_si256(out[at(2 * c)..at(2 * c) + 16].as_mut_ptr().cast(), h);
                        _mm256_storeu_si256(out[at(2 * c + 1)..at(2 * c + 1) + 16].as_mut_ptr().cast(), l);
                    }
                }
            }
        }
    }

    /// The 16 x 16 transpose of 32-bit words: `rows[w]` lane `r` becomes `out[r]` lane `w`.
    /// Three rounds of in-lane unpacks and 128-bit lane shuffles (64 instructions) instead of
    /// 16 scatters, which cost a cycle or more per word: the transposed packing took a tenth
    /// of the training step at H 512 with scatters.
    #[inline(always)]
    fn transpose16(rows: &[__m512i; 16]) -> [__m512i; 16] {
        // SAFETY (all intrinsics here): AVX-512F in the callers.
        unsafe {
            // t[2k], t[2k+1]: rows 2k and 2k+1 interleaved (low and high pairs of each lane).
            let t: [__m512i; 16] = std::array::from_fn(|q| {
                let (a, b) = (rows[q & !1], rows[q | 1]);
                if q % 2 == 0 { _mm512_unpacklo_epi32(a, b) } else { _mm512_unpackhi_epi32(a, b) }
            });
            // u[4g + e], lane L: word column 4L + e of rows 4g..4g+3.
            let u: [__m512i; 16] = std::array::from_fn(|q| {
                let (g, e) = (q / 4, q % 4);
                let (a, b) = (t[4 * g + (e / 2)], t[4 * g + 2 + (e / 2)]);
                if e % 2 == 0 { _mm512_unpacklo_epi64(a, b) } else { _mm512_unpackhi_epi64(a, b) }
            });
            let mut out = [_mm512_setzero_si512(); 16];
            for e in 0..4 {
                // Lanes 0 and 2 (even) or 1 and 3 (odd) of rows 0-7, and of rows 8-15.
                let v_even = _mm512_shuffle_i32x4::<0x88>(u[e], u[4 + e]);
                let v_odd = _mm512_shuffle_i32x4::<0xDD>(u[e], u[4 + e]);
                let w_even = _mm512_shuffle_i32x4::<0x88>(u[8 + e], u[12 + e]);
                let w_odd = _mm512_shuffle_i32x4::<0xDD>(u[8 + e], u[12 + e]);
                out[e] = _mm512_shuffle_i32x4::<0x88>(v_even, w_even);
                out[8 + e] = _mm512_shuffle_i32x4::<0xDD>(v_even, w_even);
                out[4 + e] = _mm512_shuffle_i32x4::<0x88>(v_odd, w_odd);
                out[12 + e] = _mm512_shuffle_i32x4::<0xDD>(v_odd, w_odd);
            }
            out
        }
    }

    /// A'' for A = Xᵀ, X (k x m) row-major at row stride `ld` (the weight gradient's input):
    /// two rows of X (two consecutive K values) give one word column of a tile, 16 rows deep;
    /// 16 such columns are transposed into the tile's 16 rows.
    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    fn pack_a_transposed(m: usize, k: usize, x: &[f32], ld: usize, mp: usize, kp: usize, out: &mut [u32]) {
        let sections = kp / 32;
        let chunks = 2 * sections;
        for g in 0..mp / 16 {
            let i = g * 16;
            for c in 0..sections {
                let tile = |chunk: usize| (g * chunks + chunk) * 256;
                let mut hi = [_mm512_setzero_si512(); 16];
                let mut lo = [_mm512_setzero_si512(); 16];
                for w in 0..16 {
                    let j = c * 32 + 2 * w;
                    let row = |j: usize| {
                        if j < k && i < m { load16(&x[j * ld + i..j * ld + m]) } else { _mm512_setzero_ps() }
                    };
                    let (h0, l0) = split16(row(j));
                    let (h1, l1) = split16(row(j + 1));
                    (hi[w], lo[w]) = (pair(h0, h1), pair(l0, l1));
                }
                let (hi, lo) = (transpose16(&hi), transpose16(&lo));
                let (t0, t1) = (tile(2 * c), tile(2 * c + 1));
                for r in 0..16 {
                    // SAFETY: each destination is one 16-word tile row inside `out`.
                    unsafe {
                        _mm512_storeu_si512(out[t0 + r * 16..t0 + r * 16 + 16].as_mut_ptr().cast(), hi[r]);
                        _mm512_storeu_si512(out[t1 + r * 16..t1 + r * 16 + 16].as_mut_ptr().cast(), lo[r]);
                    }
                }
            }
        }
    }

    /// B'' from B (k x n) row-major (cs = 1): two rows give one tile row (16 columns of pairs).
    #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
    fn pack_b(k: usize, n: usize, b: &[f32], rs: usize, kp: usize, np: usize, out: &mut [u32]) {
        let sections = kp / 32;
        let chunks = 2 * sections;
        for g in 0..np / 16 {
            let j = g * 16;
            for p in 0..kp / 2 {
                let r = 2 * p;
                let row =
                    |r: usize| if r < k && j < n { load16(&b[r * rs + j..r * rs + n]) } else { _mm512_setzero_ps() };
                let (h0, l0) = split16(row(r));
                let (h1, l1) = split16(row(r + 1));
                let (c, pr) = (r / 32, p % 16);
                let at = |chunk: usize| ((g * chunks + chunk) * 16 + pr) * 16;
                // SAFETY: each destination is one 16-word tile row inside `out`.
                unsafe {
                    _mm512_storeu_si512(out[at(2 * c)..at(2 * c) + 16].as_mut_ptr().cast(), pair(h0, h1));
                    _mm512_storeu_si512(out[at(2 * c + 1)..at(2 * c + 1) + 16].as_mut_ptr().cast(), pair(l0, l1));
                }
            }
        }
    }

    /// The 64-byte tile configuration: palette 1, all eight tiles 16 rows of 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    const CONFIG: TileConfig = {
        let mut c = [0u8; 64];
        c[0] = 1;
        let mut t = 0;
        while t < 8 {
            c[16 + 2 * t] = 64; // bytes per row (u16, little-endian)
            c[48 + t] = 16; // rows
            t += 1;
        }
        TileConfig(c)
    };

    /// The tile kernel: C (a 32 x 32 block of f32, rows `stride` bytes apart at `c`) +=
    /// A_hi B_hi + A_lo B_hi + A_hi B_lo over `sections` 32-deep slices of K. `$init` says how
    /// the four accumulator tiles start: loaded from C, or zero (then C is only written).
    ///
    /// Per slice: 12 tile products from 10 tile loads (the hi tiles are loaded once for two
    /// products each), and A, the operand that streams from L2 while B stays in L1, is loaded
    /// 4 times instead of the 6 a K three times as long would need.
    macro_rules! tile_block {
        ($name:ident, $($init:literal),*) => {
            /// SAFETY: the tile configuration is loaded; `a0`/`a1` point at the first hi tile
            /// of the block's two row groups in A'' and `b0`/`b1` at that of its two column
            /// groups in B'', each followed by `sections` (hi, lo) pairs of 1 KB tiles; `c`
            /// holds 32 rows of 32 floats, `stride` bytes apart.
            #[inline(always)]
            unsafe fn $name(a0: *const u16, a1: *const u16, b0: *const u16, b1: *const u16, sections: usize, c: *mut f32, stride: usize) {
                unsafe {
                    asm!(
                        $($init,)*
                        "2:",
                        // hi x hi
                        "tileloadd tmm4, [{a0} + {s}*1]",
                        "tileloadd tmm6, [{b0} + {s}*1]",
                        "tileloadd tmm7, [{b1} + {s}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tileloadd tmm5, [{a1} + {s}*1]",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        // lo x hi: B_hi stays
                        "tileloadd tmm4, [{a0} + {s}*1 + 1024]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tileloadd tmm5, [{a1} + {s}*1 + 1024]",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        // hi x lo: A_hi again, B_lo
                        "tileloadd tmm6, [{b0} + {s}*1 + 1024]",
                        "tileloadd tmm7, [{b1} + {s}*1 + 1024]",
                        "tileloadd tmm4, [{a0} + {s}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tileloadd tmm5, [{a1} + {s}*1]",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        "add {a0}, 2048",
                        "add {a1}, 2048",
                        "add {b0}, 2048",
                        "add {b1}, 2048",
                        "dec {n}",
                        "jnz 2b",
                        "tilestored [{c} + {sc}*1], tmm0",
                        "tilestored [{c} + {sc}*1 + 64], tmm1",
                        "tilestored [{c2} + {sc}*1], tmm2",
                        "tilestored [{c2} + {sc}*1 + 64], tmm3",
                        a0 = inout(reg) a0 => _,
                        a1 = inout(reg) a1 => _,
                        b0 = inout(reg) b0 => _,
                        b1 = inout(reg) b1 => _,
                        s = in(reg) 64usize,
                        n = inout(reg) sections => _,
                        c = in(reg) c,
                        c2 = in(reg) c.byte_add(16 * stride),
                        sc = in(reg) stride,
                        options(nostack),
                    );
                }
            }
        };
    }
    tile_block!(
        block_onto,
        "tileloadd tmm0, [{c} + {sc}*1]",
        "tileloadd tmm1, [{c} + {sc}*1 + 64]",
        "tileloadd tmm2, [{c2} + {sc}*1]",
        "tileloadd tmm3, [{c2} + {sc}*1 + 64]"
    );
    tile_block!(block_fresh, "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");

    /// 32-deep slices of K per pass: the B'' piece of a 32-column panel (hi and lo, 2 x 2 x 4 KB)
    /// stays in L1 while the A'' piece of every row group streams from L2; C waits in memory
    /// between passes. Without the split, A'' and B'' at H 512 left L2.
    /// (Measured at 512-1000 x 512 x 512: 3 to 6 within noise of each other, 2 and 8 slower.)
    const SECTIONS_PER_PASS: usize = 4;

    struct Buffers {
        a: Vec<u32>,
        b: Vec<u32>,
        /// C's blocks over its edges (32 x 32 each) while the passes over K accumulate.
        c: Vec<f32>,
        /// A row-major copy of an operand given in another layout.
        copy: Vec<f32>,
        /// Packed right-hand sides marked as weights, most recent first.
        weights: Vec<PackedWeights>,
    }

    /// A packed weight matrix and the values it was packed from: the flow multiplies by the
    /// same W (and Wᵀ) in all 32 evaluations of a step, forward and backward, so packing it
    /// once a step instead of once a product saved 10-25 % of the product at H 512. The kept
    /// values are compared bit for bit on every use (Adam changes W in place between steps).
    struct PackedWeights {
        key: (usize, usize, usize, usize, usize),
        /// The [`with_weights_frozen`] scope it was packed or last checked in (0: none).
        epoch: u64,
        source: Vec<u32>,
        packed: Vec<u32>,
    }

    /// How many weight matrices a thread keeps packed (the flow has two H x H layers, each used
    /// as W and as Wᵀ).
    const KEPT_WEIGHTS: usize = 4;

    /// `len` elements of `v` starting at a 64-byte boundary (a tile row straddling two cache
    /// lines would cost two line reads), growing `v` as needed.
    fn aligned<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
        let pad = 64 / std::mem::size_of::<T>();
        if v.len() < len + pad {
            v.resize(len + pad, T::default());
        }
        let off = v.as_ptr().align_offset(64);
        &mut v[off..off + len]
    }

    static NEXT_EPOCH: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

    thread_local! {
        static FROZEN: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
    }

    /// Runs `f` on this thread in a scope where the weight matrices given as [`Right::Weights`]
    /// cannot change (the caller holds them borrowed immutably for the whole call): a packing
    /// made or checked in the scope is then reused without comparing its source again. The
    /// comparison reads 2 MB at H 512, about as much as the L2 holds, before every product.
    pub fn with_weights_frozen<R>(f: impl FnOnce() -> R) -> R {
        let epoch = NEXT_EPOCH.fetch_add(1, Ordering::Relaxed);
        let outer = FROZEN.replace(epoch);
        let out = f();
        FROZEN.set(outer);
        out
    }

    thread_local! {
        // Reused across calls: the packed operands are up to a few MB, and fresh allocations
        // that size come from mmap and fault in page by page.
        static BUFFERS: RefCell<Buffers> = const { RefCell::new(Buffers { a: Vec::new(), b: Vec::new(), c: Vec::new(), copy: Vec::new(), weights: Vec::new() }) };
    }

    /// B'' from any layout: row-major directly, anything else through a row-major copy.
    fn pack_right(k: usize, n: usize, b: MatRef, kp: usize, np: usize, out: &mut [u32], copy: &mut Vec<f32>) {
        // SAFETY (both calls): matmul checked AVX-512F/BW before coming here.
        if b.cs == 1 {
            return unsafe { pack_b(k, n, b.data, b.rs, kp, np, out) };
        }
        b.copy_row_major(k, n, copy);
        unsafe { pack_b(k, n, copy, n, kp, np, out) }
    }

    /// C (m x n, row-major, row stride ldc) = A B, or += with `accumulate`. Only call when
    /// [`available`] said yes.
    #[allow(clippy::too_many_arguments)] // the shape, two operands and the output's layout
    pub fn matmul(
        m: usize,
        k: usize,
        n: usize,
        a_src: Left,
        b_src: Right,
        c: &mut [f32],
        ldc: usize,
        accumulate: bool,
    ) {
        assert!(available(), "the AMX path was called on a machine without it");
        if m == 0 || n == 0 {
            return;
        }
        assert!(ldc >= n && c.len() >= (m - 1) * ldc + n, "C is smaller than {m} x {n} at row stride {ldc}");
        if k == 0 {
            if !accumulate {
                (0..m).for_each(|r| c[r * ldc..r * ldc + n].fill(0.0));
            }
            return;
        }
        let (mp, kp, np) = (m.div_ceil(32) * 32, k.div_ceil(32) * 32, n.div_ceil(32) * 32);
        BUFFERS.with_borrow_mut(|bufs| {
            let Buffers { a: a_buf, b: b_buf, c: c_buf, copy, weights } = bufs;
            let a = aligned(a_buf, mp * kp);
            // SAFETY: available() checked AVX-512F/BW and AMX; the buffers are sized here.
            unsafe {
                match a_src {
                    Left::Plain(a_src) if a_src.cs == 1 => pack_a(
                        m,
                        k,
                        a_src.data,
                        a_src.rs,
                        mp,
                        kp,
                        std::slice::from_raw_parts_mut(a.as_mut_ptr().cast::<u16>(), a.len() * 2),
                    ),
                    Left::Plain(a_src) => {
                        a_src.copy_row_major(m, k, copy);
                        pack_a(
                            m,
                            k,
                            copy,
                            k,
                            mp,
                            kp,
                            std::slice::from_raw_parts_mut(a.as_mut_ptr().cast::<u16>(), a.len() * 2),
                        );
                    }
                    Left::Transposed { x, ld } => pack_a_transposed(m, k, x, ld, mp, kp, a),
                }
            }
            let b_packed: &[u32] = match b_src {
                Right::Data(b) => {
                    let out = aligned(b_buf, kp * np);
                    pack_right(k, n, b, kp, np, out, copy);
                    out
                }
                Right::Weights(b) => {
                    let span = &b.data[..(k - 1) * b.rs + (n - 1) * b.cs + 1];
                    let key = (span.as_ptr() as usize, b.rs, b.cs, k, n);
                    let same = |w: &PackedWeights| {
                        w.key == key
                            && w.source.len() == span.len()
                            && w.source.iter().zip(span).all(|(s, v)| *s == v.to_bits())
                    };
                    let epoch = FROZEN.get();
                    let unchanged = |w: &PackedWeights| epoch != 0 && w.epoch == epoch && w.key == key;
                    let at = match weights.iter().position(unchanged).or_else(|| weights.iter().position(same)) {
                        Some(at) => {
                            weights[at].epoch = epoch;
                            at
                        }
                        None => {
                            let mut entry = if weights.len() >= KEPT_WEIGHTS {
                                weights.pop().expect("full")
                            } else {
                                PackedWeights { key, epoch, source: Vec::new(), packed: Vec::new() }
                            };
                            entry.key = key;
                            entry.epoch = epoch;
                            entry.source.clear();
                            entry.source.extend(span.iter().map(|v| v.to_bits()));
                            pack_right(k, n, b, kp, np, aligned(&mut entry.packed, kp * np), copy);
                            weights.push(entry);
                            weights.len() - 1
                        }
                    };
                    // Most recent first.
                    weights[..=at].rotate_right(1);
                    let entry = &mut weights[0];
                    aligned(&mut entry.packed, kp * np)
                }
            };
            // SAFETY: as above; the tile loads stay inside the packed buffers (sizes above).
            unsafe {
                asm!("ldtilecfg [{}]", in(reg) CONFIG.0.as_ptr(), options(nostack, readonly));
                let sections = kp / 32;
                // One row group's tiles (u16 units): a hi and a lo tile per section.
                let tile_row = 2 * sections * 512;
                let (a_tiles, b_tiles) = (a.as_ptr().cast::<u16>(), b_packed.as_ptr().cast::<u16>());
                // C accumulates block by block in a buffer (each 32 x 32 block contiguous: tile
                // rows 128 bytes apart; tiles kept in C itself, rows 2 KB apart at H 512, ran
                // 1.7x slower from cache-set conflicts), starting from zero tiles in the first
                // pass (no buffer to clear), and goes into C at the end.
                let blocks = aligned(c_buf, mp * np);
                let slot = |mb: usize, nb: usize| (mb / 32 * (np / 32) + nb / 32) * 1024;
                // Short K (H 128): one pass; else passes of SECTIONS_PER_PASS with each pass's
                // B'' panel piece kept in L1 (at H 256 two passes were 8 % faster a step than one).
                let per_pass = if sections <= SECTIONS_PER_PASS { sections } else { SECTIONS_PER_PASS };
                let blocks_ptr = blocks.as_mut_ptr();
                for k0 in (0..sections).step_by(per_pass) {
                    let pass = per_pass.min(sections - k0);
                    for nb in (0..np).step_by(32) {
                        let b0 = b_tiles.add(nb / 16 * tile_row + k0 * 1024);
                        for mb in (0..mp).step_by(32) {
                            let a0 = a_tiles.add(mb / 16 * tile_row + k0 * 1024);
                            let (a1, b1, at) = (a0.add(tile_row), b0.add(tile_row), blocks_ptr.add(slot(mb, nb)));
                            if k0 == 0 {
                                block_fresh(a0, a1, b0, b1, pass, at, 128);
                            } else {
                                block_onto(a0, a1, b0, b1, pass, at, 128);
                            }
                        }
                    }
                }
                for mb in (0..m).step_by(32) {
                    for nb in (0..n).step_by(32) {
                        let (rows, cols) = ((m - mb).min(32), (n - nb).min(32));
                        let c32 = &blocks[slot(mb, nb)..slot(mb, nb) + 1024];
                        for r in 0..rows {
                            let dst = &mut c[(mb + r) * ldc + nb..(mb + r) * ldc + nb + cols];
                            let src = &c32[r * 32..r * 32 + cols];
                            if accumulate {
                                dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                            } else {
                                dst.copy_from_slice(src);
                            }
                        }
                    }
                }
                asm!("tilerelease", options(nostack, nomem));
            }
        });
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
mod imp {
    /// AMX is an x86-64 feature, and only Linux is asked for the tile state here.
    pub fn available() -> bool {
        false
    }
    pub fn set_enabled(_: bool) {}
    pub fn with_weights_frozen<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
    use super::{Left, Right};
    pub fn matmul(_: usize, _: usize, _: usize, _: Left, _: Right, _: &mut [f32], _: usize, _: bool) {
        unreachable!("available() is false on this platform")
    }
}

pub use imp::{available, matmul, set_enabled, with_weights_frozen};
