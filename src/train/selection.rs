//! Choosing the checkpoint a run ends with on the selection sessions (`select_sessions`): the
//! best one so far kept as `best.safetensors` and `best.json` across resumes, and, at the end,
//! the choice made the run's checkpoint with its Platt calibration (`eval::calibration`).

use super::atomic::{copy_atomic, write_atomic};
use super::{TrainConfig, TrainError};
use crate::model::checkpoint::CheckpointRecord;
pub use crate::model::checkpoint::Selected;

/// `best.json` of a run folder: the selection's choice so far (None before the first).
pub(super) fn read_best(dir: &std::path::Path) -> Result<Option<Selected>, TrainError> {
    let path = dir.join("best.json");
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| TrainError::Checkpoint {
                path: path.display().to_string(),
                msg: format!("{e}: delete it to forget the selection"),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(TrainError::Checkpoint {
            path: path.display().to_string(),
            msg: e.to_string(),
        }),
    }
}

/// Keeps `weights` as `best.safetensors` and the choice as `best.json` (weights first: a
/// `best.json` always describes the weights beside it).
pub(super) fn keep_best(
    dir: &std::path::Path,
    weights: &std::path::Path,
    b: &Selected,
) -> Result<(), TrainError> {
    copy_atomic(weights, &dir.join("best.safetensors"))?;
    write_atomic(&dir.join("best.json"), &serde_json::json!(b).to_string())
}

/// Ends a run with selection sessions: the chosen weights become `checkpoint.safetensors` (the
/// last epoch's are kept as `last.safetensors`), then, with `cfg.calibrate`, Platt scaling is
/// fitted on the raw probabilities of the selection sessions (`score` evaluates a model folder
/// there) and stored with the choice in `checkpoint.json`. Running it again gives the same
/// files, so a run killed here finishes on resume.
pub(super) fn finish_selection(
    dir: &std::path::Path,
    ckpt: &std::path::Path,
    best: Option<&Selected>,
    cfg: &TrainConfig,
    score: impl Fn(&std::path::Path) -> Result<crate::eval::sogm::SogmEval, TrainError>,
) -> Result<Option<crate::eval::calibration::Calibration>, TrainError> {
    let Some(best) = best else {
        return Ok(None);
    };
    if best.epoch.is_none_or(|e| e + 1 != cfg.epochs) {
        let last = dir.join("last.safetensors");
        if !last.exists() {
            copy_atomic(ckpt, &last)?;
        }
        copy_atomic(&dir.join("best.safetensors"), ckpt)?;
    }
    let calibration = if cfg.calibrate {
        let ev = score(dir)?;
        ev.model_logits
            .filter(|h| !h.is_empty())
            .map(|h| crate::eval::calibration::Calibration::fit(&h, &ev.sessions))
    } else {
        None
    };
    let mut rec = CheckpointRecord::read(dir)?;
    rec.selected = Some(best.clone());
    rec.calibration = calibration.clone();
    rec.write(dir)?;
    Ok(calibration)
}
