//! `sogm run PIPELINE`: runs the stages a pipeline file declares: simulate (or an inbox of
//! logs), ingest, annotate (SLAM, ray tracing, labels), cache (2D frames), train (KPConv
//! back-end and 2D front-end, checkpoint under `<warehouse>/models/<pipeline name>/`), eval (per-step AP on
//! the held-out session).

use super::{Ctx, Outcome, emit};
use crate::ingest::{self, IngestOptions};
use crate::pipeline::Pipeline;
use crate::warehouse::Warehouse;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file, e.g. pipelines/default.toml.
    pipeline: PathBuf,
    /// Folder of new logs to ingest instead of simulating.
    #[arg(long)]
    inbox: Option<PathBuf>,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = Pipeline::load(&a.pipeline)?;
    let mut stages = Vec::new();
    let inputs = match (&a.inbox, &p.simulate) {
        (Some(inbox), _) => vec![inbox.clone()],
        (None, Some(sim)) => {
            let pb = super::bar(sim.sessions as u64, "simulate");
            let r = crate::sim::run(sim, &p.logs, &|d, _| pb.set_position(d as u64))?;
            pb.finish_and_clear();
            eprintln!("simulate: {} sessions, {} frames in {:.1} s", r.files.len(), r.frames, r.seconds);
            stages.push(serde_json::json!({ "stage": "simulate", "result": r }));
            vec![p.logs.clone()]
        }
        (None, None) => anyhow::bail!("{}: no [simulate] section and no --inbox: nothing to ingest", a.pipeline.display()),
    };
    let files = ingest::collect_inputs(&inputs);
    let wh = Warehouse::open(&ctx.warehouse)?;
    let pb = super::bar(files.len() as u64, "ingest");
    let reports = ingest::ingest(&wh, &files, &IngestOptions::default(), &|| pb.inc(1));
    pb.finish_and_clear();
    for r in &reports {
        eprintln!("ingest: {:<8} {:>6} frames {:>9} points  {}", r.status, r.lidar_frames, r.lidar_points, r.path);
    }
    let mut lossy = reports.iter().any(|r| r.status != "clean" && r.status != "skipped");
    stages.push(serde_json::json!({ "stage": "ingest", "inputs": reports }));
    let ann = crate::annotate::annotate(&wh, &p.slam, &p.annotate, &super::annotate::progress())?;
    super::annotate::print_report(&ann);
    lossy |= !ann.failed.is_empty();
    stages.push(serde_json::json!({ "stage": "annotate", "result": ann }));
    let cache = crate::sogm::build_cache(&wh, &p.slam, &p.sogm, &super::annotate::progress())?;
    super::cache::print_report(&cache);
    stages.push(serde_json::json!({ "stage": "cache", "result": cache }));
    let model_dir = wh.root().join("models").join(&p.name);
    match crate::train::train(&wh, &p.slam, &p.sogm, &p.train, &model_dir, &super::annotate::progress()) {
        // Logs too short for a single sample (under 3 s of future) leave nothing to train on:
        // the data stages above are kept, training and evaluation are skipped with the reason.
        Err(crate::train::TrainError::Usage(why)) => {
            eprintln!("train: skipped: {why}");
            stages.push(serde_json::json!({ "stage": "train", "skipped": why }));
        }
        Err(e) => return Err(e.into()),
        Ok(tr) => {
            for e in &tr.epochs {
                eprintln!("train: epoch {} loss {:.4} (init {:.4}, propagation {:.4}, 3D {:.4}) {:.2} samples/s", e.epoch, e.loss, e.loss_init, e.loss_prop, e.loss_3d, e.samples_per_s);
            }
            stages.push(serde_json::json!({ "stage": "train", "result": tr }));
            let val: Vec<String> = crate::annotate::annotated_sessions(&wh)?.into_iter().rev().take(p.train.val_sessions.max(1)).collect();
            let ev = crate::eval::sogm::evaluate(&wh, &p.slam, &p.sogm, Some(&model_dir), &val)?;
            for (k, v) in &ev.predictors {
                eprintln!("eval: {k:<12} AP 1 s {:5.1}  AP 2 s {:5.1}  AP_tot {:5.1}  MSE {:6.1}e-4 ({} frames)", v.ap_1s, v.ap_2s, v.ap_tot, v.mse, ev.frames);
            }
            stages.push(serde_json::json!({ "stage": "eval", "result": ev }));
        }
    }
    emit(ctx, &serde_json::json!({ "pipeline": p.name, "stages": stages }), || {
        format!("pipeline {} done; `sogm sessions` lists the warehouse", p.name)
    });
    Ok(if lossy { Outcome::DataLoss } else { Outcome::Ok })
}
