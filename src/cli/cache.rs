//! `sogm cache`, `sogm bench sample` and `sogm plot sample`.

use super::{Ctx, Outcome, emit};
use crate::sogm::{self, SogmConfig, sample::SampleSource};
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

/// Example: `sogm cache --pipeline pipelines/default.toml`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file whose [slam] and [sogm] sections configure the cache.
    #[arg(long)]
    pipeline: Option<PathBuf>,
}

fn configs(p: Option<&Path>) -> anyhow::Result<(crate::slam::SlamConfig, SogmConfig)> {
    let p = crate::pipeline::Pipeline::load_or_default(p)?;
    Ok((p.slam, p.sogm))
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let (slam, cfg) = configs(a.pipeline.as_deref())?;
    let wh = Warehouse::open(&ctx.warehouse)?;
    let _lock = wh.lock_stages("cache")?;
    let r = sogm::build_cache(&wh, &slam, &cfg, &super::annotate::progress())?;
    print_report(&r);
    emit(ctx, &serde_json::to_value(&r)?, || {
        format!("2D cache: {} sessions, {} frames", r.sessions, r.frames)
    });
    Ok(Outcome::Ok)
}

pub(crate) fn print_report(r: &sogm::CacheReport) {
    eprintln!("{}", r.log_line());
}

/// An annotated session by id prefix, or by default the first (`last == false`) or the last.
pub(super) fn session_id(
    wh: &Warehouse,
    prefix: Option<&str>,
    last: bool,
) -> anyhow::Result<String> {
    let sessions = crate::annotate::annotated_sessions(wh)?;
    match prefix {
        Some(p) => sessions
            .iter()
            .find(|s| s.starts_with(p))
            .cloned()
            .ok_or_else(|| {
                anyhow::anyhow!("no annotated session starts with {p:?} (see `sogm sessions`)")
            }),
        None => if last {
            sessions.last()
        } else {
            sessions.first()
        }
        .cloned()
        .ok_or_else(|| {
            anyhow::anyhow!(
                "no annotated session in {}: run `sogm annotate` and `sogm cache` first",
                wh.root().display()
            )
        }),
    }
}

/// The index of lidar frame `frame` among the session's frames with a full horizon, or of the
/// middle such frame by default.
pub(super) fn frame_index(
    src: &SampleSource,
    cfg: &SogmConfig,
    frame: Option<i32>,
) -> anyhow::Result<usize> {
    let valid = src.valid(cfg);
    match frame {
        Some(f) => valid
            .iter()
            .copied()
            .find(|&k| src.frames[k].frame == f)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "frame {f} has no full {} s horizon in session {}",
                    cfg.horizon_s,
                    src.session
                )
            }),
        None => valid.get(valid.len() / 2).copied().ok_or_else(|| {
            anyhow::anyhow!("session {} has no frame with a full horizon", src.session)
        }),
    }
}

fn source(
    wh: &Warehouse,
    slam: &crate::slam::SlamConfig,
    session: Option<&str>,
) -> anyhow::Result<SampleSource> {
    Ok(SampleSource::load(
        wh,
        &session_id(wh, session, false)?,
        slam,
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

/// Milliseconds per sample on one core (a one-thread rayon pool), augmentation on: the steady
/// state, and the first epoch where each frame is also reduced to its input cells.
pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let (slam, cfg) = configs(a.pipeline.as_deref())?;
    let wh = Warehouse::open(&ctx.warehouse)?;
    let src = source(&wh, &slam, a.session.as_deref())?;
    let limits = sogm::neighbour_limits(&wh, &src, &cfg)?;
    let valid = src.valid(&cfg);
    anyhow::ensure!(
        !valid.is_empty(),
        "session {} has no frame with {} s of future",
        src.session,
        cfg.horizon_s
    );
    let step = (valid.len() / a.samples.max(1)).max(1);
    let picks: Vec<usize> = valid
        .iter()
        .copied()
        .step_by(step)
        .take(a.samples)
        .collect();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    // Passes over the same frames: the first also reduces each frame to its input cells
    // (once per frame per run, as the first epoch of a training run does), the second is the
    // steady state every later epoch sees.
    let pass = || {
        pool.install(|| {
            let t = std::time::Instant::now();
            let mut points = 0usize;
            let mut parts = [0.0f64; 4];
            for &k in &picks {
                let s = src.sample(k, &cfg, 0, &limits, true);
                points += s.points.len();
                for i in 0..4 {
                    parts[i] += s.timings[i];
                }
            }
            (
                t.elapsed().as_secs_f64() * 1e3 / picks.len() as f64,
                points,
                parts,
            )
        })
    };
    // The machines this runs on are noisy: the steady state is the median of three passes.
    let (cold, _, _) = pass();
    let mut warm: Vec<(f64, usize, [f64; 4])> = (0..3).map(|_| pass()).collect();
    warm.sort_by(|a, b| a.0.total_cmp(&b.0));
    let fastest = warm[0].0;
    let (ms, points, parts) = warm[1];
    let part_ms: Vec<f64> = parts.iter().map(|p| p * 1e3 / picks.len() as f64).collect();
    let v = serde_json::json!({ "ms_per_sample": ms, "ms_per_sample_first_epoch": cold, "ms_per_sample_fastest_pass": fastest, "samples": picks.len(), "mean_points": points as f64 / picks.len() as f64, "limits": limits, "threads": 1, "ms_cloud_sogm_pyramid_pools2d": part_ms });
    emit(ctx, &v, || {
        format!(
            "| what | value |\n|---|---|\n| samples | {} |\n| mean level-0 points | {:.0} |\n| neighbour limits | {:?} / pools {:?} |\n| ms per sample, one core (median of 3 passes; fastest {:.2}) | {:.2} (goal: at most 20) |\n| of which cloud / SOGM / pyramid / 2D pools | {:.1} / {:.1} / {:.1} / {:.1} ms |\n| ms per sample, first epoch (frames reduced to input cells on first use) | {:.2} |",
            picks.len(),
            points as f64 / picks.len() as f64,
            limits.neighbors,
            limits.pools,
            fastest,
            ms,
            part_ms[0],
            part_ms[1],
            part_ms[2],
            part_ms[3],
            cold
        )
    });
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
    let (slam, cfg) = configs(a.pipeline.as_deref())?;
    let wh = Warehouse::open(&ctx.warehouse)?;
    let src = source(&wh, &slam, a.session.as_deref())?;
    let k = frame_index(&src, &cfg, a.frame)?;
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
