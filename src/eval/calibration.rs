//! Calibration of the network's dynamic-channel probabilities: per future step, Platt scaling
//! `p' = sigmoid(a * logit(p) + b)` fitted by weighted Newton steps on held-out frames.
//!
//! Why it is needed: training weighs the BCE at occupied dynamic cells 20x
//! (`TrainConfig::dynamic_weight`), which moves the loss's optimum from the true frequency `q`
//! to `20q / (20q + 1 - q)`. The network therefore over-predicts by design (expected calibration
//! error 1.5% and soft IoU 2 to 3 against the trackers' 16 to 18, BENCHMARKS.md "The shipped
//! model"), and the risk maps read the probabilities as they are. The map is monotonic within a
//! step, so per-step rankings do not change; AP can still move, because the reference's
//! thresholds stop at 0.01 and cells pushed below it are never counted as predicted.

pub use crate::model::checkpoint::Calibration;
use crate::model::checkpoint::sigmoid;

/// Logit range and bin width of the histograms the fit reads.
const Z_MAX: f64 = 16.0;
const BIN: f64 = 0.05;
const BINS: usize = (2.0 * Z_MAX / BIN) as usize;

fn logit(p: f32) -> f64 {
    let p = f64::from(p).clamp(1e-9, 1.0 - 1e-9);
    (p / (1.0 - p)).ln().clamp(-Z_MAX, Z_MAX)
}

/// Per future step, the cells binned by logit: [cells, occupied cells] per bin.
#[derive(Debug, Clone, Default)]
pub struct LogitHistogram {
    steps: Vec<Vec<[f64; 2]>>,
}

impl LogitHistogram {
    pub fn new(steps: usize) -> LogitHistogram {
        LogitHistogram {
            steps: vec![vec![[0.0; 2]; BINS]; steps],
        }
    }

    /// `pred[t][cell]` probabilities and `gt[t][cell]` outcomes of one frame.
    pub fn add(&mut self, pred: &[Vec<f32>], gt: &[Vec<bool>]) {
        for (h, (p, g)) in self.steps.iter_mut().zip(pred.iter().zip(gt)) {
            for (&x, &y) in p.iter().zip(g) {
                let b = (((logit(x) + Z_MAX) / BIN) as usize).min(BINS - 1);
                h[b][0] += 1.0;
                if y {
                    h[b][1] += 1.0;
                }
            }
        }
    }

    pub fn merge(&mut self, other: &LogitHistogram) {
        if self.steps.is_empty() {
            self.steps = other.steps.clone();
            return;
        }
        for (a, b) in self.steps.iter_mut().zip(&other.steps) {
            for (x, y) in a.iter_mut().zip(b) {
                x[0] += y[0];
                x[1] += y[1];
            }
        }
    }

    pub fn is_empty(&self) -> bool {
        self.steps.iter().all(|h| h.iter().all(|b| b[1] == 0.0))
    }
}

/// The fit; what a checkpoint stores and how it is applied is `model::checkpoint::Calibration`.
impl Calibration {
    /// Fits every step of `h` by Newton's method on the binned log loss (a step without an
    /// occupied cell keeps the identity).
    pub fn fit(h: &LogitHistogram, sessions: &[String]) -> Calibration {
        let (mut before, mut after, mut cells) = (0.0, 0.0, 0.0);
        // Bin centres, the logit every cell of a bin is fitted at.
        let z: Vec<f64> = (0..BINS).map(|i| -Z_MAX + (i as f64 + 0.5) * BIN).collect();
        let steps = h
            .steps
            .iter()
            .map(|bins| {
                let loss = |a: f64, b: f64| -> f64 {
                    bins.iter()
                        .zip(&z)
                        .map(|(c, &z)| {
                            let s = a * z + b;
                            // n * softplus(s) - k * s: the BCE of sigmoid(s) summed over the bin.
                            let sp = if s > 0.0 {
                                s + (-s).exp().ln_1p()
                            } else {
                                s.exp().ln_1p()
                            };
                            c[0] * sp - c[1] * s
                        })
                        .sum()
                };
                let n: f64 = bins.iter().map(|c| c[0]).sum();
                let k: f64 = bins.iter().map(|c| c[1]).sum();
                cells += n;
                before += loss(1.0, 0.0);
                if k == 0.0 || k == n {
                    after += loss(1.0, 0.0);
                    return [1.0, 0.0];
                }
                let (mut a, mut b) = (1.0f64, 0.0f64);
                let mut cur = loss(a, b);
                for _ in 0..100 {
                    // Gradient and Hessian of the summed BCE in (a, b); a small ridge keeps the
                    // system solvable when the logits barely vary.
                    let (mut ga, mut gb, mut haa, mut hab, mut hbb) = (0.0, 0.0, 1e-9, 0.0, 1e-9);
                    for (c, &z) in bins.iter().zip(&z) {
                        if c[0] == 0.0 {
                            continue;
                        }
                        let p = sigmoid(a * z + b);
                        let r = c[0] * p - c[1];
                        let w = c[0] * p * (1.0 - p);
                        ga += r * z;
                        gb += r;
                        haa += w * z * z;
                        hab += w * z;
                        hbb += w;
                    }
                    let det = haa * hbb - hab * hab;
                    if det.abs() < 1e-18 {
                        break;
                    }
                    let da = (hbb * ga - hab * gb) / det;
                    let db = (haa * gb - hab * ga) / det;
                    // Halve the step until the loss does not rise (Newton can overshoot on
                    // nearly separable bins).
                    let mut t = 1.0;
                    let mut next = loss(a - t * da, b - t * db);
                    while next > cur && t > 1e-6 {
                        t *= 0.5;
                        next = loss(a - t * da, b - t * db);
                    }
                    if next > cur {
                        break;
                    }
                    a -= t * da;
                    b -= t * db;
                    let done = (cur - next).abs() <= 1e-10 * cur.abs().max(1.0);
                    cur = next;
                    if done {
                        break;
                    }
                }
                after += cur;
                [a, b]
            })
            .collect();
        Calibration {
            steps,
            sessions: sessions.to_vec(),
            log_loss_before: before / cells.max(1.0),
            log_loss_after: after / cells.max(1.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A predictor that says 4x the true frequency in every cell is mapped back onto it: the
    /// fit recovers the shift, lowers the log loss, and the calibrated probabilities match the
    /// frequencies.
    #[test]
    fn platt_scaling_undoes_a_known_overestimate() {
        let mut h = LogitHistogram::new(1);
        // Cells at true frequencies 0.5%, 2% and 10%, predicted with the odds 4x too high.
        let groups = [(0.005f64, 40_000usize), (0.02, 20_000), (0.10, 10_000)];
        let mut pred = vec![];
        let mut gt = vec![];
        for (q, n) in groups {
            let odds = 4.0 * q / (1.0 - q);
            let p = (odds / (1.0 + odds)) as f32;
            let k = (q * n as f64).round() as usize;
            for i in 0..n {
                pred.push(p);
                gt.push(i < k);
            }
        }
        h.add(&[pred], &[gt]);
        let c = Calibration::fit(&h, &["s".into()]);
        let [a, b] = c.steps[0];
        assert!((a - 1.0).abs() < 0.05, "slope {a}");
        assert!((b + 4f64.ln()).abs() < 0.05, "offset {b}");
        assert!(c.log_loss_after < c.log_loss_before);
        for (q, _) in groups {
            let odds = 4.0 * q / (1.0 - q);
            let mut p = [(odds / (1.0 + odds)) as f32];
            c.apply(0, &mut p);
            assert!((f64::from(p[0]) - q).abs() < 0.1 * q, "{q}: {}", p[0]);
        }
    }

    /// A step where nothing is ever occupied keeps the identity instead of diverging.
    #[test]
    fn a_step_without_positives_is_left_alone() {
        let mut h = LogitHistogram::new(2);
        h.add(
            &[vec![0.2, 0.2, 0.3, 0.3], vec![0.2, 0.2, 0.3, 0.3]],
            &[vec![false; 4], vec![true, false, false, true]],
        );
        let c = Calibration::fit(&h, &[]);
        assert_eq!(c.steps[0], [1.0, 0.0]);
        assert!(c.steps[1] != [1.0, 0.0]);
        let mut p = [0.25f32];
        c.apply(0, &mut p);
        assert!((p[0] - 0.25).abs() < 1e-6);
    }
}
