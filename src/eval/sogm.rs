//! `sogm eval sogm`: per-step average precision of the dynamic channel (reference section 4,
//! `fast_threshold_stats`): thresholds 1.00, 0.99 ... 0.01, a pixel positive when the
//! prediction is above the threshold, TP / FP / FN pooled over every evaluated frame (every 10th
//! frame of the validation sessions, augmentation off) and pixel, AP = the step integral with
//! the point (P = 1, R = 0) prepended and undefined precision set to 1.
//!
//! AP at 1 s and 2 s use step indices 9 and 19 (t = 1.0 s and 2.0 s); the reference code's
//! indices 10 and 20 are t = 1.1 s and 2.1 s. AP_tot is the mean over the 30 steps.

use crate::model::{ModelConfig, SogmNet};
use crate::sogm::sample::{GridFrame, SampleSource, SogmSample};
use crate::sogm::{self, LabelledFrame, SogmConfig};
use crate::track::{self as tracker, TrackerConfig};
use crate::warehouse::Warehouse;
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

const THRESHOLDS: usize = 100;
/// Bins of the calibration measurements (expected calibration error, reliability diagram).
const CAL_BINS: usize = 10;

/// Pooled counts of one predictor over frames: per step, how many positive and negative pixels
/// first pass each threshold (TP / FP / FN follow by cumulative sums), the squared error, the
/// sums of the soft IoU, and per probability bin the pixels, predictions and outcomes.
#[derive(Clone)]
pub struct Counts {
    steps: usize,
    /// [step][first threshold index passed, 0..=THRESHOLDS (THRESHOLDS: none)]
    pos: Vec<u64>,
    neg: Vec<u64>,
    se: Vec<f64>,
    /// Soft IoU sums per step: Σ p t, Σ p, Σ t.
    pt: Vec<f64>,
    p: Vec<f64>,
    t: Vec<f64>,
    /// Per probability bin: pixels, Σ p, Σ t.
    cal: [[f64; 3]; CAL_BINS],
    /// Pixel-steps counted (every pixel of every step without a mask).
    counted: u64,
    frames: usize,
}

impl Counts {
    pub fn new(steps: usize) -> Counts {
        Counts {
            steps,
            pos: vec![0; steps * (THRESHOLDS + 1)],
            neg: vec![0; steps * (THRESHOLDS + 1)],
            se: vec![0.0; steps],
            pt: vec![0.0; steps],
            p: vec![0.0; steps],
            t: vec![0.0; steps],
            cal: [[0.0; 3]; CAL_BINS],
            counted: 0,
            frames: 0,
        }
    }

    /// `pred[t][pixel]` probabilities and `gt[t][pixel]` booleans of one frame.
    pub fn add(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>]) {
        self.add_where(pred, gt, None);
    }

    /// `add`, counting only the pixels where `keep` is true (the same pixels at every step).
    pub fn add_where(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>], keep: Option<&[bool]>) {
        let w = THRESHOLDS + 1;
        for t in 0..self.steps {
            let (pos, neg) = (
                &mut self.pos[t * w..(t + 1) * w],
                &mut self.neg[t * w..(t + 1) * w],
            );
            let (mut se, mut pt, mut ps, mut ts) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
            for (i, (&x, &g)) in pred[t].iter().zip(&gt[t]).enumerate() {
                if keep.is_some_and(|k| !k[i]) {
                    continue;
                }
                // Thresholds 1 - k/100: x > thr for k > (1 - x) * 100.
                let first = (((1.0 - x) * THRESHOLDS as f32).floor() as i64 + 1)
                    .clamp(0, THRESHOLDS as i64) as usize;
                let y = if g { 1.0 } else { 0.0 };
                if g {
                    pos[first] += 1;
                } else {
                    neg[first] += 1;
                }
                let xf = x as f64;
                se += (xf - y).powi(2);
                pt += xf * y;
                ps += xf;
                ts += y;
                let b = ((x * CAL_BINS as f32).floor().max(0.0) as usize).min(CAL_BINS - 1);
                self.cal[b][0] += 1.0;
                self.cal[b][1] += xf;
                self.cal[b][2] += y;
                self.counted += 1;
            }
            self.se[t] += se;
            self.pt[t] += pt;
            self.p[t] += ps;
            self.t[t] += ts;
        }
        self.frames += 1;
    }

    /// (TP, FP, FN) of step `t` at threshold index `k`: threshold 1 - k / 100, the reference's
    /// 1.00, 0.99 ... 0.01 for k = 0 ... 99.
    fn tfp(&self, t: usize, k: usize) -> (f64, f64, f64) {
        let w = THRESHOLDS + 1;
        let (pos, neg) = (&self.pos[t * w..(t + 1) * w], &self.neg[t * w..(t + 1) * w]);
        let tp: u64 = pos[..=k].iter().sum();
        let fp: u64 = neg[..=k].iter().sum();
        let all: u64 = pos.iter().sum();
        (tp as f64, fp as f64, (all - tp) as f64)
    }

    /// AP per step; NaN at a step with no positive pixel in any evaluated frame.
    pub fn ap(&self) -> Vec<f64> {
        (0..self.steps)
            .map(|t| {
                let (tp, _, fn_) = self.tfp(t, THRESHOLDS - 1);
                if tp + fn_ == 0.0 {
                    return f64::NAN;
                }
                let (mut ap, mut r_prev) = (0.0, 0.0);
                for k in 0..THRESHOLDS {
                    let (tp, fp, fn_) = self.tfp(t, k);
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
                let (tp, fp, fn_) = self.tfp(t, k);
                [
                    if tp + fn_ > 0.0 { tp / (tp + fn_) } else { 0.0 },
                    if tp + fp > 0.0 { tp / (tp + fp) } else { 1.0 },
                ]
            })
            .collect()
    }

    /// Adds the counts of other frames (same number of steps).
    pub fn merge(&mut self, other: &Counts) {
        for (a, b) in [(&mut self.pos, &other.pos), (&mut self.neg, &other.neg)] {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        for (a, b) in [
            (&mut self.se, &other.se),
            (&mut self.pt, &other.pt),
            (&mut self.p, &other.p),
            (&mut self.t, &other.t),
        ] {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        for (a, b) in self.cal.iter_mut().zip(&other.cal) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        self.counted += other.counted;
        self.frames += other.frames;
    }

    /// Mean squared error over every counted pixel and step: the Brier score of the dynamic
    /// channel, the ground truth being 0 or 1.
    pub fn mse(&self) -> f64 {
        self.se.iter().sum::<f64>() / self.counted.max(1) as f64
    }

    /// Soft IoU per step (Waymo occupancy-flow metrics: Σ p t / (Σ p + Σ t - Σ p t)); NaN where
    /// neither prediction nor truth has any mass.
    pub fn soft_iou(&self) -> Vec<f64> {
        (0..self.steps)
            .map(|t| {
                let den = self.p[t] + self.t[t] - self.pt[t];
                if den > 0.0 {
                    self.pt[t] / den
                } else {
                    f64::NAN
                }
            })
            .collect()
    }

    /// Per probability bin: mean prediction, observed frequency and pixels.
    pub fn reliability(&self) -> Vec<[f64; 3]> {
        self.cal
            .iter()
            .map(|[n, p, t]| {
                if *n > 0.0 {
                    [p / n, t / n, *n]
                } else {
                    [f64::NAN, f64::NAN, 0.0]
                }
            })
            .collect()
    }

    /// Expected calibration error over the bins: Σ_b (n_b / N) |mean p_b - frequency_b|.
    pub fn ece(&self) -> f64 {
        let n: f64 = self.cal.iter().map(|c| c[0]).sum();
        if n == 0.0 {
            return f64::NAN;
        }
        self.cal
            .iter()
            .filter(|c| c[0] > 0.0)
            .map(|c| c[0] / n * (c[1] / c[0] - c[2] / c[0]).abs())
            .sum()
    }
}

/// Counts of one predictor on every pixel, and on the pixels visible and occluded at t.
#[derive(Clone)]
struct Scored {
    all: Counts,
    visible: Counts,
    occluded: Counts,
}

impl Scored {
    fn new(steps: usize) -> Scored {
        Scored {
            all: Counts::new(steps),
            visible: Counts::new(steps),
            occluded: Counts::new(steps),
        }
    }
    fn add(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>], visible: &[bool]) {
        self.all.add(pred, gt);
        self.visible.add_where(pred, gt, Some(visible));
        let hidden: Vec<bool> = visible.iter().map(|v| !v).collect();
        self.occluded.add_where(pred, gt, Some(&hidden));
    }
    fn merge(&mut self, o: &Scored) {
        self.all.merge(&o.all);
        self.visible.merge(&o.visible);
        self.occluded.merge(&o.occluded);
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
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
    /// Soft IoU (percent) of the dynamic channel: mean over the steps, at 1 s and 2 s, per step.
    #[serde(default)]
    pub soft_iou: f64,
    #[serde(default)]
    pub soft_iou_1s: f64,
    #[serde(default)]
    pub soft_iou_2s: f64,
    #[serde(default)]
    pub soft_iou_per_step: Vec<f64>,
    /// AP_tot and AP at 1 s (percent) over the cells the current sweep sees, and over those it
    /// cannot see (behind an obstacle or a person at t): what is foreseen of the unseen.
    #[serde(default)]
    pub ap_tot_visible: f64,
    #[serde(default)]
    pub ap_tot_occluded: f64,
    #[serde(default)]
    pub ap_1s_visible: f64,
    #[serde(default)]
    pub ap_1s_occluded: f64,
    /// Calibration of the probabilities, which the risk maps read as they are: expected
    /// calibration error over ten bins (percent) and the Brier score (the mean squared error).
    #[serde(default)]
    pub ece: f64,
    #[serde(default)]
    pub brier: f64,
    /// Per probability bin [0, 0.1) ... [0.9, 1]: mean prediction, observed frequency, pixels.
    #[serde(default)]
    pub reliability: Vec<[f64; 3]>,
}

/// What each predictor of `SogmEval::predictors` is, for the reports; the ones that read the
/// annotation's labels say so, since those labels were derived from the whole session.
pub fn describe(name: &str) -> &'static str {
    match name {
        "model" => "the trained network, on the raw sweeps up to t",
        "model_calibrated" => {
            "the same network's probabilities after the Platt scaling fitted on its held-out \
             selection sessions"
        }
        "2d_only" => "the 2D front-end alone on past grids of labelled points",
        "static" => "online: the people the tracker sees at t, kept in place",
        "constant_velocity" => {
            "online: people found in the sweeps up to t (permanent map and background \
             differencing, clustering) and moved with a constant-velocity Kalman filter"
        }
        "static_annotated" => {
            "reference that sees the future: the annotation's dynamic points at t, kept in place"
        }
        "constant_velocity_annotated" => {
            "reference that sees the future: the same tracker on the annotation's dynamic points"
        }
        "true_future" => "reference: the ground truth itself (AP 100)",
        _ => "",
    }
}

/// Whether a predictor reads what the annotation derived from the whole session.
pub fn sees_future(name: &str) -> bool {
    matches!(
        name,
        "static_annotated" | "constant_velocity_annotated" | "true_future" | "2d_only"
    )
}

#[derive(Debug, Clone, Serialize, Deserialize)]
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
    /// Share of the scored cells the current sweep sees (the rest are occluded at t).
    #[serde(default)]
    pub visible_share: f64,
    /// Predictor name -> what it is (`describe`).
    #[serde(default)]
    pub descriptions: BTreeMap<String, String>,
    /// The raw `model` probabilities binned by logit against the outcomes, which
    /// `calibration::Calibration::fit` reads (not serialised).
    #[serde(skip)]
    pub model_logits: Option<super::calibration::LogitHistogram>,
}

impl SogmEval {
    /// Takes the baselines of `other`, an evaluation of the same frames without a network.
    pub fn add_baselines(&mut self, other: SogmEval) {
        for (k, v) in other.predictors {
            self.predictors.entry(k).or_insert(v);
        }
        for (k, v) in other.descriptions {
            self.descriptions.entry(k).or_insert(v);
        }
        self.visible_share = other.visible_share;
    }
}

/// What `evaluate` scores beside the networks.
#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    /// Score the baselines too (online tracker, annotated references, true future); a training
    /// run's intermediate validations only need the network.
    pub baselines: bool,
    pub tracker: TrackerConfig,
}

impl EvalOptions {
    pub fn full(tracker: &TrackerConfig) -> EvalOptions {
        EvalOptions {
            baselines: true,
            tracker: tracker.clone(),
        }
    }
}

fn score(sc: &Scored) -> PredictorScore {
    let mean_pct = |v: &[f64]| {
        let d: Vec<f64> = v.iter().copied().filter(|a| a.is_finite()).collect();
        if d.is_empty() {
            f64::NAN
        } else {
            100.0 * d.iter().sum::<f64>() / d.len() as f64
        }
    };
    let at = |v: &[f64], i: usize| v.get(i).copied().unwrap_or(f64::NAN) * 100.0;
    let c = &sc.all;
    let ap = c.ap();
    let (ap_vis, ap_occ) = (sc.visible.ap(), sc.occluded.ap());
    let iou = c.soft_iou();
    PredictorScore {
        ap_1s: at(&ap, 9),
        ap_2s: at(&ap, 19),
        // Steps without any positive pixel have no AP and are left out of the mean.
        ap_tot: mean_pct(&ap),
        mse: c.mse() * 1e4,
        pr_1s: c.pr(9),
        pr_2s: c.pr(19),
        soft_iou: mean_pct(&iou),
        soft_iou_1s: at(&iou, 9),
        soft_iou_2s: at(&iou, 19),
        ap_tot_visible: mean_pct(&ap_vis),
        ap_tot_occluded: mean_pct(&ap_occ),
        ap_1s_visible: at(&ap_vis, 9),
        ap_1s_occluded: at(&ap_occ, 9),
        ece: c.ece() * 100.0,
        brier: c.mse(),
        reliability: c.reliability(),
        ap_per_step: ap,
        soft_iou_per_step: iou,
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

/// The sample's grid, laid on the map.
fn grid_of(sample: &SogmSample, sc: &SogmConfig) -> GridFrame {
    GridFrame::new(
        sc,
        [sample.origin[0] as f32, sample.origin[1] as f32],
        sample.rotation,
        sample.scale,
    )
}

/// Points rasterised like the ground truth's dynamic channel: each counts in the cells of its
/// membership disk, counts clipped at `dynamic_clip` and scaled to [0, 1].
fn rasterise(points: &[[f32; 2]], grid: &GridFrame, sc: &SogmConfig) -> Vec<f32> {
    let mut out = vec![0f32; grid.size() * grid.size()];
    for p in points {
        grid.for_cells(*p, |c| out[c] += 1.0);
    }
    for v in &mut out {
        *v = v.clamp(0.0, sc.dynamic_clip) / sc.dynamic_clip;
    }
    out
}

/// Which cells of the sample's grid the sweep at t sees: a cell is occluded when, in its
/// direction from the sensor, something in the band 0.2 to 2 m above the floor was hit more
/// than one cell nearer (its azimuth and the two next to it, in 0.5 degree bins). The floor is
/// read off the sweep as the tracker does.
fn visibility(frame: &LabelledFrame, grid: &GridFrame) -> Vec<bool> {
    const BINS: usize = 720;
    let o = frame.pose.translation.vector;
    let sensor = [o.x as f32, o.y as f32, o.z as f32];
    let floor = sensor[2] + crate::geom::plane::floor_below(&frame.pts, sensor).unwrap_or(-0.6);
    let bin = |dx: f32, dy: f32| {
        let a = dy.atan2(dx) + std::f32::consts::PI;
        ((a / std::f32::consts::TAU * BINS as f32) as usize).min(BINS - 1)
    };
    let mut near = vec![f32::INFINITY; BINS];
    for p in &frame.pts {
        let h = p[2] - floor;
        if !(0.2..=2.0).contains(&h) {
            continue;
        }
        let (dx, dy) = (p[0] - sensor[0], p[1] - sensor[1]);
        let r = (dx * dx + dy * dy).sqrt();
        if r < 0.3 {
            continue;
        }
        let b = bin(dx, dy);
        near[b] = near[b].min(r);
    }
    let margin = grid.dl();
    let g = grid.size();
    (0..g * g)
        .map(|c| {
            let q = grid.centre(c / g, c % g);
            let (dx, dy) = (q[0] - sensor[0], q[1] - sensor[1]);
            let r = (dx * dx + dy * dy).sqrt();
            let b = bin(dx, dy);
            (0..3).any(|k| r <= near[(b + BINS - 1 + k) % BINS] + margin)
        })
        .collect()
}

/// A trained network loaded for inference (CPU device, no autodiff).
pub struct Predictor {
    net: SogmNet,
    device: Device,
    pub config: ModelConfig,
    /// The Platt scaling fitted when the model was trained with held-out selection sessions
    /// (`eval::calibration`); `predict_calibrated` applies it, `predict` does not.
    pub calibration: Option<super::calibration::Calibration>,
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
        let mut net = SogmNet::new(&cfg, &crate::model::Geometry::of(sc), &device);
        let calibration = super::calibration::Calibration::of_checkpoint(&v).map_err(bad)?;
        let mut store = SafetensorsStore::from_file(dir.join("checkpoint.safetensors"));
        net.load_from(&mut store)
            .map_err(|e| bad(format!("{e:?}")))?;
        Ok(Predictor {
            net,
            device,
            config: cfg,
            calibration,
        })
    }

    /// `sc` with the samples this network reads (its history grids).
    pub fn samples(&self, sc: &SogmConfig) -> SogmConfig {
        self.config.samples(sc)
    }

    /// Occupancy probabilities `[1 + steps][3][grid][grid]`: layer 0 from the t = 0 head, then
    /// one layer per propagation step, as the network gives them (raw).
    pub fn predict(&self, sample: &SogmSample, steps: usize) -> Vec<f32> {
        self.predict_with_classes(sample, steps).0
    }

    /// `predict` with the future dynamic channel calibrated when the model carries a
    /// calibration: the chance that a cell holds a person, which the exports, the dashboard
    /// and the report panels show. The risk maps read it only with `[risk] calibrated`.
    pub fn predict_calibrated(&self, sample: &SogmSample, steps: usize) -> Vec<f32> {
        self.calibrated(self.predict(sample, steps), steps)
    }

    /// `predict_calibrated` when `calibrated`, else `predict`: what a consumer with that
    /// setting (`[risk] calibrated`) reads.
    pub fn predict_as(&self, sample: &SogmSample, steps: usize, calibrated: bool) -> Vec<f32> {
        if calibrated {
            self.predict_calibrated(sample, steps)
        } else {
            self.predict(sample, steps)
        }
    }

    /// Raw probabilities of `predict` made calibrated ones (unchanged without a calibration).
    pub fn calibrated(&self, mut v: Vec<f32>, steps: usize) -> Vec<f32> {
        if let Some(cal) = &self.calibration {
            let cells = v.len() / (3 * (steps + 1)).max(1);
            for l in 1..=steps {
                if let Some(layer) = v.get_mut((l * 3 + 2) * cells..(l * 3 + 3) * cells) {
                    cal.apply(l - 1, layer);
                }
            }
        }
        v
    }

    /// `predict`, plus the 3D head's class per level-0 point (0 ground, 1 permanent,
    /// 2 movable, 3 dynamic) when the network has the KPConv back-end.
    pub fn predict_with_classes(
        &self,
        sample: &SogmSample,
        steps: usize,
    ) -> (Vec<f32>, Option<Vec<u8>>) {
        let b = crate::batch::batch(std::slice::from_ref(sample), &self.device);
        let clouds = if self.net.has_back_end() {
            vec![crate::batch::cloud(sample, &self.device)]
        } else {
            vec![]
        };
        // Samples built for a network with more history carry more grids, newest first; ones
        // with fewer (built without `samples`) read as frames before the session's start.
        let need = self.config.history_frames.max(1);
        let [bn, have, g, _] = b.history.dims();
        let history = if have >= need {
            b.history.narrow(1, 0, need)
        } else {
            let pad = Tensor::<4>::zeros([bn, need - have, g, g], &self.device);
            Tensor::cat(vec![b.history, pad], 1)
        };
        let both = self
            .net
            .forward(b.input, history, b.tracked, &clouds, steps);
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
    counts: BTreeMap<String, Scored>,
    now_counts: BTreeMap<String, Counts>,
    confusion: [[u64; 4]; 4],
    any_3d: bool,
    visible_cells: u64,
    cells: u64,
    logits: Option<super::calibration::LogitHistogram>,
}

impl FrameScores {
    fn add(&mut self, name: &str, pred: &[Vec<f32>], gt: &[Vec<bool>], visible: &[bool]) {
        self.counts
            .entry(name.into())
            .or_insert_with(|| Scored::new(gt.len()))
            .add(pred, gt, visible);
    }

    fn merge(&mut self, other: FrameScores) {
        self.frames += other.frames;
        for (name, c) in other.counts {
            match self.counts.get_mut(&name) {
                Some(acc) => acc.merge(&c),
                None => {
                    self.counts.insert(name, c);
                }
            }
        }
        for (name, c) in other.now_counts {
            match self.now_counts.get_mut(&name) {
                Some(acc) => acc.merge(&c),
                None => {
                    self.now_counts.insert(name, c);
                }
            }
        }
        for (row, o) in self.confusion.iter_mut().zip(other.confusion) {
            for (x, y) in row.iter_mut().zip(o) {
                *x += y;
            }
        }
        self.any_3d |= other.any_3d;
        self.visible_cells += other.visible_cells;
        self.cells += other.cells;
        if let Some(h) = other.logits {
            self.logits
                .get_or_insert_with(super::calibration::LogitHistogram::default)
                .merge(&h);
        }
    }
}

/// What the tracking baselines foresaw at one scored frame: online, and on the annotation's
/// dynamic points.
struct Tracked {
    online: tracker::Foreseen,
    annotated: tracker::Foreseen,
}

/// Runs both trackers over `frames` (and their 2D cache `frames_2d`, for the annotated
/// reference) up to the last of `scored`, one sweep at a time, and keeps what they foresee at
/// each scored frame: (online, annotated). Each prediction reads the sweeps up to its frame
/// and nothing later (the e2e test cuts a session after a frame and compares).
pub fn track_session(
    frames: &[LabelledFrame],
    frames_2d: &[sogm::Frame2d],
    permanent: &[[f32; 3]],
    scored: &[usize],
    sc: &SogmConfig,
    tc: &TrackerConfig,
) -> BTreeMap<usize, (tracker::Foreseen, tracker::Foreseen)> {
    use crate::geom::label::DYNAMIC;
    let mut out = BTreeMap::new();
    let Some(&last) = scored.iter().max() else {
        return out;
    };
    let want: BTreeSet<usize> = scored.iter().copied().collect();
    let mut det = tracker::Detector::new(tc, permanent, None);
    let mut online = tracker::Tracker::new(tc, true);
    let mut annotated = tracker::Tracker::new(tc, false);
    let dt = (sc.horizon_s / sc.n_2d_layers.max(1) as f32) as f64;
    for j in 0..=last.min(frames.len().min(frames_2d.len()).saturating_sub(1)) {
        let f = &frames[j];
        let t = f.stamp_ns as f64 * 1e-9;
        let o = f.pose.translation.vector;
        online.sweep(&mut det, t, &f.pts, [o.x as f32, o.y as f32, o.z as f32]);
        let dynamic: Vec<[f32; 2]> = frames_2d[j]
            .xy
            .iter()
            .zip(&frames_2d[j].label)
            .filter(|(_, l)| **l == DYNAMIC)
            .map(|(p, _)| *p)
            .collect();
        annotated.step(t, &tracker::clusters(&dynamic, tc));
        if want.contains(&j) {
            out.insert(
                j,
                (
                    tracker::foresee(&online, sc.n_2d_layers, dt),
                    tracker::foresee(&annotated, sc.n_2d_layers, dt),
                ),
            );
        }
    }
    out
}

/// Scores one validation sample: the baselines (when `tracked` is given: online static and
/// constant velocity, their annotated references, the true future) and the networks given,
/// `model` then `2d_only`.
fn score_frame(
    sample: &SogmSample,
    frame: &LabelledFrame,
    tracked: Option<&Tracked>,
    nets: [&Option<Predictor>; 2],
    sc: &SogmConfig,
) -> FrameScores {
    let steps = sc.n_2d_layers;
    let mut out = FrameScores {
        frames: 1,
        ..FrameScores::default()
    };
    let grid = grid_of(sample, sc);
    let visible = visibility(frame, &grid);
    out.cells = visible.len() as u64;
    out.visible_cells = visible.iter().filter(|v| **v).count() as u64;
    let (gt, now_map) = future_gt(sample);
    if let Some(tr) = tracked {
        out.add(
            "static_annotated",
            &vec![now_map.clone(); steps],
            &gt,
            &visible,
        );
        for (name, f) in [
            ("constant_velocity", &tr.online),
            ("constant_velocity_annotated", &tr.annotated),
        ] {
            let pred: Vec<Vec<f32>> = f.future.iter().map(|p| rasterise(p, &grid, sc)).collect();
            out.add(name, &pred, &gt, &visible);
        }
        let present = rasterise(&tr.online.present, &grid, sc);
        out.add("static", &vec![present; steps], &gt, &visible);
        let truth: Vec<Vec<f32>> = gt
            .iter()
            .map(|g| g.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect())
            .collect();
        out.add("true_future", &truth, &gt, &visible);
    }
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
        out.add(name, &pred, &gt, &visible);
        if name != "model" {
            continue;
        }
        let mut h = super::calibration::LogitHistogram::new(steps);
        h.add(&pred, &gt);
        out.logits = Some(h);
        if let Some(cal) = &net.calibration {
            let mut pred = pred;
            for (k, p) in pred.iter_mut().enumerate() {
                cal.apply(k, p);
            }
            out.add("model_calibrated", &pred, &gt, &visible);
        }
    }
    out
}

/// Evaluates a checkpoint folder (`sogm train --out`) and, with `opts.baselines`, the
/// baselines on `sessions`.
pub fn evaluate(
    wh: &Warehouse,
    sc: &SogmConfig,
    model_dir: Option<&std::path::Path>,
    baseline_2d: Option<&std::path::Path>,
    sessions: &[String],
    opts: &EvalOptions,
) -> Result<SogmEval, super::EvalError> {
    let net = model_dir.map(|d| Predictor::load(d, sc)).transpose()?;
    // The paper's comparison with 2D video prediction: the same front-end on past grids.
    let net_2d = baseline_2d.map(|d| Predictor::load(d, sc)).transpose()?;
    // Samples with the history grids and tracker input the networks read.
    let mut wants = sc.clone();
    for n in [&net, &net_2d].into_iter().flatten() {
        let s = n.samples(sc);
        wants.history_frames = wants.history_frames.max(s.history_frames);
        wants.tracker_frames = wants.tracker_frames.max(s.tracker_frames);
    }
    let sc = &wants;
    let mut all = FrameScores::default();
    for s in sessions {
        let nothing = |e: sogm::SogmError| super::EvalError::Nothing(e.to_string());
        // Every 10th valid frame is scored: read the points of only the frames they need (and,
        // for the trackers, of every frame up to the last scored one).
        let skeleton = SampleSource::skeleton(wh, s).map_err(nothing)?;
        let scored: Vec<usize> = skeleton.valid(sc).into_iter().step_by(10).collect();
        let mut keys: BTreeSet<usize> = scored.iter().copied().collect();
        if opts.baselines {
            keys.extend(0..=scored.last().copied().unwrap_or(0));
        }
        keys.extend(sogm::calibration_keys(wh, &skeleton, sc));
        let src = skeleton.with_points(wh, sc, &keys).map_err(nothing)?;
        let limits = sogm::neighbour_limits(wh, &src, sc).map_err(nothing)?;
        let mut tracked: BTreeMap<usize, Tracked> = if opts.baselines {
            let permanent = crate::annotate::permanent_map_before(wh, s)?;
            track_session(
                &src.frames,
                &src.frames_2d,
                &permanent,
                &scored,
                sc,
                &opts.tracker,
            )
            .into_iter()
            .map(|(k, (online, annotated))| (k, Tracked { online, annotated }))
            .collect()
        } else {
            BTreeMap::new()
        };
        // One frame per thread: burn's CPU back-end runs this network's narrow tensors on one
        // thread per operation, so frames side by side are what keeps every core busy. Each
        // frame is scored on its own and the scores are added in frame order, so the result
        // does not depend on scheduling. (A few frames at a time: each frame's counts are
        // a few hundred kilobytes.)
        for chunk in scored.chunks(8) {
            let jobs: Vec<(usize, Option<Tracked>)> =
                chunk.iter().map(|&k| (k, tracked.remove(&k))).collect();
            let per_frame: Vec<FrameScores> = jobs
                .par_iter()
                .with_max_len(1)
                .map(|(k, tr)| {
                    let sample = src.sample(*k, sc, 0, &limits, false);
                    score_frame(&sample, &src.frames[*k], tr.as_ref(), [&net, &net_2d], sc)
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
        visible_cells,
        cells,
        logits,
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
        descriptions: counts
            .keys()
            .map(|k| (k.clone(), describe(k).to_string()))
            .collect(),
        predictors: counts.iter().map(|(k, c)| (k.clone(), score(c))).collect(),
        ap_now: now_counts
            .iter()
            .map(|(k, c)| (k.clone(), c.ap()[0] * 100.0))
            .collect(),
        visible_share: visible_cells as f64 / cells.max(1) as f64,
        model_logits: logits,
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
        let sc = score(&whole(&none));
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
        let sc = score(&whole(&mixed));
        assert!((sc.ap_tot - 100.0).abs() < 1e-9, "{}", sc.ap_tot);
    }

    /// Counts of every pixel as visible.
    fn whole(c: &Counts) -> Scored {
        Scored {
            all: c.clone(),
            visible: c.clone(),
            occluded: Counts::new(c.steps),
        }
    }

    #[test]
    fn soft_iou_calibration_and_masks() {
        let gt = vec![vec![true, true, false, false]];
        let mut c = Counts::new(1);
        c.add(&[vec![1.0, 0.5, 0.5, 0.0]], &gt);
        // Σ p t = 1.5, Σ p = 2, Σ t = 2: 1.5 / 2.5.
        assert!((c.soft_iou()[0] - 0.6).abs() < 1e-12);
        // Bins: p = 1.0 (bin 9, hit), 0.5 twice (bin 5: one hit of two), 0.0 (bin 0, miss):
        // |1 - 1| 1/4 + |0.5 - 0.5| 2/4 + |0 - 0| 1/4 = 0.
        assert!(c.ece().abs() < 1e-12);
        let mut over = Counts::new(1);
        over.add(&[vec![0.95, 0.95, 0.95, 0.95]], &gt);
        // One bin, mean 0.95 against a frequency of 0.5.
        assert!((over.ece() - 0.45).abs() < 1e-6, "{}", over.ece());
        assert!((over.mse() - (0.0025 * 2.0 + 0.9025 * 2.0) / 4.0).abs() < 1e-6);
        // Only the kept pixels count: the two positives alone, both found.
        let mut kept = Counts::new(1);
        kept.add_where(
            &[vec![0.9, 0.8, 0.99, 0.99]],
            &gt,
            Some(&[true, true, false, false]),
        );
        assert!((kept.ap()[0] - 1.0).abs() < 1e-12);
        let mut every = Counts::new(1);
        every.add(&[vec![0.9, 0.8, 0.99, 0.99]], &gt);
        assert!(every.ap()[0] < 0.6);
        let r = kept.reliability();
        assert_eq!(r.len(), 10);
        assert_eq!(r[8][2] + r[9][2], 2.0);
    }
}
