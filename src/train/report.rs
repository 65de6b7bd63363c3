//! What a training run reports: one record per epoch (losses, throughput, validation and
//! selection scores; a line of `epochs.jsonl` and the `last` of `checkpoint.json`), and the run's
//! whole account.

pub use crate::model::checkpoint::EpochReport;
use crate::model::checkpoint::Selected;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub epochs: Vec<EpochReport>,
    pub checkpoint: String,
    pub resumed_from_epoch: Option<usize>,
    /// On resume: whether the optimiser's momentum was restored from `optimizer.bpk` (false for
    /// a checkpoint written before it was saved, where the run then differs from an
    /// uninterrupted one).
    pub optimizer_restored: Option<bool>,
    pub samples: usize,
    /// The held-out sessions validated on after each epoch.
    pub val_sessions: Vec<String>,
    /// The held-out sessions the final checkpoint was chosen on (`select_sessions`).
    pub select_sessions: Vec<String>,
    /// What the selection chose, when there are selection sessions.
    pub selected: Option<Selected>,
    /// The calibration fitted on the selection sessions.
    pub calibration: Option<crate::eval::calibration::Calibration>,
    /// The last epoch's validation in full: the final checkpoint evaluated on `val_sessions`,
    /// which the eval stage right after would compute again (not serialised: the eval stage
    /// records it).
    #[serde(skip)]
    pub final_validation: Option<crate::eval::sogm::SogmEval>,
}
