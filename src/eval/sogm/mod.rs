//! `sogm eval sogm`: per-step average precision of the dynamic channel (reference section 4,
//! `fast_threshold_stats`): thresholds 1.00, 0.99 ... 0.01, a pixel positive when the
//! prediction is above the threshold, TP / FP / FN pooled over every evaluated frame (every 10th
//! frame of the validation sessions, augmentation off) and pixel, AP = the step integral with
//! the point (P = 1, R = 0) prepended and undefined precision set to 1.
//!
//! AP at 1 s and 2 s use step indices 9 and 19 (t = 1.0 s and 2.0 s); the reference code's
//! indices 10 and 20 are t = 1.1 s and 2.1 s. AP_tot is the mean over the 30 steps.
//!
//! This module holds `evaluate` and its result; the pieces it reads are the pooled counts and
//! the metrics on them (`counts`), a predictor's score (`score`), the baselines (`baselines`),
//! the truth a sample is scored against (`truth`), the loaded network (`predictor`) and the
//! scores of single frames (`frame`).

mod baselines;
mod counts;
mod frame;
mod predictor;
mod score;
mod truth;

pub use baselines::{describe, sees_future, track_session};
pub use counts::Counts;
pub use predictor::Predictor;
pub use score::PredictorScore;

use crate::sogm::sample::SampleSource;
use crate::sogm::{self, SogmConfig};
use crate::track::TrackerConfig;
use crate::warehouse::Warehouse;
use baselines::Tracked;
use frame::{FrameScores, score_frame};
use rayon::prelude::*;
use score::score;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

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
