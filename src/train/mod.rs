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

pub use crate::batch::{Batch, batch};
use crate::model::kpfcnn::{CloudTensors, cross_entropy_3d};
use crate::model::{ModelConfig, SogmNet};
use crate::sogm::sample::{BatchRule, Loader, SampleSource, SogmSample};
use crate::sogm::{self, SogmConfig};
use burn::optim::SgdConfig;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::sync::Arc;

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

/// Loss of a forward pass: (total, init part, propagation part, 3D part).
pub fn loss(
    net: &SogmNet,
    b: &Batch,
    clouds: &[CloudTensors],
    cfg: &TrainConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> (Tensor<1>, Tensor<1>, Tensor<1>, Tensor<1>) {
    let o = net.forward(
        b.input.clone(),
        b.history.clone(),
        b.tracked.clone(),
        clouds,
        b.future.len(),
    );
    let out = o.out;
    let mut ce: Option<Tensor<1>> = None;
    for (l, c) in o.logits_3d.into_iter().zip(clouds) {
        let t = cross_entropy_3d(l, c);
        ce = Some(match ce {
            Some(a) => a + t,
            None => t,
        });
    }
    let init = weighted_bce(out.init, b.gt0.clone(), cfg).mean()
        + weighted_bce(out.merged, b.merged.clone(), cfg).mean();
    let mut prop: Option<Tensor<1>> = None;
    for (x, y) in out.future.into_iter().zip(&b.future) {
        let term = masked_bce(x, y.clone(), cfg, rng);
        prop = Some(match prop {
            Some(p) => p + term,
            None => term,
        });
    }
    let steps = b.future.len().max(1) as f64;
    let prop = prop
        .map(|p| p.div_scalar(steps))
        .unwrap_or_else(|| init.clone().mul_scalar(0.0));
    let ce = ce
        .map(|c| c.div_scalar(clouds.len().max(1) as f64))
        .unwrap_or_else(|| init.clone().mul_scalar(0.0));
    let mut total = init.clone() + prop.clone().mul_scalar(cfg.prop_weight);
    if cfg.loss_3d && net.has_back_end() {
        total = total + ce.clone();
    }
    // The flow head's velocity against the annotation's people (squared error in (m/s)^2,
    // where a person is at t).
    if let (Some(v), true) = (out.velocity, cfg.velocity_weight > 0.0) {
        let target = b.velocity.clone().narrow(1, 0, 2);
        let mask = b.velocity.clone().narrow(1, 2, 1);
        let n = mask.clone().sum().add_scalar(1e-6);
        let err = ((v - target).powi_scalar(2) * mask).sum().div(n);
        total = total + err.mul_scalar(cfg.velocity_weight);
    }
    (total, init, prop, ce)
}

/// Initialises every parameter now, on this thread, in module order. burn initialises a
/// parameter at its first use, drawing from the device's generator; the gradient threads would
/// otherwise race for that first use and a seed would no longer fix the weights.
pub fn initialise(net: &SogmNet) {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            let _ = p.val();
        }
    }
    burn::module::Module::visit(net, &mut Touch);
}

/// Gives every parameter an id derived from its path in the module (`encoder.0.conv.weight`),
/// so ids are the same in every process that builds the same network. burn draws them at random
/// and keys the optimiser's state by them: with stable ids, the momentum saved at a checkpoint
/// finds its parameters again when a killed run resumes. Initialises the parameters on the way,
/// in module order, as `initialise` does.
pub fn with_stable_ids(net: SogmNet) -> SogmNet {
    struct Ids {
        path: Vec<String>,
    }
    impl burn::module::ModuleMapper for Ids {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(
            &mut self,
            p: burn::module::Param<Tensor<D>>,
        ) -> burn::module::Param<Tensor<D>> {
            let h = blake3::hash(self.path.join(".").as_bytes());
            let mut id = [0u8; 8];
            id.copy_from_slice(&h.as_bytes()[..8]);
            let (_, value, mapper) = p.consume();
            burn::module::Param::from_mapped_value(
                burn::module::ParamId::from(u64::from_le_bytes(id)),
                value,
                mapper,
            )
        }
    }
    burn::module::Module::map(net, &mut Ids { path: Vec::new() })
}

/// Threads that compute a batch's per-sample gradients (`batch_gradients`): one per core.
pub fn gradient_pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads().max(1))
        .thread_name(|i| format!("sogm-grad-{i}"))
        .build()
        .unwrap_or_else(|_| {
            // Building a pool only fails when the OS refuses threads; one thread still works.
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .expect("a one-thread pool")
        })
}

/// The gradients of a batch and its mean losses (total, init, propagation, 3D). Sample `i` runs
/// its forward and backward on thread `i mod T` of `pool`, on a fork of `net` (its own autodiff
/// graph: burn consumes a graph on backward, so two samples may not share one), and the
/// gradients are summed in sample order, each loss weighted 1 / B. This keeps both cores of a
/// CPU busy (burn's CPU back-end runs this network's narrow tensors on one thread per
/// operation; `sogm bench train` measured 1.7x).
///
/// Differences from one pass over the stacked batch: the 2D batch norms take statistics per
/// sample (the 3D ones already did, per cloud); their running statistics, shared by the forks,
/// are averaged over the threads by burn at the next read. Each sample draws its random
/// negatives from a generator seeded by `seed` and its index. Fixed threads, fixed order and a
/// two-way average (commutative) keep a run's bytes independent of scheduling.
pub fn batch_gradients(
    net: &SogmNet,
    samples: &[SogmSample],
    cfg: &TrainConfig,
    seed: u64,
    device: &Device,
    pool: &rayon::ThreadPool,
) -> (burn::optim::GradientsParams, [f64; 4]) {
    use burn::module::Module;
    use rand::SeedableRng;
    type Part = (burn::optim::GradientsParams, [f64; 4]);
    let n = samples.len().max(1) as f64;
    let threads = pool.current_num_threads().min(samples.len()).max(1);
    let parts: Vec<std::sync::Mutex<Option<Part>>> = samples
        .iter()
        .map(|_| std::sync::Mutex::new(None))
        .collect();
    pool.broadcast(|ctx| {
        for i in (ctx.index()..samples.len()).step_by(threads) {
            let s = &samples[i];
            let local = net.clone().fork(device);
            let b = batch(std::slice::from_ref(s), device);
            let clouds: Vec<CloudTensors> = if cfg.model.kpconv {
                vec![crate::batch::cloud(s, device)]
            } else {
                vec![]
            };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                seed ^ (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let (l, li, lp, l3) = loss(&local, &b, &clouds, cfg, &mut rng);
            let values = [
                l.clone().into_scalar::<f64>() / n,
                li.into_scalar::<f64>() / n,
                lp.into_scalar::<f64>() / n,
                l3.into_scalar::<f64>() / n,
            ];
            let grads =
                burn::optim::GradientsParams::from_grads(l.div_scalar(n).backward(), &local);
            if let Ok(mut slot) = parts[i].lock() {
                *slot = Some((grads, values));
            }
        }
    });
    let mut acc = burn::optim::GradientsAccumulator::new();
    let mut total = [0.0; 4];
    for (g, v) in parts
        .into_iter()
        .filter_map(|p| p.into_inner().ok().flatten())
    {
        acc.accumulate(net, g);
        for k in 0..4 {
            total[k] += v[k];
        }
    }
    (acc.grads(), total)
}

/// Element-wise BCE with logits, `cfg.dynamic_weight` times at occupied dynamic cells.
fn weighted_bce(x: Tensor<4>, y: Tensor<4>, cfg: &TrainConfig) -> Tensor<4> {
    let map = crate::model::bce_logits_map(x, y.clone());
    if (cfg.dynamic_weight - 1.0).abs() < f32::EPSILON {
        return map;
    }
    let [b, c, h, w] = y.dims();
    let device = y.device();
    let dynamic = Tensor::<4>::from_data(
        TensorData::new(
            (0..c).map(|k| if k == 2 { 1.0f32 } else { 0.0 }).collect(),
            [1, c, 1, 1],
        ),
        &device,
    )
    .expand([b, c, h, w]);
    let weight = (y.greater_elem(0.01).float() * dynamic)
        .mul_scalar(cfg.dynamic_weight - 1.0)
        .add_scalar(1.0);
    map * weight
}

/// BCE averaged over the mask: every pixel (None), pixels with ground truth (Gt) or with ground
/// truth or a predicted probability over 0.03 (Active), plus random negatives about
/// `neg_pos_ratio` times the positives (reference section 3.5; the GT-Mask's 1-pixel dilation is
/// not applied).
fn masked_bce(
    x: Tensor<4>,
    y: Tensor<4>,
    cfg: &TrainConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Tensor<1> {
    if cfg.mask == Mask::None {
        return weighted_bce(x, y, cfg).mean();
    }
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let gt_any = y.clone().sum_dim(1).greater_elem(0.01);
    let pos = match cfg.mask {
        Mask::Active => {
            let p = burn::tensor::activation::sigmoid(x.clone().detach())
                .sum_dim(1)
                .greater_elem(0.03);
            gt_any.bool_or(p)
        }
        _ => gt_any,
    };
    let n = (b * h * w) as f32;
    let ratio_pos: f32 = pos.clone().float().sum().into_scalar::<f32>() / n;
    let thresh: f32 = if ratio_pos >= 0.99 {
        0.0
    } else {
        (1.0 - ratio_pos * cfg.neg_pos_ratio / (1.0 - ratio_pos)).min(0.99)
    };
    // Random negatives drawn on the host from the seeded run generator (reproducible).
    let draws: Vec<f32> = (0..b * h * w)
        .map(|_| rand::Rng::random::<f32>(rng))
        .collect();
    let noise = Tensor::<4>::from_data(TensorData::new(draws, [b, 1, h, w]), &device);
    let mask = pos
        .bool_or(noise.greater_elem(thresh))
        .float()
        .repeat_dim(1, c);
    (weighted_bce(x, y, cfg) * mask.clone())
        .sum()
        .div(mask.sum().add_scalar(1e-6))
}

/// The optimiser of `cfg`: SGD with momentum (no dampening, as PyTorch's default that the
/// reference ran with; burn's own default damps by 0.1), or Adam; weight decay and clipping by
/// value either way.
pub fn optimizer(cfg: &TrainConfig) -> burn::optim::ModuleOptimizer {
    let clip = Some(burn::grad_clipping::GradientClippingConfig::Value(
        cfg.grad_clip_value,
    ));
    let decay = Some(WeightDecayConfig::new(cfg.weight_decay as f32));
    match cfg.optimizer {
        OptimizerKind::Sgd => SgdConfig::new()
            .with_momentum(Some(
                MomentumConfig::new()
                    .with_momentum(cfg.momentum)
                    .with_dampening(0.0),
            ))
            .with_weight_decay(decay)
            .with_gradient_clipping(clip)
            .init(),
        OptimizerKind::Adam => burn::optim::AdamConfig::new()
            .with_weight_decay(decay)
            .with_grad_clipping(clip)
            .init(),
    }
}

/// `epochs.jsonl` in a model folder: one epoch report per line, across resumes (a resume drops
/// the lines of the epochs it redoes), so a run's whole learning curve stays beside it.
struct Curve {
    path: std::path::PathBuf,
}

impl Curve {
    fn open(dir: &std::path::Path, start: usize) -> Result<Curve, TrainError> {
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
        let tmp = dir.join("epochs.jsonl.partial");
        let body: String = kept.iter().map(|l| format!("{l}\n")).collect();
        std::fs::write(&tmp, body).map_err(err)?;
        std::fs::rename(&tmp, &path).map_err(err)?;
        Ok(Curve { path })
    }

    fn append(&mut self, r: &EpochReport) -> Result<(), TrainError> {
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

/// The checkpoint a run with selection sessions ends with: `epoch` None is the starting weights
/// of a fine-tune (training did not beat them), and its AP_tot on the selection sessions.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Selected {
    pub epoch: Option<usize>,
    pub select_ap_tot: f64,
    /// The selection score of the starting weights of a fine-tune, for comparison.
    pub start_select_ap_tot: Option<f64>,
}

/// Sessions by role: trained on, chosen on (`select_sessions`), validated on.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Split {
    pub train: Vec<String>,
    pub select: Vec<String>,
    pub val: Vec<String>,
}

/// Splits off the last `n` sessions for validation when more than `n` exist (otherwise none:
/// every session trains). Returns the held-out ones; `sessions` keeps the training ones.
pub fn held_out(sessions: &mut Vec<String>, n: usize) -> Vec<String> {
    if sessions.len() > n {
        sessions.split_off(sessions.len() - n)
    } else {
        vec![]
    }
}

/// The sessions of `sessions` by role under `cfg`: validation by `val_session_ids` when set
/// (each must be annotated), else the last `val_sessions`; then selection, the last
/// `select_sessions` of the rest; training, what remains (at least one session).
pub fn split(sessions: &[String], cfg: &TrainConfig) -> Result<Split, TrainError> {
    let (mut train, val) = if cfg.val_session_ids.is_empty() {
        let mut train = sessions.to_vec();
        let val = held_out(&mut train, cfg.val_sessions);
        (train, val)
    } else {
        if let Some(missing) = cfg.val_session_ids.iter().find(|v| !sessions.contains(v)) {
            return Err(TrainError::Usage(format!(
                "validation session {missing} is not annotated in this warehouse (see `sogm sessions`)"
            )));
        }
        let (val, train): (Vec<String>, Vec<String>) = sessions
            .iter()
            .cloned()
            .partition(|s| cfg.val_session_ids.contains(s));
        (train, val)
    };
    if train.is_empty() && !val.is_empty() {
        return Err(TrainError::Usage(
            "every annotated session is a validation session: nothing left to train on".into(),
        ));
    }
    let select = if cfg.select_sessions == 0 {
        vec![]
    } else if train.len() > cfg.select_sessions {
        train.split_off(train.len() - cfg.select_sessions)
    } else {
        return Err(TrainError::Usage(format!(
            "[train] select_sessions = {} leaves no session to train on ({} annotated besides \
             the {} validation ones): simulate or ingest more, or set select_sessions = 0",
            cfg.select_sessions,
            train.len(),
            val.len()
        )));
    };
    Ok(Split { train, select, val })
}

/// The samples (source, frame) of `epoch` in the order they are served, and the generator
/// that then draws the epoch's step seeds.
fn epoch_order(
    all: &[(usize, usize)],
    cfg: &TrainConfig,
    epoch: usize,
) -> (Vec<(usize, usize)>, rand_chacha::ChaCha8Rng) {
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9));
    let mut order = all.to_vec();
    order.shuffle(&mut rng);
    let n = (cfg.steps_per_epoch * cfg.batch).min(order.len().max(cfg.batch));
    (order.into_iter().cycle().take(n).collect(), rng)
}

/// Trains from scratch, or resumes from `<dir>/checkpoint.safetensors` when it exists.
pub fn train(
    wh: &crate::warehouse::Warehouse,
    sc: &SogmConfig,
    cfg: &TrainConfig,
    dir: &std::path::Path,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<TrainReport, TrainError> {
    // The samples carry the history grids the network reads.
    let sc = &cfg.model.samples(sc);
    let snap = cfg
        .snapshot
        .as_deref()
        .map(|n| crate::warehouse::snapshot::Snapshot::load(wh.root(), n))
        .transpose()
        .map_err(|e| TrainError::Usage(e.to_string()))?;
    // A snapshot's tables are read at its versions, whatever the warehouse holds now.
    let pinned;
    let wh = match &snap {
        Some(s) => {
            pinned = crate::warehouse::Warehouse::open_pinned(wh.root(), s.pins())
                .map_err(|e| TrainError::Usage(format!("snapshot {}: {e}", s.name)))?;
            &pinned
        }
        None => wh,
    };
    let mut all_sessions = crate::annotate::annotated_sessions(wh)?;
    if let Some(s) = &snap {
        all_sessions.retain(|x| s.sessions.contains(x));
    }
    if all_sessions.is_empty() {
        return Err(TrainError::Usage(
            "no annotated session: run `sogm annotate` and `sogm cache` first".into(),
        ));
    }
    let Split {
        train: sessions,
        select,
        val,
    } = split(&all_sessions, cfg)?;
    // Sessions are read twice: first without points, to draw every epoch's samples, then with
    // the points of only the frames those samples read (a fine-tune touches a few frames of
    // each session), two sessions at a time (Parquet decoding is single-threaded).
    let skeletons: Vec<SampleSource> = sessions
        .par_iter()
        .map(|s| SampleSource::skeleton(wh, s))
        .collect::<Result<_, _>>()?;
    let mut all: Vec<(usize, usize)> = Vec::new();
    for (i, s) in skeletons.iter().enumerate() {
        all.extend(
            s.valid(sc)
                .into_iter()
                .filter(|&k| {
                    snap.as_ref()
                        .is_none_or(|sn| sn.selects(&s.session, i64::from(s.frames[k].frame)))
                })
                .map(|k| (i, k)),
        );
    }
    if all.is_empty() {
        return Err(TrainError::NoSamples(format!(
            "no frame has {} s of future in the annotated sessions",
            sc.horizon_s
        )));
    }
    let mut keys: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); skeletons.len()];
    for epoch in 0..cfg.epochs {
        for (i, k) in epoch_order(&all, cfg, epoch).0 {
            keys[i].insert(k);
        }
    }
    // The neighbour limits are calibrated on the first session.
    keys[0].extend(sogm::calibration_keys(wh, &skeletons[0], sc));
    let sources: Vec<SampleSource> = skeletons
        .into_par_iter()
        .zip(keys.par_iter())
        .map(|(s, keys)| s.with_points(wh, sc, keys))
        .collect::<Result<_, _>>()?;
    let limits = sogm::neighbour_limits(wh, &sources[0], sc)?;
    let sources = Arc::new(sources);
    let device = Device::default().autodiff();
    // Parameter initialisation draws from the backend's generator: seed it.
    device.seed(cfg.seed);
    let mut net = SogmNet::new(&cfg.model, &crate::model::Geometry::of(sc), &device);
    let werr = |path: &std::path::Path, msg: String| TrainError::Checkpoint {
        path: path.display().to_string(),
        msg,
    };
    std::fs::create_dir_all(dir).map_err(|e| werr(dir, e.to_string()))?;
    let ckpt = dir.join("checkpoint.safetensors");
    let state = dir.join("checkpoint.json");
    let mut start = 0usize;
    let mut resumed = None;
    let (mut seen, mut trained_s) = (0usize, 0.0f64);
    if ckpt.exists() && state.exists() {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut store = SafetensorsStore::from_file(&ckpt);
        net.load_from(&mut store)
            .map_err(|e| werr(&ckpt, format!("{e:?}: delete it to start over")))?;
        let text = std::fs::read_to_string(&state).map_err(|e| werr(&state, e.to_string()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| werr(&state, e.to_string()))?;
        start = v["epochs_done"].as_u64().unwrap_or(0) as usize;
        resumed = Some(start);
        seen = v["last"]["samples_seen"].as_u64().unwrap_or(0) as usize;
        trained_s = v["last"]["train_seconds"].as_f64().unwrap_or(0.0);
    } else if let Some(parent) = &cfg.init_from {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let from = parent.join("checkpoint.safetensors");
        if !from.exists() {
            return Err(werr(
                &from,
                "no checkpoint to fine-tune from: train that model first, or drop init_from".into(),
            ));
        }
        let mut store = SafetensorsStore::from_file(&from);
        net.load_from(&mut store).map_err(|e| {
            werr(
                &from,
                format!("{e:?}: was it trained with the same [train.model] settings?"),
            )
        })?;
    }
    let net = with_stable_ids(net);
    let mut net = net;
    let mut optim = optimizer(cfg);
    // The optimiser's state (SGD momentum) is saved beside each checkpoint and restored on
    // resume; a fine-tune (`init_from`) starts it afresh, as does a checkpoint written before
    // it was saved.
    let optim_path = dir.join("optimizer.bpk");
    let optimizer_restored = resumed.map(|_| optim_path.exists());
    if optimizer_restored == Some(false) {
        eprintln!(
            "train: warning: {} is missing, so SGD momentum restarts from zero at epoch {}; \
             the run will differ from an uninterrupted one",
            optim_path.display(),
            start + 1
        );
    }
    if optimizer_restored == Some(true) {
        let record = burn::optim::OptimizerRecord::load(&optim_path).map_err(|e| {
            werr(
                &optim_path,
                format!("{e:?}: delete it to restart the optimiser"),
            )
        })?;
        optim = optim.load_record(record);
    }
    let pool = gradient_pool();
    let mut reports = Vec::new();
    let mut curve = Curve::open(dir, start)?;
    let mut final_validation = None;
    // The network alone on `sessions`: the eval stage adds the baselines it needs.
    let validate = |model: Option<&std::path::Path>, sessions: &[String]| {
        crate::eval::sogm::evaluate(
            wh,
            sc,
            model,
            None,
            sessions,
            &crate::eval::sogm::EvalOptions::default(),
        )
        .map_err(|e| TrainError::Validation(e.to_string()))
    };
    // With selection sessions, the best checkpoint so far (`best.json`, kept across resumes);
    // a fine-tune's starting weights are the first candidate, so training that does not beat
    // them leaves them in place.
    let mut best = read_best(dir)?;
    if !select.is_empty() && resumed.is_none() {
        if let Some(parent) = &cfg.init_from {
            let ap = validate(Some(parent), &select)?
                .predictors
                .get("model")
                .map_or(f64::NAN, |m| m.ap_tot);
            if ap.is_finite() {
                let b = Selected {
                    epoch: None,
                    select_ap_tot: ap,
                    start_select_ap_tot: Some(ap),
                };
                keep_best(dir, &parent.join("checkpoint.safetensors"), &b)?;
                best = Some(b);
            }
        }
    }
    for epoch in start..cfg.epochs {
        let (order, mut rng) = epoch_order(&all, cfg, epoch);
        let n = order.len();
        let loader = Loader::new(
            sources.clone(),
            order,
            sc.clone(),
            limits.clone(),
            epoch as u64,
            true,
            cfg.batch * 2,
        );
        let lr = cfg.lr * cfg.lr_decay_per_epoch.powi(epoch as i32);
        let t0 = std::time::Instant::now();
        let (mut sum, mut sum_i, mut sum_p, mut sum_3, mut steps, mut served) =
            (0.0, 0.0, 0.0, 0.0, 0usize, 0usize);
        let rule = BatchRule {
            max_samples: cfg.batch,
            point_budget: cfg.batch_points,
        };
        let mut pending: Vec<SogmSample> = Vec::new();
        let mut step = |pending: &mut Vec<SogmSample>, net: SogmNet| -> SogmNet {
            // Each step's random negatives come from a seed drawn in step order, so the run is
            // reproducible however rayon schedules the samples.
            let seed = rand::Rng::random::<u64>(&mut rng);
            let (grads, [l, li, lp, l3]) =
                batch_gradients(&net, pending, cfg, seed, &device, &pool);
            served += pending.len();
            pending.clear();
            sum += l;
            sum_i += li;
            sum_p += lp;
            sum_3 += l3;
            steps += 1;
            progress(&format!("epoch {epoch}"), served as u64, n as u64);
            optim.step(lr, net, grads)
        };
        for s in loader {
            let points: usize = pending.iter().map(|p| p.points.len()).sum();
            if rule.closes_before(pending.len(), points, s.points.len()) {
                net = step(&mut pending, net);
            }
            pending.push(s);
        }
        if !pending.is_empty() {
            net = step(&mut pending, net);
        }
        let secs = t0.elapsed().as_secs_f64();
        seen += served;
        trained_s += secs;
        let r = EpochReport {
            samples_seen: seen,
            train_seconds: trained_s,
            epoch,
            loss: sum / steps.max(1) as f64,
            loss_init: sum_i / steps.max(1) as f64,
            loss_prop: sum_p / steps.max(1) as f64,
            loss_3d: sum_3 / steps.max(1) as f64,
            samples_per_s: served as f64 / secs.max(1e-9),
            lr,
            val_ap_tot: None,
            val_ap_now: None,
            select_ap_tot: None,
        };
        // The state file (epochs done, last report, model settings), written beside and renamed
        // over so a kill never leaves half of it.
        let write_state = |r: &EpochReport| -> Result<(), TrainError> {
            let v = serde_json::json!({ "epochs_done": epoch + 1, "last": r, "model": cfg.model });
            write_atomic(&state, &v.to_string())
        };
        // Atomic checkpoint: write beside, then rename over.
        {
            use burn::store::{ModuleSnapshot, SafetensorsStore};
            let tmp = dir.join("checkpoint.safetensors.partial");
            let mut store = SafetensorsStore::from_file(&tmp);
            net.save_into(&mut store)
                .map_err(|e| werr(&tmp, format!("{e:?}")))?;
            let otmp = dir.join("optimizer.bpk.partial");
            optim
                .to_record()
                .save(&otmp)
                .map_err(|e| werr(&otmp, format!("{e:?}")))?;
            // The state file goes last: until it says the epoch is done, a resume redoes the
            // epoch (from the new weights, should a kill fall between these renames).
            std::fs::rename(&tmp, &ckpt).map_err(|e| werr(&ckpt, e.to_string()))?;
            std::fs::rename(&otmp, &optim_path).map_err(|e| werr(&optim_path, e.to_string()))?;
            write_state(&r)?;
        }
        // Validation: the checkpoint just written, on the held-out sessions (every 10th frame).
        let mut r = r;
        let last = epoch + 1 == cfg.epochs;
        if (epoch + 1) % cfg.val_every.max(1) == 0 || last {
            if !val.is_empty() {
                // The network alone: the eval stage adds the baselines it needs.
                let ev = validate(Some(dir), &val)?;
                r.val_ap_tot = ev.predictors.get("model").map(|m| m.ap_tot);
                r.val_ap_now = ev.ap_now.get("model").copied();
                if last && select.is_empty() {
                    final_validation = Some(ev);
                }
            }
            if !select.is_empty() {
                let ap = validate(Some(dir), &select)?
                    .predictors
                    .get("model")
                    .map_or(f64::NAN, |m| m.ap_tot);
                r.select_ap_tot = Some(ap);
                // NaN (no person in the selection frames) chooses nothing.
                if ap.is_finite() && best.as_ref().is_none_or(|b| ap > b.select_ap_tot) {
                    let b = Selected {
                        epoch: Some(epoch),
                        select_ap_tot: ap,
                        start_select_ap_tot: best.as_ref().and_then(|b| b.start_select_ap_tot),
                    };
                    keep_best(dir, &ckpt, &b)?;
                    best = Some(b);
                }
            }
            // The state file now carries the validation result too.
            write_state(&r)?;
        }
        curve.append(&r)?;
        reports.push(r);
    }
    let (selected, calibration) = if select.is_empty() {
        (None, None)
    } else {
        let calibration = finish_selection(dir, &ckpt, best.as_ref(), cfg, |d| {
            validate(Some(d), &select)
        })?;
        // The model the run ends with (the chosen checkpoint, calibrated) on the validation
        // sessions; the loop's last validation may have scored another checkpoint.
        if !val.is_empty() && start < cfg.epochs {
            final_validation = Some(validate(Some(dir), &val)?);
        }
        (best, calibration)
    };
    Ok(TrainReport {
        epochs: reports,
        checkpoint: ckpt.display().to_string(),
        resumed_from_epoch: resumed,
        optimizer_restored,
        samples: all.len(),
        val_sessions: val,
        select_sessions: select,
        selected,
        calibration,
        final_validation,
    })
}

/// `best.json` of a run folder: the selection's choice so far (None before the first).
fn read_best(dir: &std::path::Path) -> Result<Option<Selected>, TrainError> {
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

/// Writes `text` beside `path` (`<name>.partial`) and renames it over, so a kill never leaves
/// half a file.
fn write_atomic(path: &std::path::Path, text: &str) -> Result<(), TrainError> {
    let werr = |p: &std::path::Path, e: std::io::Error| TrainError::Checkpoint {
        path: p.display().to_string(),
        msg: e.to_string(),
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, text).map_err(|e| werr(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| werr(path, e))
}

/// Copies `from` beside and renames it over `to`, so a kill never leaves half a file.
fn copy_atomic(from: &std::path::Path, to: &std::path::Path) -> Result<(), TrainError> {
    let werr = |p: &std::path::Path, e: std::io::Error| TrainError::Checkpoint {
        path: p.display().to_string(),
        msg: e.to_string(),
    };
    let tmp = to.with_extension("partial");
    std::fs::copy(from, &tmp).map_err(|e| werr(from, e))?;
    std::fs::rename(&tmp, to).map_err(|e| werr(to, e))
}

/// Keeps `weights` as `best.safetensors` and the choice as `best.json` (weights first: a
/// `best.json` always describes the weights beside it).
fn keep_best(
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
fn finish_selection(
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
    let state = dir.join("checkpoint.json");
    let werr = |e: String| TrainError::Checkpoint {
        path: state.display().to_string(),
        msg: e,
    };
    let text = std::fs::read_to_string(&state).map_err(|e| werr(e.to_string()))?;
    let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| werr(e.to_string()))?;
    v["selected"] = serde_json::json!(best);
    v["calibration"] = serde_json::json!(calibration);
    write_atomic(&state, &v.to_string())?;
    Ok(calibration)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Validation comes off the end, selection off the end of the rest, and a split that would
    /// leave nothing to train on is refused with the setting to change.
    #[test]
    fn split_by_role() {
        let s: Vec<String> = ["a", "b", "c", "d"].map(String::from).to_vec();
        let cfg = TrainConfig {
            val_sessions: 1,
            select_sessions: 1,
            ..TrainConfig::default()
        };
        let r = split(&s, &cfg).expect("split");
        assert_eq!(
            (r.train, r.select, r.val),
            (s[..2].to_vec(), s[2..3].to_vec(), s[3..].to_vec())
        );
        let by_id = TrainConfig {
            val_session_ids: vec!["b".into()],
            ..cfg.clone()
        };
        let r = split(&s, &by_id).expect("split");
        assert_eq!(
            (r.train, r.select, r.val),
            (
                vec!["a".into(), "c".into()],
                vec!["d".into()],
                vec!["b".into()]
            )
        );
        let greedy = TrainConfig {
            select_sessions: 3,
            ..cfg
        };
        let err = split(&s, &greedy)
            .expect_err("nothing left to train on")
            .to_string();
        assert!(err.contains("select_sessions = 3"), "{err}");
        let none = split(&s, &TrainConfig::default()).expect("split");
        assert!(none.select.is_empty());
    }

    /// The masked future loss under each mask: autodiff against central finite differences
    /// (the same generator state for every evaluation, so the random negatives do not move).
    #[test]
    fn masked_bce_gradients_match_finite_differences() {
        let device = Device::default().autodiff();
        let shape = [1, 1, 3, 4];
        let x0: Vec<f32> = vec![
            -2.0, -0.3, 0.4, 1.5, -4.0, -1.2, 0.9, -3.0, 2.2, -0.8, -5.0, 0.1,
        ];
        let y = Tensor::<4>::from_data(
            TensorData::new(
                vec![
                    0.0f32, 0.0, 0.75, 1.0, 0.0, 0.0, 0.6, 0.0, 0.9, 0.0, 0.0, 0.0,
                ],
                shape,
            ),
            &device,
        );
        for mask in [Mask::None, Mask::Gt, Mask::Active] {
            let cfg = TrainConfig {
                mask,
                ..TrainConfig::default()
            };
            let f = |x: &[f32], grad: bool| {
                let mut t = Tensor::<4>::from_data(TensorData::new(x.to_vec(), shape), &device);
                if grad {
                    t = t.require_grad();
                }
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
                (masked_bce(t.clone(), y.clone(), &cfg, &mut rng), t)
            };
            let (l, t) = f(&x0, true);
            let grads = l.backward();
            let g = t
                .grad(&grads)
                .map(|t| t.into_data().try_to_vec::<f32>().unwrap_or_default())
                .unwrap_or_default();
            assert_eq!(g.len(), x0.len());
            let eps = 1e-3f32;
            for i in 0..x0.len() {
                let (mut a, mut b) = (x0.clone(), x0.clone());
                a[i] += eps;
                b[i] -= eps;
                let fd = (f(&a, false).0.into_scalar::<f32>()
                    - f(&b, false).0.into_scalar::<f32>())
                    / (2.0 * eps);
                assert!(
                    (fd - g[i]).abs() < 2e-3 * (1.0 + fd.abs()),
                    "{mask:?} pixel {i}: autodiff {} vs finite difference {fd}",
                    g[i]
                );
            }
            // Under the GT mask, pixels outside it (and not drawn as negatives) carry no gradient.
            if mask == Mask::Gt {
                assert!(
                    g.iter().filter(|v| v.abs() < 1e-12).count() > 0,
                    "some pixels are masked out"
                );
            }
        }
    }
}
