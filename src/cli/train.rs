//! `sogm train` and `sogm bench train`.

use super::{Ctx, Outcome, emit};
use crate::model::{ModelConfig, Propagation};
use crate::train::summary::TrainSummary;
use crate::train::{Mask, OptimizerKind, TrainConfig};
use crate::warehouse::Warehouse;
use std::path::PathBuf;

/// The data and network settings `train` and `bench train` share.
#[derive(clap::Args, Debug)]
pub struct NetArgs {
    /// Pipeline file whose [sogm] section describes the data.
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Architecture preset (n1-n2-n3): 4-4-3, 3-2-2 or 2-2-1.
    #[arg(long, default_value = "2-2-1", value_parser = ["4-4-3", "3-2-2", "2-2-1"])]
    arch: String,
    /// Width preset: paper (100 channels) or cpu (16).
    #[arg(long, default_value = "cpu", value_parser = ["paper", "cpu"])]
    width: String,
    /// First-level channels, replacing the width preset's.
    #[arg(long)]
    channels: Option<usize>,
    /// How the future is produced: blocks (the paper's propagation blocks) or flow (the present
    /// carried by a predicted velocity).
    #[arg(long, default_value = "blocks", value_parser = ["blocks", "flow"])]
    propagation: String,
    /// Unlabelled history grids of past sweeps for the 2D front-end (0: the paper's input).
    #[arg(long, default_value_t = 0)]
    history: usize,
    /// Give the flow head the cost volume of the history grids (needs --history 3 or more).
    #[arg(long)]
    cost_volume: bool,
    /// Read the online tracker's velocities (see `[train.model] tracker_input`).
    #[arg(long)]
    tracker_input: bool,
    /// Start the propagation blocks as the identity (see `[train.model] identity_init`).
    #[arg(long)]
    identity_init: bool,
    /// With --shared, each step keeps its own batch norms (see `[train.model] step_norms`).
    #[arg(long)]
    step_norms: bool,
    /// With --shared, the mean gradient over the steps (see `[train.model] mean_grad`).
    #[arg(long)]
    mean_grad: bool,
}

impl NetArgs {
    fn model(&self) -> anyhow::Result<ModelConfig> {
        let mut m = ModelConfig::preset(&self.arch, &self.width).ok_or_else(|| {
            anyhow::anyhow!(
                "--arch must be 4-4-3, 3-2-2 or 2-2-1 and --width paper or cpu (got {} and {})",
                self.arch,
                self.width
            )
        })?;
        if let Some(c) = self.channels {
            anyhow::ensure!(c >= 4, "--channels must be at least 4 (got {c})");
            m.width = c;
        }
        m.propagation = self.propagation.parse().map_err(anyhow::Error::msg)?;
        m.history_frames = self.history;
        anyhow::ensure!(
            !self.cost_volume || (self.history >= 3 && m.propagation == Propagation::Flow),
            "--cost-volume needs --propagation flow and --history 3 or more"
        );
        m.cost_volume = self.cost_volume;
        m.tracker_input = self.tracker_input;
        m.identity_init = self.identity_init;
        m.step_norms = self.step_norms;
        m.mean_grad = self.mean_grad;
        Ok(m)
    }
}

/// Example: `sogm train --arch 2-2-1 --width cpu --epochs 3 --out models/first`
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    net: NetArgs,
    /// One set of propagation weights for every step.
    #[arg(long)]
    shared: bool,
    /// The 2D-only network on past occupancy grids (no KPConv back-end).
    #[arg(long)]
    grids_only: bool,
    /// Drop the 3D cross-entropy (the "no 3D loss" ablation).
    #[arg(long)]
    no_3d_loss: bool,
    #[arg(long, default_value_t = 3)]
    epochs: usize,
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Most samples per step.
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Level-0 point budget per step (0: exactly --batch samples per step).
    #[arg(long, default_value_t = 40_000)]
    batch_points: usize,
    /// Loss mask of the future steps: none, gt or active.
    #[arg(long, default_value = "active", value_parser = ["none", "gt", "active"])]
    mask: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Optimiser: sgd (the reference's, momentum 0.98) or adam.
    #[arg(long, default_value = "sgd", value_parser = ["sgd", "adam"])]
    optimizer: String,
    /// Learning rate (default: 1e-2 for sgd, 1e-3 for adam).
    #[arg(long)]
    lr: Option<f64>,
    /// Weight of the future steps' loss against the t = 0 and merged maps' (reference 50).
    #[arg(long, default_value_t = 50.0)]
    prop_weight: f64,
    /// Weight of the BCE at occupied dynamic cells (the reference: 1).
    #[arg(long, default_value_t = 20.0)]
    dynamic_weight: f32,
    /// Weight of the flow head's velocity loss (see `[train] velocity_weight`).
    #[arg(long, default_value_t = 1.0)]
    velocity_weight: f64,
    /// Moving-average decay of the weights that become the model (`[train] average_decay`; 0: off)
    #[arg(long, default_value_t = 0.0)]
    average_decay: f64,
    /// Validate every this many epochs (and after the last).
    #[arg(long, default_value_t = 1)]
    val_every: usize,
    /// Fine-tune from this model folder's weights instead of a random start.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Train on a dataset snapshot (`sogm query ... --save-as NAME`; `sogm snapshots` lists them).
    #[arg(long)]
    snapshot: Option<String>,
    /// Checkpoint folder (resumed when it holds a checkpoint).
    #[arg(long, default_value = "models/latest")]
    out: PathBuf,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = crate::pipeline::Pipeline::load_or_default(a.net.pipeline.as_deref())?;
    let sc = p.sogm;
    let mut model = a.net.model()?;
    model.shared = a.shared;
    model.kpconv = !a.grids_only;
    // clap lets through only the two enums' serde names.
    let mask: Mask = serde_json::from_value(a.mask.clone().into())?;
    let optimizer: OptimizerKind = serde_json::from_value(a.optimizer.clone().into())?;
    let cfg = TrainConfig {
        model,
        epochs: a.epochs,
        steps_per_epoch: a.steps,
        batch: a.batch.max(1),
        batch_points: a.batch_points,
        init_from: a.init_from.clone(),
        snapshot: a.snapshot.clone(),
        mask,
        seed: a.seed,
        loss_3d: !a.no_3d_loss,
        prop_weight: a.prop_weight,
        dynamic_weight: a.dynamic_weight,
        velocity_weight: a.velocity_weight,
        average_decay: a.average_decay,
        val_every: a.val_every,
        optimizer,
        lr: a.lr.unwrap_or(optimizer.default_lr()),
        ..TrainConfig::default()
    };
    let wh = Warehouse::open(&ctx.warehouse)?;
    let r = crate::train::train(&wh, &sc, &cfg, &a.out, &super::annotate::progress())?;
    for e in &r.epochs {
        eprintln!("{}", e.log_line());
    }
    let s = TrainSummary::new(r, cfg.snapshot.clone(), &a.out)?;
    emit(ctx, &serde_json::to_value(&s)?, || {
        format!(
            "model {}: checkpoint {}, validation AP_tot {:?}",
            s.model_id, s.checkpoint, s.val_ap_tot
        )
    });
    Ok(Outcome::Ok)
}

/// Example: `sogm bench train --samples 8 --steps 10`
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    net: NetArgs,
    /// Samples built from the first annotated session (spread over its frames).
    #[arg(long, default_value_t = 8)]
    samples: usize,
    /// Timed training steps of `--batch` samples (after two untimed warm-up steps).
    #[arg(long, default_value_t = 10)]
    steps: usize,
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Skip the PyTorch reference (tests/python/train_reference.py).
    #[arg(long)]
    no_python: bool,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let m = crate::bench::train::run(
        &ctx.warehouse,
        &crate::bench::train::TrainBenchOptions {
            model: a.net.model()?,
            pipeline: a.net.pipeline,
            arch: a.net.arch,
            width: a.net.width,
            samples: a.samples,
            steps: a.steps,
            batch: a.batch,
            no_python: a.no_python,
        },
        &super::annotate::progress(),
    )?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
}
