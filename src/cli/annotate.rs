//! `sogm annotate`, `sogm eval labels` and `sogm plot map`.

use super::{Ctx, Outcome, emit};
use crate::annotate::{self, AnnotateReport};
use crate::eval::request::{self, EvalRequest};
use crate::pipeline::Pipeline;
use crate::warehouse::Warehouse;
use std::path::PathBuf;
use std::sync::Mutex;

/// Examples: `sogm annotate`, `sogm annotate --pipeline pipelines/default.toml --mapping-session <id>`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file whose [slam] and [annotate] sections configure the run (defaults otherwise).
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Session that fixes the map frame (first annotation run only); the earliest by default.
    #[arg(long)]
    mapping_session: Option<String>,
    /// Odometry topic for ICP's initial guess.
    #[arg(long)]
    odometry_topic: Option<String>,
}

/// Progress bars keyed by what is running; one at a time on stderr.
pub(crate) fn progress() -> impl Fn(&str, u64, u64) + Sync {
    let cur: Mutex<Option<(String, indicatif::ProgressBar)>> = Mutex::new(None);
    move |what: &str, done: u64, total: u64| {
        let Ok(mut g) = cur.lock() else { return };
        if g.as_ref().is_none_or(|(w, _)| w != what) {
            if let Some((_, pb)) = g.take() {
                pb.finish_and_clear();
            }
            *g = Some((what.to_string(), super::bar(total, what)));
        }
        if let Some((_, pb)) = g.as_ref() {
            pb.set_position(done);
            if done >= total {
                pb.finish_and_clear();
            }
        }
    }
}

pub(crate) fn print_report(r: &AnnotateReport) {
    for l in r.log_lines() {
        eprintln!("{l}");
    }
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = Pipeline::load_or_default(a.pipeline.as_deref())?;
    let (mut slam, mut cfg) = (p.slam, p.annotate);
    if let Some(m) = a.mapping_session {
        cfg.mapping_session = Some(m);
    }
    if let Some(t) = a.odometry_topic {
        slam.odometry_topic = t;
    }
    let wh = Warehouse::open(&ctx.warehouse)?;
    let _lock = wh.lock_stages("annotate")?;
    let r = annotate::annotate(&wh, &slam, &cfg, &progress())?;
    print_report(&r);
    emit(ctx, &serde_json::to_value(&r)?, || {
        format!("annotated sessions: {}", r.sessions.len())
    });
    Ok(if r.failed.is_empty() {
        Outcome::Ok
    } else {
        Outcome::DataLoss
    })
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(subcommand)]
    what: EvalWhat,
}

#[derive(clap::Subcommand, Debug)]
enum EvalWhat {
    /// Per-step AP of the dynamic channel for a trained model and the baselines.
    Sogm {
        #[arg(long)]
        pipeline: Option<PathBuf>,
        /// Model: a checkpoint folder of `sogm train --out`, or the id (or a unique prefix)
        /// of one the main job stored under `<warehouse>/models/`.
        #[arg(long)]
        model: Option<String>,
        /// A 2D-only network (`sogm train --grids-only`) scored as the `2d_only` baseline.
        #[arg(long)]
        baseline_2d: Option<String>,
        /// Validation sessions (id prefixes); the last annotated session by default.
        #[arg(long)]
        session: Vec<String>,
    },
    /// SLAM trajectory error and label IoU against simulator truth.
    Labels {
        #[arg(long)]
        pipeline: Option<PathBuf>,
        /// Topic of the true base pose.
        #[arg(long, default_value = "/ground_truth/state")]
        truth_topic: String,
    },
}

pub(crate) fn eval(ctx: &Ctx, a: EvalArgs) -> anyhow::Result<Outcome> {
    match a.what {
        EvalWhat::Sogm {
            pipeline,
            model,
            baseline_2d,
            session,
        } => {
            let p = Pipeline::load_or_default(pipeline.as_deref())?;
            let req = EvalRequest {
                model,
                baseline_2d,
                sessions: session,
            };
            let ev = request::evaluate(&ctx.warehouse, &p.sogm, &p.tracker, &req)?;
            emit(ctx, &ev.json()?, || ev.table());
            Ok(Outcome::Ok)
        }
        EvalWhat::Labels {
            pipeline,
            truth_topic,
        } => {
            let slam = Pipeline::load_or_default(pipeline.as_deref())?.slam;
            let wh = Warehouse::open(&ctx.warehouse)?;
            let r = crate::eval::labels(&wh, &slam, &truth_topic)?;
            emit(ctx, &serde_json::to_value(&r)?, || {
                let mut s = format!(
                    "{} sessions, {} frames, {} points\nATE RMSE: SLAM {:.3} m, odometry {:.3} m\nIoU:",
                    r.sessions, r.frames, r.points, r.ate_rmse_m, r.odom_ate_rmse_m
                );
                for (k, v) in &r.iou {
                    s.push_str(&format!(" {k} {v:.3}"));
                }
                s
            });
            Ok(Outcome::Ok)
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    #[command(subcommand)]
    what: PlotWhat,
}

#[derive(clap::Subcommand, Debug)]
enum PlotWhat {
    /// Top-down PNG of a session's day map coloured by label, with the trajectories.
    Map {
        /// Session id (or a unique prefix); the last annotated one by default.
        #[arg(long)]
        session: Option<String>,
        #[arg(long, default_value = "map.png")]
        out: PathBuf,
        /// Pixel size in metres.
        #[arg(long, default_value_t = 0.05)]
        resolution: f32,
    },
    /// PNG of one training sample's SOGM: static channels grey, dynamic steps cyan to green.
    Sample(super::cache::PlotSampleArgs),
    /// Learning curves of model folders (their `epochs.jsonl`) in one PNG: validation AP_tot
    /// against samples seen or training seconds, with horizontal reference lines.
    Curves {
        /// A run: `NAME=MODEL_DIR` (repeat to compare).
        #[arg(long = "run", required = true)]
        runs: Vec<String>,
        /// A reference level: `NAME=AP_TOT` (e.g. constant_velocity=22.3).
        #[arg(long = "line")]
        lines: Vec<String>,
        /// The x axis: samples or seconds.
        #[arg(long, default_value = "samples", value_parser = ["samples", "seconds"])]
        x: String,
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
        #[arg(long, default_value = "Validation AP_tot")]
        title: String,
    },
}

pub(crate) fn plot(ctx: &Ctx, a: PlotArgs) -> anyhow::Result<Outcome> {
    match a.what {
        PlotWhat::Map {
            session,
            out,
            resolution,
        } => {
            let wh = Warehouse::open(&ctx.warehouse)?;
            let r = crate::annotate::plot::map_png(&wh, session.as_deref(), &out, resolution)?;
            emit(ctx, &serde_json::to_value(&r)?, || {
                format!("wrote {}", out.display())
            });
            Ok(Outcome::Ok)
        }
        PlotWhat::Sample(a) => super::cache::plot_sample(ctx, a),
        PlotWhat::Curves {
            runs,
            lines,
            x,
            out,
            title,
        } => {
            let r = crate::train::curves::plot(&crate::train::curves::CurvesRequest {
                runs,
                lines,
                seconds: x == "seconds",
                title,
                out,
            })?;
            emit(ctx, &serde_json::to_value(&r)?, || {
                format!("wrote {}", r.png.display())
            });
            Ok(Outcome::Ok)
        }
    }
}

/// Example: `sogm bench annotate --sessions 10 --duration 10s`
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    s: super::simulate::BenchSessions,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let m = crate::bench::annotate::run(&a.s.options()?, &progress())?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
}

/// A model argument: a checkpoint folder, an alias of the registry (`champion`,
/// `challenger`), or the id (or a unique prefix) of a model stored under `<warehouse>/models/`.
pub(crate) fn resolve_model(warehouse: &std::path::Path, arg: &str) -> anyhow::Result<PathBuf> {
    Ok(crate::warehouse::registry::resolve(warehouse, arg)?)
}
