//! `sogm risk`, `sogm navigate`, `sogm report` (`risk::frame`, `risk::trials`,
//! `risk::report`) and `sogm bench srm`.

use super::{Ctx, Outcome, emit};
use crate::pipeline::Pipeline;
use crate::risk::frame::FrameOptions;
use crate::risk::report::{Pictures, ReportOptions};
use crate::risk::trials::{Settings, TrialOptions, Trials};
use std::path::PathBuf;

/// Example: `sogm risk --model warehouse/models/<id> --frame 120 --out risk.png --store`
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Model (checkpoint folder or stored model id); without it, the risk of the true future.
    #[arg(long)]
    model: Option<String>,
    /// Session id or prefix (the last annotated session by default).
    #[arg(long)]
    session: Option<String>,
    /// Lidar frame index (the middle frame with a full horizon by default).
    #[arg(long)]
    frame: Option<i32>,
    /// PNG of layers 0, 10, 20 and 30 (t0, +1 s, +2 s, +3 s) side by side.
    #[arg(long, default_value = "risk.png")]
    out: PathBuf,
    /// Also store the map in the `risk_maps` table.
    #[arg(long)]
    store: bool,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = Pipeline::load_or_default(a.pipeline.as_deref())?;
    let opts = FrameOptions {
        model: a.model,
        session: a.session,
        frame: a.frame,
        png: a.out,
        store: a.store,
    };
    let r = crate::risk::frame::run(&ctx.warehouse, &p.sogm, &p.risk, &opts)?;
    emit(ctx, &serde_json::to_value(&r)?, || r.describe());
    Ok(Outcome::Ok)
}

/// Example: `sogm bench srm --frames 20`
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Ground-truth SOGMs of this many frames of the first annotated session (when the
    /// warehouse has one), besides the synthetic ones.
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Repetitions per input (the median is reported).
    #[arg(long, default_value_t = 20)]
    reps: usize,
    /// Also time the SRM of this trained model's predictions of the same frames.
    #[arg(long)]
    model: Option<String>,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let m = crate::bench::srm::run(
        &ctx.warehouse,
        &crate::bench::srm::SrmOptions {
            pipeline: a.pipeline,
            frames: a.frames,
            reps: a.reps,
            model: a.model,
        },
    )?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
}

/// Example: `sogm navigate --model warehouse/models/<id> --episodes 2 --delay-ms 100`
#[derive(clap::Args, Debug)]
pub struct NavigateArgs {
    /// Pipeline file: [sogm] and [risk] describe the maps, [navigate] the episodes.
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Model for the SOGM planner: checkpoint folder or stored model id (without it that
    /// planner is left out).
    #[arg(long)]
    model: Option<String>,
    /// Episodes per behaviour (overrides [navigate] episodes).
    #[arg(long)]
    episodes: Option<usize>,
    /// Behaviours to run: bouncer, wanderer, flow (all by default).
    #[arg(long, value_delimiter = ',')]
    behaviours: Vec<String>,
    /// Planners to compare: static, constant_velocity, sogm, oracle, and the references
    /// static_truth and constant_velocity_truth (all by default).
    #[arg(long, value_delimiter = ',')]
    planners: Vec<String>,
    /// Fixed prediction delay in milliseconds (default: each prediction's measured time).
    #[arg(long)]
    delay_ms: Option<f64>,
    /// People per episode.
    #[arg(long)]
    actors: Option<usize>,
    /// Episode time limit in seconds.
    #[arg(long)]
    max_time: Option<f64>,
    /// Write one PNG per episode (the planners' paths over the floor) into this folder.
    #[arg(long)]
    png_dir: Option<PathBuf>,
}

pub(crate) fn navigate(ctx: &Ctx, a: NavigateArgs) -> anyhow::Result<Outcome> {
    let p = Pipeline::load_or_default(a.pipeline.as_deref())?;
    let settings = Settings {
        navigate: &p.navigate,
        sogm: &p.sogm,
        risk: &p.risk,
        tracker: &p.tracker,
    };
    let opts = TrialOptions {
        model: a.model,
        episodes: a.episodes,
        behaviours: a.behaviours,
        planners: a.planners,
        delay_ms: a.delay_ms,
        actors: a.actors,
        max_time_s: a.max_time,
        png_dir: a.png_dir,
    };
    let trials = Trials::new(&ctx.warehouse, settings, &opts)?;
    if trials.sogm_left_out() {
        eprintln!("navigate: no --model, so the sogm planner is left out");
    }
    let pb = super::bar(trials.episode_count() as u64, "navigate");
    let r = trials.run(&|| pb.inc(1))?;
    pb.finish_and_clear();
    emit(ctx, &serde_json::to_value(&r)?, || {
        crate::risk::trials::markdown(&r.rows)
    });
    Ok(Outcome::Ok)
}

/// Example: `sogm report --eval eval.json --navigate nav.json --episodes-dir episodes --out docs/report`
#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// Output of `sogm eval sogm --json`.
    #[arg(long)]
    eval: PathBuf,
    /// Output of `sogm navigate --json`.
    #[arg(long)]
    navigate: Option<PathBuf>,
    /// The folder of `sogm navigate --png-dir` (a few episode pictures are copied in).
    #[arg(long)]
    episodes_dir: Option<PathBuf>,
    #[arg(long, default_value = "report")]
    out: PathBuf,
    /// Also draw this model's predictions (panels and a GIF) on a validation session of the
    /// warehouse.
    #[arg(long)]
    model: Option<String>,
    /// The session of the pictures (the eval's first session by default).
    #[arg(long)]
    session: Option<String>,
    /// Frames in the GIF (0.1 s each).
    #[arg(long, default_value_t = 40)]
    frames: usize,
    #[arg(long)]
    pipeline: Option<PathBuf>,
}

pub(crate) fn report(ctx: &Ctx, a: ReportArgs) -> anyhow::Result<Outcome> {
    let model = match &a.model {
        Some(m) => Some((
            super::annotate::resolve_model(&ctx.warehouse, m)?,
            Pipeline::load_or_default(a.pipeline.as_deref())?,
        )),
        None => None,
    };
    let pictures = model.as_ref().map(|(dir, p)| Pictures {
        model_dir: dir,
        sogm: &p.sogm,
    });
    let opts = ReportOptions {
        eval: a.eval,
        navigate: a.navigate,
        episodes_dir: a.episodes_dir,
        out: a.out,
        session: a.session,
        frames: a.frames,
    };
    let w = crate::risk::report::write(&ctx.warehouse, pictures, &opts)?;
    emit(ctx, &serde_json::to_value(&w)?, || {
        format!(
            "wrote {} and {} with {} plots",
            w.markdown.display(),
            w.html.display(),
            w.pngs.len()
        )
    });
    Ok(Outcome::Ok)
}
