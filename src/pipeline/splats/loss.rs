//! The photometric loss of the splat fit: (1 - λ) L1 + λ D-SSIM on colour (3DGS's λ = 0.2),
//! plus an L1 term between the rendered alpha and the frame's mask, with gradients.

/// An image as planar f32 channels in [0, 1].
#[derive(Clone, Debug)]
pub struct Planes {
    pub width: usize,
    pub height: usize,
    /// `channels[c][y * width + x]`.
    pub channels: Vec<Vec<f32>>,
}

impl Planes {
    pub fn from_rgb(width: usize, height: usize, rgb: &[[f32; 3]]) -> Planes {
        let channels = (0..3).map(|c| rgb.iter().map(|p| p[c]).collect()).collect();
        Planes { width, height, channels }
    }
    pub(crate) fn from_rgba8(img: &image::RgbaImage) -> Planes {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let channels = (0..3).map(|c| img.pixels().map(|p| p.0[c] as f32 / 255.0).collect()).collect();
        Planes { width: w, height: h, channels }
    }
}

/// 11-tap Gaussian window, σ = 1.5 (the SSIM paper's and 3DGS's).
fn window() -> [f32; 11] {
    let mut w = [0.0f32; 11];
    let mut sum = 0.0;
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f32 - 5.0;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
        sum += *v;
    }
    w.iter_mut().for_each(|v| *v /= sum);
    w
}

/// Separable blur with zero padding ("same" size). The window is symmetric, so this is also its
/// own adjoint, which the backward pass relies on.
fn blur(src: &[f32], w: usize, h: usize, k: &[f32; 11]) -> Vec<f32> {
    blur_axis(&blur_axis(src, w, h, k, true), w, h, k, false)
}

/// One 1-D pass of [`blur`], along rows (`horizontal`) or columns. Each output sums its taps in
/// the window's order from 0.0, skipping those past the edge (zero padding), so the loops below
/// (taps outer, pixels inner, which the compiler vectorises; the splat fit calls this 24 times an
/// iteration) give the same bits as a tap-by-tap sum per pixel.
fn blur_axis(src: &[f32], w: usize, h: usize, k: &[f32; 11], horizontal: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; w * h];
    if horizontal {
        for (row_in, row_out) in src.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
            for (i, &kv) in k.iter().enumerate() {
                // Output x reads input x + i - 5.
                let (lo, hi) = ((5usize.saturating_sub(i)).min(w), (w + 5).saturating_sub(i).min(w));
                if lo >= hi {
                    continue;
                }
                let input = &row_in[lo + i - 5..hi + i - 5];
                for (o, &v) in row_out[lo..hi].iter_mut().zip(input) {
                    *o += kv * v;
                }
            }
        }
    } else {
        for (y, row_out) in out.chunks_exact_mut(w).enumerate() {
            for (i, &kv) in k.iter().enumerate() {
                let Some(p) = (y + i).checked_sub(5).filter(|&p| p < h) else { continue };
                for (o, &v) in row_out.iter_mut().zip(&src[p * w..(p + 1) * w]) {
                    *o += kv * v;
                }
            }
        }
    }
    out
}

/// [`blur`] of each of `images`, in parallel.
fn blur_all<const N: usize>(images: [&[f32]; N], w: usize, h: usize, k: &[f32; 11]) -> [Vec<f32>; N] {
    use rayon::prelude::*;
    let mut out: [Vec<f32>; N] = std::array::from_fn(|_| Vec::new());
    out.par_iter_mut().zip(images.par_iter()).for_each(|(o, src)| *o = blur(src, w, h, k));
    out
}

const C1: f32 = 0.01 * 0.01;
const C2: f32 = 0.03 * 0.03;

/// Mean SSIM of one channel pair and, if asked, dSSIM/dx.
pub(crate) fn ssim_channel(x: &[f32], y: &[f32], w: usize, h: usize, want_grad: bool) -> (f32, Option<Vec<f32>>) {
    let k = window();
    let n = (w * h) as f32;
    let xx: Vec<f32> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f32> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f32> = x.iter().zip(y).map(|(a, b)| a * b).collect();
    // The five moments' blurs are independent: on the cores the rasteriser leaves idle here.
    let [mx, my, exx, eyy, exy] = blur_all([x, y, &xx, &yy, &xy], w, h, &k);
    let mut total = 0.0f64;
    let (mut g_m, mut g_xx, mut g_xy) = if want_grad {
        (vec![0.0f32; w * h], vec![0.0f32; w * h], vec![0.0f32; w * h])
    } else {
        (Vec::new(), Vec::new(), Vec::new())
    };
    for i in 0..w * h {
        let (mux, muy) = (mx[i], my[i]);
        let sxx = exx[i] - mux * mux;
        let syy = eyy[i] - muy * muy;
        let sxy = exy[i] - mux * muy;
        let a1 = 2.0 * mux * muy + C1;
        let a2 = 2.0 * sxy + C2;
        let b1 = mux * mux + muy * muy + C1;
        let b2 = sxx + syy + C2;
        let s = a1 * a2 / (b1 * b2);
        total += s as f64;
        if want_grad {
            // In raw moments: m_x, E[x²], E[xy] (σ² = E[x²] - m², σ_xy = E[xy] - m_x m_y).
            g_m[i] = (2.0 * muy * a2 - 2.0 * muy * a1) / (b1 * b2) - s * 2.0 * mux / b1 + s * 2.0 * mux / b2;
            g_xx[i] = -s / b2;
            g_xy[i] = 2.0 * a1 / (b1 * b2);
        }
    }
    let mean = (total / n as f64) as f32;
    if !want_grad {
        return (mean, None);
    }
    let [bm, bxx, bxy] = blur_all([&g_m, &g_xx, &g_xy], w, h, &k);
    let grad = (0..w * h).map(|p| (bm[p] + 2.0 * x[p] * bxx[p] + y[p] * bxy[p]) / n).collect();
    (mean, Some(grad))
}

/// Weights of the loss terms.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    /// λ of (1 - λ) L1 + λ D-SSIM.
    pub ssim: f32,
    /// Weight of mean |alpha - mask|.
    pub mask: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights { ssim: 0.2, mask: 0.5 }
    }
}

/// The loss's value, its parts, and dLoss/d(colour), dLoss/d(alpha) per pixel.
pub struct ImageLoss {
    pub total: f32,
    pub l1: f32,
    pub ssim: f32,
    pub mask: f32,
    pub d_color: Vec<[f32; 3]>,
    pub d_alpha: Vec<f32>,
}

/// Loss of a render (`color`, `alpha`) against a frame (`target`, `mask` in [0, 1]).
pub fn image_loss(
    color: &[[f32; 3]],
    alpha: &[f32],
    target: &Planes,
    mask: &[f32],
    weights: &LossWeights,
) -> ImageLoss {
    let (w, h) = (target.width, target.height);
    let n = (w * h) as f32;
    let rendered = Planes::from_rgb(w, h, color);
    let mut d_color = vec![[0.0f32; 3]; w * h];
    let mut l1 = 0.0f64;
    let mut ssim = 0.0f32;
    let lambda = weights.ssim;
    // The three channels' SSIM in parallel (most of the loss's time); everything is then summed
    // in the channel order the serial loop had, so the figures are the same to the bit.
    let ssims: Vec<(f32, Option<Vec<f32>>)> = if lambda > 0.0 {
        use rayon::prelude::*;
        (0..3).into_par_iter().map(|c| ssim_channel(&rendered.channels[c], &target.channels[c], w, h, true)).collect()
    } else {
        Vec::new()
    };
    for c in 0..3 {
        let (x, y) = (&rendered.channels[c], &target.channels[c]);
        for i in 0..w * h {
            let d = x[i] - y[i];
            l1 += d.abs() as f64;
            d_color[i][c] += (1.0 - lambda) * d.signum() / (3.0 * n);
        }
        if let Some((s, g)) = ssims.get(c) {
            ssim += s / 3.0;
            if let Some(g) = g {
                for i in 0..w * h {
                    // D-SSIM = 1 - SSIM, averaged over channels.
                    d_color[i][c] -= lambda * g[i] / 3.0;
                }
            }
        }
    }
    let l1 = (l1 / (3.0 * n as f64)) as f32;
    let mut mask_loss = 0.0f64;
    let mut d_alpha = vec![0.0f32; w * h];
    for i in 0..w * h {
        let d = alpha[i] - mask[i];
        mask_loss += d.abs() as f64;
        d_alpha[i] = weights.mask * d.signum() / n;
    }
    let mask_loss = (mask_loss / n as f64) as f32;
    let total = (1.0 - lambda) * l1 + if lambda > 0.0 { lambda * (1.0 - ssim) } else { 0.0 } + weights.mask * mask_loss;
    ImageLoss { total, l1, ssim, mask: mask_loss, d_color, d_alpha }
}

/// Peak signal-to-noise ratio (dB) of a render against a frame, colour only.
pub fn psnr(color: &[[f32; 3]], target: &Planes) -> f32 {
    let mut se = 0.0f64;
    for (i, p) in color.iter().enumerate() {
        for c in 0..3 {
            let d = (p[c].clamp(0.0, 1.0) - target.channels[c][i]) as f64;
            se += d * d;
        }
    }
    let mse = se / (3.0 * color.len().max(1) as f64);
    if mse <= 1e-12 { 120.0 } else { (10.0 * (1.0 / mse).log10()) as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blur as first written: each output a tap-by-tap sum, taps past the edge skipped.
    fn blur_axis_per_pixel(src: &[f32], w: usize, h: usize, k: &[f32; 11], horizontal: bool) -> Vec<f32> {
        let (len, step) = if horizontal { (w, 1) } else { (h, w) };
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (at, base) = if horizontal { (x, y * w) } else { (y, x) };
                let mut s = 0.0;
                for (i, kv) in k.iter().enumerate() {
                    let p = at as isize + i as isize - 5;
                    if p >= 0 && (p as usize) < len {
                        s += kv * src[base + p as usize * step];
                    }
                }
                out[y * w + x] = s;
            }
        }
        out
    }

    #[test]
    fn the_vectorised_blur_gives_the_per_pixel_sums_bits() {
        let k = window();
        // Sizes below, at and above the window, square and not.
        for (w, h) in [(1, 1), (3, 7), (11, 11), (12, 5), (37, 64), (128, 128)] {
            let src: Vec<f32> = (0..w * h).map(|i| ((i * 7919 % 1013) as f32 / 1013.0).sin()).collect();
            for horizontal in [true, false] {
                let fast = blur_axis(&src, w, h, &k, horizontal);
                let slow = blur_axis_per_pixel(&src, w, h, &k, horizontal);
                let same = fast.iter().zip(&slow).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{w}x{h}, horizontal {horizontal}");
            }
        }
    }
}
