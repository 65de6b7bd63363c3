//! `sogm bench sample`: milliseconds per training sample on one core (a one-thread rayon pool),
//! augmentation on: the steady state, and the first epoch where each frame is also reduced to
//! its input cells.

use super::{BenchError, Measured};
use crate::sogm::{self, sample::SampleSource};
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

pub struct SampleOptions {
    pub pipeline: Option<PathBuf>,
    /// Session id or prefix; the first annotated session by default.
    pub session: Option<String>,
    pub samples: usize,
}

pub fn run(warehouse: &Path, o: &SampleOptions) -> Result<Measured, BenchError> {
    let p = crate::pipeline::Pipeline::load_or_default(o.pipeline.as_deref())?;
    let cfg = p.sogm;
    let wh = Warehouse::open(warehouse)?;
    let session = crate::annotate::annotated_session(&wh, o.session.as_deref(), false)?;
    let src = SampleSource::load(&wh, &session)?;
    let limits = sogm::neighbour_limits(&wh, &src, &cfg)?;
    let valid = src.valid(&cfg);
    if valid.is_empty() {
        return Err(BenchError::Usage(format!(
            "session {} has no frame with {} s of future",
            src.session, cfg.horizon_s
        )));
    }
    let step = (valid.len() / o.samples.max(1)).max(1);
    let picks: Vec<usize> = valid
        .iter()
        .copied()
        .step_by(step)
        .take(o.samples)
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
                for (p, t) in parts.iter_mut().zip(s.timings) {
                    *p += t;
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
    let part_ms = parts.map(|p| p * 1e3 / picks.len() as f64);
    let json = serde_json::json!({ "ms_per_sample": ms, "ms_per_sample_first_epoch": cold, "ms_per_sample_fastest_pass": fastest, "samples": picks.len(), "mean_points": points as f64 / picks.len() as f64, "limits": limits, "threads": 1, "ms_cloud_sogm_pyramid_pools2d": part_ms });
    let table = format!(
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
    );
    Ok(Measured { json, table })
}
