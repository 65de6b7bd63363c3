//! `sogm report`: Markdown and HTML with the paper's table layout (section IV, Table I: AP at
//! 1 s and 2 s, AP_tot and MSE per predictor), PNG plots of AP against the horizon and of the
//! precision-recall curves, and the closed-loop navigation table with its plots.
//!
//! The report reads what the other commands print with `--json` (`sogm eval sogm`,
//! `sogm navigate`), so it can be rebuilt from stored results without rerunning a model.
//! Text in the plots uses the font `plot` compiles in, so a machine without fonts draws the
//! same pictures.

use plotters::prelude::*;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {msg}")]
    Input { path: String, msg: String },
    #[error("{path}: {msg}")]
    Write { path: String, msg: String },
    #[error("plot {0}")]
    Plot(String),
}

use crate::plot::fonts;

impl From<crate::plot::PlotError> for ReportError {
    fn from(e: crate::plot::PlotError) -> ReportError {
        match e {
            crate::plot::PlotError::Plot(m) => ReportError::Plot(m),
            crate::plot::PlotError::Write { path, msg } => ReportError::Write { path, msg },
        }
    }
}

/// Colours per predictor or planner, the same in every plot.
fn colour(name: &str) -> RGBColor {
    match name {
        "model" | "sogm" => RGBColor(20, 160, 60),
        "2d_only" => RGBColor(30, 120, 220),
        "constant_velocity" => RGBColor(240, 140, 20),
        "static" => RGBColor(110, 110, 110),
        "constant_velocity_annotated" | "constant_velocity_truth" => RGBColor(250, 200, 120),
        "static_annotated" | "static_truth" => RGBColor(180, 180, 180),
        "true_future" | "oracle" => RGBColor(150, 60, 200),
        _ => RGBColor(0, 0, 0),
    }
}

/// The colour of series `k`: the fixed one of a known predictor, else the k-th of a palette
/// (ablation rows).
fn colour_at(name: &str, k: usize) -> RGBColor {
    const PALETTE: [RGBColor; 10] = [
        RGBColor(20, 160, 60),
        RGBColor(30, 120, 220),
        RGBColor(220, 50, 50),
        RGBColor(240, 140, 20),
        RGBColor(150, 60, 200),
        RGBColor(0, 150, 150),
        RGBColor(120, 80, 40),
        RGBColor(230, 80, 170),
        RGBColor(110, 110, 110),
        RGBColor(0, 0, 0),
    ];
    match colour(name) {
        RGBColor(0, 0, 0) => PALETTE[k % PALETTE.len()],
        c => c,
    }
}

/// A line chart with a legend, saved as PNG.
fn line_chart(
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
fn bar_chart(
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
            let c = colour(name);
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

fn read_json(path: &Path) -> Result<Value, ReportError> {
    let bad = |msg: String| ReportError::Input {
        path: path.display().to_string(),
        msg,
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| bad(format!("not the JSON of `sogm ... --json`: {e}")))
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn fmt1(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "-".into()
    }
}

/// The title and first paragraph of a table of rows (`write_ablation`).
pub struct Heading<'a> {
    pub title: &'a str,
    pub intro: &'a str,
}

/// The ablation table (paper Table I rows: one trained model each, same validation frames)
/// and their AP against the horizon, into `out/report.md` and `out/ap_vs_time.png`.

pub fn write_ablation(
    rows: &[(String, Value)],
    out: &Path,
    heading: &Heading<'_>,
) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let model = |e: &Value| e["predictors"]["model"].clone();
    let mut md = format!("# {}\n\n{}\n\n", heading.title, heading.intro);
    let mut t = Table {
        head: ["row", "AP 1 s", "AP 2 s", "AP_tot", "MSE (1e-4)"]
            .map(String::from)
            .to_vec(),
        rows: vec![],
    };
    for (name, e) in rows {
        t.rows.push(row_of(name.clone(), &model(e)));
    }
    if let Some((_, e)) = rows.first() {
        for b in [
            "constant_velocity",
            "static",
            "constant_velocity_annotated",
            "static_annotated",
        ] {
            if e["predictors"][b].is_object() {
                t.rows
                    .push(row_of(format!("baseline: {b}"), &e["predictors"][b]));
            }
        }
    }
    md.push_str(&t.markdown());
    let checks = orderings(rows);
    if !checks.is_empty() {
        md.push_str("\n## The paper's orderings on these rows\n\n| expectation | holds | numbers |\n|---|---|---|\n");
        for (what, holds, numbers) in &checks {
            let _ = writeln!(md, "| {what} | {} | {numbers} |", holds.text());
        }
    }
    md.push_str("\n![AP against the horizon](ap_vs_time.png)\n");
    let series: Vec<(String, Vec<(f64, f64)>)> = rows
        .iter()
        .map(|(n, e)| (n.clone(), ap_series(&model(e))))
        .collect();
    ap_chart(
        &out.join("ap_vs_time.png"),
        &format!("AP against the horizon: {}", heading.title),
        &series,
    )?;
    write_markdown(out, &md)
}

/// A table row in the paper's Table I layout: the name, then a predictor's AP 1 s, AP 2 s,
/// AP_tot and MSE.
fn row_of(name: String, score: &Value) -> Vec<String> {
    let mut row = vec![name];
    row.extend(["ap_1s", "ap_2s", "ap_tot", "mse"].map(|k| fmt1(num(&score[k]))));
    row
}

/// Writes `<out>/report.md`; its path.
fn write_markdown(out: &Path, md: &str) -> Result<PathBuf, ReportError> {
    let path = out.join("report.md");
    std::fs::write(&path, md).map_err(|e| ReportError::Write {
        path: path.display().to_string(),
        msg: e.to_string(),
    })?;
    Ok(path)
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
fn ap_series(score: &Value) -> Vec<(f64, f64)> {
    score["ap_per_step"]
        .as_array()
        .map(|a| {
            a.iter()
                .enumerate()
                .map(|(i, v)| ((i + 1) as f64 * 0.1, 100.0 * num(v)))
                .collect()
        })
        .unwrap_or_default()
}

/// AP against the horizon (0 to 3 s), the y axis up to just above the highest point.
fn ap_chart(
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

/// How an expected ordering came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Holds,
    Fails,
    /// The two numbers are within 0.1 AP points: the table, at one decimal, cannot tell them
    /// apart, and neither can this check.
    TooClose,
}

impl Verdict {
    /// `x` above `y` (AP in points).
    fn above(x: f64, y: f64) -> Verdict {
        if (x - y).abs() < 0.1 {
            Verdict::TooClose
        } else if x > y {
            Verdict::Holds
        } else {
            Verdict::Fails
        }
    }

    fn text(self) -> &'static str {
        match self {
            Verdict::Holds => "yes",
            Verdict::Fails => "**no**",
            Verdict::TooClose => "undecided (within 0.1)",
        }
    }
}

/// The orderings the paper reports (section IV, Table I), checked on ablation rows: (what,
/// verdict, the numbers). Rows are found by the names `pipelines/ablation.toml` gives them; a
/// check whose rows are missing or unscored is left out.
pub fn orderings(rows: &[(String, Value)]) -> Vec<(String, Verdict, String)> {
    let ap = |name: &str, predictor: &str| -> Option<f64> {
        rows.iter()
            .find(|(n, _)| n == name)
            .map(|(_, e)| num(&e["predictors"][predictor]["ap_tot"]))
            .filter(|v| v.is_finite())
    };
    let base = "base [train]";
    let mut out = Vec::new();
    // Every network row above the online static baseline: a network that has learnt anything
    // of the present beats repeating it.
    if let Some(st) = ap(base, "static") {
        let nets: Vec<(String, f64)> = rows
            .iter()
            .map(|(n, e)| (n.clone(), num(&e["predictors"]["model"]["ap_tot"])))
            .filter(|r| r.1.is_finite())
            .collect();
        if !nets.is_empty() {
            let (low, lv) = nets
                .iter()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .cloned()
                .unwrap_or_default();
            out.push((
                "every network row above static (AP_tot)".into(),
                Verdict::above(lv, st),
                format!("lowest {low} {lv:.2} vs {st:.2}"),
            ));
        }
    }
    let chain = [
        ("3D-2D", ap(base, "model")),
        ("2D-only", ap("2D-only (past grids)", "model")),
        ("constant velocity", ap(base, "constant_velocity")),
        ("static", ap(base, "static")),
    ];
    for w in chain.windows(2) {
        if let ((a, Some(x)), (b, Some(y))) = (w[0], w[1]) {
            out.push((
                format!("{a} above {b} (AP_tot)"),
                Verdict::above(x, y),
                format!("{x:.2} vs {y:.2}"),
            ));
        }
    }
    if let Some(active) = ap(base, "model") {
        for other in ["GT-Mask", "No Mask"] {
            if let Some(o) = ap(other, "model") {
                // "At least": a tie holds.
                let v = match Verdict::above(active, o) {
                    Verdict::TooClose => Verdict::Holds,
                    v => v,
                };
                out.push((
                    format!("Active-Mask at least {other}"),
                    v,
                    format!("{active:.2} vs {o:.2}"),
                ));
            }
        }
    }
    if let Some(shared) = ap("shared weights", "model") {
        let others: Vec<f64> = rows
            .iter()
            .filter(|(n, _)| n != "shared weights")
            .map(|(_, e)| num(&e["predictors"]["model"]["ap_tot"]))
            .filter(|v| v.is_finite())
            .collect();
        if !others.is_empty() {
            let lowest = others.iter().copied().fold(f64::INFINITY, f64::min);
            out.push((
                "shared weights lowest of the networks".into(),
                Verdict::above(lowest, shared),
                format!("{shared:.2} vs the others' lowest {lowest:.2}"),
            ));
        }
    }
    // Not the paper's: does carrying the present along a velocity beat its blocks, and does the
    // network beat the online tracker it reads?
    if let (Some(blocks), Some(flow)) = (ap(base, "model"), ap("flow", "model")) {
        out.push((
            "flow above the paper's blocks (AP_tot)".into(),
            Verdict::above(flow, blocks),
            format!("{flow:.2} vs {blocks:.2}"),
        ));
    }
    if let (Some(t), Some(cv)) = (
        ap("flow + tracker input", "model"),
        ap(base, "constant_velocity"),
    ) {
        out.push((
            "flow + tracker input above constant velocity (AP_tot)".into(),
            Verdict::above(t, cv),
            format!("{t:.2} vs {cv:.2}"),
        ));
    }
    if let Some((_, e)) = rows.iter().find(|(n, _)| n == base) {
        let m = &e["predictors"]["model"];
        let (a1, a2) = (num(&m["ap_1s"]), num(&m["ap_2s"]));
        if a1.is_finite() && a2.is_finite() {
            out.push((
                "AP falls with the horizon (1 s above 2 s)".into(),
                Verdict::above(a1, a2),
                format!("{a1:.2} vs {a2:.2}"),
            ));
        }
    }
    out
}

/// The behaviour comparison: one row per crowd behaviour (its own sessions and model) with the
/// model and the baselines, and a plot of AP against the horizon per behaviour
/// (`ap_<behaviour>.png`).
pub fn write_behaviours(rows: &[(String, Value)], out: &Path) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let mut md = String::from(
        "# Crowd behaviours\n\nPer behaviour, its own simulated sessions (own warehouse, map and model): the network trained on all but the last session, scored on the last (dynamic channel, AP in %).\n\n",
    );
    let mut t = Table {
        head: [
            "behaviour",
            "predictor",
            "AP 1 s",
            "AP 2 s",
            "AP_tot",
            "MSE (1e-4)",
            "frames",
        ]
        .map(String::from)
        .to_vec(),
        rows: vec![],
    };
    let predictors = [
        "model",
        "constant_velocity",
        "static",
        "constant_velocity_annotated",
    ];
    for (name, e) in rows {
        for p in predictors
            .into_iter()
            .filter(|p| e["predictors"][*p].is_object())
        {
            let mut row = vec![name.clone()];
            row.extend(row_of(p.replace('_', " "), &e["predictors"][p]));
            row.push(e["frames"].to_string());
            t.rows.push(row);
        }
    }
    md.push_str(&t.markdown());
    for (name, e) in rows {
        let series: Vec<(String, Vec<(f64, f64)>)> = predictors
            .iter()
            .filter(|p| e["predictors"][**p].is_object())
            .map(|p| (p.to_string(), ap_series(&e["predictors"][*p])))
            .collect();
        let file = format!("ap_{name}.png");
        ap_chart(
            &out.join(&file),
            &format!("AP against the horizon: {name}"),
            &series,
        )?;
        let _ = writeln!(md, "\n![{name}]({file})");
    }
    write_markdown(out, &md)
}

/// Panels of a model's predictions on consecutive frames of a session: `panels.png` (the
/// middle frame) and `predictions.gif` (every frame, 0.1 s apart, shown at real time).
pub fn write_predictions(
    wh: &crate::warehouse::Warehouse,
    sc: &crate::sogm::SogmConfig,
    model_dir: &Path,
    session: &str,
    frames: usize,
    out: &Path,
) -> Result<Vec<PathBuf>, ReportError> {
    let bad = |msg: String| ReportError::Input {
        path: model_dir.display().to_string(),
        msg,
    };
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let net = super::sogm::Predictor::load(model_dir, sc).map_err(|e| bad(e.to_string()))?;
    let sc = &net.samples(sc);
    let src = crate::sogm::sample::SampleSource::load_for(wh, session, sc)
        .map_err(|e| bad(e.to_string()))?;
    let limits = crate::sogm::neighbour_limits(wh, &src, sc).map_err(|e| bad(e.to_string()))?;
    let valid = src.valid(sc);
    if valid.is_empty() {
        return Err(bad(format!(
            "session {session} has no frame with a full horizon"
        )));
    }
    let start = valid.len().saturating_sub(frames) / 2;
    let layer = super::panels::layer_2_5s(sc);
    let mut imgs = Vec::new();
    for &k in valid.iter().skip(start).take(frames.max(1)) {
        let s = src.sample(k, sc, 0, &limits, false);
        let probs = net.predict_calibrated(&s, sc.n_2d_layers);
        imgs.push(super::panels::panel(&s, &probs, layer));
    }
    let (png, gif) = (out.join("panels.png"), out.join("predictions.gif"));
    imgs[imgs.len() / 2]
        .save(&png)
        .map_err(|e| ReportError::Write {
            path: png.display().to_string(),
            msg: e.to_string(),
        })?;
    super::panels::write_gif(&imgs, &gif, 100).map_err(|msg| ReportError::Write {
        path: gif.display().to_string(),
        msg,
    })?;
    Ok(vec![png, gif])
}

/// What the report was built from and where it went.
#[derive(Debug, serde::Serialize)]
pub struct Written {
    pub markdown: PathBuf,
    pub html: PathBuf,
    pub pngs: Vec<PathBuf>,
}

/// A table as Markdown and as HTML.
struct Table {
    head: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn markdown(&self) -> String {
        let mut s = format!(
            "| {} |\n|{}\n",
            self.head.join(" | "),
            "---|".repeat(self.head.len())
        );
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }
    fn html(&self) -> String {
        let esc = |t: &str| t.replace('&', "&amp;").replace('<', "&lt;");
        let mut s = String::from("<table>\n<tr>");
        for h in &self.head {
            let _ = write!(s, "<th>{}</th>", esc(h));
        }
        s.push_str("</tr>\n");
        for r in &self.rows {
            s.push_str("<tr>");
            for c in r {
                let _ = write!(s, "<td>{}</td>", esc(c));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
        s
    }
}

/// Writes `report.md`, `report.html` and the plots into `out` from the JSON of
/// `sogm eval sogm` and, optionally, `sogm navigate` (whose episode PNGs, when `episodes_dir`
/// holds them, are linked), with the prediction `pictures` of `write_predictions` shown.
pub fn write(
    eval: &Path,
    navigate: Option<&Path>,
    episodes_dir: Option<&Path>,
    pictures: &[PathBuf],
    out: &Path,
) -> Result<Written, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let ev = read_json(eval)?;
    let preds = ev["predictors"]
        .as_object()
        .ok_or_else(|| ReportError::Input {
            path: eval.display().to_string(),
            msg: "no \"predictors\": write it with `sogm eval sogm --json`".into(),
        })?;
    // The paper's row order: learned models first, then the online baselines, then the
    // references that see the future, the bound last.
    let order = [
        "model",
        "2d_only",
        "constant_velocity",
        "static",
        "constant_velocity_annotated",
        "static_annotated",
        "true_future",
    ];
    let mut names: Vec<&String> = preds.keys().collect();
    names.sort_by_key(|n| order.iter().position(|o| o == n).unwrap_or(order.len()));
    let mut md = String::from("# sogm report\n\n");
    let mut html = String::from(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>sogm report</title>\n<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>\n<h1>sogm report</h1>\n",
    );
    let sessions = ev["sessions"].as_array().map_or(0, |a| a.len());
    let visible = ev["visible_share"].as_f64().map_or(String::new(), |v| {
        format!(" ({:.0}% of the cells)", 100.0 * v)
    });
    let intro = format!(
        "SOGM prediction on {} frame(s) of {} validation session(s): the dynamic channel only, average precision from 100 thresholds pooled over frames and pixels, AP at 1 s and 2 s (step indices 9 and 19), AP_tot the mean over the 30 steps, MSE in units of 1e-4 (reference section 4; it is the Brier score of the dynamic channel times 10^4). Beside them: the soft IoU (mean over the steps), AP_tot over the cells the sweep at t sees{visible} and over those it cannot, and the expected calibration error of the probabilities over ten bins. All in %.",
        ev["frames"], sessions
    );
    let _ = write!(
        md,
        "## SOGM prediction (paper Table I layout)\n\n{intro}\n\n"
    );
    let _ = write!(
        html,
        "<h2>SOGM prediction (paper Table I layout)</h2>\n<p>{intro}</p>\n"
    );
    let table = Table {
        head: [
            "predictor",
            "AP 1 s",
            "AP 2 s",
            "AP_tot",
            "MSE (1e-4)",
            "soft IoU",
            "AP_tot visible",
            "AP_tot occluded",
            "ECE",
        ]
        .map(String::from)
        .to_vec(),
        rows: names
            .iter()
            .map(|n| {
                let p = &preds[n.as_str()];
                let mut r = row_of(n.to_string(), p);
                r.extend(
                    ["soft_iou", "ap_tot_visible", "ap_tot_occluded", "ece"]
                        .map(|k| fmt1(num(&p[k]))),
                );
                r
            })
            .collect(),
    };
    md.push_str(&table.markdown());
    html.push_str(&table.html());
    // What each row is; the references read the annotation's labels, which ray tracing
    // derived from the whole session, future frames included.
    let mut legend = String::new();
    let mut legend_html = String::from("<ul>\n");
    for n in &names {
        let d = ev["descriptions"][n.as_str()]
            .as_str()
            .filter(|d| !d.is_empty())
            .unwrap_or_else(|| super::sogm::describe(n));
        if !d.is_empty() {
            let _ = writeln!(legend, "- `{n}`: {d}");
            let _ = writeln!(legend_html, "<li><code>{n}</code>: {d}</li>");
        }
    }
    legend_html.push_str("</ul>\n");
    if !legend.is_empty() {
        let _ = write!(md, "\n{legend}");
        html.push_str(&legend_html);
    }
    if let Some(iou) = ev["iou_3d"].as_object() {
        let parts: Vec<String> = iou
            .iter()
            .map(|(k, v)| {
                format!(
                    "{k} {}",
                    v.as_f64().map_or("-".into(), |x| format!("{x:.3}"))
                )
            })
            .collect();
        let line = format!(
            "3D segmentation IoU of the model's 3D head (level-0 points, uncertain left out): {}.",
            parts.join(", ")
        );
        let _ = write!(md, "\n{line}\n");
        let _ = write!(html, "<p>{line}</p>\n");
    }
    let mut pngs = Vec::new();
    // AP against the horizon (the bound is left out: it is 100 everywhere and flattens the rest).
    let shown: Vec<&&String> = names
        .iter()
        .filter(|n| n.as_str() != "true_future")
        .collect();
    let series: Vec<(String, Vec<(f64, f64)>)> = shown
        .iter()
        .map(|n| (n.to_string(), ap_series(&preds[n.as_str()])))
        .collect();
    let ap_png = out.join("ap_vs_time.png");
    ap_chart(
        &ap_png,
        "AP of the dynamic channel against the horizon",
        &series,
    )?;
    pngs.push(ap_png);
    for (key, label) in [("pr_1s", "1 s"), ("pr_2s", "2 s")] {
        let series: Vec<(String, Vec<(f64, f64)>)> = shown
            .iter()
            .map(|n| {
                let pts = preds[n.as_str()][key]
                    .as_array()
                    .map(|a| a.iter().map(|p| (num(&p[0]), num(&p[1]))).collect())
                    .unwrap_or_default();
                (n.to_string(), pts)
            })
            .collect();
        let png = out.join(format!("{key}.png"));
        line_chart(
            &png,
            &format!("Precision-recall at {label}"),
            "recall",
            "precision",
            0.0..1.0,
            0.0..1.02,
            &series,
        )?;
        pngs.push(png);
    }
    // Soft IoU against the horizon, and the reliability diagram (observed frequency against
    // mean prediction per bin; the diagonal is perfect calibration).
    let iou_series: Vec<(String, Vec<(f64, f64)>)> = shown
        .iter()
        .map(|n| {
            let pts = preds[n.as_str()]["soft_iou_per_step"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .enumerate()
                        .map(|(i, v)| ((i + 1) as f64 * 0.1, 100.0 * num(v)))
                        .collect()
                })
                .unwrap_or_default();
            (n.to_string(), pts)
        })
        .collect();
    let iou_png = out.join("soft_iou_vs_time.png");
    let top = iou_series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(1.0f64, f64::max)
        * 1.1;
    line_chart(
        &iou_png,
        "Soft IoU of the dynamic channel against the horizon",
        "time ahead (s)",
        "soft IoU (%)",
        0.0..3.05,
        0.0..top,
        &iou_series,
    )?;
    pngs.push(iou_png);
    let mut cal_series: Vec<(String, Vec<(f64, f64)>)> =
        vec![("perfect".into(), vec![(0.0, 0.0), (1.0, 1.0)])];
    cal_series.extend(shown.iter().map(|n| {
        let pts = preds[n.as_str()]["reliability"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter(|b| num(&b[2]) > 0.0)
                    .map(|b| (num(&b[0]), num(&b[1])))
                    .collect()
            })
            .unwrap_or_default();
        (n.to_string(), pts)
    }));
    let cal_png = out.join("calibration.png");
    line_chart(
        &cal_png,
        "Calibration of the dynamic probabilities",
        "mean predicted probability",
        "observed frequency",
        0.0..1.0,
        0.0..1.02,
        &cal_series,
    )?;
    pngs.push(cal_png);
    let figs = "![AP against the horizon](ap_vs_time.png)\n\n![Precision-recall at 1 s](pr_1s.png) ![Precision-recall at 2 s](pr_2s.png)\n\n![Soft IoU against the horizon](soft_iou_vs_time.png) ![Calibration](calibration.png)\n\n";
    md.push('\n');
    md.push_str(figs);
    html.push_str("<p><img src=\"ap_vs_time.png\"></p><p><img src=\"pr_1s.png\"> <img src=\"pr_2s.png\"></p><p><img src=\"soft_iou_vs_time.png\"> <img src=\"calibration.png\"></p>\n");
    if !pictures.is_empty() {
        let what = "Predictions against the truth (left: future steps merged, predicted probability in red, true future cells from cyan at t0 to green at 3 s; right: the layer at 2.5 s with the true contour in black; static cells grey):";
        let _ = write!(md, "{what}\n\n");
        let _ = write!(html, "<p>{what}</p>\n");
        for p in pictures {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let _ = write!(md, "![{name}]({name})\n\n");
            let _ = write!(html, "<p><img src=\"{name}\"></p>\n");
            pngs.push(p.clone());
        }
    }

    if let Some(nav_path) = navigate {
        let nav = read_json(nav_path)?;
        let rows = nav["rows"].as_array().ok_or_else(|| ReportError::Input {
            path: nav_path.display().to_string(),
            msg: "no \"rows\": write it with `sogm navigate --json`".into(),
        })?;
        let delay = nav["delay_s"]
            .as_f64()
            .map_or("each prediction's measured time".to_string(), |d| {
                format!("{:.0} ms", d * 1e3)
            });
        let intro = format!(
            "Closed-loop navigation in the simulator, {} people per episode, prediction delay {delay}. A collision is a person's body touching the robot's; a near miss is closer than 0.5 m; distances are surface to surface.",
            nav["actors"]
        );
        let _ = write!(md, "## Closed-loop navigation\n\n{intro}\n\n");
        let _ = write!(html, "<h2>Closed-loop navigation</h2>\n<p>{intro}</p>\n");
        let t = Table {
            head: [
                "planner",
                "behaviour",
                "episodes",
                "collision rate",
                "collisions / episode",
                "near misses / episode",
                "min distance (m)",
                "reached",
                "time to goal (s)",
                "path (m)",
                "ms / prediction",
            ]
            .map(String::from)
            .to_vec(),
            rows: rows
                .iter()
                .map(|r| {
                    vec![
                        r["planner"].as_str().unwrap_or("").to_string(),
                        r["behaviour"].as_str().unwrap_or("").to_string(),
                        r["episodes"].to_string(),
                        format!("{:.2}", num(&r["collision_rate"])),
                        format!("{:.2}", num(&r["collisions_per_episode"])),
                        format!("{:.2}", num(&r["near_misses_per_episode"])),
                        format!("{:.2}", num(&r["mean_min_distance_m"])),
                        format!("{:.2}", num(&r["success_rate"])),
                        fmt1(num(&r["mean_time_to_goal_s"])),
                        fmt1(num(&r["mean_path_length_m"])),
                        fmt1(num(&r["mean_prediction_ms"])),
                    ]
                })
                .collect(),
        };
        md.push_str(&t.markdown());
        html.push_str(&t.html());
        let mut behaviours: Vec<String> = rows
            .iter()
            .filter_map(|r| r["behaviour"].as_str().map(String::from))
            .collect();
        behaviours.dedup();
        let mut seen = std::collections::BTreeSet::new();
        behaviours.retain(|b| seen.insert(b.clone()));
        let mut planners: Vec<String> = rows
            .iter()
            .filter_map(|r| r["planner"].as_str().map(String::from))
            .collect();
        let mut seen = std::collections::BTreeSet::new();
        planners.retain(|p| seen.insert(p.clone()));
        for (key, title, file) in [
            (
                "near_misses_per_episode",
                "Near misses per episode",
                "navigate_near_misses.png",
            ),
            (
                "collisions_per_episode",
                "Collisions per episode",
                "navigate_collisions.png",
            ),
            (
                "mean_min_distance_m",
                "Mean minimum distance to people (m)",
                "navigate_min_distance.png",
            ),
        ] {
            let series: Vec<(String, Vec<f64>)> = planners
                .iter()
                .map(|p| {
                    (
                        p.clone(),
                        behaviours
                            .iter()
                            .map(|b| {
                                rows.iter()
                                    .find(|r| {
                                        r["planner"] == p.as_str() && r["behaviour"] == b.as_str()
                                    })
                                    .map_or(f64::NAN, |r| num(&r[key]))
                            })
                            .collect(),
                    )
                })
                .collect();
            let png = out.join(file);
            bar_chart(&png, title, "", &behaviours, &series)?;
            let _ = write!(md, "\n![{title}]({file})\n");
            let _ = write!(html, "<p><img src=\"{file}\"></p>\n");
            pngs.push(png);
        }
        if let Some(dir) = episodes_dir {
            let mut eps: Vec<PathBuf> = std::fs::read_dir(dir)
                .map(|r| {
                    r.filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.extension().is_some_and(|x| x == "png"))
                        .collect()
                })
                .unwrap_or_default();
            eps.sort();
            if !eps.is_empty() {
                md.push_str("\nEpisodes (paths: static blue, constant velocity orange, SOGM green, oracle purple, the truth-fed references paler; contacts red; start and goal gold):\n\n");
                html.push_str("<p>Episodes (paths: static blue, constant velocity orange, SOGM green, oracle purple, the truth-fed references paler; contacts red; start and goal gold):</p>\n");
                // Two of each behaviour (names are episode-<behaviour>-<seed>.png).
                let behaviour = |p: &PathBuf| {
                    p.file_name()
                        .map(|n| {
                            n.to_string_lossy()
                                .split('-')
                                .nth(1)
                                .unwrap_or("")
                                .to_string()
                        })
                        .unwrap_or_default()
                };
                let mut per: std::collections::BTreeMap<String, usize> = Default::default();
                eps.retain(|p| {
                    let n = per.entry(behaviour(p)).or_default();
                    *n += 1;
                    *n <= 2
                });
                for p in &eps {
                    let name = p
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    let dst = out.join(&name);
                    if p != &dst {
                        std::fs::copy(p, &dst).map_err(|e| ReportError::Write {
                            path: dst.display().to_string(),
                            msg: e.to_string(),
                        })?;
                    }
                    let _ = write!(md, "![{name}]({name}) ");
                    let _ = write!(html, "<img src=\"{name}\" width=\"32%\"> ");
                    pngs.push(dst);
                }
                md.push('\n');
            }
        }
    }
    html.push_str("</body></html>\n");
    let (mp, hp) = (out.join("report.md"), out.join("report.html"));
    for (p, text) in [(&mp, &md), (&hp, &html)] {
        std::fs::write(p, text).map_err(|e| ReportError::Write {
            path: p.display().to_string(),
            msg: e.to_string(),
        })?;
    }
    Ok(Written {
        markdown: mp,
        html: hp,
        pngs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, model: f64, cv: f64, st: f64, a1: f64, a2: f64) -> (String, Value) {
        let p = |v: f64| serde_json::json!({ "ap_tot": v, "ap_1s": a1, "ap_2s": a2 });
        (
            name.to_string(),
            serde_json::json!({ "predictors": { "model": p(model), "constant_velocity": p(cv), "static": p(st) } }),
        )
    }

    #[test]
    fn orderings_say_which_of_the_papers_expectations_hold() {
        let rows = vec![
            row("base [train]", 30.0, 10.0, 5.0, 40.0, 20.0),
            row("2D-only (past grids)", 20.0, 10.0, 5.0, 0.0, 0.0),
            row("GT-Mask", 31.0, 10.0, 5.0, 0.0, 0.0),
            row("No Mask", 12.0, 10.0, 5.0, 0.0, 0.0),
            row("shared weights", 11.0, 10.0, 5.0, 0.0, 0.0),
            row("flow", 35.0, 10.0, 5.0, 0.0, 0.0),
            row("flow + tracker input", 12.0, 10.0, 5.0, 0.0, 0.0),
        ];
        let got: Vec<(String, Verdict)> = orderings(&rows)
            .into_iter()
            .map(|(w, h, _)| (w, h))
            .collect();
        use Verdict::{Fails, Holds, TooClose};
        let expect = [
            ("every network row above static (AP_tot)", Holds),
            ("3D-2D above 2D-only (AP_tot)", Holds),
            ("2D-only above constant velocity (AP_tot)", Holds),
            ("constant velocity above static (AP_tot)", Holds),
            ("Active-Mask at least GT-Mask", Fails),
            ("Active-Mask at least No Mask", Holds),
            ("shared weights lowest of the networks", Holds),
            ("flow above the paper's blocks (AP_tot)", Holds),
            (
                "flow + tracker input above constant velocity (AP_tot)",
                Holds,
            ),
            ("AP falls with the horizon (1 s above 2 s)", Holds),
        ];
        assert_eq!(got, expect.map(|(w, h)| (w.to_string(), h)).to_vec());
        // Networks that all sit near 0 cannot be ranked: 0.03 against 0.01 is undecided, and
        // a tie satisfies "at least".
        let flat = vec![
            row("base [train]", 0.01, 9.0, 1.8, 0.0, 0.0),
            row("2D-only (past grids)", 0.03, 9.0, 1.8, 0.0, 0.0),
            row("No Mask", 0.02, 9.0, 1.8, 0.0, 0.0),
        ];
        let got: Vec<Verdict> = orderings(&flat).into_iter().map(|c| c.1).collect();
        assert_eq!(got, [Fails, TooClose, Fails, Holds, Holds, TooClose]);
        // Unscored (NaN) or missing rows leave their checks out.
        let few = vec![row("base [train]", f64::NAN, 10.0, 5.0, f64::NAN, 1.0)];
        let got: Vec<String> = orderings(&few).into_iter().map(|c| c.0).collect();
        assert_eq!(got, ["constant velocity above static (AP_tot)"]);
    }
}
