//! `sogm bench train`: training samples/s and inference ms per sample of the network, and of
//! the PyTorch script of the same architecture (`tests/python/train_reference.py`) on the same
//! samples, batches, threads and loss, in one run.

use super::{BenchError, Measured, Progress};
use crate::model::ModelConfig;
use crate::train::TrainConfig;
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

pub struct TrainBenchOptions {
    pub pipeline: Option<PathBuf>,
    pub model: ModelConfig,
    /// The architecture and width presets the model was made from, for the report.
    pub arch: String,
    pub width: String,
    /// Samples built from the first annotated session (spread over its frames).
    pub samples: usize,
    /// Timed training steps of `batch` samples (after two untimed warm-up steps).
    pub steps: usize,
    pub batch: usize,
    /// Skip the PyTorch reference.
    pub no_python: bool,
}

pub fn run(
    warehouse: &Path,
    o: &TrainBenchOptions,
    progress: Progress,
) -> Result<Measured, BenchError> {
    use crate::model::SogmNet;
    use burn::tensor::Device;
    let p = crate::pipeline::Pipeline::load_or_default(o.pipeline.as_deref())?;
    let model = o.model.clone();
    let sc = model.samples(&p.sogm);
    let wh = Warehouse::open(warehouse)?;
    let session = crate::annotate::annotated_sessions(&wh)?
        .into_iter()
        .next()
        .ok_or_else(|| {
            BenchError::Usage(format!(
                "no annotated session in {}: run `sogm run pipelines/default.toml` first",
                warehouse.display()
            ))
        })?;
    let src = crate::sogm::sample::SampleSource::load_for(&wh, &session, &sc)?;
    let limits = crate::sogm::neighbour_limits(&wh, &src, &sc)?;
    let valid = src.valid(&sc);
    if valid.len() < o.batch.max(1) {
        return Err(BenchError::Usage(format!(
            "session {session} has {} frames with {} s of future; the benchmark needs {}",
            valid.len(),
            sc.horizon_s,
            o.batch.max(1)
        )));
    }
    let step = (valid.len() / o.samples.max(1)).max(1);
    let samples: Vec<_> = valid
        .iter()
        .step_by(step)
        .take(o.samples.max(o.batch))
        .map(|&k| src.sample(k, &sc, 0, &limits, true))
        .collect();
    let cfg = TrainConfig {
        model,
        batch: o.batch.max(1),
        ..TrainConfig::default()
    };
    let threads = rayon::current_num_threads();
    let dir = super::scratch("train");
    export_samples(&dir, &samples, &cfg, &sc, o.steps, threads)?;
    let batches: Vec<&[crate::sogm::sample::SogmSample]> = samples.chunks(cfg.batch).collect();
    let steps = cfg.model.steps;

    // Training: forward, loss, backward and the SGD step, tensors built from the samples each
    // step as `sogm train` does; two warm-up steps untimed.
    let device = Device::default().autodiff();
    device.seed(0);
    let geo = crate::model::Geometry::of(&sc);
    let mut net = SogmNet::new(&cfg.model, &geo, &device);
    crate::train::initialise(&net);
    let mut optim = crate::train::optimizer(&cfg);
    let pool = crate::train::gradient_pool();
    let (mut timed, mut served, mut losses) = (0.0f64, 0usize, Vec::new());
    // Seconds in the batch's gradients (tensors, forward, loss, backward) and the optimiser.
    let mut split = [0.0f64; 2];
    for i in 0..o.steps + 2 {
        let chunk = batches[i % batches.len()];
        let t = std::time::Instant::now();
        let (grads, l) = crate::train::batch_gradients(&net, chunk, &cfg, i as u64, &device, &pool);
        losses.push(l[0]);
        let t1 = t.elapsed().as_secs_f64();
        net = optim.step(cfg.lr, net, grads);
        if i >= 2 {
            split[0] += t1;
            split[1] += t.elapsed().as_secs_f64() - t1;
            timed += t.elapsed().as_secs_f64();
            served += chunk.len();
        }
        progress("bench train: sogm", i as u64 + 1, o.steps as u64 + 2);
    }
    let train_sps = served as f64 / timed.max(1e-9);
    // Inference: one sample at a time on the plain device (batch norm on running statistics).
    let plain = Device::default();
    let inf = SogmNet::new(&cfg.model, &geo, &plain);
    let mut inf_ms = Vec::new();
    for (i, s) in samples.iter().enumerate().take(samples.len().min(6)) {
        let t = std::time::Instant::now();
        let b = crate::train::batch(std::slice::from_ref(s), &plain);
        let c = [crate::batch::cloud(s, &plain)];
        let fwd = inf.forward(b.input, b.history, b.tracked, &c, steps);
        let _ = fwd.out.future.last().map(|x| x.clone().into_data());
        if i > 0 {
            inf_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let inf_ms = inf_ms.iter().sum::<f64>() / inf_ms.len().max(1) as f64;
    let torch = if o.no_python {
        None
    } else {
        python_reference(&dir)
    };
    let _ = std::fs::remove_dir_all(&dir);
    let t_sps = torch
        .as_ref()
        .and_then(|v| v["train_samples_per_s"].as_f64());
    let t_ms = torch
        .as_ref()
        .and_then(|v| v["infer_ms_per_sample"].as_f64());
    let mean_points =
        samples.iter().map(|s| s.points.len()).sum::<usize>() as f64 / samples.len() as f64;
    let json = serde_json::json!({
        "arch": o.arch, "width": o.width, "batch": cfg.batch, "threads": threads,
        "samples": samples.len(), "mean_points": mean_points, "timed_steps": o.steps,
        "sogm": {"parameters": burn::module::Module::num_params(&inf), "train_samples_per_s": train_sps,
            "ms_per_step_gradients_optimiser": split.map(|x| x * 1e3 / o.steps.max(1) as f64), "infer_ms_per_sample": inf_ms, "losses": losses},
        "torch": torch,
        "train_ratio": t_sps.map(|t| train_sps / t),
        "infer_ratio": t_ms.map(|t| t / inf_ms),
    });
    let f = |x: Option<f64>, d: usize| x.map_or("n/a".into(), |x| format!("{x:.d$}"));
    let table = format!(
        "| what ({} {} preset, batch {}, {} threads, {:.0} level-0 points per sample) | sogm (Burn) | PyTorch | sogm / PyTorch |\n|---|---|---|---|\n| training samples/s | {:.2} | {} | {} |\n| inference ms per sample | {:.0} | {} | {} |",
        o.arch,
        o.width,
        cfg.batch,
        threads,
        mean_points,
        train_sps,
        f(t_sps, 2),
        f(t_sps.map(|t| train_sps / t), 2),
        inf_ms,
        f(t_ms, 0),
        f(t_ms.map(|t| t / inf_ms), 2),
    );
    Ok(Measured { json, table })
}

/// Writes the samples for the PyTorch script: `manifest.json` (model settings, loss and
/// optimiser settings, and per sample the arrays' names, types, shapes and byte offsets) and
/// one little-endian `sample_<i>.bin` per sample.
fn export_samples(
    dir: &Path,
    samples: &[crate::sogm::sample::SogmSample],
    cfg: &TrainConfig,
    sc: &crate::sogm::SogmConfig,
    steps: usize,
    threads: usize,
) -> Result<(), BenchError> {
    use burn::tensor::Device;
    std::fs::create_dir_all(dir).map_err(super::io(dir))?;
    let device = Device::default();
    let mut entries = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        let mut bytes: Vec<u8> = Vec::new();
        let mut arrays = Vec::new();
        let mut put_f32 = |name: String, v: &[f32], shape: Vec<usize>, bytes: &mut Vec<u8>| {
            arrays.push(serde_json::json!({"name": name, "dtype": "f32", "shape": shape, "offset": bytes.len()}));
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        };
        let b = crate::train::batch(std::slice::from_ref(s), &device);
        let data = |t: burn::tensor::Tensor<4>| -> Vec<f32> {
            t.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap_or_default()
        };
        let g = s.grid;
        let n0 = s.points.len();
        put_f32(
            "features".into(),
            &s.features.concat(),
            vec![n0, 3],
            &mut bytes,
        );
        let (targets, mask) = crate::batch::class_targets(&s.labels);
        put_f32("target_mask".into(), &mask, vec![n0], &mut bytes);
        put_f32("gt0".into(), &data(b.gt0), vec![3, g, g], &mut bytes);
        put_f32("merged".into(), &data(b.merged), vec![3, g, g], &mut bytes);
        let fut: Vec<f32> = b.future.into_iter().flat_map(data).collect();
        put_f32(
            "future".into(),
            &fut,
            vec![fut.len() / (3 * g * g), 3, g, g],
            &mut bytes,
        );
        for (l, lv) in s.pyramid.iter().enumerate() {
            let p = crate::batch::padded_points(&lv.points);
            put_f32(
                format!("pts{l}"),
                &p,
                vec![lv.points.len() + 1, 3],
                &mut bytes,
            );
        }
        let mut put_i64 = |name: String, v: Vec<i64>, bytes: &mut Vec<u8>| {
            arrays.push(serde_json::json!({"name": name, "dtype": "i64", "shape": [v.len()], "offset": bytes.len()}));
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        };
        let ints = |v: &[u32]| v.iter().map(|&x| i64::from(x)).collect::<Vec<i64>>();
        put_i64("targets".into(), targets, &mut bytes);
        put_i64("pools_2d".into(), ints(&s.pools_2d), &mut bytes);
        for (l, lv) in s.pyramid.iter().enumerate() {
            put_i64(format!("nb{l}"), ints(&lv.neighbors), &mut bytes);
            if !lv.pools.is_empty() {
                put_i64(format!("pools{l}"), ints(&lv.pools), &mut bytes);
                put_i64(format!("up{l}"), ints(&lv.upsamples), &mut bytes);
            }
        }
        let file = format!("sample_{i}.bin");
        let path = dir.join(&file);
        std::fs::write(&path, &bytes).map_err(super::io(&path))?;
        entries.push(serde_json::json!({
            "file": file,
            "arrays": arrays,
            "grid": g,
            "max_2d_pools": s.pools_2d.len() / (g * g).max(1),
            "levels": s.pyramid.iter().map(|l| serde_json::json!({"n": l.points.len(), "k": l.limit, "pool_k": l.pool_limit})).collect::<Vec<_>>(),
        }));
    }
    use crate::model::kpfcnn::{CONV_RADIUS_CELLS, KP_EXTENT_CELLS, N_KERNEL};
    let kernel: Vec<[f32; 3]> = crate::model::kpconv::kernel_points(N_KERNEL);
    let m = serde_json::json!({
        "model": cfg.model,
        "pyramid_levels": sc.levels,
        "first_dl": sc.first_dl_m,
        "kernel_points_unit": kernel,
        "conv_radius_cells": CONV_RADIUS_CELLS,
        "kp_extent_cells": KP_EXTENT_CELLS,
        "batch": cfg.batch,
        "steps": steps,
        "threads": threads,
        "lr": cfg.lr,
        "momentum": cfg.momentum,
        "weight_decay": cfg.weight_decay,
        "grad_clip_value": cfg.grad_clip_value,
        "prop_weight": cfg.prop_weight,
        "neg_pos_ratio": cfg.neg_pos_ratio,
        "dynamic_weight": cfg.dynamic_weight,
        "loss_3d": cfg.loss_3d,
        "samples": entries,
    });
    let path = dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&m)?).map_err(super::io(&path))?;
    Ok(())
}

/// Runs the PyTorch script on the exported samples; None (with the reason on stderr) when
/// python3 or torch is missing or the script fails.
fn python_reference(dir: &Path) -> Option<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/train_reference.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(dir)
        .stderr(std::process::Stdio::inherit())
        .output();
    match out {
        Ok(o) if o.status.success() => serde_json::from_slice(&o.stdout).ok(),
        Ok(_) => {
            eprintln!(
                "bench train: the PyTorch reference failed (install it with `python3 -m pip install -r tests/python/bench-requirements.txt`)"
            );
            None
        }
        Err(e) => {
            eprintln!("bench train: python3: {e}");
            None
        }
    }
}
