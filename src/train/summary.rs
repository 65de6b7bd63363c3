//! What `sogm train` reports of a run: a log line per epoch, and the trained model's id, last
//! validation and checkpoint.

use super::{EpochReport, TrainReport};
use serde::Serialize;
use std::path::Path;

/// The summary of one training run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// The registry id of the trained weights.
    pub model_id: String,
    pub epochs: Vec<EpochReport>,
    pub samples_per_s: Option<f64>,
    /// The last epoch's validation AP_tot on the held-out sessions.
    pub val_ap_tot: Option<f64>,
    pub val_sessions: Vec<String>,
    pub samples: usize,
    pub snapshot: Option<String>,
    pub checkpoint: String,
    pub resumed_from_epoch: Option<usize>,
    pub optimizer_restored: Option<bool>,
}

impl TrainSummary {
    /// The summary of `r`, trained on `snapshot` into the model folder `dir`.
    pub fn new(
        r: TrainReport,
        snapshot: Option<String>,
        dir: &Path,
    ) -> Result<TrainSummary, crate::warehouse::registry::RegistryError> {
        let last = r.epochs.last();
        Ok(TrainSummary {
            model_id: crate::warehouse::registry::weights_id(dir)?,
            samples_per_s: last.map(|e| e.samples_per_s),
            // Validation ran after every epoch on the held-out sessions.
            val_ap_tot: last.and_then(|e| e.val_ap_tot),
            epochs: r.epochs,
            val_sessions: r.val_sessions,
            samples: r.samples,
            snapshot,
            checkpoint: r.checkpoint,
            resumed_from_epoch: r.resumed_from_epoch,
            optimizer_restored: r.optimizer_restored,
        })
    }
}

impl EpochReport {
    /// What training logs after this epoch.
    pub fn log_line(&self) -> String {
        let val = self
            .val_ap_tot
            .map_or(String::new(), |v| format!(", validation AP_tot {v:.2}"));
        let now = self
            .val_ap_now
            .map_or(String::new(), |v| format!(", AP now {v:.1}"));
        format!(
            "train: epoch {} loss {:.4} (init {:.4}, propagation {:.4}, 3D {:.4}) {:.2} samples/s lr {:.5}{val}{now}",
            self.epoch,
            self.loss,
            self.loss_init,
            self.loss_prop,
            self.loss_3d,
            self.samples_per_s,
            self.lr
        )
    }
}
