//! `sogm eval sogm`: per-step average precision of the dynamic channel (reference section 4,
//! `fast_threshold_stats`): thresholds 1.00, 0.99 ... 0.01, a pixel positive when the
//! prediction is above the threshold, TP / FP / FN pooled over every evaluated frame (every 10th
//! frame of the validation sessions, augmentation off) and pixel, AP = the step integral with
//! the point (P = 1, R = 0) prepended and undefined precision set to 1.
//!
//! AP at 1 s and 2 s use step indices 9 and 19 (t = 1.0 s and 2.0 s); the reference code's
//! indices 10 and 20 are t = 1.1 s and 2.1 s. AP_tot is the mean over the 30 steps.

use crate::model::{ModelConfig, SogmNet};
use crate::sogm::sample::{SampleSource, SogmSample};
use crate::sogm::{self, SogmConfig};
use crate::warehouse::Warehouse;
use burn::tensor::Device;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};

const THRESHOLDS: usize = 100;

/// TP / FP / FN per step and threshold.
#[derive(Clone)]
pub struct Counts {
    steps: usize,
    tp: Vec<u64>,
    fp: Vec<u64>,
    fn_: Vec<u64>,
    se: Vec<f64>,
    frames: usize,
    pixels: usize,
}

impl Counts {
    pub fn new(steps: usize) -> Counts {
        Counts {
            steps,
            tp: vec![0; steps * THRESHOLDS],
            fp: vec![0; steps * THRESHOLDS],
            fn_: vec![0; steps * THRESHOLDS],
            se: vec![0.0; steps],
            frames: 0,
            pixels: 0,
        }
    }
    /// `pred[t][pixel]` probabilities and `gt[t][pixel]` booleans of one frame.
    pub fn add(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>]) {
        for t in 0..self.steps {
            for (x, &g) in pred[t].iter().zip(&gt[t]) {
                // Thresholds 1 - k/100: x > thr for k > (1 - x) * 100.
                let first = (((1.0 - x) * THRESHOLDS as f32).floor() as i64 + 1)
                    .clamp(0, THRESHOLDS as i64) as usize;
                let base = t * THRESHOLDS;
                if g {
                    for k in 0..first {
                        self.fn_[base + k] += 1;
                    }
                    for k in first..THRESHOLDS {
                        self.tp[base + k] += 1;
                    }
                } else {
                    for k in first..THRESHOLDS {
                        self.fp[base + k] += 1;
                    }
                }
                self.se[t] += ((x - if g { 1.0 } else { 0.0 }) as f64).powi(2);
            }
            self.pixels = pred[t].len();
        }
        self.frames += 1;
    }
    /// AP per step; NaN at a step with no positive pixel in any evaluated frame.
    pub fn ap(&self) -> Vec<f64> {
        (0..self.steps)
            .map(|t| {
                let base = t * THRESHOLDS;
                if self.tp[base + THRESHOLDS - 1] + self.fn_[base + THRESHOLDS - 1] == 0 {
                    return f64::NAN;
                }
                let (mut ap, mut r_prev) = (0.0, 0.0);
                for k in 0..THRESHOLDS {
                    let (tp, fp, fn_) = (
                        self.tp[base + k] as f64,
                        self.fp[base + k] as f64,
                        self.fn_[base + k] as f64,
                    );
                    let p = if tp + fp > 0.0 { tp / (tp + fp) } else { 1.0 };
                    let r = if tp + fn_ > 0.0 { tp / (tp + fn_) } else { 0.0 };
                    ap += (r - r_prev) * p;
                    r_prev = r;
                }
                ap
            })
            .collect()
    }
    /// `[recall, precision]` per threshold of one step, strictest first.
    pub fn pr(&self, t: usize) -> Vec<[f64; 2]> {
        if t >= self.steps {
            return vec![];
        }
        (0..THRESHOLDS)
            .map(|k| {
                let i = t * THRESHOLDS + k;
                let (tp, fp, fn_) = (self.tp[i] as f64, self.fp[i] as f64, self.fn_[i] as f64);
                [
                    if tp + fn_ > 0.0 { tp / (tp + fn_) } else { 0.0 },
                    if tp + fp > 0.0 { tp / (tp + fp) } else { 1.0 },
                ]
            })
            .collect()
    }

    /// Adds the counts of other frames (same number of steps).
    pub fn merge(&mut self, other: &Counts) {
        for (a, b) in [
            (&mut self.tp, &other.tp),
            (&mut self.fp, &other.fp),
            (&mut self.fn_, &other.fn_),
        ] {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        for (x, y) in self.se.iter_mut().zip(&other.se) {
            *x += y;
        }
        self.frames += other.frames;
        self.pixels = self.pixels.max(other.pixels);
    }

    pub fn mse(&self) -> f64 {
        self.se.iter().sum::<f64>()
            / (self.frames.max(1) * self.steps.max(1) * self.pixels.max(1)) as f64
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct PredictorScore {
    pub ap_1s: f64,
    pub ap_2s: f64,
    pub ap_tot: f64,
    pub mse: f64,
    pub ap_per_step: Vec<f64>,
    /// Precision-recall curves at 1 s and 2 s: `[recall, precision]` at thresholds 0.99 down
    /// to 0.00 (the reference's 100 thresholds; undefined precision as 1).
    pub pr_1s: Vec<[f64; 2]>,
    pub pr_2s: Vec<[f64; 2]>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SogmEval {
    pub sessions: Vec<String>,
    pub frames: usize,
    pub predictors: BTreeMap<String, PredictorScore>,
    /// The model's 3D segmentation IoU per class on the level-0 points of the evaluated
    /// samples (uncertain points left out); absent for a network without the 3D back-end.
    pub iou_3d: Option<BTreeMap<String, f64>>,
    /// Per network: AP (percent) of its t = 0 head's dynamic channel against the present
    /// dynamic map. A network that does not see the present cannot foresee the future.
    pub ap_now: BTreeMap<String, f64>,
}

fn score(c: &Counts) -> PredictorScore {
    let ap = c.ap();
    let at = |i: usize| ap.get(i).copied().unwrap_or(f64::NAN) * 100.0;
    // Steps without any positive pixel have no AP and are left out of the mean.
    let defined: Vec<f64> = ap.iter().copied().filter(|a| a.is_finite()).collect();
    let ap_tot = if defined.is_empty() {
        f64::NAN
    } else {
        100.0 * defined.iter().sum::<f64>() / defined.len() as f64
    };
    PredictorScore {
        ap_1s: at(9),
        ap_2s: at(19),
        ap_tot,
        mse: c.mse() * 1e4,
        ap_per_step: ap,
        pr_1s: c.pr(9),
        pr_2s: c.pr(19),
    }
}

/// The dynamic channel of the future stamps: (probability-free GT booleans per step).
fn future_gt(s: &SogmSample) -> (Vec<Vec<bool>>, Vec<f32>) {
    let cells = s.grid * s.grid;
    let now = s.stamps.iter().position(|t| t.abs() < 1e-6).unwrap_or(0);
    let gt = (now + 1..s.stamps.len())
        .map(|st| {
            (0..cells)
                .map(|c| s.sogm[(st * cells + c) * 3 + 2] > 0.01)
                .collect()
        })
        .collect();
    let now_map = (0..cells)
        .map(|c| {
            if s.sogm[(now * cells + c) * 3 + 2] > 0.01 {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    (gt, now_map)
}

/// The velocity of every dynamic point of a frame: toward it from its nearest dynamic point of
/// the frame `dt` seconds before, within 0.4 m (else zero). Points are `[x, y, _]`.
pub(crate) fn point_velocities(now: &[[f32; 3]], before: &[[f32; 3]], dt: f32) -> Vec<[f32; 2]> {
    let grid = crate::slam::map::Grid::build(0.4, before);
    now.iter()
        .map(|p| match grid.nearest(before, *p, 0.4) {
            Some((j, _)) => [
                (p[0] - before[j as usize][0]) / dt,
                (p[1] - before[j as usize][1]) / dt,
            ],
            None => [0.0, 0.0],
        })
        .collect()
}

/// Constant-velocity baseline: every dynamic 2D point of the current frame moves with the
/// velocity to it from its nearest dynamic point of the previous frame (within 0.4 m, else it
/// stays), and the moved points are rasterised per future step like the ground truth
/// (counts clipped at 10 and scaled). No learning.
fn constant_velocity(
    src: &SampleSource,
    k: usize,
    sample: &SogmSample,
    sc: &SogmConfig,
) -> Vec<Vec<f32>> {
    use crate::annotate::labels::DYNAMIC;
    let grid_frame = crate::sogm::sample::GridFrame::new(
        sc,
        [sample.origin[0] as f32, sample.origin[1] as f32],
        sample.rotation,
        sample.scale,
    );
    let cells = grid_frame.size() * grid_frame.size();
    let steps = sc.n_2d_layers;
    let dt_step = sc.horizon_s / steps as f32;
    let mut out = vec![vec![0f32; cells]; steps];
    let (Some(cur), Some(prev)) = (
        src.frames_2d.get(k),
        k.checked_sub(1).and_then(|i| src.frames_2d.get(i)),
    ) else {
        return out;
    };
    let dt = ((cur.stamp_ns - prev.stamp_ns) as f32 * 1e-9).max(1e-3);
    let dyn_pts = |f: &crate::sogm::Frame2d| -> Vec<[f32; 3]> {
        f.xy.iter()
            .zip(&f.label)
            .filter(|(_, l)| **l == DYNAMIC)
            .map(|(p, _)| [p[0], p[1], 0.0])
            .collect()
    };
    let (now, before) = (dyn_pts(cur), dyn_pts(prev));
    for (p, v) in now.iter().zip(point_velocities(&now, &before, dt)) {
        for (t, grid_t) in out.iter_mut().enumerate() {
            let tt = (t + 1) as f32 * dt_step;
            grid_frame.for_cells([p[0] + v[0] * tt, p[1] + v[1] * tt], |c| grid_t[c] += 1.0);
        }
    }
    for grid_t in &mut out {
        for v in grid_t.iter_mut() {
            *v = v.clamp(0.0, sc.dynamic_clip) / sc.dynamic_clip;
        }
    }
    out
}

/// A trained network loaded for inference (CPU device, no autodiff).
pub struct Predictor {
    net: SogmNet,
    device: Device,
}

impl Predictor {
    /// Loads a checkpoint folder of `sogm train --out` (its `checkpoint.json` names the model
    /// settings).
    pub fn load(dir: &std::path::Path, sc: &SogmConfig) -> Result<Predictor, super::EvalError> {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let bad = |e: String| super::EvalError::Nothing(format!("{}: {e}", dir.display()));
        let text = std::fs::read_to_string(dir.join("checkpoint.json"))
            .map_err(|e| bad(format!("{e}; train a model first (sogm train --out DIR)")))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let cfg: ModelConfig = serde_json::from_value(v["model"].clone())
            .map_err(|e| bad(format!("model settings: {e}")))?;
        let device = Device::default();
        let mut net = SogmNet::new(&cfg, sc.levels, sc.first_dl_m, &device);
        let mut store = SafetensorsStore::from_file(dir.join("checkpoint.safetensors"));
        net.load_from(&mut store)
            .map_err(|e| bad(format!("{e:?}")))?;
        Ok(Predictor { net, device })
    }

    /// Occupancy probabilities `[1 + steps][3][grid][grid]`: layer 0 from the t = 0 head, then
    /// one layer per propagation step.
    pub fn predict(&self, sample: &SogmSample, steps: usize) -> Vec<f32> {
        self.predict_with_classes(sample, steps).0
    }

    /// `predict`, plus the 3D head's class per level-0 point (0 ground, 1 permanent,
    /// 2 movable, 3 dynamic) when the network has the KPConv back-end.
    pub fn predict_with_classes(
        &self,
        sample: &SogmSample,
        steps: usize,
    ) -> (Vec<f32>, Option<Vec<u8>>) {
        let b = crate::train::batch(std::slice::from_ref(sample), &self.device);
        let clouds = if self.net.has_back_end() {
            vec![crate::model::kpfcnn::CloudTensors::new(
                sample,
                &self.device,
            )]
        } else {
            vec![]
        };
        let both = self.net.forward(b.input, &clouds, steps);
        let classes = both.logits_3d.into_iter().next().map(|l| {
            l.argmax(1)
                .into_data()
                .convert::<i64>()
                .try_to_vec::<i64>()
                .unwrap_or_default()
                .into_iter()
                .map(|c| c as u8)
                .collect()
        });
        let out = both.out;
        let probs = |x| {
            burn::tensor::activation::sigmoid(x)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default()
        };
        let mut v = probs(out.init);
        for x in out.future {
            v.extend(probs(x));
        }
        (v, classes)
    }
}

/// The scores of some evaluated frames: pooled counts per predictor, the present-map counts
/// per network, and the 3D head's confusion (rows: label ground, permanent, movable, dynamic;
/// columns: its class).
#[derive(Default)]
struct FrameScores {
    frames: usize,
    counts: BTreeMap<String, Counts>,
    now_counts: BTreeMap<String, Counts>,
    confusion: [[u64; 4]; 4],
    any_3d: bool,
}

impl FrameScores {
    fn add(&mut self, name: &str, steps: usize, pred: &[Vec<f32>], gt: &[Vec<bool>]) {
        self.counts
            .entry(name.into())
            .or_insert_with(|| Counts::new(steps))
            .add(pred, gt);
    }

    fn merge(&mut self, other: FrameScores) {
        self.frames += other.frames;
        for (into, from) in [
            (&mut self.counts, other.counts),
            (&mut self.now_counts, other.now_counts),
        ] {
            for (name, c) in from {
                match into.get_mut(&name) {
                    Some(acc) => acc.merge(&c),
                    None => {
                        into.insert(name, c);
                    }
                }
            }
        }
        for (row, o) in self.confusion.iter_mut().zip(other.confusion) {
            for (x, y) in row.iter_mut().zip(o) {
                *x += y;
            }
        }
        self.any_3d |= other.any_3d;
    }
}

/// Scores one validation sample: the baselines (static, constant velocity `cv`, true future)
/// and the networks given, `model` then `2d_only`.
fn score_frame(
    sample: &SogmSample,
    cv: Vec<Vec<f32>>,
    nets: [&Option<Predictor>; 2],
    steps: usize,
) -> FrameScores {
    let mut out = FrameScores {
        frames: 1,
        ..FrameScores::default()
    };
    let (gt, now_map) = future_gt(sample);
    out.add("static", steps, &vec![now_map.clone(); steps], &gt);
    out.add("constant_velocity", steps, &cv, &gt);
    let truth: Vec<Vec<f32>> = gt
        .iter()
        .map(|g| g.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect())
        .collect();
    out.add("true_future", steps, &truth, &gt);
    let now_gt = [now_map.iter().map(|&v| v > 0.5).collect::<Vec<bool>>()];
    for (name, net) in ["model", "2d_only"].into_iter().zip(nets) {
        let Some(net) = net else { continue };
        let (probs, classes) = net.predict_with_classes(sample, steps);
        if let (Some(classes), "model") = (classes, name) {
            for (&c, &l) in classes.iter().zip(&sample.labels) {
                if (1..=4).contains(&l) {
                    out.confusion[(l - 1) as usize][(c as usize).min(3)] += 1;
                    out.any_3d = true;
                }
            }
        }
        let cells = sample.grid * sample.grid;
        out.now_counts
            .entry(name.into())
            .or_insert_with(|| Counts::new(1))
            .add(&[probs[2 * cells..3 * cells].to_vec()], &now_gt);
        // Layers 1.. are the future steps; channel 2 is the dynamic one.
        let pred: Vec<Vec<f32>> = (1..=steps)
            .map(|l| probs[(l * 3 + 2) * cells..(l * 3 + 3) * cells].to_vec())
            .collect();
        out.add(name, steps, &pred, &gt);
    }
    out
}

/// Evaluates a checkpoint folder (`sogm train --out`) and the baselines on `sessions`.
pub fn evaluate(
    wh: &Warehouse,
    slam: &crate::slam::SlamConfig,
    sc: &SogmConfig,
    model_dir: Option<&std::path::Path>,
    baseline_2d: Option<&std::path::Path>,
    sessions: &[String],
) -> Result<SogmEval, super::EvalError> {
    let net = model_dir.map(|d| Predictor::load(d, sc)).transpose()?;
    // The paper's comparison with 2D video prediction: the same front-end on past grids.
    let net_2d = baseline_2d.map(|d| Predictor::load(d, sc)).transpose()?;
    let mut all = FrameScores::default();
    let steps = sc.n_2d_layers;
    for s in sessions {
        let nothing = |e: sogm::SogmError| super::EvalError::Nothing(e.to_string());
        // Every 10th valid frame is scored: read the points of only the frames they need.
        let skeleton = SampleSource::skeleton(wh, s, slam).map_err(nothing)?;
        let scored: Vec<usize> = skeleton.valid(sc).into_iter().step_by(10).collect();
        let mut keys: BTreeSet<usize> = scored.iter().copied().collect();
        keys.extend(sogm::calibration_keys(wh, &skeleton, sc));
        let src = skeleton.with_points(wh, slam, sc, &keys).map_err(nothing)?;
        let limits = sogm::neighbour_limits(wh, &src, sc).map_err(nothing)?;
        // One frame per thread: burn's CPU back-end runs this network's narrow tensors on one
        // thread per operation, so frames side by side are what keeps every core busy. Each
        // frame is scored on its own and the scores are added in frame order, so the result
        // does not depend on scheduling. (A few frames at a time: each frame's counts are
        // most of a megabyte.)
        for chunk in scored.chunks(8) {
            let per_frame: Vec<FrameScores> = chunk
                .par_iter()
                .with_max_len(1)
                .map(|&k| {
                    let sample = src.sample(k, sc, 0, &limits, false);
                    let cv = constant_velocity(&src, k, &sample, sc);
                    score_frame(&sample, cv, [&net, &net_2d], steps)
                })
                .collect();
            for f in per_frame {
                all.merge(f);
            }
        }
    }
    let FrameScores {
        frames,
        counts,
        now_counts,
        confusion,
        any_3d,
    } = all;
    if frames == 0 {
        return Err(super::EvalError::Nothing(
            "no validation frame with a full horizon".into(),
        ));
    }
    let iou_3d = any_3d.then(|| {
        let names = ["ground", "permanent", "movable", "dynamic"];
        (0..4)
            .map(|k| {
                let tp = confusion[k][k] as f64;
                let fp: f64 = (0..4)
                    .filter(|&r| r != k)
                    .map(|r| confusion[r][k] as f64)
                    .sum();
                let fn_: f64 = (0..4)
                    .filter(|&c| c != k)
                    .map(|c| confusion[k][c] as f64)
                    .sum();
                (
                    names[k].to_string(),
                    if tp + fp + fn_ > 0.0 {
                        tp / (tp + fp + fn_)
                    } else {
                        f64::NAN
                    },
                )
            })
            .collect()
    });
    Ok(SogmEval {
        iou_3d,
        sessions: sessions.to_vec(),
        frames,
        predictors: counts.iter().map(|(k, c)| (k.clone(), score(c))).collect(),
        ap_now: now_counts
            .iter()
            .map(|(k, c)| (k.clone(), c.ap()[0] * 100.0))
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_of_a_perfect_and_of_a_useless_predictor() {
        let gt = vec![vec![true, false, false, true]];
        let mut perfect = Counts::new(1);
        perfect.add(&[vec![0.9, 0.1, 0.2, 0.8]], &gt);
        assert!((perfect.ap()[0] - 1.0).abs() < 1e-12);
        let mut inverse = Counts::new(1);
        inverse.add(&[vec![0.1, 0.9, 0.8, 0.2]], &gt);
        // Positives only come after both negatives: precision 0.5 at full recall... ∫P dR = 0.5 x 1.
        assert!(inverse.ap()[0] < 0.6, "{}", inverse.ap()[0]);
        let mut flat = Counts::new(1);
        flat.add(&[vec![0.5; 4]], &gt);
        assert!(
            (flat.ap()[0] - 0.5).abs() < 1e-12,
            "constant prediction: AP = positive rate"
        );
        assert!((perfect.mse() - (0.01 + 0.01 + 0.04 + 0.04) / 4.0).abs() < 1e-9);
        // The perfect predictor's curve reaches recall 1 at precision 1; the flat one sits at
        // the positive rate once its threshold is passed.
        let pr = perfect.pr(0);
        assert_eq!(pr.len(), 100);
        assert!(pr.iter().any(|&[r, p]| r == 1.0 && p == 1.0));
        assert_eq!(flat.pr(0).last().copied(), Some([1.0, 0.5]));
        assert!(flat.pr(1).is_empty());
    }

    #[test]
    fn all_negative_and_all_positive_grids() {
        // No positive pixel anywhere: AP is undefined (left out of AP_tot), MSE is the mean
        // square of the predictions.
        let mut none = Counts::new(2);
        none.add(
            &[vec![0.2, 0.0], vec![0.0, 0.0]],
            &[vec![false, false], vec![false, false]],
        );
        assert!(none.ap().iter().all(|a| a.is_nan()));
        assert!((none.mse() - 0.04 / 4.0).abs() < 1e-9);
        let sc = score(&none);
        assert!(sc.ap_tot.is_nan());
        // Every pixel positive: any prediction above 0.01 is a true positive, so AP = 1 as soon
        // as all predictions pass the loosest threshold, and stays below 1 otherwise.
        let mut all = Counts::new(1);
        all.add(&[vec![0.3, 0.7, 0.05]], &[vec![true, true, true]]);
        assert!((all.ap()[0] - 1.0).abs() < 1e-12);
        let mut missed = Counts::new(1);
        missed.add(&[vec![0.3, 0.7, 0.0]], &[vec![true, true, true]]);
        assert!(
            (missed.ap()[0] - 2.0 / 3.0).abs() < 1e-12,
            "{}",
            missed.ap()[0]
        );
        // A step with positives next to one without: AP_tot averages only the defined one.
        let mut mixed = Counts::new(2);
        mixed.add(
            &[vec![0.9, 0.1], vec![0.5, 0.5]],
            &[vec![true, false], vec![false, false]],
        );
        let sc = score(&mixed);
        assert!((sc.ap_tot - 100.0).abs() < 1e-9, "{}", sc.ap_tot);
    }
}
