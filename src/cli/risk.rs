//! `sogm risk` and `sogm bench srm`.

use super::{Ctx, Outcome, emit};
use crate::pipeline::Pipeline;
use crate::risk::{RiskBuilder, Sogm};
use crate::sogm;
use crate::warehouse::Warehouse;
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
    let (slam, sc) = (p.slam, p.sogm);
    let wh = Warehouse::open(&ctx.warehouse)?;
    let model = a
        .model
        .as_deref()
        .map(|m| super::annotate::resolve_model(&ctx.warehouse, m))
        .transpose()?;
    let net = model
        .as_deref()
        .map(|dir| crate::eval::sogm::Predictor::load(dir, &sc))
        .transpose()?;
    // Samples with the history grids the network reads.
    let sc = net.as_ref().map_or(sc.clone(), |n| n.samples(&sc));
    let session = crate::annotate::annotated_session(&wh, a.session.as_deref(), true)?;
    let src = crate::sogm::sample::SampleSource::load_for(&wh, &session, &slam, &sc)?;
    let k = super::cache::frame_index(&src, &sc, a.frame)?;
    let limits = sogm::neighbour_limits(&wh, &src, &sc)?;
    let sample = src.sample(k, &sc, 0, &limits, false);
    let stamp = src.frames[k].stamp_ns;
    let (sogm, source) = match (&model, &net) {
        (Some(dir), Some(net)) => {
            let id = crate::warehouse::registry::weights_id(dir)?;
            (
                Sogm::predicted(
                    &sample,
                    &sc,
                    stamp,
                    net.predict_as(&sample, sc.n_2d_layers, p.risk.calibrated),
                ),
                id,
            )
        }
        _ => (Sogm::truth(&sample, &sc, stamp), "true_future".to_string()),
    };
    let builder = RiskBuilder::new(&p.risk, sc.dl_2d_m)?;
    let t = std::time::Instant::now();
    let m = builder.compute(&sogm)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let shown: Vec<usize> = [0, 10, 20, 30]
        .into_iter()
        .filter(|&l| l < m.layers)
        .collect();
    m.write_png(&a.out, &shown)?;
    let stored = if a.store {
        Some(crate::risk::store(
            &wh,
            &session,
            sample.frame,
            stamp,
            &source,
            &m,
        )?)
    } else {
        None
    };
    let occupied = |l: usize| {
        m.dynamic_risk[l * m.grid * m.grid..(l + 1) * m.grid * m.grid]
            .iter()
            .filter(|&&v| v > 0.5)
            .count()
    };
    let v = serde_json::json!({
        "session": session, "frame": sample.frame, "source": source, "layers": m.layers, "grid": m.grid,
        "ms_per_srm": ms, "png": a.out, "png_layers": shown,
        "dynamic_cells_above_half": (0..m.layers).map(occupied).collect::<Vec<_>>(),
        "rows_stored": stored.map(|s| s.0), "risk_maps_version": stored.map(|s| s.1),
    });
    emit(ctx, &v, || {
        let st = stored.map_or(String::new(), |(n, ver)| {
            format!("; {n} rows in risk_maps version {ver}")
        });
        format!(
            "risk of {source} at frame {} of {}: {} layers in {ms:.2} ms, {} (layers {shown:?}){st}",
            sample.frame,
            &session[..8.min(session.len())],
            m.layers,
            a.out.display()
        )
    });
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
    use crate::risk::navigate::{Predictor, episode, table};
    use crate::sim::crowd::Behaviour;
    let p = Pipeline::load_or_default(a.pipeline.as_deref())?;
    let mut cfg = p.navigate.clone();
    if let Some(e) = a.episodes {
        cfg.episodes = e;
    }
    if let Some(d) = a.delay_ms {
        cfg.prediction_delay_s = Some(d / 1e3);
    }
    if let Some(n) = a.actors {
        cfg.actors = n;
    }
    if let Some(t) = a.max_time {
        cfg.max_time_s = t;
    }
    let world = crate::sim::world::World::load(&cfg.world)?;
    let behaviours: Vec<Behaviour> = if a.behaviours.is_empty() {
        vec![Behaviour::Bouncer, Behaviour::Wanderer, Behaviour::Flow]
    } else {
        a.behaviours
            .iter()
            .map(|b| match b.as_str() {
                "bouncer" | "bounce" => Ok(Behaviour::Bouncer),
                "wanderer" | "wander" => Ok(Behaviour::Wanderer),
                "flow" => Ok(Behaviour::Flow),
                other => Err(anyhow::anyhow!(
                    "--behaviours takes bouncer, wanderer and flow (got {other:?})"
                )),
            })
            .collect::<anyhow::Result<_>>()?
    };
    const PLANNERS: [&str; 6] = [
        "static",
        "constant_velocity",
        "sogm",
        "static_truth",
        "constant_velocity_truth",
        "oracle",
    ];
    let wanted: Vec<String> = if a.planners.is_empty() {
        PLANNERS.map(String::from).to_vec()
    } else {
        a.planners.clone()
    };
    for w in &wanted {
        anyhow::ensure!(
            PLANNERS.contains(&w.as_str()),
            "--planners takes {} (got {w:?})",
            PLANNERS.join(", ")
        );
    }
    // The network, and the KPConv neighbour limits of the warehouse it was trained on.
    let net = match a
        .model
        .as_deref()
        .map(|m| super::annotate::resolve_model(&ctx.warehouse, m))
        .transpose()?
    {
        Some(dir) => {
            let net = crate::eval::sogm::Predictor::load(&dir, &p.sogm)?;
            let wh = Warehouse::open(&ctx.warehouse)?;
            let first = crate::annotate::annotated_sessions(&wh)?.into_iter().next().ok_or_else(|| anyhow::anyhow!("the SOGM planner needs the warehouse the model was trained on (--warehouse): it has no annotated session"))?;
            let src = crate::sogm::sample::SampleSource::load(&wh, &first, &p.slam)?;
            let limits = sogm::neighbour_limits(&wh, &src, &p.sogm)?;
            Some((net, limits))
        }
        None => None,
    };
    if wanted.iter().any(|w| w == "sogm") && net.is_none() {
        eprintln!("navigate: no --model, so the sogm planner is left out");
    }
    let mut predictors: Vec<Predictor> = Vec::new();
    for w in &wanted {
        match w.as_str() {
            "static" => predictors.push(Predictor::Static),
            "constant_velocity" => predictors.push(Predictor::ConstantVelocity),
            "static_truth" => predictors.push(Predictor::StaticTruth),
            "constant_velocity_truth" => predictors.push(Predictor::ConstantVelocityTruth),
            "oracle" => predictors.push(Predictor::Oracle),
            _ => {
                if let Some((n, l)) = &net {
                    predictors.push(Predictor::Sogm(n, l));
                }
            }
        }
    }
    let n_pred = predictors.len();
    let jobs: Vec<(Behaviour, u64, usize)> = behaviours
        .iter()
        .enumerate()
        .flat_map(|(bi, &b)| {
            (0..cfg.episodes).flat_map(move |e| {
                (0..n_pred).map(move |pi| (b, cfg.seed + (bi * 1000 + e) as u64, pi))
            })
        })
        .collect();
    let pb = super::bar(jobs.len() as u64, "navigate");
    // Episodes run in parallel; each is deterministic on its own (with --delay-ms).
    use rayon::prelude::*;
    let episodes: Vec<crate::risk::navigate::Episode> = jobs
        .par_iter()
        .map(|&(b, seed, pi)| {
            let r = episode(
                &world,
                b,
                seed,
                &predictors[pi],
                &cfg,
                &p.sogm,
                &p.risk,
                &p.tracker,
            );
            pb.inc(1);
            r
        })
        .collect::<Result<_, _>>()?;
    pb.finish_and_clear();
    let rows = table(&episodes);
    let pngs = match &a.png_dir {
        Some(d) => crate::risk::navigate::write_pngs(&world, &episodes, d)?,
        None => vec![],
    };
    let v = serde_json::json!({ "rows": rows, "episodes": episodes, "delay_s": cfg.prediction_delay_s, "actors": cfg.actors, "pngs": pngs });
    emit(ctx, &v, || {
        let mut s = String::from(
            "| planner | behaviour | episodes | collision rate | collisions / ep | near misses / ep | min distance (m) | reached | time to goal (s) | path (m) | ms / prediction |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for r in &rows {
            s.push_str(&format!(
                "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {:.1} | {:.1} |\n",
                r.planner,
                r.behaviour,
                r.episodes,
                r.collision_rate,
                r.collisions_per_episode,
                r.near_misses_per_episode,
                r.mean_min_distance_m,
                r.success_rate,
                r.mean_time_to_goal_s
                    .map_or("-".into(), |t| format!("{t:.1}")),
                r.mean_path_length_m,
                r.mean_prediction_ms
            ));
        }
        s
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
    let mut pictures = Vec::new();
    if let Some(m) = &a.model {
        let dir = super::annotate::resolve_model(&ctx.warehouse, m)?;
        let p = Pipeline::load_or_default(a.pipeline.as_deref())?;
        let wh = Warehouse::open(&ctx.warehouse)?;
        // The pictures show the session the evaluation scored, unless told otherwise.
        let ev: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&a.eval)?).unwrap_or_default();
        let wanted = a
            .session
            .clone()
            .or_else(|| ev["sessions"][0].as_str().map(String::from));
        let session = crate::annotate::annotated_session(&wh, wanted.as_deref(), true)?;
        pictures = crate::eval::report::write_predictions(
            &wh, &p.slam, &p.sogm, &dir, &session, a.frames, &a.out,
        )?;
    }
    let w = crate::eval::report::write(
        &a.eval,
        a.navigate.as_deref(),
        a.episodes_dir.as_deref(),
        &pictures,
        &a.out,
    )?;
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
