//! The `[train]` settings of a pipeline file: the network, the schedule, the optimiser and the
//! loss (reference section 3.5 loss, 3.6 optimiser), the sessions held out and the starting
//! weights. Defaults are the reference's values except where a field says otherwise.

use crate::model::ModelConfig;
use serde::{Deserialize, Serialize};

/// Loss masks of the future steps (reference `loss2D_version` 0, 1, 2).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Mask {
    None,
    Gt,
    Active,
}

/// The optimiser: the reference's SGD, or Adam (not in the reference; it learns faster within
/// the few thousand samples a CPU run affords).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum OptimizerKind {
    Sgd,
    Adam,
}

impl OptimizerKind {
    /// The learning rate a run starts from when none is given: the reference's 1e-2 for SGD,
    /// the usual 1e-3 for Adam.
    pub fn default_lr(self) -> f64 {
        match self {
            OptimizerKind::Sgd => 1e-2,
            OptimizerKind::Adam => 1e-3,
        }
    }
}

/// Training settings (`[train]` in a pipeline file).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub epochs: usize,
    /// Steps per epoch (reference epoch_steps 500): an epoch serves `steps_per_epoch * batch`
    /// samples.
    pub steps_per_epoch: usize,
    /// Most samples per step (reference batch_num 6; 2 here for the CPU).
    pub batch: usize,
    /// Level-0 point budget per step (0: exactly `batch` samples per step). Consecutive
    /// samples join a step while their points fit, so the step's memory and time are bounded
    /// whatever the clouds' sizes (`sogm::sample::BatchRule` gives the reasoning).
    pub batch_points: usize,
    pub optimizer: OptimizerKind,
    /// Learning rate (reference 1e-2 with SGD; 1e-3 is the usual start for Adam).
    pub lr: f64,
    pub lr_decay_per_epoch: f64,
    pub momentum: f64,
    pub weight_decay: f64,
    pub grad_clip_value: f32,
    /// Decay per optimiser step of the moving average of the weights that the run validates,
    /// chooses among and saves as its model (`train::average`; not in the reference). 0 turns
    /// it off: the model is the last step's weights, as in the reference. The average spans
    /// about `1 / (1 - decay)` steps. Left out of the serialised settings when 0, so the stage
    /// keys of runs without it stay those of the code before it.
    #[serde(skip_serializing_if = "is_zero")]
    pub average_decay: f64,
    pub prop_weight: f64,
    /// Train the 3D head too (reference weight 1); off for the "no 3D loss" ablation.
    pub loss_3d: bool,
    pub mask: Mask,
    /// Random negatives per positive in the masks (reference neg_pos_ratio 1.0).
    pub neg_pos_ratio: f32,
    /// Weight of the BCE at occupied cells of the dynamic channel, in every 2D loss. Default 20;
    /// the reference uses 1 (its later Simulator branch weighs the dynamic class 2x). People
    /// fill about ten of the 9,025 cells of a map, and with weight 1 the 3D-2D network learnt
    /// to keep every dynamic probability under 0.01, where the AP thresholds start, within a
    /// CPU run's 1,800 samples (validation AP_tot 0.17, present AP 0.1%, although its 3D head
    /// found the people: IoU 0.80); with 20 it beat the static baseline with each of three seeds
    /// (AP_tot 2.58 after 1,500 samples with seed 0, 2.42 and 2.38 after 3,000 with seeds 1 and
    /// 2, against 1.42; BENCHMARKS.md, "Training at CPU scale").
    pub dynamic_weight: f32,
    /// Weight of the flow head's velocity loss against the annotation's people (squared error
    /// in (m/s)^2 where a person is at t; `sogm::sample::SampleSource::motion`). The future's
    /// loss alone teaches the velocity only through the splat's bilinear weights, a gradient
    /// of a cell or so; this tells it the answer. 0 turns it off; unused by the paper's blocks.
    pub velocity_weight: f64,
    /// The last this many annotated sessions are held out for validation (when more exist).
    pub val_sessions: usize,
    /// Validate every this many epochs, and always after the last (default 1: every epoch).
    /// Scoring the held-out session costs about a third of a CPU epoch of 60 samples.
    pub val_every: usize,
    /// The last this many sessions before the validation ones are held out from training too,
    /// to pick the checkpoint the run ends with and to fit its calibration: after each
    /// validation (and, for a fine-tune, before the first epoch) the checkpoint is scored on
    /// them, and the best one, the starting weights included, becomes the run's model. Default
    /// 0: no selection, the last checkpoint is the model (and the validation sessions are only
    /// watched, never chosen on).
    pub select_sessions: usize,
    /// With selection sessions: fit Platt scaling of the dynamic channel on them
    /// (`eval::calibration`) and store it in `checkpoint.json`, scored as `model_calibrated`.
    pub calibrate: bool,
    /// Validation sessions by id; when set they replace `val_sessions`. The nightly job fixes
    /// them so that a fine-tuned model and its parent are scored on the same sessions while new
    /// ones keep arriving at the end.
    pub val_session_ids: Vec<String>,
    pub seed: u64,
    /// Train on this dataset snapshot (`sogm query ... --save-as NAME`): its sessions and
    /// frames, every table read at the versions it pins. None: every annotated session now.
    pub snapshot: Option<String>,
    /// Fine-tune: start from this model folder's weights (with a fresh optimiser) instead of a
    /// random initialisation. Ignored when resuming a checkpoint of the run itself.
    pub init_from: Option<std::path::PathBuf>,
    /// A shipped model (`pretrained/<name>/`, made by `sogm run pipelines/pretrain.toml`) that
    /// `sogm run` fine-tunes from when the folder holds one and `init_from` is unset; its
    /// architecture then replaces `model`. Relative to the repository root; ignored when absent
    /// (the run trains from scratch and says so). `pretrained = ""` turns it off.
    pub pretrained: Option<std::path::PathBuf>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: ModelConfig::default(),
            epochs: 3,
            steps_per_epoch: 20,
            batch: 2,
            batch_points: 40_000,
            optimizer: OptimizerKind::Sgd,
            lr: 1e-2,
            lr_decay_per_epoch: 0.1f64.powf(1.0 / 120.0),
            momentum: 0.98,
            weight_decay: 1e-3,
            grad_clip_value: 100.0,
            average_decay: 0.0,
            prop_weight: 50.0,
            loss_3d: true,
            mask: Mask::Active,
            neg_pos_ratio: 1.0,
            dynamic_weight: 20.0,
            velocity_weight: 1.0,
            val_sessions: 1,
            val_every: 1,
            select_sessions: 0,
            calibrate: true,
            val_session_ids: vec![],
            seed: 0,
            snapshot: None,
            init_from: None,
            pretrained: None,
        }
    }
}
