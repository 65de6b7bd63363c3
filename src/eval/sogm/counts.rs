//! Pooled pixel counts of one predictor and the metrics read off them (reference section 4,
//! `fast_threshold_stats`): per-step average precision over the thresholds 1.00, 0.99 ... 0.01
//! and the precision-recall curve, the squared error (Brier score), the soft IoU (Waymo
//! occupancy-flow metrics) and the calibration measurements (expected calibration error,
//! reliability diagram).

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
