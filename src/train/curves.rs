//! Learning curves of several model folders (their `epochs.jsonl`) in one PNG, with
//! horizontal reference levels (`sogm plot curves`).

use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum CurvesError {
    #[error(transparent)]
    Report(#[from] crate::eval::report::ReportError),
    #[error("{0}")]
    Usage(String),
}

/// One run's points: validation AP_tot against the x axis.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// The picture and the runs drawn in it.
#[derive(Debug, Clone, Serialize)]
pub struct Curves {
    pub png: PathBuf,
    pub runs: Vec<Curve>,
}

/// What to draw, as `NAME=MODEL_DIR` runs and `NAME=AP_TOT` reference lines.
#[derive(Debug, Clone)]
pub struct CurvesRequest {
    pub runs: Vec<String>,
    pub lines: Vec<String>,
    /// Training seconds on the x axis instead of samples seen.
    pub seconds: bool,
    pub title: String,
    pub out: PathBuf,
}

fn split(s: &str, what: &str) -> Result<(String, String), CurvesError> {
    s.split_once('=')
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .ok_or_else(|| CurvesError::Usage(format!("{what} {s:?}: expected NAME=VALUE")))
}

/// Draws the learning curves `r` asks for.
pub fn plot(r: &CurvesRequest) -> Result<Curves, CurvesError> {
    let mut series = Vec::new();
    let mut runs = Vec::new();
    for run in &r.runs {
        let (name, dir) = split(run, "--run")?;
        let curve = super::learning_curve(Path::new(&dir));
        if curve.is_empty() {
            return Err(CurvesError::Usage(format!(
                "--run {run}: no epochs.jsonl in {dir} (a model folder of `sogm train --out`)"
            )));
        }
        let points: Vec<(f64, f64)> = curve
            .iter()
            .filter_map(|e| {
                let at = if r.seconds {
                    e.train_seconds
                } else {
                    e.samples_seen as f64
                };
                e.val_ap_tot.map(|v| (at, v))
            })
            .collect();
        runs.push(Curve {
            name: name.clone(),
            points: points.clone(),
        });
        series.push((name, points));
    }
    let right = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    for l in &r.lines {
        let (name, v) = split(l, "--line")?;
        let v: f64 = v
            .parse()
            .map_err(|_| CurvesError::Usage(format!("--line {l}: {v:?} is not a number")))?;
        series.push((name, vec![(0.0, v), (right, v)]));
    }
    let x_desc = if r.seconds {
        "training seconds (2 cores)"
    } else {
        "samples seen"
    };
    crate::eval::report::curve_png(&r.out, &r.title, x_desc, &series)?;
    Ok(Curves {
        png: r.out.clone(),
        runs,
    })
}
