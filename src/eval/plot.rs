//! Cumulative error curves as PNG (plotters' bitmap backend, with egui's bundled Ubuntu font
//! so no system fonts are needed).

use super::EvalError;
use crate::geometry::io::atomic_write;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

const FONT: &str = "srif-sans";
static REGISTER_FONT: Once = Once::new();

fn plot_err(e: impl std::fmt::Display) -> EvalError {
    EvalError::Bad(format!("plot: {e}"))
}

/// Draw one curve per (name, fractions at `thresholds`) and write a PNG atomically.
pub(crate) fn write_curves_png(
    path: &Path,
    title: &str,
    thresholds: &[f64],
    curves: &[(String, Vec<f64>)],
) -> Result<(), EvalError> {
    REGISTER_FONT.call_once(|| {
        // The font is compiled in; registering it cannot fail for a valid TTF.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT);
    });
    let (w, h) = (720u32, 480u32);
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        // Zoom to where the curves end: just past the first threshold at which every curve has
        // reached 1 (at least 0.05, at most the last threshold).
        let last = thresholds.last().copied().unwrap_or(0.25).max(1e-6);
        let done = (0..thresholds.len()).find(|&k| curves.iter().all(|(_, f)| f.get(k).is_some_and(|&v| v >= 0.999)));
        let x_max = done.map_or(last, |k| (thresholds[k] * 1.25).clamp(0.05, last));
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..x_max, 0f64..1.0)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("normalised geodesic error")
            .y_desc("fraction of matches")
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .draw()
            .map_err(plot_err)?;
        for (k, (name, fractions)) in curves.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let points: Vec<(f64, f64)> = thresholds
                .iter()
                .copied()
                .zip(fractions.iter().copied())
                .filter(|&(x, _)| x <= x_max + 1e-12)
                .collect();
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(3)))
                .map_err(plot_err)?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((FONT, 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    let img = image::RgbImage::from_raw(w, h, buffer).ok_or_else(|| plot_err("buffer size"))?;
    atomic_write(path, |out| {
        img.write_to(out, image::ImageFormat::Png).map_err(|e| std::io::Error::other(e.to_string()))
    })
    .map_err(|e| EvalError::Bad(format!("{}: {e}", path.display())))
}
