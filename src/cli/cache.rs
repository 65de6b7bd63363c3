//! `sogm cache`, `sogm bench sample` and `sogm plot sample`.

use super::{Ctx, Outcome, emit};
use crate::sogm::{self, SogmConfig, sample::SampleSource};
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

/// Example: `sogm cache --pipeline pipelines/default.toml`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file whose [sogm] section configures the cache.
    #[arg(long)]
    pipeline: Option<PathBuf>,
}

fn configs(p: Option<&Path>) -> anyhow::Result<SogmConfig> {
    Ok(crate::pipeline::Pipeline::load_or_default(p)?.sogm)
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let cfg = configs(a.pipeline.as_deref())?;
    let wh = Warehouse::open(&ctx.warehouse)?;
    let _lock = wh.lock_stages("cache")?;
    let r = sogm::build_cache(&wh, &cfg, &super::annotate::progress())?;
    print_report(&r);
    emit(ctx, &serde_json::to_value(&r)?, || {
        format!("2D cache: {} sessions, {} frames", r.sessions, r.frames)
    });
    Ok(Outcome::Ok)
}

pub(crate) fn print_report(r: &sogm::CacheReport) {
    eprintln!("{}", r.log_line());
}

fn source(wh: &Warehouse, session: Option<&str>) -> anyhow::Result<SampleSource> {
    Ok(SampleSource::load(
        wh,
        &crate::annotate::annotated_session(wh, session, false)?,
    )?)
}

/// Example: `sogm bench sample --samples 50`
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[arg(long)]
    pipeline: Option<PathBuf>,
    #[arg(long)]
    session: Option<String>,
    #[arg(long, default_value_t = 50)]
    samples: usize,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let m = crate::bench::sample::run(
        &ctx.warehouse,
        &crate::bench::sample::SampleOptions {
            pipeline: a.pipeline,
            session: a.session,
            samples: a.samples,
        },
    )?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
}

#[derive(clap::Args, Debug)]
pub struct PlotSampleArgs {
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Session id or prefix (the first annotated session by default).
    #[arg(long)]
    session: Option<String>,
    /// Lidar frame index (the middle valid frame by default).
    #[arg(long)]
    frame: Option<i32>,
    #[arg(long, default_value = "sample.png")]
    out: PathBuf,
    /// Apply the training augmentation (rotation, scale, noise) of this epoch.
    #[arg(long)]
    augment_epoch: Option<u64>,
}

pub(crate) fn plot_sample(ctx: &Ctx, a: PlotSampleArgs) -> anyhow::Result<Outcome> {
    let cfg = configs(a.pipeline.as_deref())?;
    let wh = Warehouse::open(&ctx.warehouse)?;
    let src = source(&wh, a.session.as_deref())?;
    let k = src.frame_index(&cfg, a.frame)?;
    let limits = sogm::neighbour_limits(&wh, &src, &cfg)?;
    let s = src.sample(
        k,
        &cfg,
        a.augment_epoch.unwrap_or(0),
        &limits,
        a.augment_epoch.is_some(),
    );
    sogm::sample_png(&s, &a.out)?;
    let dynamic = (0..s.stamps.len())
        .map(|t| {
            (0..s.grid * s.grid)
                .filter(|c| s.sogm[(t * s.grid * s.grid + c) * 3 + 2] >= 0.5)
                .count()
        })
        .collect::<Vec<_>>();
    emit(
        ctx,
        &serde_json::json!({ "session": s.session, "frame": s.frame, "path": a.out, "points": s.points.len(), "dynamic_cells_per_stamp": dynamic }),
        || {
            format!(
                "wrote {} (session {}, frame {})",
                a.out.display(),
                &s.session[..8.min(s.session.len())],
                s.frame
            )
        },
    );
    Ok(Outcome::Ok)
}
