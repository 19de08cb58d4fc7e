//! The AMX matrix kernel (bf16x3 split, f32 accumulation) against products in f64: every shape
//! the flow uses (plain, transposed left side, strided right side, accumulate), odd sizes that
//! exercise the padding, and the accuracy the split promises (about 1e-5 relative).

use srif_studio::pipeline::flow::fast::amx::{self, Left, MatRef, Right};

fn lcg(seed: u64, len: usize) -> Vec<f32> {
    let mut s = seed;
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Whether this machine lacks AMX (then the flow uses the f32 kernels, which
/// tests/flow_fast.rs covers, and there is nothing here to check); says so.
fn no_amx() -> bool {
    let missing = !amx::available();
    if missing {
        eprintln!("no AMX on this machine: the kernel is not used here");
    }
    missing
}

/// max |C - C_ref| / max |C_ref| over the whole output.
fn relative_error(c: &[f32], reference: &[f64]) -> f64 {
    let scale = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    c.iter().zip(reference).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max) / scale
}

/// A (m x k) B (k x n) in f64, both row-major.
fn product_f64(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
    (0..m * n).map(|q| (0..k).map(|p| a[(q / n) * k + p] as f64 * b[p * n + q % n] as f64).sum()).collect()
}

#[test]
fn amx_products_match_f64_for_every_layout() {
    if no_amx() {
        return;
    }
    for &(m, k, n) in &[(32, 32, 32), (37, 45, 70), (512, 128, 128), (100, 256, 33), (64, 1000, 96)] {
        let a = lcg(1 + m as u64, m * k);
        let b = lcg(2 + n as u64, k * n);
        let c0 = lcg(3, m * n);
        // Plain A (m x k) and B (k x n), accumulating onto c0.
        let plain = product_f64(m, k, n, &a, &b);
        let reference: Vec<f64> = plain.iter().zip(&c0).map(|(p, c)| p + *c as f64).collect();
        let mut c = c0.clone();
        amx::matmul(
            m,
            k,
            n,
            Left::Plain(MatRef { data: &a, rs: k, cs: 1 }),
            Right::Data(MatRef { data: &b, rs: n, cs: 1 }),
            &mut c,
            n,
            true,
        );
        let e = relative_error(&c, &reference);
        assert!(e < 3e-5, "{m}x{k}x{n} plain: relative error {e}");
        // A given as Xᵀ (X is k x m) and B as Yᵀ (Y is n x k), overwriting.
        let x: Vec<f32> = (0..k * m).map(|q| a[(q % m) * k + q / m]).collect();
        let y: Vec<f32> = (0..n * k).map(|q| b[(q % k) * n + q / k]).collect();
        let mut c = vec![f32::NAN; m * n];
        amx::matmul(
            m,
            k,
            n,
            Left::Transposed { x: &x, ld: m },
            Right::Data(MatRef { data: &y, rs: 1, cs: k }),
            &mut c,
            n,
            false,
        );
        let e = relative_error(&c, &plain);
        assert!(e < 3e-5, "{m}x{k}x{n} transposed: relative error {e}");
    }
}

#[test]
fn the_split_is_far_more_accurate_than_bf16_alone() {
    if no_amx() {
        return;
    }
    // A sum of products whose terms cancel: bf16 alone (8 mantissa bits) is off by about 1e-2
    // relative here; the split must stay near f32's own rounding over the sum.
    let (m, k, n) = (32, 512, 32);
    let a = lcg(11, m * k);
    let b = lcg(12, k * n);
    let mut c = vec![0.0f32; m * n];
    amx::matmul(
        m,
        k,
        n,
        Left::Plain(MatRef { data: &a, rs: k, cs: 1 }),
        Right::Data(MatRef { data: &b, rs: n, cs: 1 }),
        &mut c,
        n,
        false,
    );
    let bf = |x: f32| f32::from_bits(x.to_bits() & 0xFFFF_0000);
    let (mut split_err, mut bf16_err, mut scale) = (0.0f64, 0.0f64, 0.0f64);
    for i in 0..m {
        for j in 0..n {
            let exact: f64 = (0..k).map(|p| a[i * k + p] as f64 * b[p * n + j] as f64).sum();
            let coarse: f64 = (0..k).map(|p| bf(a[i * k + p]) as f64 * bf(b[p * n + j]) as f64).sum();
            split_err = split_err.max((c[i * n + j] as f64 - exact).abs());
            bf16_err = bf16_err.max((coarse - exact).abs());
            scale = scale.max(exact.abs());
        }
    }
    assert!(split_err < bf16_err / 50.0, "split {split_err} vs bf16 {bf16_err}");
    assert!(split_err / scale < 3e-5, "split relative error {}", split_err / scale);
}

#[test]
fn kept_weights_are_repacked_when_they_change_in_place() {
    if no_amx() {
        return;
    }
    // The kernel keeps packed weight matrices between calls; an optimiser changes them in
    // place (same address), which must never reuse the stale packing.
    let (m, k, n) = (64, 96, 64);
    let a = lcg(21, m * k);
    let mut w = lcg(22, k * n);
    for round in 0..3 {
        let mut c = vec![0.0f32; m * n];
        amx::matmul(
            m,
            k,
            n,
            Left::Plain(MatRef { data: &a, rs: k, cs: 1 }),
            Right::Weights(MatRef { data: &w, rs: n, cs: 1 }),
            &mut c,
            n,
            false,
        );
        let reference = product_f64(m, k, n, &a, &w);
        let e = relative_error(&c, &reference);
        assert!(e < 3e-5, "round {round}: relative error {e}");
        // One entry changed, as one Adam step might leave most of a matrix alone.
        w[round * 7] += 0.5;
    }
}

#[test]
fn frozen_scopes_reuse_packings_and_new_scopes_see_changes() {
    if no_amx() {
        return;
    }
    // Inside one scope the packing of W is reused without comparing W again; a change made
    // between scopes (as Adam's step between two training steps) must show in the next one,
    // whether the next product runs in a scope or outside any.
    let (m, k, n) = (64, 256, 96);
    let a = lcg(31, m * k);
    let mut w = lcg(32, k * n);
    let product = |w: &[f32]| {
        let mut c = vec![0.0f32; m * n];
        amx::matmul(
            m,
            k,
            n,
            Left::Plain(MatRef { data: &a, rs: k, cs: 1 }),
            Right::Weights(MatRef { data: w, rs: n, cs: 1 }),
            &mut c,
            n,
            false,
        );
        relative_error(&c, &product_f64(m, k, n, &a, w))
    };
    for round in 0..3 {
        let errors = amx::with_weights_frozen(|| [product(&w), product(&w)]);
        assert!(errors.iter().all(|&e| e < 3e-5), "round {round} in a scope: relative errors {errors:?}");
        w[round * 11 + 3] -= 0.75;
        let e = product(&w);
        assert!(e < 3e-5, "round {round} outside a scope: relative error {e}");
        w[round * 5 + 1] += 0.5;
    }
}
