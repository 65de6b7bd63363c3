//! Reports of several trained models side by side, one row each on the same validation
//! frames (paper section IV, Table I rows): the ablation table with the paper's orderings
//! checked, and the crowd-behaviour comparison, each with AP against the horizon.

use super::ReportError;
use super::orderings::orderings;
use super::plots::{ap_chart, ap_series};
use super::table::{Table, row_of};
use crate::eval::sogm::SogmEval;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The title and first paragraph of a table of rows (`write_ablation`).
pub struct Heading<'a> {
    pub title: &'a str,
    pub intro: &'a str,
}

/// The ablation table (paper Table I rows: one trained model each, same validation frames)
/// and their AP against the horizon, into `out/report.md` and `out/ap_vs_time.png`.

pub fn write_ablation(
    rows: &[(String, SogmEval)],
    out: &Path,
    heading: &Heading<'_>,
) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let mut md = format!("# {}\n\n{}\n\n", heading.title, heading.intro);
    let mut t = Table {
        head: ["row", "AP 1 s", "AP 2 s", "AP_tot", "MSE (1e-4)"]
            .map(String::from)
            .to_vec(),
        rows: vec![],
    };
    for (name, e) in rows {
        t.rows.push(row_of(name.clone(), e.model()));
    }
    if let Some((_, e)) = rows.first() {
        for b in [
            "constant_velocity",
            "static",
            "constant_velocity_annotated",
            "static_annotated",
        ] {
            if let Some(s) = e.score(b) {
                t.rows.push(row_of(format!("baseline: {b}"), Some(s)));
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
        .map(|(n, e)| (n.clone(), e.model().map_or_else(Vec::new, ap_series)))
        .collect();
    ap_chart(
        &out.join("ap_vs_time.png"),
        &format!("AP against the horizon: {}", heading.title),
        &series,
    )?;
    write_markdown(out, &md)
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

/// The behaviour comparison: one row per crowd behaviour (its own sessions and model) with the
/// model and the baselines, and a plot of AP against the horizon per behaviour
/// (`ap_<behaviour>.png`).
pub fn write_behaviours(rows: &[(String, SogmEval)], out: &Path) -> Result<PathBuf, ReportError> {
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
        for (p, s) in predictors
            .into_iter()
            .filter_map(|p| e.score(p).map(|s| (p, s)))
        {
            let mut row = vec![name.clone()];
            row.extend(row_of(p.replace('_', " "), Some(s)));
            row.push(e.frames.to_string());
            t.rows.push(row);
        }
    }
    md.push_str(&t.markdown());
    for (name, e) in rows {
        let series: Vec<(String, Vec<(f64, f64)>)> = predictors
            .iter()
            .filter_map(|p| e.score(p).map(|s| (p.to_string(), ap_series(s))))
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
