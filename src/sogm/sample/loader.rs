//! Serving samples to training: how consecutive samples are grouped into batches
//! (`BatchRule`) and the loader that builds them ahead of their consumer.

use super::{SampleSource, SogmSample};
use crate::sogm::SogmConfig;
use crate::sogm::pyramid::Limits;
use rayon::prelude::*;

/// How consecutive samples are grouped into training steps.
///
/// The choice: an exact point budget rather than the reference's calibrated mean batch size.
/// Memory and step time on a CPU grow with the points of a batch, so a budget bounds both, and
/// the split depends only on the samples, not on a calibration run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchRule {
    /// Most samples in a batch.
    pub max_samples: usize,
    /// Most level-0 points in a batch (0: no budget, batches of `max_samples`); a sample over
    /// the budget gets a batch of its own.
    pub point_budget: usize,
}

impl BatchRule {
    /// Whether a batch holding `n` samples and `points` points must close before a sample of
    /// `next` points joins it.
    pub fn closes_before(&self, n: usize, points: usize, next: usize) -> bool {
        n > 0
            && (n >= self.max_samples.max(1)
                || (self.point_budget > 0 && points + next > self.point_budget))
    }
}

/// Splits samples (in serving order) into batches by `rule`.
pub fn batches(points: &[usize], rule: BatchRule) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let (mut lo, mut total) = (0, 0usize);
    for (i, &n) in points.iter().enumerate() {
        if rule.closes_before(i - lo, total, n) {
            out.push(lo..i);
            lo = i;
            total = 0;
        }
        total += n;
    }
    if lo < points.len() {
        out.push(lo..points.len());
    }
    out
}

/// Builds samples ahead of their consumer: a background thread builds them in parallel chunks
/// of `ahead` with rayon and hands them over in order through a bounded channel, so at most
/// two chunks wait in memory while the training step runs.
pub struct Loader {
    rx: std::sync::mpsc::Receiver<SogmSample>,
    _worker: std::thread::JoinHandle<()>,
}

impl Loader {
    /// `order`: (source index, frame index within that source) in the order to serve.
    pub fn new(
        sources: std::sync::Arc<Vec<SampleSource>>,
        order: Vec<(usize, usize)>,
        cfg: SogmConfig,
        limits: Limits,
        epoch: u64,
        augment: bool,
        ahead: usize,
    ) -> Loader {
        let ahead = ahead.max(1);
        let (tx, rx) = std::sync::mpsc::sync_channel(ahead);
        let worker = std::thread::spawn(move || {
            for chunk in order.chunks(ahead) {
                let built: Vec<SogmSample> = chunk
                    .par_iter()
                    .map(|&(s, k)| sources[s].sample(k, &cfg, epoch, &limits, augment))
                    .collect();
                for b in built {
                    if tx.send(b).is_err() {
                        return;
                    }
                }
            }
        });
        Loader {
            rx,
            _worker: worker,
        }
    }
}

impl Iterator for Loader {
    type Item = SogmSample;
    fn next(&mut self) -> Option<SogmSample> {
        self.rx.recv().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sogm::sample::tests::source;

    #[test]
    fn batches_respect_the_point_budget() {
        let rule = BatchRule {
            max_samples: 8,
            point_budget: 60,
        };
        let b = batches(&[10, 20, 30, 50, 5, 5, 200, 1], rule);
        assert_eq!(b, vec![0..3, 3..6, 6..7, 7..8]);
        for r in &b {
            let total: usize = [10, 20, 30, 50, 5, 5, 200, 1][r.clone()].iter().sum();
            assert!(total <= 60 || r.len() == 1);
        }
        assert!(batches(&[], rule).is_empty());
        // The sample cap holds under the budget; no budget means fixed-size batches.
        assert_eq!(
            batches(
                &[1; 5],
                BatchRule {
                    max_samples: 2,
                    point_budget: 60
                }
            ),
            vec![0..2, 2..4, 4..5]
        );
        assert_eq!(
            batches(
                &[100; 3],
                BatchRule {
                    max_samples: 2,
                    point_budget: 0
                }
            ),
            vec![0..2, 2..3]
        );
    }

    #[test]
    fn the_loader_serves_the_same_samples_in_order() {
        let cfg = SogmConfig::default();
        let limits = Limits {
            neighbors: vec![8; 5],
            pools: vec![8; 4],
        };
        let src = std::sync::Arc::new(vec![source(40, |k| [-1.0 + 0.12 * k as f32, 0.0])]);
        let order: Vec<(usize, usize)> = vec![(0, 9), (0, 2), (0, 5), (0, 7), (0, 3)];
        let got: Vec<SogmSample> = Loader::new(
            src.clone(),
            order.clone(),
            cfg.clone(),
            limits.clone(),
            3,
            true,
            2,
        )
        .collect();
        assert_eq!(got.len(), order.len());
        for (s, &(_, k)) in got.iter().zip(&order) {
            let direct = src[0].sample(k, &cfg, 3, &limits, true);
            assert_eq!(s.frame, direct.frame);
            assert_eq!(s.sogm, direct.sogm);
            assert_eq!(s.points, direct.points);
        }
    }
}
