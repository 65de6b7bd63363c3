//! The predictors scored beside the networks (paper section IV, Table I): what every
//! predictor's name stands for, the online tracker and its annotated reference run over a
//! session, and the people they foresee rasterised like the ground truth's dynamic channel.

use crate::session::LabelledFrame;
use crate::sogm::sample::GridFrame;
use crate::sogm::{self, SogmConfig};
use crate::track::{self as tracker, TrackerConfig};
use std::collections::{BTreeMap, BTreeSet};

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

/// Points rasterised like the ground truth's dynamic channel: each counts in the cells of its
/// membership disk, counts clipped at `dynamic_clip` and scaled to [0, 1].
pub(super) fn rasterise(points: &[[f32; 2]], grid: &GridFrame, sc: &SogmConfig) -> Vec<f32> {
    let mut out = vec![0f32; grid.size() * grid.size()];
    for p in points {
        grid.for_cells(*p, |c| out[c] += 1.0);
    }
    for v in &mut out {
        *v = v.clamp(0.0, sc.dynamic_clip) / sc.dynamic_clip;
    }
    out
}

/// What the tracking baselines foresaw at one scored frame: online, and on the annotation's
/// dynamic points.
pub(super) struct Tracked {
    pub(super) online: tracker::Foreseen,
    pub(super) annotated: tracker::Foreseen,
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
