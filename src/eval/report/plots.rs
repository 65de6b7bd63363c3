//! The report's PNG plots (paper section IV): line charts (AP and soft IoU against the horizon,
//! precision-recall, calibration, learning curves) and grouped bars (closed-loop navigation),
//! each predictor or planner in the same colour everywhere. Text uses the font `plot` compiles
//! in, so a machine without fonts draws the same pictures.

use super::ReportError;
use crate::eval::sogm::PredictorScore;
use crate::plot::fonts;
use plotters::prelude::*;
use std::path::Path;

/// Colours per predictor or planner, the same in every plot. A reference line named after one
/// (`constant_velocity (online)` in a learning-curve plot) takes its colour.
fn colour(name: &str) -> Option<RGBColor> {
    let base = name.split_once(" (").map_or(name, |(b, _)| b);
    Some(match base {
        "model" | "sogm" => RGBColor(20, 160, 60),
        "2d_only" => RGBColor(30, 120, 220),
        "constant_velocity" => RGBColor(240, 140, 20),
        "static" => RGBColor(110, 110, 110),
        "constant_velocity_annotated" | "constant_velocity_truth" => RGBColor(250, 200, 120),
        "static_annotated" | "static_truth" => RGBColor(180, 180, 180),
        "true_future" | "oracle" => RGBColor(150, 60, 200),
        _ => return None,
    })
}

/// Colours of series that are no known predictor (ablation rows, model folders): none is a
/// predictor's, so a learning curve never looks like a baseline's reference line, and there are
/// enough for the ablation's eleven rows without repeating one.
const PALETTE: [RGBColor; 16] = [
    RGBColor(214, 39, 40),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(0, 0, 0),
    RGBColor(128, 128, 0),
    RGBColor(20, 30, 120),
    RGBColor(210, 170, 0),
    RGBColor(130, 20, 40),
    RGBColor(150, 200, 40),
    RGBColor(0, 120, 120),
    RGBColor(60, 60, 200),
    RGBColor(0, 90, 30),
    RGBColor(255, 150, 150),
    RGBColor(120, 160, 255),
    RGBColor(200, 0, 200),
];

/// The colour of series `k`: the fixed one of a known predictor, else the k-th of the palette.
fn colour_at(name: &str, k: usize) -> RGBColor {
    colour(name).unwrap_or(PALETTE[k % PALETTE.len()])
}

/// A line chart with a legend, saved as PNG.
pub(super) fn line_chart(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), ReportError> {
    fonts();
    let (w, h) = (720u32, 480u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let e = |e: &dyn std::fmt::Display| ReportError::Plot(format!("{}: {e}", path.display()));
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(x, y)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|x| e(&x))?;
        for (k, (name, pts)) in series.iter().enumerate() {
            let c = colour_at(name, k);
            chart
                .draw_series(LineSeries::new(
                    pts.iter().copied().filter(|p| p.1.is_finite()),
                    c.stroke_width(2),
                ))
                .map_err(|x| e(&x))?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], c.stroke_width(3))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|x| e(&x))?;
        root.present().map_err(|x| e(&x))?;
    }
    save_rgb(path, w, h, buf)
}

/// Grouped bars: one group per category, one bar per series.
pub(super) fn bar_chart(
    path: &Path,
    title: &str,
    y_desc: &str,
    groups: &[String],
    series: &[(String, Vec<f64>)],
) -> Result<(), ReportError> {
    fonts();
    let (w, h) = (720u32, 420u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let e = |e: &dyn std::fmt::Display| ReportError::Plot(format!("{}: {e}", path.display()));
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let top = series
            .iter()
            .flat_map(|s| s.1.iter().copied())
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(1e-3)
            * 1.15;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..groups.len() as f64, 0.0..top)
            .map_err(|x| e(&x))?;
        let names = groups.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(groups.len() * 2 + 1)
            .x_label_formatter(&move |v| {
                let i = v.floor() as usize;
                if (v - i as f64 - 0.5).abs() < 0.01 {
                    names.get(i).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_desc)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|x| e(&x))?;
        let n = series.len().max(1) as f64;
        for (k, (name, values)) in series.iter().enumerate() {
            let c = colour_at(name, k);
            chart
                .draw_series(values.iter().enumerate().map(|(g, &v)| {
                    let x0 = g as f64 + 0.1 + 0.8 * k as f64 / n;
                    Rectangle::new(
                        [
                            (x0, 0.0),
                            (x0 + 0.8 / n * 0.9, if v.is_finite() { v } else { 0.0 }),
                        ],
                        c.filled(),
                    )
                }))
                .map_err(|x| e(&x))?
                .label(name.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|x| e(&x))?;
        root.present().map_err(|x| e(&x))?;
    }
    save_rgb(path, w, h, buf)
}

fn save_rgb(path: &Path, w: u32, h: u32, buf: Vec<u8>) -> Result<(), ReportError> {
    Ok(crate::plot::save_rgb(path, w, h, buf)?)
}

/// A learning curve (validation AP_tot against `x_desc`: samples seen or seconds) as PNG.
pub fn curve_png(
    path: &Path,
    title: &str,
    x_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), ReportError> {
    let fin = |f: fn(&(f64, f64)) -> f64| {
        series
            .iter()
            .flat_map(|s| s.1.iter().map(f))
            .filter(|v| v.is_finite())
            .fold(1.0f64, f64::max)
    };
    line_chart(
        path,
        title,
        x_desc,
        "validation AP_tot (%)",
        0.0..fin(|p| p.0) * 1.02,
        0.0..fin(|p| p.1) * 1.1,
        series,
    )
}

/// A predictor's AP (%) per future step as (seconds ahead, AP) points.
pub(super) fn ap_series(score: &PredictorScore) -> Vec<(f64, f64)> {
    score
        .ap_per_step
        .iter()
        .enumerate()
        .map(|(i, v)| ((i + 1) as f64 * 0.1, 100.0 * v))
        .collect()
}

/// AP against the horizon (0 to 3 s), the y axis up to just above the highest point.
pub(super) fn ap_chart(
    path: &Path,
    title: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), ReportError> {
    let top = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(1.0f64, f64::max)
        * 1.1;
    line_chart(
        path,
        title,
        "time ahead (s)",
        "AP (%)",
        0.0..3.05,
        0.0..top,
        series,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb(c: RGBColor) -> (u8, u8, u8) {
        (c.0, c.1, c.2)
    }

    #[test]
    fn the_ablations_rows_and_reference_lines_get_colours_of_their_own() {
        let rows: Vec<_> = (0..PALETTE.len())
            .map(|k| rgb(colour_at(&format!("row {k}"), k)))
            .collect();
        let known = super::super::PREDICTORS.map(|n| rgb(colour_at(n, 0)));
        for (i, a) in rows.iter().enumerate() {
            assert!(!rows[i + 1..].contains(a), "row {i}'s colour repeats");
            assert!(!known.contains(a), "row {i} has a predictor's colour");
        }
        // A learning-curve plot's reference lines are the baselines' colours.
        assert_eq!(
            rgb(colour_at("constant_velocity (online)", 3)),
            rgb(colour_at("constant_velocity", 0))
        );
        assert_eq!(rgb(colour_at("static (online)", 0)), (110, 110, 110));
    }
}
