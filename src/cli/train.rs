//! `sogm train`.

use super::{Ctx, Outcome, emit};
use crate::model::ModelConfig;
use crate::train::{Mask, OptimizerKind, TrainConfig};
use crate::warehouse::Warehouse;
use std::path::PathBuf;

/// Example: `sogm train --arch 2-2-1 --width cpu --epochs 3 --out models/first`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file whose [slam] and [sogm] sections describe the data.
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Architecture preset (n1-n2-n3): 4-4-3, 3-2-2 or 2-2-1.
    #[arg(long, default_value = "2-2-1", value_parser = ["4-4-3", "3-2-2", "2-2-1"])]
    arch: String,
    /// Width preset: paper (100 channels) or cpu (16).
    #[arg(long, default_value = "cpu", value_parser = ["paper", "cpu"])]
    width: String,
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
    let p = crate::pipeline::Pipeline::load_or_default(a.pipeline.as_deref())?;
    let (slam, sc) = (p.slam, p.sogm);
    let mut model = ModelConfig::preset(&a.arch, &a.width).ok_or_else(|| {
        anyhow::anyhow!(
            "--arch must be 4-4-3, 3-2-2 or 2-2-1 and --width paper or cpu (got {} and {})",
            a.arch,
            a.width
        )
    })?;
    model.shared = a.shared;
    model.kpconv = !a.grids_only;
    let mask = match a.mask.as_str() {
        "none" => Mask::None,
        "gt" => Mask::Gt,
        "active" => Mask::Active,
        m => anyhow::bail!("--mask must be none, gt or active (got {m})"),
    };
    let optimizer = if a.optimizer == "adam" {
        OptimizerKind::Adam
    } else {
        OptimizerKind::Sgd
    };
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
        optimizer,
        lr: a.lr.unwrap_or(if optimizer == OptimizerKind::Adam {
            1e-3
        } else {
            1e-2
        }),
        ..TrainConfig::default()
    };
    let wh = Warehouse::open(&ctx.warehouse)?;
    let r = crate::train::train(&wh, &slam, &sc, &cfg, &a.out, &super::annotate::progress())?;
    for e in &r.epochs {
        let val = e
            .val_ap_tot
            .map_or(String::new(), |v| format!(", validation AP_tot {v:.1}"));
        eprintln!(
            "train: epoch {} loss {:.4} (init {:.4}, propagation {:.4}, 3D {:.4}) {:.2} samples/s lr {:.5}{val}",
            e.epoch, e.loss, e.loss_init, e.loss_prop, e.loss_3d, e.samples_per_s, e.lr
        );
    }
    // Validation ran after every epoch on the held-out sessions (the last `val_sessions`).
    let val_ap_tot = r.epochs.last().and_then(|e| e.val_ap_tot);
    let model_id = crate::pipeline::registry::weights_id(&a.out)?;
    let v = serde_json::json!({
        "model_id": model_id,
        "epochs": r.epochs,
        "samples_per_s": r.epochs.last().map(|e| e.samples_per_s),
        "val_ap_tot": val_ap_tot,
        "val_sessions": r.val_sessions,
        "samples": r.samples,
        "snapshot": cfg.snapshot,
        "checkpoint": r.checkpoint,
        "resumed_from_epoch": r.resumed_from_epoch,
    });
    emit(ctx, &v, || {
        format!(
            "model {model_id}: checkpoint {}, validation AP_tot {:?}",
            r.checkpoint, val_ap_tot
        )
    });
    Ok(Outcome::Ok)
}
