//! `sogm bench srm`: milliseconds per SRM of a 31 x 95 x 95 x 3 SOGM on one thread, for inputs
//! of three densities: the ground truth of real frames, a synthetic crowd of 20 people with a
//! spread like a prediction's, and the dense worst case where every cell is above the
//! hysteresis. Each against the sparse scatter alone in the same run.

use super::{BenchError, Measured};
use crate::pipeline::Pipeline;
use crate::risk::{RiskBuilder, Sogm};
use crate::sogm;
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

pub struct SrmOptions {
    pub pipeline: Option<PathBuf>,
    /// Ground-truth SOGMs of this many frames of the first annotated session (when the
    /// warehouse has one), besides the synthetic ones.
    pub frames: usize,
    /// Repetitions per input (the median is reported).
    pub reps: usize,
    /// Also time the SRM of this trained model's predictions of the same frames: a checkpoint
    /// folder, a registry alias or a stored model id.
    pub model: Option<String>,
}

pub fn run(warehouse: &Path, o: &SrmOptions) -> Result<Measured, BenchError> {
    use rand::{Rng, SeedableRng};
    let p = Pipeline::load_or_default(o.pipeline.as_deref())?;
    let sc = p.sogm;
    let builder = RiskBuilder::new(&p.risk, sc.dl_2d_m)?;
    let g = sogm::sample::ticks(&sc).len();
    let layers = sc.n_2d_layers + 1;
    let cells = g * g;
    let mk = |data: Vec<f32>| Sogm::around([0.0, 0.0], 0.0, &sc, data);
    let mut inputs: Vec<(String, Vec<Sogm>)> = Vec::new();
    // Ground truth of a real warehouse, when there is one.
    if let Ok(wh) = Warehouse::open(warehouse)
        && let Some(s) = crate::annotate::annotated_sessions(&wh)
            .ok()
            .and_then(|v| v.into_iter().next())
    {
        let src = crate::sogm::sample::SampleSource::load(&wh, &s)?;
        let limits = sogm::neighbour_limits(&wh, &src, &sc)?;
        let valid = src.valid(&sc);
        let step = (valid.len() / o.frames.max(1)).max(1);
        let samples: Vec<_> = valid
            .iter()
            .step_by(step)
            .take(o.frames)
            .map(|&k| src.sample(k, &sc, 0, &limits, false))
            .collect();
        if !samples.is_empty() {
            inputs.push((
                format!(
                    "ground truth, {} frames of session {}",
                    samples.len(),
                    &s[..8.min(s.len())]
                ),
                samples.iter().map(|x| Sogm::truth(x, &sc, 0)).collect(),
            ));
        }
        if let Some(dir) = o
            .model
            .as_deref()
            .map(|m| crate::warehouse::registry::resolve(warehouse, m))
            .transpose()?
        {
            let net = crate::eval::sogm::Predictor::load(&dir, &sc)?;
            let v: Vec<Sogm> = samples
                .iter()
                .map(|x| Sogm::predicted(x, &sc, 0, net.predict(x, sc.n_2d_layers)))
                .collect();
            inputs.push((
                format!("predictions of model {}, same frames", dir.display()),
                v,
            ));
        }
    }
    // A synthetic prediction: walls on the border, 20 people whose probability spreads over
    // a disk growing from 0.3 m to 1.5 m across the horizon (a banana-free stand-in for the
    // network's blur).
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut crowd = vec![0f32; layers * 3 * cells];
    let people: Vec<[f32; 4]> = (0..20)
        .map(|_| {
            [
                rng.random_range(0.0..g as f32),
                rng.random_range(0.0..g as f32),
                rng.random_range(-8.0..8.0),
                rng.random_range(-8.0..8.0),
            ]
        })
        .collect();
    for i in 0..g {
        for j in [0, 1, g - 2, g - 1] {
            crowd[i * g + j] = 0.9;
            crowd[j * g + i] = 0.9;
        }
    }
    for l in 0..layers {
        let tt = l as f32 / (layers - 1) as f32;
        let r = (0.3 + 1.2 * tt) / sc.dl_2d_m;
        for pp in &people {
            let (cx, cy) = (pp[0] + pp[2] * tt, pp[1] + pp[3] * tt);
            for i in (cx - r).floor().max(0.0) as usize..((cx + r).ceil() as usize).min(g) {
                for j in (cy - r).floor().max(0.0) as usize..((cy + r).ceil() as usize).min(g) {
                    let d = ((i as f32 - cx).powi(2) + (j as f32 - cy).powi(2)).sqrt() / r;
                    if d < 1.0 {
                        let c = &mut crowd[(l * 3 + 2) * cells + i * g + j];
                        *c = c.max(0.8 * (1.0 - d) / (1.0 + 2.0 * tt));
                    }
                }
            }
        }
    }
    inputs.push((
        "synthetic prediction, 20 people spreading to 1.5 m".into(),
        vec![mk(crowd)],
    ));
    inputs.push((
        "dense worst case (every cell at 0.5)".into(),
        vec![mk(vec![0.5; layers * 3 * cells])],
    ));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let sparse = RiskBuilder::new(&p.risk, sc.dl_2d_m)?.sparse_only();
    let time = |b: &RiskBuilder, sogms: &[Sogm]| -> Result<f64, BenchError> {
        pool.install(|| {
            let mut per = Vec::new();
            for _ in 0..o.reps.max(1) {
                let t = std::time::Instant::now();
                for s in sogms {
                    std::hint::black_box(b.compute(s)?);
                }
                per.push(t.elapsed().as_secs_f64() * 1e3 / sogms.len() as f64);
            }
            per.sort_by(f64::total_cmp);
            Ok(per[per.len() / 2])
        })
    };
    let mut rows = Vec::new();
    for (name, sogms) in &inputs {
        let ms = time(&builder, sogms)?;
        // The peer in the same run: every layer by the sparse scatter.
        let ms_sparse = time(&sparse, sogms)?;
        let values: usize = sogms.iter().map(|s| s.data.len()).sum();
        let active: usize = sogms
            .iter()
            .map(|s| s.data.iter().filter(|&&v| v > p.risk.hysteresis[0]).count())
            .sum();
        rows.push(serde_json::json!({ "input": name, "ms_per_srm": ms, "ms_per_srm_sparse_only": ms_sparse, "active_fraction": active as f64 / values.max(1) as f64 }));
    }
    // The headline figure is the first input: real frames when there are any.
    let first = rows.first().and_then(|r| r["ms_per_srm"].as_f64());
    let mut table = format!(
        "SRM of a {layers} x {g} x {g} x 3 SOGM, one thread, d0 {} m, p {} (median of {} reps; goal at most 3 ms)\n| input | cells above the hysteresis | ms per SRM | sparse scatter only | ratio |\n|---|---|---|---|---|\n",
        p.risk.radius_m, p.risk.p, o.reps
    );
    for r in &rows {
        let (ms, sp) = (
            r["ms_per_srm"].as_f64().unwrap_or(f64::NAN),
            r["ms_per_srm_sparse_only"].as_f64().unwrap_or(f64::NAN),
        );
        table.push_str(&format!(
            "| {} | {:.1}% | {ms:.2} | {sp:.2} | {:.1}x |\n",
            r["input"].as_str().unwrap_or(""),
            100.0 * r["active_fraction"].as_f64().unwrap_or(0.0),
            sp / ms
        ));
    }
    let json = serde_json::json!({ "ms_per_srm": first, "grid": [layers, g, g, 3], "radius_m": p.risk.radius_m, "p": p.risk.p, "threads": 1, "rows": rows });
    Ok(Measured { json, table })
}
