//! `checkpoint.json`, the record beside a model folder's weights (`checkpoint.safetensors`):
//! how far training went (`epochs_done`, the last epoch's report), the network's settings,
//! and, for a run that chose its checkpoint on selection sessions, the choice and the Platt
//! calibration of its dynamic-channel probabilities. Training writes it after every epoch and
//! reads it to resume; evaluation, the registry and the shipped model's card read it through
//! `CheckpointRecord::read` alone.

use super::ModelConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
#[error("checkpoint {path}: {msg}")]
pub struct CheckpointError {
    pub path: String,
    pub msg: String,
}

/// What one training epoch did (a line of `epochs.jsonl`, and the `last` of `checkpoint.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub loss: f64,
    pub loss_init: f64,
    pub loss_prop: f64,
    pub loss_3d: f64,
    pub samples_per_s: f64,
    pub lr: f64,
    /// Samples trained on up to the end of this epoch, and the wall seconds of those training
    /// steps (validation left out), both counted across resumes: the learning curve's axes.
    #[serde(default)]
    pub samples_seen: usize,
    #[serde(default)]
    pub train_seconds: f64,
    /// Dynamic AP_tot of this epoch's checkpoint on the held-out sessions (none held out: None).
    pub val_ap_tot: Option<f64>,
    /// AP of the t = 0 head against the present dynamic map on the same frames.
    pub val_ap_now: Option<f64>,
    /// Dynamic AP_tot of this epoch's checkpoint on the selection sessions (none: None).
    #[serde(default)]
    pub select_ap_tot: Option<f64>,
}

/// The checkpoint a run with selection sessions ends with: `epoch` None is the starting weights
/// of a fine-tune (training did not beat them), and its AP_tot on the selection sessions.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Selected {
    pub epoch: Option<usize>,
    pub select_ap_tot: f64,
    /// The selection score of the starting weights of a fine-tune, for comparison.
    pub start_select_ap_tot: Option<f64>,
}

/// Platt scaling per future step (`[a, b]`, step 1 first): `p' = sigmoid(a * logit(p) + b)`,
/// with the sessions it was fitted on (`eval::calibration` fits it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Calibration {
    pub steps: Vec<[f64; 2]>,
    /// The sessions the fit read (held out from training and from the evaluation).
    pub sessions: Vec<String>,
    /// Mean log loss per cell on those sessions before and after (the fit's own measure).
    pub log_loss_before: f64,
    pub log_loss_after: f64,
}

impl Calibration {
    /// Maps the probabilities of future step `step` (0: the first step ahead) in place.
    pub fn apply(&self, step: usize, probs: &mut [f32]) {
        let Some(&[a, b]) = self.steps.get(step) else {
            return;
        };
        for p in probs {
            // Unclamped logit here: the fit's histogram clamps only to bound its bins.
            let q = f64::from(*p).clamp(1e-12, 1.0 - 1e-12);
            *p = sigmoid(a * (q / (1.0 - q)).ln() + b) as f32;
        }
    }
}

pub(crate) fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// The contents of `checkpoint.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointRecord {
    pub epochs_done: usize,
    pub last: EpochReport,
    pub model: ModelConfig,
    /// Absent until a run with selection sessions finishes.
    #[serde(default)]
    pub selected: Option<Selected>,
    #[serde(default)]
    pub calibration: Option<Calibration>,
}

impl CheckpointRecord {
    pub const FILE: &'static str = "checkpoint.json";

    /// The record of the model folder `dir`.
    pub fn read(dir: &Path) -> Result<CheckpointRecord, CheckpointError> {
        let path = dir.join(Self::FILE);
        let err = |msg: String| CheckpointError {
            path: path.display().to_string(),
            msg,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| {
            err(if e.kind() == std::io::ErrorKind::NotFound {
                format!("{e}: not a model folder; train a model first (sogm train --out DIR)")
            } else {
                e.to_string()
            })
        })?;
        serde_json::from_str(&text)
            .map_err(|e| err(format!("{e}: not a checkpoint record sogm wrote")))
    }

    /// Writes the record into `dir`, beside and renamed over, so a kill never leaves half of it.
    pub fn write(&self, dir: &Path) -> Result<(), CheckpointError> {
        let path = dir.join(Self::FILE);
        let err = |p: &Path, e: String| CheckpointError {
            path: p.display().to_string(),
            msg: e,
        };
        let text = serde_json::to_string(self).map_err(|e| err(&path, e.to_string()))?;
        crate::warehouse::replace(&path, text).map_err(|(p, e)| err(&p, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_record_reads_and_a_broken_one_is_named() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("pretrained/office-flow");
        let rec = CheckpointRecord::read(&shipped).expect("the shipped checkpoint.json");
        assert!(rec.epochs_done > 0 && rec.last.samples_seen > 0);
        assert!(rec.calibration.is_some(), "the shipped model is calibrated");
        let dir = tempfile::tempdir().expect("tmp");
        rec.write(dir.path()).expect("write");
        let again = CheckpointRecord::read(dir.path()).expect("read back");
        assert_eq!(again.epochs_done, rec.epochs_done);
        assert_eq!(again.calibration, rec.calibration);
        std::fs::write(dir.path().join("checkpoint.json"), "{\"epochs_done\": 1}").expect("w");
        let e = CheckpointRecord::read(dir.path()).expect_err("a record without its fields");
        assert!(e.to_string().contains("checkpoint.json"), "{e}");
        let e = CheckpointRecord::read(&dir.path().join("nothing")).expect_err("no folder");
        assert!(e.to_string().contains("train a model first"), "{e}");
    }
}
