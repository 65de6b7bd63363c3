//! A model folder's learning curve, `epochs.jsonl`: the epoch reports of a run appended as it
//! trains and read back for plots and shipping.

use super::{EpochReport, TrainError};

/// `epochs.jsonl` in a model folder: one epoch report per line, across resumes (a resume drops
/// the lines of the epochs it redoes), so a run's whole learning curve stays beside it.
pub(super) struct Curve {
    path: std::path::PathBuf,
}

impl Curve {
    pub(super) fn open(dir: &std::path::Path, start: usize) -> Result<Curve, TrainError> {
        let path = dir.join("epochs.jsonl");
        let err = |e: std::io::Error| TrainError::Checkpoint {
            path: path.display().to_string(),
            msg: e.to_string(),
        };
        let kept: Vec<String> = match std::fs::read_to_string(&path) {
            Ok(text) => text
                .lines()
                .filter(|l| serde_json::from_str::<EpochReport>(l).is_ok_and(|e| e.epoch < start))
                .map(String::from)
                .collect(),
            Err(_) => vec![],
        };
        let body: String = kept.iter().map(|l| format!("{l}\n")).collect();
        crate::warehouse::replace(&path, body).map_err(|(_, e)| err(e))?;
        Ok(Curve { path })
    }

    pub(super) fn append(&mut self, r: &EpochReport) -> Result<(), TrainError> {
        use std::io::Write;
        let err = |e: String| TrainError::Checkpoint {
            path: self.path.display().to_string(),
            msg: e,
        };
        let line = serde_json::to_string(r).map_err(|e| err(e.to_string()))?;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)
            .map_err(|e| err(e.to_string()))?;
        writeln!(f, "{line}").map_err(|e| err(e.to_string()))
    }
}

/// A model folder's learning curve (`epochs.jsonl`), oldest epoch first.
pub fn learning_curve(dir: &std::path::Path) -> Vec<EpochReport> {
    std::fs::read_to_string(dir.join("epochs.jsonl"))
        .map(|t| {
            t.lines()
                .filter_map(|l| serde_json::from_str(l).ok())
                .collect()
        })
        .unwrap_or_default()
}
