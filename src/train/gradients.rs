//! The optimisation step's machinery (reference section 3.6): parameters initialised and given
//! stable ids, a batch's gradients computed per sample on a thread pool, and the optimiser (SGD
//! with momentum, or Adam) that applies them.

use super::{OptimizerKind, TrainConfig, batch, loss};
use crate::model::SogmNet;
use crate::model::kpfcnn::CloudTensors;
use crate::sogm::sample::SogmSample;
use burn::optim::SgdConfig;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::tensor::{Device, Tensor};

/// Initialises every parameter now, on this thread, in module order. burn initialises a
/// parameter at its first use, drawing from the device's generator; the gradient threads would
/// otherwise race for that first use and a seed would no longer fix the weights.
pub fn initialise(net: &SogmNet) {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            let _ = p.val();
        }
    }
    burn::module::Module::visit(net, &mut Touch);
}

/// Gives every parameter an id derived from its path in the module (`encoder.0.conv.weight`),
/// so ids are the same in every process that builds the same network. burn draws them at random
/// and keys the optimiser's state by them: with stable ids, the momentum saved at a checkpoint
/// finds its parameters again when a killed run resumes. Initialises the parameters on the way,
/// in module order, as `initialise` does.
pub fn with_stable_ids(net: SogmNet) -> SogmNet {
    struct Ids {
        path: Vec<String>,
    }
    impl burn::module::ModuleMapper for Ids {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(
            &mut self,
            p: burn::module::Param<Tensor<D>>,
        ) -> burn::module::Param<Tensor<D>> {
            let h = blake3::hash(self.path.join(".").as_bytes());
            let mut id = [0u8; 8];
            id.copy_from_slice(&h.as_bytes()[..8]);
            let (_, value, mapper) = p.consume();
            burn::module::Param::from_mapped_value(
                burn::module::ParamId::from(u64::from_le_bytes(id)),
                value,
                mapper,
            )
        }
    }
    burn::module::Module::map(net, &mut Ids { path: Vec::new() })
}

/// Threads that compute a batch's per-sample gradients (`batch_gradients`): one per core.
pub fn gradient_pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads().max(1))
        .thread_name(|i| format!("sogm-grad-{i}"))
        .build()
        .unwrap_or_else(|_| {
            // Building a pool only fails when the OS refuses threads; one thread still works.
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .expect("a one-thread pool")
        })
}

/// The gradients of a batch and its mean losses (total, init, propagation, 3D). Sample `i` runs
/// its forward and backward on thread `i mod T` of `pool`, on a fork of `net` (its own autodiff
/// graph: burn consumes a graph on backward, so two samples may not share one), and the
/// gradients are summed in sample order, each loss weighted 1 / B. This keeps both cores of a
/// CPU busy (burn's CPU back-end runs this network's narrow tensors on one thread per
/// operation; `sogm bench train` measured 1.7x).
///
/// Differences from one pass over the stacked batch: the 2D batch norms take statistics per
/// sample (the 3D ones already did, per cloud); their running statistics, shared by the forks,
/// are averaged over the threads by burn at the next read. Each sample draws its random
/// negatives from a generator seeded by `seed` and its index. Fixed threads, fixed order and a
/// two-way average (commutative) keep a run's bytes independent of scheduling.
pub fn batch_gradients(
    net: &SogmNet,
    samples: &[SogmSample],
    cfg: &TrainConfig,
    seed: u64,
    device: &Device,
    pool: &rayon::ThreadPool,
) -> (burn::optim::GradientsParams, [f64; 4]) {
    use burn::module::Module;
    use rand::SeedableRng;
    type Part = (burn::optim::GradientsParams, [f64; 4]);
    let n = samples.len().max(1) as f64;
    let threads = pool.current_num_threads().min(samples.len()).max(1);
    let parts: Vec<std::sync::Mutex<Option<Part>>> = samples
        .iter()
        .map(|_| std::sync::Mutex::new(None))
        .collect();
    pool.broadcast(|ctx| {
        for i in (ctx.index()..samples.len()).step_by(threads) {
            let s = &samples[i];
            let local = net.clone().fork(device);
            let b = batch(std::slice::from_ref(s), device);
            let clouds: Vec<CloudTensors> = if cfg.model.kpconv {
                vec![crate::batch::cloud(s, device)]
            } else {
                vec![]
            };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                seed ^ (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let (l, li, lp, l3) = loss(&local, &b, &clouds, cfg, &mut rng);
            let values = [
                l.clone().into_scalar::<f64>() / n,
                li.into_scalar::<f64>() / n,
                lp.into_scalar::<f64>() / n,
                l3.into_scalar::<f64>() / n,
            ];
            let grads =
                burn::optim::GradientsParams::from_grads(l.div_scalar(n).backward(), &local);
            if let Ok(mut slot) = parts[i].lock() {
                *slot = Some((grads, values));
            }
        }
    });
    let mut acc = burn::optim::GradientsAccumulator::new();
    let mut total = [0.0; 4];
    for (g, v) in parts
        .into_iter()
        .filter_map(|p| p.into_inner().ok().flatten())
    {
        acc.accumulate(net, g);
        for k in 0..4 {
            total[k] += v[k];
        }
    }
    (acc.grads(), total)
}

/// The optimiser of `cfg`: SGD with momentum (no dampening, as PyTorch's default that the
/// reference ran with; burn's own default damps by 0.1), or Adam; weight decay and clipping by
/// value either way.
pub fn optimizer(cfg: &TrainConfig) -> burn::optim::ModuleOptimizer {
    let clip = Some(burn::grad_clipping::GradientClippingConfig::Value(
        cfg.grad_clip_value,
    ));
    let decay = Some(WeightDecayConfig::new(cfg.weight_decay as f32));
    match cfg.optimizer {
        OptimizerKind::Sgd => SgdConfig::new()
            .with_momentum(Some(
                MomentumConfig::new()
                    .with_momentum(cfg.momentum)
                    .with_dampening(0.0),
            ))
            .with_weight_decay(decay)
            .with_gradient_clipping(clip)
            .init(),
        OptimizerKind::Adam => burn::optim::AdamConfig::new()
            .with_weight_decay(decay)
            .with_grad_clipping(clip)
            .init(),
    }
}
