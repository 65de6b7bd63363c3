//! An exponential moving average of the weights (Polyak averaging; not in the reference), the
//! model a run validates, chooses and ships when `[train] average_decay` is set.
//!
//! Why: with SGD at momentum 0.98 and a CPU run's batch of 2, the weights wander from step to
//! step, and checkpoints ten epochs apart scored from 15 to 22 AP_tot on one held-out session
//! (`pretrained/office-flow/epochs.jsonl`). Which checkpoint a run ends on is then a draw. The
//! average over the last few hundred steps keeps the direction the steps agree on and drops the
//! noise they do not; for a fine-tune it also leaves the shipped weights slowly, so a few bad
//! steps cannot undo them (BENCHMARKS.md, "Weight averaging").
//!
//! The batch norms' running statistics are averaged as well, so the averaged weights are scored
//! with statistics of the same mixture of steps.

use crate::model::SogmNet;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;
use std::collections::BTreeMap;

/// The running average, one flat tensor per float parameter or buffer, keyed by its path in the
/// module (`frontend.0.conv.weight`): paths, unlike burn's buffer ids, are the same in every
/// process, so an average saved at a checkpoint finds its tensors again on resume.
pub(crate) struct WeightAverage {
    decay: f64,
    /// Warm up from a random start: the decay at step `t` is `min(decay, (1 + t) / (10 + t))`,
    /// so the average forgets the initialisation within the first steps. A fine-tune keeps the
    /// full decay from its first step: its start is the model it must not lose.
    warm_up: bool,
    values: BTreeMap<String, Tensor<1>>,
}

/// Visits every float tensor of a module with its dotted path.
struct Collect<F: FnMut(String, Tensor<1>)> {
    path: Vec<String>,
    each: F,
}

impl<F: FnMut(String, Tensor<1>)> ModuleVisitor for Collect<F> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val().detach();
        let n = t.shape().num_elements();
        (self.each)(self.path.join("."), t.reshape([n]));
    }
}

fn each_float(net: &SogmNet, each: impl FnMut(String, Tensor<1>)) {
    net.visit(&mut Collect {
        path: Vec::new(),
        each,
    });
}

impl WeightAverage {
    /// Starts the average at `net`'s weights.
    pub(crate) fn new(net: &SogmNet, decay: f64, warm_up: bool) -> WeightAverage {
        let mut values = BTreeMap::new();
        each_float(net, |k, t| {
            values.insert(k, t);
        });
        WeightAverage {
            decay,
            warm_up,
            values,
        }
    }

    /// The decay applied after optimiser step `step` (0-based, counted from the run's start).
    pub(crate) fn decay_at(&self, step: u64) -> f64 {
        if self.warm_up {
            self.decay.min((1.0 + step as f64) / (10.0 + step as f64))
        } else {
            self.decay
        }
    }

    /// Folds `net`'s weights after optimiser step `step` into the average.
    pub(crate) fn update(&mut self, net: &SogmNet, step: u64) {
        let d = self.decay_at(step);
        let values = &mut self.values;
        each_float(net, |k, t| match values.remove(&k) {
            Some(a) => {
                values.insert(k, a.mul_scalar(d).add(t.mul_scalar(1.0 - d)).detach());
            }
            // A tensor the start did not have (none in a fixed architecture): start it here.
            None => {
                values.insert(k, t);
            }
        });
    }

    /// A copy of `net` that carries the averaged weights (what the run saves as its model).
    pub(crate) fn averaged(&self, net: &SogmNet) -> SogmNet {
        struct Put<'a> {
            path: Vec<String>,
            values: &'a BTreeMap<String, Tensor<1>>,
        }
        impl ModuleMapper for Put<'_> {
            fn enter_module(&mut self, name: &str, _container: &str) {
                self.path.push(name.to_string());
            }
            fn exit_module(&mut self, _name: &str, _container: &str) {
                self.path.pop();
            }
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let Some(a) = self.values.get(&self.path.join(".")) else {
                    return p;
                };
                let (id, value, mapper): (ParamId, Tensor<D>, _) = p.consume();
                let shape = value.shape();
                let grad = value.is_require_grad();
                // A leaf again (burn refuses to track a tensor that an operation made).
                let v = a.clone().reshape(shape).detach().set_require_grad(grad);
                Param::from_mapped_value(id, v, mapper)
            }
        }
        net.clone().map(&mut Put {
            path: Vec::new(),
            values: &self.values,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Geometry, ModelConfig};
    use crate::sogm::SogmConfig;
    use burn::tensor::Device;

    fn weights(net: &SogmNet) -> BTreeMap<String, Vec<f32>> {
        let mut out = BTreeMap::new();
        each_float(net, |k, t| {
            out.insert(k, t.into_data().try_to_vec::<f32>().unwrap_or_default());
        });
        out
    }

    /// The average of a start `a` and one later state `b` is `d a + (1 - d) b` in every
    /// parameter and batch-norm buffer, and the live network is left as it was.
    #[test]
    fn the_average_mixes_every_tensor_and_leaves_the_live_weights() {
        let device = Device::default();
        device.seed(3);
        let sc = SogmConfig::default();
        let cfg = ModelConfig::default();
        let a = SogmNet::new(&cfg, &Geometry::of(&sc), &device);
        let b = super::super::with_stable_ids(SogmNet::new(&cfg, &Geometry::of(&sc), &device));
        let a = super::super::with_stable_ids(a);
        let mut avg = WeightAverage::new(&a, 0.75, false);
        avg.update(&b, 0);
        let (wa, wb) = (weights(&a), weights(&b));
        let mixed = weights(&avg.averaged(&b));
        assert_eq!(mixed.len(), wa.len());
        assert!(
            mixed.keys().any(|k| k.contains("running")),
            "buffers averaged"
        );
        let mut differed = 0;
        for (k, m) in &mixed {
            for ((x, y), z) in wa[k].iter().zip(&wb[k]).zip(m) {
                assert!((0.75 * x + 0.25 * y - z).abs() < 1e-5, "{k}");
                differed += usize::from((x - y).abs() > 1e-3);
            }
        }
        assert!(differed > 100, "the two starts differ ({differed})");
        assert_eq!(weights(&b), wb, "the live network is unchanged");
    }

    #[test]
    fn a_random_start_warms_up_and_a_fine_tune_does_not() {
        let device = Device::default();
        let sc = SogmConfig::default();
        let net = SogmNet::new(&ModelConfig::default(), &Geometry::of(&sc), &device);
        let warm = WeightAverage::new(&net, 0.99, true);
        assert!((warm.decay_at(0) - 0.1).abs() < 1e-12);
        assert!(warm.decay_at(100) < 0.92);
        assert_eq!(warm.decay_at(100_000), 0.99);
        let fine = WeightAverage::new(&net, 0.99, false);
        assert_eq!(fine.decay_at(0), 0.99);
    }
}
