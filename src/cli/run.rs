//! `sogm run PIPELINE`: runs the stages a pipeline file declares: simulate (or an inbox of
//! logs), ingest, annotate (SLAM, ray tracing, labels), cache (2D frames), train (KPConv
//! back-end and 2D front-end, checkpoint under `<warehouse>/models/<stage key>/`), eval
//! (per-step AP on the held-out session), and writes the report of that evaluation under
//! `<warehouse>/reports/<model>/`.
//!
//! The stages and their runner live in `pipeline` (`pipeline::run`); this is the arguments
//! and the rendering of what the run did.

use super::{Ctx, Outcome, emit};
use crate::pipeline::Pipeline;
use crate::pipeline::run::RunOptions;
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file, e.g. pipelines/default.toml.
    pipeline: PathBuf,
    /// Folder of new logs to ingest instead of simulating.
    #[arg(long)]
    inbox: Option<PathBuf>,
    /// Train (the [train] model and every ablation row) with the pipeline's [quick] profile.
    #[arg(long)]
    quick: bool,
    /// Run only the per-session stage (ingest) on this worker's part of the inbox (I/N), then
    /// stop; a last `sogm run` without --shard does the rest once every shard is in.
    #[arg(long, requires = "inbox")]
    shard: Option<crate::pipeline::Shard>,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = Pipeline::load(&a.pipeline)?;
    let opts = RunOptions {
        pipeline_file: a.pipeline.clone(),
        inbox: a.inbox,
        quick: a.quick,
        shard: a.shard,
    };
    let done = crate::pipeline::run::run(&p, &opts, &ctx.warehouse, &super::Console::new())?;
    finish(ctx, &p, &done.stages, done.lossy)
}

/// Prints what the run did and picks the exit status.
fn finish(
    ctx: &Ctx,
    p: &Pipeline,
    report: &[serde_json::Value],
    lossy: bool,
) -> anyhow::Result<Outcome> {
    emit(
        ctx,
        &json!({ "pipeline": p.name, "stages": report }),
        || {
            let ran: Vec<&str> = report
                .iter()
                .filter(|s| s["status"] != "skipped")
                .filter_map(|s| s["stage"].as_str())
                .collect();
            format!(
                "pipeline {} done: ran {}; `sogm runs` lists every stage run, `sogm sessions` the sessions",
                p.name,
                if ran.is_empty() {
                    "nothing new".into()
                } else {
                    ran.join(", ")
                }
            )
        },
    );
    Ok(if lossy {
        Outcome::DataLoss
    } else {
        Outcome::Ok
    })
}
