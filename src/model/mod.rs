//! The 2D front-end of the SOGM network in Burn (reference-implementation.md sections 3.3 and
//! 3.4): an initial 2D U-Net, heads for the t = 0 map and the time-merged map, and one
//! propagation block per future step, each with its own head.
//!
//! `SogmNet` puts the KPConv back-end (`kpfcnn`, `kpconv`) in front: its level-0 point features
//! are max-pooled into the grid and feed the U-Net (paper section III-B). Without the back-end
//! the same front-end reads past occupancy grids (the paper's 2D video-prediction comparison).
//!
//! Departures from the reference, each an option: the 3D head's class probabilities can be
//! projected beside the features (`project_classes`, on by default: at CPU scale the front-end
//! otherwise does not learn to read the present from the raw features within the few thousand
//! samples a run affords; BENCHMARKS.md has the runs), and narrow stride-1 convolutions run as
//! one matrix product (`blocks::conv_as_gemm`, same result, faster on the CPU back-end).

mod blocks;
pub mod checkpoint;
pub mod flow;
pub mod kpconv;
pub mod kpfcnn;

use blocks::{ConvBn, Resnet2d, StepNorms, head_scaled};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::leaky_relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

const SLOPE: f64 = 0.1;

/// Architecture settings. Presets: (n1, n2, n3) = (4, 4, 3), (3, 2, 2), (2, 2, 1); widths
/// `paper` (100 channels, the reference) and `cpu` (16).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// U-Net levels (n1) and ResNet blocks per level (n2).
    pub levels: usize,
    pub resnets: usize,
    /// ResNet blocks per propagation step (n3).
    pub prop_resnets: usize,
    /// Channels at the first level (doubling per level).
    pub width: usize,
    /// Future steps (n_2D_layers).
    pub steps: usize,
    /// One set of propagation weights for every step (the ablation's "shared weights").
    pub shared: bool,
    /// Input channels: past frames x (permanent, movable, dynamic).
    pub in_channels: usize,
    /// Batch norm momentum of the 3D back-end (reference 0.02, PyTorch convention: the running
    /// statistics take this share of each batch).
    pub bn_momentum: f64,
    /// Batch norm momentum of the 2D front-end: the reference's 2D blocks keep PyTorch's
    /// default, 0.1, not the 3D value.
    #[serde(default = "bn_2d")]
    pub bn_momentum_2d: f64,
    /// Feed the 2D front-end with the KPConv back-end's projected features (the paper's 3D-2D
    /// network) instead of past occupancy grids (the 2D-only baseline).
    pub kpconv: bool,
    /// Project the 3D head's class probabilities beside the features (4 more channels into the
    /// 2D front-end). Not in the reference; see `SogmNet::forward` for why. Checkpoints written
    /// before the option existed read as `false`.
    #[serde(default = "no")]
    pub project_classes: bool,
    /// How the future is produced: the paper's propagation blocks, or the present carried by a
    /// predicted velocity (`flow`).
    #[serde(default)]
    pub propagation: Propagation,
    /// Unlabelled history grids read by the 2D front-end (`SogmConfig::history_frames`; 0:
    /// none, the paper's input).
    #[serde(default)]
    pub history_frames: usize,
    /// Motion evidence for the flow head (`flow::cost_volume`): the current history grid
    /// correlated with the next two at every displacement within reach, the cost volume of
    /// optical-flow networks. Needs `history_frames` of at least 3.
    #[serde(default)]
    pub cost_volume: bool,
    /// Read the online tracker (`track`, run over the last 1.5 s of sweeps before each sample):
    /// its people's velocities, cells and points as four more input channels, and, in the flow
    /// head, its velocity as the prior the learnt velocity corrects and its points as a second
    /// present to carry forward. At CPU scale the network does
    /// not learn to read velocities off 0.2 s of sweeps (BENCHMARKS.md, "Learning the future on
    /// a CPU"); with this it learns the rest: who is there, how far the spread grows, where
    /// people turn.
    #[serde(default)]
    pub tracker_input: bool,
    /// Start every propagation block as the identity: the scale of its residual branch's last
    /// batch norm at zero (the "zero-init residual" of Goyal et al., 2017), so that step k
    /// begins with the U-Net's features of the present and learns the motion as a correction.
    /// Not in the reference, whose blocks start at random: from there the paper's network
    /// learnt even the present late (its t = 0 AP 16 after 1,200 samples, 65 from the identity;
    /// BENCHMARKS.md, "Ablation runs"). Only the initialisation differs; checkpoints written
    /// before the option existed read as `false`.
    #[serde(default)]
    pub identity_init: bool,
    /// With `shared`, each step keeps its own batch norms (scales, offsets and running
    /// statistics) around the convolutions every step shares: the recurrent batch
    /// normalisation of Cooijmans et al. (2016). Not in the reference, whose shared block
    /// normalises every step with one set, so evaluation reads running statistics averaged over
    /// thirty steps whose features differ. It needs `mean_grad` beside it: alone it gave 1.28
    /// validation AP_tot after 1,200 samples, `mean_grad` alone 0.13, both 1.93, 4.35 and 2.83
    /// for three seeds against online static's 2.0 (BENCHMARKS.md, "Ablation runs", 2026-12-25).
    /// Checkpoints written before the option existed read as `false`.
    #[serde(default)]
    pub step_norms: bool,
    /// With `shared`, the shared block's and head's weight gradients are the mean over the
    /// steps that apply them, not their sum: thirty applications otherwise move the one block
    /// thirty times as far per SGD step as a per-step block moves, and the chain diverges or
    /// drags the present's features (BENCHMARKS.md, "Ablation runs", 2026-12-25). Not in the
    /// reference. Checkpoints written before the option existed read as `false`.
    #[serde(default)]
    pub mean_grad: bool,
}

/// The future steps' generator.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Propagation {
    /// One stack of ResNet blocks and a head per step, applied in sequence (paper III-C).
    #[default]
    Blocks,
    /// The t = 0 map splatted along a predicted velocity and spread per step (`flow`).
    Flow,
}

impl std::str::FromStr for Propagation {
    type Err = String;
    /// The names of the pipeline files (serde's, so the two cannot drift apart).
    fn from_str(s: &str) -> Result<Propagation, String> {
        use serde::de::value::{Error, StrDeserializer};
        Propagation::deserialize(StrDeserializer::<Error>::new(s)).map_err(|e| e.to_string())
    }
}

/// Where the network's grids sit: the KPConv pyramid's depth and first cell, the SOGM cell and
/// the time between future steps.
#[derive(Debug, Clone, Copy)]
pub struct Geometry {
    pub pyramid_levels: usize,
    pub first_dl: f32,
    pub cell_m: f32,
    pub step_s: f32,
}

impl ModelConfig {
    /// `sc` with the samples this network reads (its history grids, the tracker's sweeps).
    pub fn samples(&self, sc: &crate::sogm::SogmConfig) -> crate::sogm::SogmConfig {
        crate::sogm::SogmConfig {
            history_frames: self.history_frames,
            tracker_frames: if self.tracker_input {
                crate::sogm::TRACKER_FRAMES
            } else {
                0
            },
            ..sc.clone()
        }
    }
}

impl Geometry {
    pub fn of(sc: &crate::sogm::SogmConfig) -> Geometry {
        Geometry {
            pyramid_levels: sc.levels,
            first_dl: sc.first_dl_m,
            cell_m: sc.dl_2d_m,
            step_s: sc.horizon_s / sc.n_2d_layers.max(1) as f32,
        }
    }
}

fn no() -> bool {
    false
}

fn bn_2d() -> f64 {
    0.1
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            levels: 2,
            resnets: 2,
            prop_resnets: 1,
            width: 16,
            steps: 30,
            shared: false,
            in_channels: 9,
            bn_momentum: 0.02,
            bn_momentum_2d: 0.1,
            kpconv: true,
            project_classes: true,
            propagation: Propagation::Blocks,
            history_frames: 0,
            cost_volume: false,
            tracker_input: false,
            identity_init: false,
            step_norms: false,
            mean_grad: false,
        }
    }
}

impl ModelConfig {
    /// `arch` is "4-4-3", "3-2-2" or "2-2-1"; `width` is "paper" or "cpu".
    pub fn preset(arch: &str, width: &str) -> Option<ModelConfig> {
        let (levels, resnets, prop_resnets) = match arch {
            "4-4-3" => (4, 4, 3),
            "3-2-2" => (3, 2, 2),
            "2-2-1" => (2, 2, 1),
            _ => return None,
        };
        let width = match width {
            "paper" => 100,
            "cpu" => 16,
            _ => return None,
        };
        Some(ModelConfig {
            levels,
            resnets,
            prop_resnets,
            width,
            ..ModelConfig::default()
        })
    }
}

/// The initial 2D U-Net (reference `Initial2DBlock`).
#[derive(Module, Debug)]
struct Unet2d {
    down: Vec<Vec<Resnet2d>>,
    up: Vec<ConvBn>,
}

impl Unet2d {
    fn new(cfg: &ModelConfig, device: &Device) -> Unet2d {
        let w = |l: usize| cfg.width << l;
        let down = (0..cfg.levels)
            .map(|l| {
                (0..cfg.resnets.max(1))
                    .map(|k| {
                        let cin = if k == 0 && l > 0 { w(l - 1) } else { w(l) };
                        let stride = if k == 0 && l > 0 { 2 } else { 1 };
                        Resnet2d::new(cin, w(l), stride, cfg.bn_momentum_2d, device)
                    })
                    .collect()
            })
            .collect();
        let up = (0..cfg.levels.saturating_sub(1))
            .map(|l| ConvBn::new(w(l + 1) + w(l), w(l), 1, 1, cfg.bn_momentum_2d, device))
            .collect();
        Unet2d { down, up }
    }
    /// [B, w, H, W] -> [B, w, H, W]
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut skips = Vec::new();
        let mut x = x;
        for blocks in &self.down {
            for b in blocks {
                x = b.forward(x);
            }
            skips.push(x.clone());
        }
        let mut x = skips.pop().unwrap_or(x);
        for (l, unary) in self.up.iter().enumerate().rev() {
            let skip = &skips[l];
            let [_, _, h, w] = skip.dims();
            let opts = InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(true)
                .with_output_size([h, w]);
            let upx = interpolate(x, opts);
            x = leaky_relu(
                unary.forward(Tensor::cat(vec![upx, skip.clone()], 1)),
                SLOPE,
            );
        }
        x
    }
}

/// The network: input grids -> logits at t = 0, the merged map, and every future step.
#[derive(Module, Debug)]
pub struct Net2d {
    input: ConvBn,
    unet: Unet2d,
    init_head: Conv2d,
    merge_head: Conv2d,
    props: Vec<Vec<Resnet2d>>,
    /// With `step_norms`: steps 2 onwards' norms of the shared block (step 1 uses its own).
    step_norms: Vec<Vec<StepNorms>>,
    /// `ModelConfig::mean_grad`, with the one shared block it applies to.
    mean_grad: bool,
    heads: Vec<Conv2d>,
    flow: Option<flow::FlowHead>,
    motion: Option<flow::MotionEncoder>,
}

/// Outputs of a forward pass (logits).
pub struct Output {
    /// [B, 3, H, W]
    pub init: Tensor<4>,
    /// [B, 3, H, W]
    pub merged: Tensor<4>,
    /// steps x [B, 3, H, W]
    pub future: Vec<Tensor<4>>,
    /// With the flow head: the velocity field [B, 2, H, W] (m/s along the grid's axes).
    pub velocity: Option<Tensor<4>>,
}

impl Net2d {
    pub fn new(cfg: &ModelConfig, geo: &Geometry, device: &Device) -> Net2d {
        let w = cfg.width;
        let head = || Conv2dConfig::new([w, 3], [1, 1]).init(device);
        let motion = (cfg.propagation == Propagation::Flow && cfg.cost_volume)
            .then(|| flow::MotionEncoder::new(flow::COST_CHANNELS, w, cfg.bn_momentum_2d, device));
        let flow = (cfg.propagation == Propagation::Flow).then(|| {
            let cin = w + if motion.is_some() { w } else { 0 };
            flow::FlowHead::new(cin, cfg.steps, geo.step_s, geo.cell_m, device)
        });
        let n_props = match (flow.is_some(), cfg.shared) {
            (true, _) => 0,
            (false, true) => 1,
            (false, false) => cfg.steps,
        };
        let props: Vec<Vec<Resnet2d>> = (0..n_props)
            .map(|_| {
                (0..cfg.prop_resnets.max(1))
                    .map(|_| {
                        let b = Resnet2d::new(w, w, 1, cfg.bn_momentum_2d, device);
                        if cfg.identity_init { b.silenced() } else { b }
                    })
                    .collect()
            })
            .collect();
        let step_norms = match (&props[..], cfg.step_norms) {
            ([shared], true) => (1..cfg.steps)
                .map(|_| {
                    shared
                        .iter()
                        .map(|b| b.step_norms(cfg.bn_momentum_2d, cfg.identity_init, device))
                        .collect()
                })
                .collect(),
            _ => Vec::new(),
        };
        Net2d {
            input: ConvBn::new(cfg.in_channels, w, 1, 1, cfg.bn_momentum_2d, device),
            unet: Unet2d::new(cfg, device),
            init_head: head(),
            merge_head: head(),
            props,
            step_norms,
            mean_grad: cfg.mean_grad && cfg.shared,
            heads: (0..n_props).map(|_| head()).collect(),
            flow,
            motion,
        }
    }

    /// `x`: [B, in_channels, H, W] -> logits; `steps` future maps (the props are applied in
    /// sequence, the last one repeated when weights are shared). `history`: the history grids,
    /// which the flow head's motion encoder reads when there is one.
    pub fn forward(
        &self,
        x: Tensor<4>,
        history: Option<Tensor<4>>,
        tracked: Option<Tensor<4>>,
        steps: usize,
    ) -> Output {
        let x = leaky_relu(self.input.forward(x), SLOPE);
        let mut x = self.unet.forward(x);
        let init = self.init_head.forward(x.clone());
        let merged = self.merge_head.forward(x.clone());
        if let Some(flow) = &self.flow {
            let feats = match (&self.motion, history) {
                (Some(m), Some(h)) => Tensor::cat(vec![x, m.forward(flow::cost_volume(h))], 1),
                _ => x,
            };
            let (future, velocity) = flow.forward(feats, init.clone(), tracked, steps);
            return Output {
                init,
                merged,
                future,
                velocity: Some(velocity),
            };
        }
        let grad = match self.mean_grad {
            true => 1.0 / steps.max(1) as f64,
            false => 1.0,
        };
        let mut future = Vec::with_capacity(steps);
        for s in 0..steps {
            let k = s.min(self.props.len() - 1);
            let norms = s.checked_sub(1).and_then(|j| self.step_norms.get(j));
            for (i, b) in self.props[k].iter().enumerate() {
                x = b.forward_with(x, norms.and_then(|n| n.get(i)), grad);
            }
            future.push(head_scaled(&self.heads[k], x.clone(), grad));
        }
        Output {
            init,
            merged,
            future,
            velocity: None,
        }
    }
}

/// The whole network: the KPConv back-end (when configured) projected to the grid, then the
/// 2D front-end.
#[derive(Module, Debug)]
pub struct SogmNet {
    back: Option<kpfcnn::Kpfcnn>,
    front: Net2d,
    project_classes: bool,
    history: bool,
    tracker: bool,
}

/// Outputs for a batch: the 2D outputs and, with the back-end, each sample's 3D logits.
pub struct NetOutput {
    pub out: Output,
    pub logits_3d: Vec<Tensor<2>>,
}

impl SogmNet {
    pub fn new(cfg: &ModelConfig, geo: &Geometry, device: &Device) -> SogmNet {
        let mut front_cfg = cfg.clone();
        if cfg.kpconv {
            front_cfg.in_channels = cfg.width + if cfg.project_classes { 4 } else { 0 };
        }
        front_cfg.in_channels += cfg.history_frames + if cfg.tracker_input { 4 } else { 0 };
        SogmNet {
            back: cfg.kpconv.then(|| {
                kpfcnn::Kpfcnn::new(
                    cfg.width,
                    geo.pyramid_levels,
                    geo.first_dl,
                    cfg.bn_momentum,
                    device,
                )
            }),
            front: Net2d::new(&front_cfg, geo, device),
            project_classes: cfg.kpconv && cfg.project_classes,
            history: cfg.history_frames > 0,
            tracker: cfg.tracker_input,
        }
    }

    /// `grids`: [B, in_channels, G, G] past grids (used without the back-end); `history`:
    /// [B, history_frames, G, G] unlabelled history grids and `tracked` [B, 4, G, G] the online
    /// tracker's velocities, cells and points (each used when the network reads it); `clouds`: the
    /// samples' 3D inputs (used with the back-end). `steps` future maps.
    pub fn forward(
        &self,
        grids: Tensor<4>,
        history: Tensor<4>,
        tracked: Tensor<4>,
        clouds: &[kpfcnn::CloudTensors],
        steps: usize,
    ) -> NetOutput {
        let with_history = |x: Tensor<4>| {
            let mut parts = vec![x];
            if self.history {
                parts.push(history.clone());
            }
            if self.tracker {
                parts.push(tracked.clone());
            }
            Tensor::cat(parts, 1)
        };
        let hist = self.history.then(|| history.clone());
        let tr = self.tracker.then(|| tracked.clone());
        match &self.back {
            None => NetOutput {
                out: self.front.forward(with_history(grids), hist, tr, steps),
                logits_3d: vec![],
            },
            Some(back) => {
                let mut maps = Vec::with_capacity(clouds.len());
                let mut logits_3d = Vec::with_capacity(clouds.len());
                for c in clouds {
                    if c.levels.iter().any(|l| l.n == 0) {
                        // No point in the input sphere (open space around the robot, a sensor
                        // dropout): the 3D branch sees nothing, so the map it projects is
                        // empty. KPConv cannot gather over zero points.
                        let ch = back.width() + if self.project_classes { 4 } else { 0 };
                        let device = grids.device();
                        maps.push(Tensor::zeros([1, ch, c.grid, c.grid], &device));
                        logits_3d.push(Tensor::zeros([0, 4], &device));
                        continue;
                    }
                    let (feats, logits) = back.forward(c);
                    let feats = if self.project_classes {
                        let probs = burn::tensor::activation::softmax(logits.clone(), 1);
                        Tensor::cat(vec![feats, probs], 1)
                    } else {
                        feats
                    };
                    maps.push(kpfcnn::Kpfcnn::project(feats, c));
                    logits_3d.push(logits);
                }
                let out = self
                    .front
                    .forward(with_history(Tensor::cat(maps, 0)), hist, tr, steps);
                NetOutput { out, logits_3d }
            }
        }
    }

    pub fn has_back_end(&self) -> bool {
        self.back.is_some()
    }
}

/// Mean binary cross-entropy with logits, -(y log σ(x) + (1 - y) log σ(-x)). Written with
/// log-sigmoid rather than max(x, 0) - x y + log(1 + exp(-|x|)): that form's kinks at x = 0 give
/// autodiff a wrong derivative there (0 instead of σ(0) - y; caught by the finite-difference
/// test).
pub fn bce_logits(x: Tensor<4>, y: Tensor<4>) -> Tensor<1> {
    bce_logits_map(x, y).mean()
}

/// Element-wise BCE with logits (see `bce_logits`).
pub fn bce_logits_map(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    use burn::tensor::activation::log_sigmoid;
    let pos = log_sigmoid(x.clone()) * y.clone();
    let neg = log_sigmoid(x.neg()) * y.neg().add_scalar(1.0);
    (pos + neg).neg()
}

#[cfg(test)]
mod tests {
    use super::blocks::{conv_as_gemm, silence};
    use super::*;
    use burn::nn::PaddingConfig2d;
    use burn::tensor::TensorData;

    /// A standard normal tensor.
    fn noise(shape: [usize; 4], device: &Device) -> Tensor<4> {
        Tensor::<4>::random(shape, burn::tensor::Distribution::Normal(0.0, 1.0), device)
    }

    /// One pyramid level and a 0.12 m grid: the smallest geometry the 2D front-end runs on.
    fn one_level() -> Geometry {
        Geometry {
            pyramid_levels: 1,
            first_dl: 0.1,
            cell_m: 0.12,
            step_s: 0.1,
        }
    }

    /// The 2D-only network on three input channels, one block shared by `steps` steps, each
    /// with its own norms.
    fn shared_with_step_norms(steps: usize) -> ModelConfig {
        ModelConfig {
            kpconv: false,
            in_channels: 3,
            steps,
            shared: true,
            step_norms: true,
            ..ModelConfig::default()
        }
    }

    /// With `mean_grad` the forward pass is the same, the shared block's and head's weight
    /// gradients are the summed ones divided by the steps, and the gradient that reaches the
    /// front-end before the propagation is unchanged.
    #[test]
    fn mean_grad_divides_the_shared_weights_gradient_by_the_steps() {
        let device = Device::default().autodiff();
        device.seed(8);
        let steps = 5;
        let cfg = shared_with_step_norms(steps);
        let sum = Net2d::new(&cfg, &one_level(), &device);
        let mut mean = sum.clone();
        mean.mean_grad = true;
        let x = noise([2, 3, 12, 12], &device);
        let vals = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap_or_default();
        let run = |net: &Net2d| {
            let out = net.forward(x.clone(), None, None, steps);
            let last = vals(out.future[steps - 1].clone());
            let loss = out
                .future
                .into_iter()
                .enumerate()
                .map(|(k, f)| f.mul_scalar(k as f64 + 1.0).sum())
                .reduce(|a, b| a + b)
                .expect("steps");
            let g = loss.backward();
            let grad = |t: Tensor<4>| t.grad(&g).map(vals).unwrap_or_default();
            (
                last,
                grad(net.props[0][0].a.conv.weight.val()),
                grad(net.heads[0].weight.val()),
                grad(net.input.conv.weight.val()),
            )
        };
        let (f_sum, block_sum, head_sum, input_sum) = run(&sum);
        let (f_mean, block_mean, head_mean, input_mean) = run(&mean);
        let close = |a: &[f32], b: &[f32], scale: f32, what: &str| {
            assert!(!a.is_empty() && a.len() == b.len(), "{what}");
            let big = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let d = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y * scale).abs())
                .fold(0.0, f32::max);
            assert!(big > 0.0 && d <= 1e-4 * big, "{what}: off by {d} of {big}");
        };
        close(&f_mean, &f_sum, 1.0, "forward");
        let k = 1.0 / steps as f32;
        close(&block_mean, &block_sum, k, "shared block");
        close(&head_mean, &head_sum, k, "shared head");
        close(&input_mean, &input_sum, 1.0, "front-end");
    }

    /// The GEMM convolution equals burn's `Conv2d` with the same weights (1x1 and padded 3x3),
    /// in value and in the gradients of input and weights.
    #[test]
    fn gemm_convolution_equals_conv2d_in_value_and_gradient() {
        let device = Device::default().autodiff();
        device.seed(3);
        for (k, cin, cout) in [(1, 5, 3), (3, 4, 4), (3, 6, 2)] {
            let pad = if k == 3 {
                PaddingConfig2d::Explicit(1, 1, 1, 1)
            } else {
                PaddingConfig2d::Valid
            };
            let conv = Conv2dConfig::new([cin, cout], [k, k])
                .with_padding(pad)
                .with_bias(false)
                .init(&device);
            let x = noise([2, cin, 7, 9], &device).require_grad();
            // A weighting of the outputs, so the gradient differs per output cell.
            let r = noise([2, cout, 7, 9], &device);
            let want = conv.forward(x.clone());
            let got = conv_as_gemm(x.clone(), conv.weight.val(), cout, cin, k);
            let vals = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap_or_default();
            let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
                assert_eq!(a.len(), b.len(), "k={k} {what}");
                let d = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                assert!(
                    !a.is_empty() && d < 1e-4,
                    "k={k} {what}: max difference {d}"
                );
            };
            close(vals(got.clone()), vals(want.clone()), "value");
            let gw = (want * r.clone()).sum().backward();
            let gg = (got * r).sum().backward();
            let grad = |t: &Tensor<4>, g: &burn::tensor::Gradients| {
                t.grad(g).map(vals).unwrap_or_default()
            };
            close(grad(&x, &gg), grad(&x, &gw), "input gradient");
            let w = conv.weight.val();
            close(grad(&w, &gg), grad(&w, &gw), "weight gradient");
        }
    }

    /// BCE with logits: value against the textbook formula, gradient against finite differences.
    #[test]
    fn bce_with_logits_value_and_gradient() {
        let device = Device::default().autodiff();
        let xs: Vec<f32> = vec![-3.0, -0.5, 0.0, 0.7, 2.5, 8.0];
        let ys: Vec<f32> = vec![0.0, 0.5, 1.0, 0.75, 0.0, 1.0];
        let f = |x: &[f32], grad: bool| {
            let mut t = Tensor::<4>::from_data(TensorData::new(x.to_vec(), [1, 1, 2, 3]), &device);
            if grad {
                t = t.require_grad();
            }
            (
                bce_logits(
                    t.clone(),
                    Tensor::<4>::from_data(TensorData::new(ys.clone(), [1, 1, 2, 3]), &device),
                ),
                t,
            )
        };
        let want: f32 = xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| {
                let p = 1.0 / (1.0 + (-x).exp());
                -(y * p.ln() + (1.0 - y) * (1.0 - p).ln())
            })
            .sum::<f32>()
            / 6.0;
        let (l, t) = f(&xs, true);
        assert!((l.clone().into_scalar::<f32>() - want).abs() < 1e-5);
        let g = t
            .grad(&l.backward())
            .map(|g| g.into_data().try_to_vec::<f32>().unwrap_or_default())
            .unwrap_or_default();
        for i in 0..6 {
            let (mut a, mut b) = (xs.clone(), xs.clone());
            a[i] += 1e-2;
            b[i] -= 1e-2;
            let fd =
                (f(&a, false).0.into_scalar::<f32>() - f(&b, false).0.into_scalar::<f32>()) / 2e-2;
            assert!((fd - g[i]).abs() < 1e-3, "logit {i}: {} vs {fd}", g[i]);
            // d/dx mean BCE = (sigmoid(x) - y) / n
            let analytic = (1.0 / (1.0 + (-xs[i]).exp()) - ys[i]) / 6.0;
            assert!((analytic - g[i]).abs() < 1e-5);
        }
    }

    /// With `identity_init` each propagation block passes its input through (up to its closing
    /// leaky ReLU), so step k's head reads the U-Net's present features; random blocks change
    /// them, which is the difference the option exists for.
    #[test]
    fn identity_init_blocks_carry_the_present_forward() {
        let device = Device::default();
        device.seed(5);
        let geo = one_level();
        let steps = 3;
        for identity in [true, false] {
            let cfg = ModelConfig {
                kpconv: false,
                in_channels: 3,
                steps,
                identity_init: identity,
                ..ModelConfig::default()
            };
            let net = Net2d::new(&cfg, &geo, &device);
            let x = noise([1, 3, 32, 32], &device);
            let mut f = net
                .unet
                .forward(leaky_relu(net.input.forward(x.clone()), SLOPE));
            let out = net.forward(x, None, None, steps);
            for k in 0..steps {
                for _ in &net.props[k] {
                    f = leaky_relu(f, SLOPE);
                }
                let want = net.heads[k].forward(f.clone());
                let d = (out.future[k].clone() - want)
                    .abs()
                    .max()
                    .into_scalar::<f32>();
                if identity {
                    assert!(
                        d < 1e-5,
                        "step {k}: identity blocks moved the features by {d}"
                    );
                } else {
                    assert!(
                        d > 1e-3,
                        "step {k}: random blocks left the features as they were"
                    );
                }
            }
        }
    }

    /// With shared weights and `step_norms`, step k normalises with its own norms: silencing
    /// only step 3's residual scale makes step 3 carry step 2's features forward, while the
    /// steps beside it still change theirs. Step 1 keeps the block's own norms.
    #[test]
    fn shared_blocks_read_their_own_step_norms() {
        let device = Device::default();
        device.seed(6);
        let geo = one_level();
        let steps = 4;
        let cfg = shared_with_step_norms(steps);
        let mut net = Net2d::new(&cfg, &geo, &device);
        assert_eq!(net.props.len(), 1, "one shared block");
        assert_eq!(net.step_norms.len(), steps - 1, "norms for steps 2 onwards");
        let third = net.step_norms.remove(1);
        let third = third
            .into_iter()
            .map(|mut n| {
                n.c.gamma = silence(n.c.gamma);
                n
            })
            .collect();
        net.step_norms.insert(1, third);
        let x = noise([1, 3, 16, 16], &device);
        let mut f = net
            .unet
            .forward(leaky_relu(net.input.forward(x.clone()), SLOPE));
        let mut moved = Vec::new();
        for s in 0..steps {
            let before = f.clone();
            let norms = s.checked_sub(1).map(|j| &net.step_norms[j]);
            for (i, b) in net.props[0].iter().enumerate() {
                f = b.forward_with(f, norms.map(|n| &n[i]), 1.0);
            }
            let d = (f.clone() - leaky_relu(before, SLOPE))
                .abs()
                .max()
                .into_scalar::<f32>();
            moved.push(d);
        }
        assert!(moved[2] < 1e-5, "step 3 silenced, moved by {}", moved[2]);
        for k in [0, 1, 3] {
            assert!(
                moved[k] > 1e-3,
                "step {} left its input: {}",
                k + 1,
                moved[k]
            );
        }
        // The forward pass agrees with the step-by-step one above.
        let out = net.forward(x, None, None, steps);
        let want = net.heads[0].forward(f);
        let d = (out.future[steps - 1].clone() - want)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-5, "forward differs from the steps by {d}");
    }
}
