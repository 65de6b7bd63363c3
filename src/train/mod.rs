//! `sogm train`: trains the network on samples of the annotated sessions (reference section 3.5
//! loss, 3.6 optimiser): BCE with logits on the t = 0 and merged maps, plus 50 x the mean over
//! the future steps of the masked BCE (masks: none, GT-Mask, Active-Mask); SGD with momentum
//! 0.98, lr 1e-2 decayed by 0.1^(1/120) per epoch, weight decay 1e-3, gradient clipping by value
//! at 100. A checkpoint (weights, and the optimiser's momentum in `optimizer.bpk`) is written
//! after every epoch and a killed run resumes from it where an uninterrupted run would be.
//!
//! The network is the KPConv back-end projected into the 2D front-end (`model::SogmNet`), or,
//! with `model.kpconv = false`, the front-end alone on past occupancy grids (the 2D-only
//! baseline).

mod atomic;
mod average;
mod config;
pub(crate) mod curves;
mod epoch_log;
mod gradients;
mod loss;
mod report;
mod run;
mod selection;
mod split;
pub(crate) mod summary;

pub use crate::batch::{Batch, batch};
pub use config::{Mask, OptimizerKind, TrainConfig};
pub use epoch_log::learning_curve;
pub use gradients::{batch_gradients, gradient_pool, initialise, optimizer, with_stable_ids};
pub use loss::loss;
pub use report::{EpochReport, TrainReport};
pub use run::train;
pub use selection::Selected;
pub use split::{Split, held_out, split};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Sogm(#[from] crate::sogm::SogmError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error("{0}")]
    Usage(String),
    /// The sessions are annotated but too short to hold one sample: the only case in which a
    /// pipeline skips training instead of failing.
    #[error("{0}")]
    NoSamples(String),
    #[error("validation on the held-out sessions: {0}")]
    Validation(String),
}

impl From<crate::model::checkpoint::CheckpointError> for TrainError {
    fn from(e: crate::model::checkpoint::CheckpointError) -> TrainError {
        TrainError::Checkpoint {
            path: e.path,
            msg: e.msg,
        }
    }
}
