//! A predictor's score as `sogm eval sogm --json` prints it (paper section IV, Table I): its
//! counts on every pixel and on the pixels visible and occluded at t, summarised in percent at
//! 1 s and 2 s (step indices 9 and 19) and over the 30 steps, with the soft IoU and the
//! calibration beside them.

use super::counts::Counts;
use super::nan;
use serde::{Deserialize, Serialize};

/// Counts of one predictor on every pixel, and on the pixels visible and occluded at t.
#[derive(Clone)]
pub(super) struct Scored {
    all: Counts,
    visible: Counts,
    occluded: Counts,
}

impl Scored {
    pub(super) fn new(steps: usize) -> Scored {
        Scored {
            all: Counts::new(steps),
            visible: Counts::new(steps),
            occluded: Counts::new(steps),
        }
    }
    pub(super) fn add(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>], visible: &[bool]) {
        self.all.add(pred, gt);
        self.visible.add_where(pred, gt, Some(visible));
        let hidden: Vec<bool> = visible.iter().map(|v| !v).collect();
        self.occluded.add_where(pred, gt, Some(&hidden));
    }
    pub(super) fn merge(&mut self, o: &Scored) {
        self.all.merge(&o.all);
        self.visible.merge(&o.visible);
        self.occluded.merge(&o.occluded);
    }
}

/// Every number of it reads `null` back as NaN (`nan`): that is how a NaN was written.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PredictorScore {
    #[serde(deserialize_with = "nan::one")]
    pub ap_1s: f64,
    #[serde(deserialize_with = "nan::one")]
    pub ap_2s: f64,
    #[serde(deserialize_with = "nan::one")]
    pub ap_tot: f64,
    #[serde(deserialize_with = "nan::one")]
    pub mse: f64,
    #[serde(deserialize_with = "nan::list")]
    pub ap_per_step: Vec<f64>,
    /// Precision-recall curves at 1 s and 2 s: `[recall, precision]` at thresholds 0.99 down
    /// to 0.00 (the reference's 100 thresholds; undefined precision as 1).
    #[serde(deserialize_with = "nan::pairs")]
    pub pr_1s: Vec<[f64; 2]>,
    #[serde(deserialize_with = "nan::pairs")]
    pub pr_2s: Vec<[f64; 2]>,
    /// Soft IoU (percent) of the dynamic channel: mean over the steps, at 1 s and 2 s, per step.
    #[serde(default, deserialize_with = "nan::one")]
    pub soft_iou: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub soft_iou_1s: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub soft_iou_2s: f64,
    #[serde(default, deserialize_with = "nan::list")]
    pub soft_iou_per_step: Vec<f64>,
    /// AP_tot and AP at 1 s (percent) over the cells the current sweep sees, and over those it
    /// cannot see (behind an obstacle or a person at t): what is foreseen of the unseen.
    #[serde(default, deserialize_with = "nan::one")]
    pub ap_tot_visible: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub ap_tot_occluded: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub ap_1s_visible: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub ap_1s_occluded: f64,
    /// Calibration of the probabilities, which the risk maps read as they are: expected
    /// calibration error over ten bins (percent) and the Brier score (the mean squared error).
    #[serde(default, deserialize_with = "nan::one")]
    pub ece: f64,
    #[serde(default, deserialize_with = "nan::one")]
    pub brier: f64,
    /// Per probability bin [0, 0.1) ... [0.9, 1]: mean prediction, observed frequency, pixels.
    #[serde(default, deserialize_with = "nan::triples")]
    pub reliability: Vec<[f64; 3]>,
}

pub(super) fn score(sc: &Scored) -> PredictorScore {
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

#[cfg(test)]
mod tests {
    use super::*;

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
            occluded: Counts::new(c.ap().len()),
        }
    }
}
