//! `sogm report`: Markdown and HTML with the paper's table layout (section IV, Table I: AP at
//! 1 s and 2 s, AP_tot and MSE per predictor), PNG plots of AP against the horizon and of the
//! precision-recall curves, and the closed-loop navigation table with its plots.
//!
//! The report reads what the other commands print with `--json` (`sogm eval sogm`,
//! `sogm navigate`), so it can be rebuilt from stored results without rerunning a model.
//! Text in the plots uses the font `plot` compiles in, so a machine without fonts draws the
//! same pictures.
//!
//! This module writes the report itself (`write`); beside it are the plots (`plots`), the
//! tables and their cells (`table`), the reports comparing trained models (`comparison`) with
//! the paper's orderings (`orderings`), and the prediction panels (`predictions`).

mod comparison;
mod orderings;
mod plots;
mod predictions;
mod table;

pub use comparison::{Heading, write_ablation, write_behaviours};
pub use orderings::{Verdict, orderings};
pub use plots::curve_png;
pub use predictions::write_predictions;

use plots::{ap_chart, ap_series, bar_chart, line_chart};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use table::{Table, fmt1, num, row_of};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {msg}")]
    Input { path: String, msg: String },
    #[error("{path}: {msg}")]
    Write { path: String, msg: String },
    #[error("plot {0}")]
    Plot(String),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
}

impl From<crate::plot::PlotError> for ReportError {
    fn from(e: crate::plot::PlotError) -> ReportError {
        match e {
            crate::plot::PlotError::Plot(m) => ReportError::Plot(m),
            crate::plot::PlotError::Write { path, msg } => ReportError::Write { path, msg },
        }
    }
}

fn read_json(path: &Path) -> Result<Value, ReportError> {
    let bad = |msg: String| ReportError::Input {
        path: path.display().to_string(),
        msg,
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| bad(format!("not the JSON of `sogm ... --json`: {e}")))
}

/// What the report was built from and where it went.
#[derive(Debug, serde::Serialize)]
pub struct Written {
    pub markdown: PathBuf,
    pub html: PathBuf,
    pub pngs: Vec<PathBuf>,
}

/// The report's predictors in the paper's row order: learned models first, then the online
/// baselines, then the references that see the future, the bound last.
pub(super) const PREDICTORS: [&str; 7] = [
    "model",
    "2d_only",
    "constant_velocity",
    "static",
    "constant_velocity_annotated",
    "static_annotated",
    "true_future",
];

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
    let ev = crate::eval::sogm::SogmEval::read(eval)?;
    let preds = &ev.predictors;
    let mut names: Vec<&String> = preds.keys().collect();
    names.sort_by_key(|n| {
        PREDICTORS
            .iter()
            .position(|o| o == n)
            .unwrap_or(PREDICTORS.len())
    });
    let mut md = String::from("# sogm report\n\n");
    let mut html = String::from(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>sogm report</title>\n<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>\n<h1>sogm report</h1>\n",
    );
    let sessions = ev.sessions.len();
    // An evaluation stored before the share was measured says nothing of it.
    let visible = if ev.visible_share.is_finite() {
        format!(" ({:.0}% of the cells)", 100.0 * ev.visible_share)
    } else {
        String::new()
    };
    let intro = format!(
        "SOGM prediction on {} frame(s) of {} validation session(s): the dynamic channel only, average precision from 100 thresholds pooled over frames and pixels, AP at 1 s and 2 s (step indices 9 and 19), AP_tot the mean over the 30 steps, MSE in units of 1e-4 (reference section 4; it is the Brier score of the dynamic channel times 10^4). Beside them: the soft IoU (mean over the steps), AP_tot over the cells the sweep at t sees{visible} and over those it cannot, and the expected calibration error of the probabilities over ten bins. All in %.",
        ev.frames, sessions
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
                let mut r = row_of(n.to_string(), Some(p));
                r.extend([p.soft_iou, p.ap_tot_visible, p.ap_tot_occluded, p.ece].map(fmt1));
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
        let d = ev
            .descriptions
            .get(n.as_str())
            .map(String::as_str)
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
    if let Some(iou) = &ev.iou_3d {
        let parts: Vec<String> = iou
            .iter()
            .map(|(k, v)| {
                let x = if v.is_finite() {
                    format!("{v:.3}")
                } else {
                    "-".into()
                };
                format!("{k} {x}")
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
    type Curve = fn(&crate::eval::sogm::PredictorScore) -> &[[f64; 2]];
    let curves: [(&str, &str, Curve); 2] = [
        ("pr_1s", "1 s", |p| &p.pr_1s),
        ("pr_2s", "2 s", |p| &p.pr_2s),
    ];
    for (key, label, curve) in curves {
        let series: Vec<(String, Vec<(f64, f64)>)> = shown
            .iter()
            .map(|n| {
                let pts = curve(&preds[n.as_str()])
                    .iter()
                    .map(|p| (p[0], p[1]))
                    .collect();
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
            let pts = preds[n.as_str()]
                .soft_iou_per_step
                .iter()
                .enumerate()
                .map(|(i, v)| ((i + 1) as f64 * 0.1, 100.0 * v))
                .collect();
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
        let pts = preds[n.as_str()]
            .reliability
            .iter()
            .filter(|b| b[2] > 0.0)
            .map(|b| (b[0], b[1]))
            .collect();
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
