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
mod nan;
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
use std::path::Path;

/// An evaluation as `sogm eval sogm --json` prints it, the eval stage records it and the
/// reports store it (`eval.json`). It reads back from any of them (`read`): keys it does not
/// hold, like the model's scores `--json` repeats at the top, are left aside, and fields added
/// after a result was stored take their defaults.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SogmEval {
    pub sessions: Vec<String>,
    pub frames: usize,
    pub predictors: BTreeMap<String, PredictorScore>,
    /// The model's 3D segmentation IoU per class on the level-0 points of the evaluated
    /// samples (uncertain points left out); absent for a network without the 3D back-end.
    #[serde(default, deserialize_with = "nan::map_or_none")]
    pub iou_3d: Option<BTreeMap<String, f64>>,
    /// Per network: AP (percent) of its t = 0 head's dynamic channel against the present
    /// dynamic map. A network that does not see the present cannot foresee the future.
    #[serde(deserialize_with = "nan::map")]
    pub ap_now: BTreeMap<String, f64>,
    /// Share of the scored cells the current sweep sees (the rest are occluded at t); NaN in a
    /// result stored before it was measured.
    #[serde(default = "nan::missing", deserialize_with = "nan::one")]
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
    /// The evaluation stored in `path`; an error naming the file when it cannot be read or
    /// holds no evaluation.
    pub(crate) fn read(path: &Path) -> Result<SogmEval, super::EvalError> {
        let bad = |msg: String| super::EvalError::Stored {
            path: path.display().to_string(),
            msg: format!(
                "{msg}: give the eval.json of a report or what `sogm eval sogm --json` printed, or evaluate again"
            ),
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| bad(format!("not an evaluation ({e})")))
    }

    /// The scores of `predictor` (`model`, `static`, `constant_velocity`, ...), when scored.
    pub(crate) fn score(&self, predictor: &str) -> Option<&PredictorScore> {
        self.predictors.get(predictor)
    }

    /// The scores of the network evaluated, when there was one.
    pub(crate) fn model(&self) -> Option<&PredictorScore> {
        self.score("model")
    }

    /// AP_tot of `predictor`, when it was scored and is defined (frames without a person
    /// leave it NaN).
    pub(crate) fn ap_tot(&self, predictor: &str) -> Option<f64> {
        self.score(predictor)
            .map(|s| s.ap_tot)
            .filter(|v| v.is_finite())
    }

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

#[cfg(test)]
mod tests {
    use super::*;

    fn scored(ap_tot: f64) -> PredictorScore {
        PredictorScore {
            ap_1s: 40.0,
            ap_2s: 20.0,
            ap_tot,
            mse: 3.5,
            ap_per_step: vec![0.4, f64::NAN, 0.2],
            pr_1s: vec![[0.0, 1.0], [0.5, 0.8]],
            pr_2s: vec![[0.0, 1.0]],
            soft_iou: 12.0,
            soft_iou_1s: 15.0,
            soft_iou_2s: 9.0,
            soft_iou_per_step: vec![0.15, 0.09],
            ap_tot_visible: 33.0,
            ap_tot_occluded: f64::NAN,
            ap_1s_visible: 45.0,
            ap_1s_occluded: 5.0,
            ece: 2.0,
            brier: 0.01,
            reliability: vec![[0.05, 0.04, 100.0], [f64::NAN, f64::NAN, 0.0]],
        }
    }

    #[test]
    fn a_stored_evaluation_reads_back_with_its_nans_and_a_malformed_one_is_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let ev = SogmEval {
            sessions: vec!["s1".into()],
            frames: 12,
            predictors: [
                ("model".into(), scored(30.0)),
                ("static".into(), scored(f64::NAN)),
            ]
            .into_iter()
            .collect(),
            iou_3d: Some([("dynamic".into(), f64::NAN), ("ground".into(), 0.9)].into()),
            ap_now: [("model".into(), 55.0)].into(),
            visible_share: 0.7,
            descriptions: [("model".into(), "the network".into())].into(),
            model_logits: None,
        };
        // serde_json writes every NaN as null: the file holds nulls where the scores are NaN.
        let path = dir.path().join("eval.json");
        let text = serde_json::to_string(&ev).expect("json");
        assert!(text.contains("\"ap_tot\":null"), "{text}");
        std::fs::write(&path, &text).expect("write");
        let back = SogmEval::read(&path).expect("a written evaluation reads back");
        assert_eq!(serde_json::to_string(&back).expect("json"), text);
        assert!(back.model().is_some_and(|m| m.ap_per_step[1].is_nan()));
        assert_eq!(back.ap_tot("model"), Some(30.0));
        assert_eq!(back.ap_tot("static"), None, "a NaN AP_tot is no AP_tot");
        assert_eq!(back.ap_tot("true_future"), None);

        // What `sogm eval sogm --json` prints (the model's scores repeated at the top, the
        // others under `baselines`) reads as the same evaluation.
        let mut printed = serde_json::to_value(&ev).expect("value");
        printed["ap_tot"] = serde_json::json!(30.0);
        printed["model"] = serde_json::Value::Null;
        printed["baselines"] = serde_json::json!({ "static": printed["predictors"]["static"] });
        std::fs::write(&path, printed.to_string()).expect("write");
        let back = SogmEval::read(&path).expect("the --json form reads");
        assert_eq!(serde_json::to_string(&back).expect("json"), text);

        // A result stored before the later fields existed still reads; what it did not
        // measure is unknown.
        let old = r#"{"sessions":["s1"],"frames":3,"iou_3d":null,"ap_now":{},
            "predictors":{"model":{"ap_1s":1.0,"ap_2s":null,"ap_tot":2.0,"mse":3.0,
            "ap_per_step":[0.1,null],"pr_1s":[[0.0,1.0]],"pr_2s":[]}}}"#;
        std::fs::write(&path, old).expect("write");
        let back = SogmEval::read(&path).expect("an older result reads");
        assert!(back.visible_share.is_nan() && back.descriptions.is_empty());
        assert!(
            back.model()
                .is_some_and(|m| m.ap_2s.is_nan() && m.soft_iou == 0.0)
        );

        // Torn, or not an evaluation at all, or not there: an error naming the file.
        for bad in [&text[..text.len() / 2], r#"{"frames": 3}"#] {
            std::fs::write(&path, bad).expect("write");
            let err = SogmEval::read(&path).expect_err("refused").to_string();
            assert!(err.contains(&path.display().to_string()), "{err}");
            assert!(err.contains("sogm eval sogm --json"), "{err}");
        }
        let gone = dir.path().join("gone.json");
        let err = SogmEval::read(&gone).expect_err("refused").to_string();
        assert!(err.contains("gone.json"), "{err}");
    }
}
