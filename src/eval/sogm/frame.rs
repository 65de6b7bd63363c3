//! The scores of validation frames (reference section 4): per frame every predictor's counts,
//! the present-map counts per network, the 3D head's confusion and the model's logit histogram,
//! pooled frame by frame. Each frame is scored on its own and the scores are added in frame
//! order, so `evaluate` does not depend on how frames are scheduled.

use super::baselines::{Tracked, rasterise};
use super::counts::Counts;
use super::predictor::Predictor;
use super::score::Scored;
use super::truth::{future_gt, grid_of, visibility};
use crate::session::LabelledFrame;
use crate::sogm::SogmConfig;
use crate::sogm::sample::SogmSample;
use std::collections::BTreeMap;

/// The scores of some evaluated frames: pooled counts per predictor, the present-map counts
/// per network, and the 3D head's confusion (rows: label ground, permanent, movable, dynamic;
/// columns: its class).
#[derive(Default)]
pub(super) struct FrameScores {
    pub(super) frames: usize,
    pub(super) counts: BTreeMap<String, Scored>,
    pub(super) now_counts: BTreeMap<String, Counts>,
    pub(super) confusion: [[u64; 4]; 4],
    pub(super) any_3d: bool,
    pub(super) visible_cells: u64,
    pub(super) cells: u64,
    pub(super) logits: Option<crate::eval::calibration::LogitHistogram>,
}

impl FrameScores {
    fn add(&mut self, name: &str, pred: &[Vec<f32>], gt: &[Vec<bool>], visible: &[bool]) {
        self.counts
            .entry(name.into())
            .or_insert_with(|| Scored::new(gt.len()))
            .add(pred, gt, visible);
    }

    pub(super) fn merge(&mut self, other: FrameScores) {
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
                .get_or_insert_with(crate::eval::calibration::LogitHistogram::default)
                .merge(&h);
        }
    }
}

/// Scores one validation sample: the baselines (when `tracked` is given: online static and
/// constant velocity, their annotated references, the true future) and the networks given,
/// `model` then `2d_only`.
pub(super) fn score_frame(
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
        let mut h = crate::eval::calibration::LogitHistogram::new(steps);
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
