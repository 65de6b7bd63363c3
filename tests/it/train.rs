//! Training end to end on a short simulated session: the loss goes down, a checkpoint is written
//! every epoch, a second run resumes from it exactly where an uninterrupted run would be, and
//! the same seed gives the same losses.

use crate::util::{annotated_warehouse, short_config};
use sogm::annotate;
use sogm::sogm::{self as cache, SogmConfig};
use sogm::train::{self, TrainConfig};

#[test]
fn training_lowers_the_loss_checkpoints_and_resumes() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = annotated_warehouse(&short_config(31, 8.0), dir.path());
    let sc = SogmConfig::default();
    cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    let cfg = TrainConfig {
        epochs: 3,
        steps_per_epoch: 3,
        batch: 2,
        seed: 5,
        ..TrainConfig::default()
    };
    let out = dir.path().join("model");
    let r = train::train(&wh, &sc, &cfg, &out, &|_, _, _| {}).expect("train");
    assert_eq!(r.epochs.len(), 3);
    assert!(r.epochs.iter().all(|e| e.loss.is_finite()));
    assert!(
        r.epochs[2].loss < r.epochs[0].loss,
        "loss goes down: {:?}",
        r.epochs.iter().map(|e| e.loss).collect::<Vec<_>>()
    );
    assert!(out.join("checkpoint.safetensors").exists() && out.join("checkpoint.json").exists());
    // Resume: a longer run starts after the third epoch.
    let more = TrainConfig {
        epochs: 4,
        ..cfg.clone()
    };
    let r2 = train::train(&wh, &sc, &more, &out, &|_, _, _| {}).expect("resume");
    assert_eq!(r2.resumed_from_epoch, Some(3));
    assert_eq!(r2.optimizer_restored, Some(true));
    assert_eq!(r.optimizer_restored, None, "a fresh run restores nothing");
    assert_eq!(r2.epochs.len(), 1);
    // Evaluation reads the checkpoint: the true future scores 100, every score is finite.
    let sessions = annotate::annotated_sessions(&wh).expect("sessions");
    let opts = sogm::eval::sogm::EvalOptions::full(&Default::default());
    let ev =
        sogm::eval::sogm::evaluate(&wh, &sc, Some(&out), None, &sessions, &opts).expect("eval");
    assert!(ev.frames > 0);
    assert!((ev.predictors["true_future"].ap_tot - 100.0).abs() < 1e-9);
    assert!(
        ev.predictors["model"].ap_tot.is_finite() && ev.predictors["static"].ap_tot.is_finite()
    );
    // The t = 0 head is scored against the present, for the network only (undefined when no
    // evaluated frame has a dynamic cell now).
    assert_eq!(ev.ap_now.keys().collect::<Vec<_>>(), ["model"]);
    let now = ev.ap_now["model"];
    assert!(
        now.is_nan() || (0.0..=100.0).contains(&now),
        "{:?}",
        ev.ap_now
    );
    // The 3D head is scored too: one IoU per class, each in [0, 1] where the class occurs.
    let iou = ev
        .iou_3d
        .as_ref()
        .expect("a 3D-2D model has a 3D segmentation IoU");
    assert_eq!(iou.len(), 4, "{iou:?}");
    assert!(
        iou.values().all(|v| v.is_nan() || (0.0..=1.0).contains(v)),
        "{iou:?}"
    );
    assert!(
        iou.values().any(|v| *v > 0.3),
        "18 training samples already separate some class: {iou:?}"
    );
    // Same seed, fresh folder, four epochs without a stop: the same first-epoch loss, and the
    // same fourth epoch as the resumed run (the optimiser's momentum was restored with the
    // weights; restarting it at zero changes the loss in the third digit).
    let again =
        train::train(&wh, &sc, &more, &dir.path().join("again"), &|_, _, _| {}).expect("train");
    assert!(
        (again.epochs[0].loss - r.epochs[0].loss).abs() < 1e-6 * r.epochs[0].loss.abs().max(1.0),
        "{} vs {}",
        again.epochs[0].loss,
        r.epochs[0].loss
    );
    assert!(
        (again.epochs[3].loss - r2.epochs[0].loss).abs() < 1e-9 * r2.epochs[0].loss.abs(),
        "uninterrupted {} vs resumed {}",
        again.epochs[3].loss,
        r2.epochs[0].loss
    );
    // And the same weights, batch-norm statistics included (burn holds each thread's last
    // update back from a save unless the run folds it in first).
    assert_eq!(
        sogm::warehouse::registry::weights_id(&out).expect("id"),
        sogm::warehouse::registry::weights_id(&dir.path().join("again")).expect("id"),
        "resumed and uninterrupted weights"
    );
    // Fine-tuning starts from the trained weights: its first epoch is below a fresh start's.
    let tune = TrainConfig {
        epochs: 1,
        init_from: Some(out.clone()),
        ..cfg.clone()
    };
    let ft =
        train::train(&wh, &sc, &tune, &dir.path().join("tuned"), &|_, _, _| {}).expect("fine-tune");
    assert!(
        ft.epochs[0].loss < again.epochs[0].loss,
        "fine-tuned {} vs fresh {}",
        ft.epochs[0].loss,
        again.epochs[0].loss
    );
    let missing = TrainConfig {
        epochs: 1,
        init_from: Some(dir.path().join("nothing")),
        ..cfg
    };
    let err = train::train(&wh, &sc, &missing, &dir.path().join("x"), &|_, _, _| {})
        .expect_err("no parent model");
    assert!(err.to_string().contains("fine-tune"), "{err}");
}

/// With weight averaging the model (`checkpoint.safetensors`) is the average and the live
/// weights lie beside it; a resumed run ends with the same average as an uninterrupted one,
/// tensor for tensor, and a resume whose live weights are gone is refused by name.
#[test]
fn an_averaged_run_resumes_to_the_same_average() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = annotated_warehouse(&short_config(32, 8.0), dir.path());
    let sc = SogmConfig::default();
    cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    let cfg = TrainConfig {
        epochs: 2,
        steps_per_epoch: 3,
        batch: 2,
        seed: 6,
        average_decay: 0.9,
        ..TrainConfig::default()
    };
    let out = dir.path().join("model");
    train::train(&wh, &sc, &cfg, &out, &|_, _, _| {}).expect("train");
    let more = TrainConfig {
        epochs: 3,
        ..cfg.clone()
    };
    let r = train::train(&wh, &sc, &more, &out, &|_, _, _| {}).expect("resume");
    assert_eq!(r.resumed_from_epoch, Some(2));
    let whole = dir.path().join("whole");
    train::train(&wh, &sc, &more, &whole, &|_, _, _| {}).expect("uninterrupted");
    // Equal tensors, compared through the weights id (burn orders the header's metadata at
    // random, so the files' bytes differ).
    let id = |d: &std::path::Path, f: &str| {
        let t = tempfile::tempdir().expect("tmp");
        std::fs::copy(d.join(f), t.path().join("checkpoint.safetensors")).expect(f);
        sogm::warehouse::registry::weights_id(t.path()).expect("weights id")
    };
    for f in ["checkpoint.safetensors", "live.safetensors"] {
        assert_eq!(
            id(&out, f),
            id(&whole, f),
            "{f}: resumed and uninterrupted runs differ"
        );
    }
    assert_ne!(
        id(&out, "checkpoint.safetensors"),
        id(&out, "live.safetensors")
    );
    // The average is scored as the model.
    let sessions = annotate::annotated_sessions(&wh).expect("sessions");
    let opts = sogm::eval::sogm::EvalOptions::default();
    let ev =
        sogm::eval::sogm::evaluate(&wh, &sc, Some(&out), None, &sessions, &opts).expect("eval");
    assert!(ev.predictors["model"].ap_tot.is_finite());
    std::fs::remove_file(whole.join("live.safetensors")).expect("rm");
    let even_more = TrainConfig { epochs: 4, ..cfg };
    let err = train::train(&wh, &sc, &even_more, &whole, &|_, _, _| {})
        .expect_err("no live weights to resume");
    assert!(err.to_string().contains("live.safetensors"), "{err}");
}

/// A simulated 6 s session annotated and cached under `sc`, as a sample source (the folder
/// lives as long as the returned guard).
fn sample_source(
    seed: u64,
    sc: &SogmConfig,
) -> (
    tempfile::TempDir,
    sogm::warehouse::Warehouse,
    sogm::sogm::sample::SampleSource,
) {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = annotated_warehouse(&short_config(seed, 6.0), dir.path());
    cache::build_cache(&wh, sc, &|_, _, _| {}).expect("cache");
    let session = annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let src = sogm::sogm::sample::SampleSource::load(&wh, &session).expect("source");
    (dir, wh, src)
}

#[test]
fn the_kpconv_back_end_runs_on_a_real_sample_and_learns_its_labels() {
    use burn::optim::{GradientsParams, SgdConfig};
    use sogm::model::kpfcnn::{Kpfcnn, cross_entropy_3d};
    let sc = SogmConfig::default();
    let (_dir, wh, src) = sample_source(41, &sc);
    let limits = cache::neighbour_limits(&wh, &src, &sc).expect("limits");
    let k = src.valid(&sc)[0];
    let sample = src.sample(k, &sc, 0, &limits, false);
    let device = burn::tensor::Device::default().autodiff();
    device.seed(3);
    let width = 8;
    let mut net = Kpfcnn::new(width, sc.levels, sc.first_dl_m, 0.02, &device);
    let c = sogm::batch::cloud(&sample, &device);
    let (feats, logits) = net.forward(&c);
    assert_eq!(feats.dims(), [sample.points.len(), width]);
    assert_eq!(logits.dims(), [sample.points.len(), 4]);
    assert_eq!(
        Kpfcnn::project(feats, &c).dims(),
        [1, width, sample.grid, sample.grid]
    );
    let mut optim = SgdConfig::new().init();
    let first = cross_entropy_3d(logits, &c);
    let first_v = first.clone().into_scalar::<f32>();
    assert!(first_v.is_finite());
    let mut last_v = first_v;
    let grads = GradientsParams::from_grads(first.backward(), &net);
    net = optim.step(0.05, net, grads);
    for _ in 0..4 {
        let (_, logits) = net.forward(&c);
        let l = cross_entropy_3d(logits, &c);
        last_v = l.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(l.backward(), &net);
        net = optim.step(0.05, net, grads);
    }
    assert!(
        last_v < first_v,
        "3D cross-entropy goes down on the sample: {first_v} -> {last_v}"
    );
}

/// Binary entropy averaged over a tensor: the floor BCE cannot go under with soft targets.
fn entropy(t: &burn::tensor::Tensor<4>) -> f64 {
    let v = t
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap_or_default();
    let h = |y: f64| {
        if y <= 0.0 || y >= 1.0 {
            0.0
        } else {
            -(y * y.ln() + (1.0 - y) * (1.0 - y).ln())
        }
    };
    v.iter().map(|&y| h(y as f64)).sum::<f64>() / v.len().max(1) as f64
}

/// Overfitting two samples with the cpu preset (2-2-1, width 16, KPConv back-end on): the loss
/// above its floor (the targets' own entropy, since the SOGM targets are soft, in [0.5, 1])
/// falls by at least 90% within 150 steps. Adam at 2e-3 rather than the reference's SGD keeps
/// the step count small; it measured 49.4 -> 4.8 in 60 steps.
#[test]
fn the_3d_2d_network_overfits_two_samples() {
    use burn::optim::{AdamConfig, GradientsParams};
    use sogm::model::SogmNet;
    use sogm::model::kpfcnn::CloudTensors;
    // A 3 m crop keeps each step short; the network and losses are the full ones.
    let sc = SogmConfig {
        in_radius_m: 3.0,
        ..SogmConfig::default()
    };
    let (_dir, wh, src) = sample_source(51, &sc);
    let limits = cache::neighbour_limits(&wh, &src, &sc).expect("limits");
    let valid = src.valid(&sc);
    let samples: Vec<_> = [valid[0], valid[valid.len() / 2]]
        .iter()
        .map(|&k| src.sample(k, &sc, 0, &limits, false))
        .collect();
    // The reference's loss, unweighted, whose floor is the targets' entropy.
    let cfg = TrainConfig {
        mask: train::Mask::None,
        dynamic_weight: 1.0,
        ..TrainConfig::default()
    };
    assert_eq!(
        cfg.model,
        sogm::model::ModelConfig::preset("2-2-1", "cpu").expect("preset")
    );
    let device = burn::tensor::Device::default().autodiff();
    device.seed(7);
    let mut net = SogmNet::new(&cfg.model, &sogm::model::Geometry::of(&sc), &device);
    let b = train::batch(&samples, &device);
    let clouds: Vec<CloudTensors> = samples
        .iter()
        .map(|s| sogm::batch::cloud(s, &device))
        .collect();
    let floor = entropy(&b.gt0)
        + entropy(&b.merged)
        + cfg.prop_weight * b.future.iter().map(entropy).sum::<f64>() / b.future.len() as f64;
    let mut optim = AdamConfig::new().init();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let mut excess = Vec::new();
    for _ in 0..150 {
        let (l, _, _, _) = train::loss(&net, &b, &clouds, &cfg, &mut rng);
        excess.push(l.clone().into_scalar::<f64>() - floor);
        if excess.last().copied().unwrap_or(f64::MAX) <= 0.1 * excess[0] {
            break;
        }
        let grads = GradientsParams::from_grads(l.backward(), &net);
        net = optim.step(2e-3, net, grads);
    }
    let (first, last) = (excess[0], excess[excess.len() - 1]);
    eprintln!(
        "overfit: loss above its floor {floor:.4}: {first:.4} -> {last:.4} in {} steps",
        excess.len()
    );
    assert!(
        first > 0.0 && last <= 0.1 * first,
        "loss above its floor {floor:.3}: {first:.3} -> {last:.3} in {} steps",
        excess.len()
    );
}

/// Training and evaluation read the points of only the frames their samples need: a source
/// cut down that way gives the very samples of a fully read one, and refuses any other.
#[test]
fn a_source_read_for_some_samples_cuts_them_as_the_full_source_does() {
    use std::collections::BTreeSet;
    let sc = SogmConfig::default();
    let (_dir, wh, full) = sample_source(43, &sc);
    let limits = cache::neighbour_limits(&wh, &full, &sc).expect("limits");
    let valid = full.valid(&sc);
    assert!(valid.len() > 20, "{} valid frames", valid.len());
    let keys: BTreeSet<usize> = [valid[0], valid[7], valid[valid.len() - 1]].into();
    let skeleton =
        sogm::sogm::sample::SampleSource::skeleton(&wh, &full.session).expect("skeleton");
    assert_eq!(
        skeleton.valid(&sc),
        valid,
        "the skeleton draws the same samples"
    );
    assert!(skeleton.frames.iter().all(|f| f.pts.is_empty()));
    let part = skeleton.with_points(&wh, &sc, &keys).expect("part");
    let read = part.frames.iter().filter(|f| !f.pts.is_empty()).count();
    assert!(read <= 3 * sc.n_frames && read > 0, "{read} frames read");
    for &k in &keys {
        for augment in [false, true] {
            let (a, b) = (
                full.sample(k, &sc, 3, &limits, augment),
                part.sample(k, &sc, 3, &limits, augment),
            );
            assert_eq!(a.points, b.points, "frame {k}");
            assert_eq!((&a.labels, &a.features), (&b.labels, &b.features));
            assert_eq!(
                (&a.sogm, &a.input_2d, &a.pools_2d),
                (&b.sogm, &b.input_2d, &b.pools_2d)
            );
        }
    }
    let other = valid[3];
    let cut = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        part.sample(other, &sc, 0, &limits, false)
    }));
    assert!(
        cut.is_err(),
        "a sample whose frames were not read is refused"
    );
}
