//! The training run (`sogm train`): the sessions split and their samples loaded, the network
//! built, resumed or fine-tuned, then the epoch loop, each epoch ending with an atomic
//! checkpoint (weights, optimiser momentum, state file), its validation and, with selection
//! sessions, the choice of the best checkpoint (reference section 3.6 schedule).

use super::average::WeightAverage;
use super::epoch_log::Curve;
use super::selection::{finish_selection, keep_best, read_best};
use super::{
    EpochReport, Selected, Split, TrainConfig, TrainError, TrainReport, batch_gradients,
    gradient_pool, optimizer, split, with_stable_ids,
};
use crate::model::SogmNet;
use crate::sogm::sample::{BatchRule, Loader, SampleSource, SogmSample};
use crate::sogm::{self, SogmConfig};
use burn::tensor::Device;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;
use std::collections::BTreeSet;
use std::sync::Arc;

/// With weight averaging, the training weights beside the checkpoint (which then holds the
/// average, the run's model): only a resume reads them.
const LIVE: &str = "live.safetensors";

/// The samples (source, frame) of `epoch` in the order they are served, and the generator
/// that then draws the epoch's step seeds.
fn epoch_order(
    all: &[(usize, usize)],
    cfg: &TrainConfig,
    epoch: usize,
) -> (Vec<(usize, usize)>, rand_chacha::ChaCha8Rng) {
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9));
    let mut order = all.to_vec();
    order.shuffle(&mut rng);
    let n = (cfg.steps_per_epoch * cfg.batch).min(order.len().max(cfg.batch));
    (order.into_iter().cycle().take(n).collect(), rng)
}

/// Trains from scratch, or resumes from `<dir>/checkpoint.safetensors` when it exists.
pub fn train(
    wh: &crate::warehouse::Warehouse,
    sc: &SogmConfig,
    cfg: &TrainConfig,
    dir: &std::path::Path,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<TrainReport, TrainError> {
    // The samples carry the history grids the network reads.
    let sc = &cfg.model.samples(sc);
    let snap = cfg
        .snapshot
        .as_deref()
        .map(|n| {
            wh.fetch("snapshots")
                .map_err(|e| crate::warehouse::snapshot::SnapshotError::Io {
                    path: "snapshots".into(),
                    msg: e.to_string(),
                })?;
            crate::warehouse::snapshot::Snapshot::load(wh.files_dir(), n)
        })
        .transpose()
        .map_err(|e| TrainError::Usage(e.to_string()))?;
    // A snapshot's tables are read at its versions, whatever the warehouse holds now.
    let pinned;
    let wh = match &snap {
        Some(s) => {
            pinned = crate::warehouse::Warehouse::open_pinned(wh.root(), s.pins())
                .map_err(|e| TrainError::Usage(format!("snapshot {}: {e}", s.name)))?;
            &pinned
        }
        None => wh,
    };
    let mut all_sessions = crate::annotate::annotated_sessions(wh)?;
    if let Some(s) = &snap {
        all_sessions.retain(|x| s.sessions.contains(x));
    }
    if all_sessions.is_empty() {
        return Err(TrainError::Usage(
            "no annotated session: run `sogm annotate` and `sogm cache` first".into(),
        ));
    }
    let Split {
        train: sessions,
        select,
        val,
    } = split(&all_sessions, cfg)?;
    // Sessions are read twice: first without points, to draw every epoch's samples, then with
    // the points of only the frames those samples read (a fine-tune touches a few frames of
    // each session), two sessions at a time (Parquet decoding is single-threaded).
    let skeletons: Vec<SampleSource> = sessions
        .par_iter()
        .map(|s| SampleSource::skeleton(wh, s))
        .collect::<Result<_, _>>()?;
    let mut all: Vec<(usize, usize)> = Vec::new();
    for (i, s) in skeletons.iter().enumerate() {
        all.extend(
            s.valid(sc)
                .into_iter()
                .filter(|&k| {
                    snap.as_ref()
                        .is_none_or(|sn| sn.selects(&s.session, i64::from(s.frames[k].frame)))
                })
                .map(|k| (i, k)),
        );
    }
    if all.is_empty() {
        return Err(TrainError::NoSamples(format!(
            "no frame has {} s of future in the annotated sessions",
            sc.horizon_s
        )));
    }
    let mut keys: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); skeletons.len()];
    for epoch in 0..cfg.epochs {
        for (i, k) in epoch_order(&all, cfg, epoch).0 {
            keys[i].insert(k);
        }
    }
    // The neighbour limits are calibrated on the first session.
    keys[0].extend(sogm::calibration_keys(wh, &skeletons[0], sc));
    let sources: Vec<SampleSource> = skeletons
        .into_par_iter()
        .zip(keys.par_iter())
        .map(|(s, keys)| s.with_points(wh, sc, keys))
        .collect::<Result<_, _>>()?;
    let limits = sogm::neighbour_limits(wh, &sources[0], sc)?;
    let sources = Arc::new(sources);
    let device = Device::default().autodiff();
    // Parameter initialisation draws from the backend's generator: seed it.
    device.seed(cfg.seed);
    let mut net = SogmNet::new(&cfg.model, &crate::model::Geometry::of(sc), &device);
    let werr = |path: &std::path::Path, msg: String| TrainError::Checkpoint {
        path: path.display().to_string(),
        msg,
    };
    std::fs::create_dir_all(dir).map_err(|e| werr(dir, e.to_string()))?;
    let ckpt = dir.join("checkpoint.safetensors");
    let state = dir.join(crate::model::checkpoint::CheckpointRecord::FILE);
    let mut start = 0usize;
    let mut resumed = None;
    let mut resumed_average: Option<SogmNet> = None;
    let (mut seen, mut trained_s) = (0usize, 0.0f64);
    if ckpt.exists() && state.exists() {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut store = SafetensorsStore::from_file(&ckpt);
        net.load_from(&mut store)
            .map_err(|e| werr(&ckpt, format!("{e:?}: delete it to start over")))?;
        let rec = crate::model::checkpoint::CheckpointRecord::read(dir)?;
        // With averaging, the checkpoint is the average and the live weights are beside it.
        if cfg.average_decay > 0.0 {
            let live = dir.join(LIVE);
            if !live.exists() {
                return Err(werr(
                    &live,
                    "the checkpoint is an average but the live weights are missing: delete the \
                     folder to start over"
                        .into(),
                ));
            }
            resumed_average = Some(net.clone());
            let mut store = SafetensorsStore::from_file(&live);
            net.load_from(&mut store)
                .map_err(|e| werr(&live, format!("{e:?}: delete the folder to start over")))?;
        }
        start = rec.epochs_done;
        resumed = Some(start);
        seen = rec.last.samples_seen;
        trained_s = rec.last.train_seconds;
    } else if let Some(parent) = &cfg.init_from {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let from = parent.join("checkpoint.safetensors");
        if !from.exists() {
            return Err(werr(
                &from,
                "no checkpoint to fine-tune from: train that model first, or drop init_from".into(),
            ));
        }
        let mut store = SafetensorsStore::from_file(&from);
        net.load_from(&mut store).map_err(|e| {
            werr(
                &from,
                format!("{e:?}: was it trained with the same [train.model] settings?"),
            )
        })?;
    }
    let mut net = with_stable_ids(net);
    // The average starts at the weights the run starts from: a fine-tune's shipped model, a
    // resumed run's saved average, or the random initialisation (with a warm-up).
    let mut average = (cfg.average_decay > 0.0).then(|| {
        WeightAverage::new(
            resumed_average.as_ref().unwrap_or(&net),
            cfg.average_decay,
            cfg.init_from.is_none(),
        )
    });
    let mut optim = optimizer(cfg);
    // The optimiser's state (SGD momentum) is saved beside each checkpoint and restored on
    // resume; a fine-tune (`init_from`) starts it afresh, as does a checkpoint written before
    // it was saved.
    let optim_path = dir.join("optimizer.bpk");
    let optimizer_restored = resumed.map(|_| optim_path.exists());
    if optimizer_restored == Some(false) {
        eprintln!(
            "train: warning: {} is missing, so SGD momentum restarts from zero at epoch {}; \
             the run will differ from an uninterrupted one",
            optim_path.display(),
            start + 1
        );
    }
    if optimizer_restored == Some(true) {
        let record = burn::optim::OptimizerRecord::load(&optim_path).map_err(|e| {
            werr(
                &optim_path,
                format!("{e:?}: delete it to restart the optimiser"),
            )
        })?;
        optim = optim.load_record(record);
    }
    let pool = gradient_pool();
    let mut reports = Vec::new();
    let mut curve = Curve::open(dir, start)?;
    let mut final_validation = None;
    // The network alone on `sessions`: the eval stage adds the baselines it needs.
    let validate = |model: Option<&std::path::Path>, sessions: &[String]| {
        crate::eval::sogm::evaluate(
            wh,
            sc,
            model,
            None,
            sessions,
            &crate::eval::sogm::EvalOptions::default(),
        )
        .map_err(|e| TrainError::Validation(e.to_string()))
    };
    // With selection sessions, the best checkpoint so far (`best.json`, kept across resumes);
    // a fine-tune's starting weights are the first candidate, so training that does not beat
    // them leaves them in place.
    let mut best = read_best(dir)?;
    if !select.is_empty() && resumed.is_none() {
        if let Some(parent) = &cfg.init_from {
            let ap = validate(Some(parent), &select)?
                .predictors
                .get("model")
                .map_or(f64::NAN, |m| m.ap_tot);
            if ap.is_finite() {
                let b = Selected {
                    epoch: None,
                    select_ap_tot: ap,
                    start_select_ap_tot: Some(ap),
                };
                keep_best(dir, &parent.join("checkpoint.safetensors"), &b)?;
                best = Some(b);
            }
        }
    }
    for epoch in start..cfg.epochs {
        let (order, mut rng) = epoch_order(&all, cfg, epoch);
        let n = order.len();
        let loader = Loader::new(
            sources.clone(),
            order,
            sc.clone(),
            limits.clone(),
            epoch as u64,
            true,
            cfg.batch * 2,
        );
        let lr = cfg.lr * cfg.lr_decay_per_epoch.powi(epoch as i32);
        let t0 = std::time::Instant::now();
        let (mut sum, mut sum_i, mut sum_p, mut sum_3, mut steps, mut served) =
            (0.0, 0.0, 0.0, 0.0, 0usize, 0usize);
        let rule = BatchRule {
            max_samples: cfg.batch,
            point_budget: cfg.batch_points,
        };
        let mut pending: Vec<SogmSample> = Vec::new();
        // The average's warm-up counts steps as if every epoch had its nominal number, so a
        // resumed run counts as an uninterrupted one does.
        let mut step_no = (epoch * cfg.steps_per_epoch) as u64;
        let mut step = |pending: &mut Vec<SogmSample>, net: SogmNet| -> SogmNet {
            // Each step's random negatives come from a seed drawn in step order, so the run is
            // reproducible however rayon schedules the samples.
            let seed = rand::Rng::random::<u64>(&mut rng);
            let (grads, [l, li, lp, l3]) =
                batch_gradients(&net, pending, cfg, seed, &device, &pool);
            served += pending.len();
            pending.clear();
            sum += l;
            sum_i += li;
            sum_p += lp;
            sum_3 += l3;
            steps += 1;
            progress(&format!("epoch {epoch}"), served as u64, n as u64);
            let net = optim.step(lr, net, grads);
            if let Some(a) = average.as_mut() {
                a.update(&net, step_no);
            }
            step_no += 1;
            net
        };
        for s in loader {
            let points: usize = pending.iter().map(|p| p.points.len()).sum();
            if rule.closes_before(pending.len(), points, s.points.len()) {
                net = step(&mut pending, net);
            }
            pending.push(s);
        }
        if !pending.is_empty() {
            net = step(&mut pending, net);
        }
        let secs = t0.elapsed().as_secs_f64();
        seen += served;
        trained_s += secs;
        let r = EpochReport {
            samples_seen: seen,
            train_seconds: trained_s,
            epoch,
            loss: sum / steps.max(1) as f64,
            loss_init: sum_i / steps.max(1) as f64,
            loss_prop: sum_p / steps.max(1) as f64,
            loss_3d: sum_3 / steps.max(1) as f64,
            samples_per_s: served as f64 / secs.max(1e-9),
            lr,
            val_ap_tot: None,
            val_ap_now: None,
            select_ap_tot: None,
        };
        // The state file (epochs done, last report, model settings), written beside and renamed
        // over so a kill never leaves half of it.
        let write_state = |r: &EpochReport| -> Result<(), TrainError> {
            let rec = crate::model::checkpoint::CheckpointRecord {
                epochs_done: epoch + 1,
                last: r.clone(),
                model: cfg.model.clone(),
                selected: None,
                calibration: None,
            };
            Ok(rec.write(dir)?)
        };
        // burn keeps each thread's last batch-norm update pending until that thread's next one,
        // and a save reads only the folded value: fold them now, so the saved statistics include
        // the epoch's last steps and a resumed run's match an uninterrupted run's (the copy that
        // `valid` returns shares the statistics with `net`; it is the fold that is wanted).
        let _ = burn::module::Module::valid(&net);
        // Atomic checkpoint: write beside, then rename over.
        {
            use burn::store::{ModuleSnapshot, SafetensorsStore};
            let tmp = dir.join("checkpoint.safetensors.partial");
            let mut store = SafetensorsStore::from_file(&tmp);
            // The model: the average when there is one, else the live weights.
            let averaged = average.as_ref().map(|a| a.averaged(&net));
            averaged
                .as_ref()
                .unwrap_or(&net)
                .save_into(&mut store)
                .map_err(|e| werr(&tmp, format!("{e:?}")))?;
            let live_tmp = dir.join(format!("{LIVE}.partial"));
            if averaged.is_some() {
                let mut live = SafetensorsStore::from_file(&live_tmp);
                net.save_into(&mut live)
                    .map_err(|e| werr(&live_tmp, format!("{e:?}")))?;
            }
            let otmp = dir.join("optimizer.bpk.partial");
            optim
                .to_record()
                .save(&otmp)
                .map_err(|e| werr(&otmp, format!("{e:?}")))?;
            // The state file goes last: until it says the epoch is done, a resume redoes the
            // epoch (from the new weights, should a kill fall between these renames).
            if averaged.is_some() {
                let live = dir.join(LIVE);
                std::fs::rename(&live_tmp, &live).map_err(|e| werr(&live, e.to_string()))?;
            }
            std::fs::rename(&tmp, &ckpt).map_err(|e| werr(&ckpt, e.to_string()))?;
            std::fs::rename(&otmp, &optim_path).map_err(|e| werr(&optim_path, e.to_string()))?;
            write_state(&r)?;
        }
        // Validation: the checkpoint just written, on the held-out sessions (every 10th frame).
        let mut r = r;
        let last = epoch + 1 == cfg.epochs;
        if (epoch + 1) % cfg.val_every.max(1) == 0 || last {
            if !val.is_empty() {
                // The network alone: the eval stage adds the baselines it needs.
                let ev = validate(Some(dir), &val)?;
                r.val_ap_tot = ev.predictors.get("model").map(|m| m.ap_tot);
                r.val_ap_now = ev.ap_now.get("model").copied();
                if last && select.is_empty() {
                    final_validation = Some(ev);
                }
            }
            if !select.is_empty() {
                let ap = validate(Some(dir), &select)?
                    .predictors
                    .get("model")
                    .map_or(f64::NAN, |m| m.ap_tot);
                r.select_ap_tot = Some(ap);
                // NaN (no person in the selection frames) chooses nothing.
                if ap.is_finite() && best.as_ref().is_none_or(|b| ap > b.select_ap_tot) {
                    let b = Selected {
                        epoch: Some(epoch),
                        select_ap_tot: ap,
                        start_select_ap_tot: best.as_ref().and_then(|b| b.start_select_ap_tot),
                    };
                    keep_best(dir, &ckpt, &b)?;
                    best = Some(b);
                }
            }
            // The state file now carries the validation result too.
            write_state(&r)?;
        }
        curve.append(&r)?;
        reports.push(r);
    }
    let (selected, calibration) = if select.is_empty() {
        (None, None)
    } else {
        let calibration = finish_selection(dir, &ckpt, best.as_ref(), cfg, |d| {
            validate(Some(d), &select)
        })?;
        // The model the run ends with (the chosen checkpoint, calibrated) on the validation
        // sessions; the loop's last validation may have scored another checkpoint.
        if !val.is_empty() && start < cfg.epochs {
            final_validation = Some(validate(Some(dir), &val)?);
        }
        (best, calibration)
    };
    Ok(TrainReport {
        epochs: reports,
        checkpoint: ckpt.display().to_string(),
        resumed_from_epoch: resumed,
        optimizer_restored,
        samples: all.len(),
        val_sessions: val,
        select_sessions: select,
        selected,
        calibration,
        final_validation,
    })
}
