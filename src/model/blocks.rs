//! The 2D front-end's building blocks: a convolution with its batch norm (run as one matrix
//! product where that is faster on the CPU back-end), the reference's residual block
//! (`Resnet2DBlock`, paper section III-C), and what lets one propagation block serve every
//! future step (`ModelConfig::step_norms` and `ModelConfig::mean_grad`): per-step norms and a
//! gradient scaled by the number of steps.

use super::SLOPE;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::leaky_relu;
use burn::tensor::{Device, Tensor};

/// Conv + batch norm.
#[derive(Module, Debug)]
pub(super) struct ConvBn {
    pub(super) conv: Conv2d,
    pub(super) bn: BatchNorm,
    stride: usize,
}

impl ConvBn {
    pub(super) fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        momentum: f64,
        device: &Device,
    ) -> ConvBn {
        let pad = if k == 3 {
            PaddingConfig2d::Explicit(1, 1, 1, 1)
        } else {
            PaddingConfig2d::Valid
        };
        ConvBn {
            conv: Conv2dConfig::new([cin, cout], [k, k])
                .with_stride([stride, stride])
                .with_padding(pad)
                .with_bias(false)
                .init(device),
            bn: BatchNormConfig::new(cout)
                .with_momentum(momentum)
                .init(device),
            stride,
        }
    }
    pub(super) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.bn.forward(self.conv_scaled(x, 1.0))
    }

    /// The convolution, its weight's gradient scaled by `grad` (the forward value is the same).
    fn conv_scaled(&self, x: Tensor<4>, grad: f64) -> Tensor<4> {
        let [cout, cin, k, _] = self.conv.weight.dims();
        let gemm = self.stride == 1 && (k == 1 || (k == 3 && cin <= GEMM_CONV_MAX_IN));
        if grad == 1.0 && !gemm {
            return self.conv.forward(x);
        }
        let w = grad_scaled(self.conv.weight.val(), grad);
        if gemm {
            conv_as_gemm(x, w, cout, cin, k)
        } else {
            let pad = if k == 3 { 1 } else { 0 };
            let opts = burn::tensor::ops::ConvOptions::new(
                [self.stride, self.stride],
                [pad, pad],
                [1, 1],
                1,
            );
            burn::tensor::module::conv2d(x, w, None, opts)
        }
    }
}

/// Input channels up to which a stride-1 3x3 convolution runs as one matrix product over the
/// nine shifted copies of its input (see `conv_as_gemm`).
const GEMM_CONV_MAX_IN: usize = 64;

/// A stride-1 convolution (1x1, or 3x3 with one cell of zero padding) as a matrix product:
/// [cout, k k cin] weights times the [k k cin, H W] stack of the input shifted by each kernel
/// offset. The front-end's convolutions are narrow (4 to 16 channels on 95 x 95 grids), where
/// burn-flex's direct small-channel kernel was half of a training step (`perf`, `sogm bench
/// train`); here the work is one GEMM per batch and its gradient is that of slices and a
/// product. Same weights and same result as `Conv2d` (unit test).
/// `x`: [B, cin, H, W], `w`: [cout, cin, k, k] -> [B, cout, H, W].
pub(super) fn conv_as_gemm(
    x: Tensor<4>,
    w: Tensor<4>,
    cout: usize,
    cin: usize,
    k: usize,
) -> Tensor<4> {
    let [b, _, h, wd] = x.dims();
    let cols = if k == 1 {
        x.reshape([b, cin, h * wd])
    } else {
        let xp = x.pad((1, 1, 1, 1), burn::tensor::ops::PadMode::Constant(0.0));
        let mut shifted = Vec::with_capacity(k * k);
        for dy in 0..k {
            for dx in 0..k {
                shifted.push(xp.clone().narrow(2, dy, h).narrow(3, dx, wd));
            }
        }
        Tensor::cat(shifted, 1).reshape([b, k * k * cin, h * wd])
    };
    // Columns are ordered (dy, dx, channel): the weights are permuted to match.
    let wm = w.permute([0, 2, 3, 1]).reshape([1, cout, k * k * cin]);
    wm.matmul(cols).reshape([b, cout, h, wd])
}

/// Bottleneck ResNet block: 1x1 (c -> c/4), 3x3 (stride 1 or 2), 1x1 (-> out), with a
/// projection shortcut when the shape changes (reference `Resnet2DBlock`).
#[derive(Module, Debug)]
pub(super) struct Resnet2d {
    pub(super) a: ConvBn,
    b: ConvBn,
    c: ConvBn,
    shortcut: Option<ConvBn>,
}

impl Resnet2d {
    pub(super) fn new(cin: usize, cout: usize, stride: usize, m: f64, device: &Device) -> Resnet2d {
        let mid = (cout / 4).max(1);
        Resnet2d {
            a: ConvBn::new(cin, mid, 1, 1, m, device),
            b: ConvBn::new(mid, mid, 3, stride, m, device),
            c: ConvBn::new(mid, cout, 1, 1, m, device),
            shortcut: (cin != cout || stride != 1)
                .then(|| ConvBn::new(cin, cout, 1, stride, m, device)),
        }
    }

    /// The block with its residual branch silenced: the identity on its input until training
    /// moves the branch's last scale off zero (`ModelConfig::identity_init`).
    pub(super) fn silenced(mut self) -> Resnet2d {
        self.c.bn.gamma = silence(self.c.bn.gamma);
        self
    }

    /// A second set of this block's residual-branch norms, for another step that shares its
    /// convolutions (`ModelConfig::step_norms`).
    pub(super) fn step_norms(&self, m: f64, silenced: bool, device: &Device) -> StepNorms {
        let bn = |c: &ConvBn| {
            let [cout, ..] = c.conv.weight.dims();
            BatchNormConfig::new(cout).with_momentum(m).init(device)
        };
        let mut n = StepNorms {
            a: bn(&self.a),
            b: bn(&self.b),
            c: bn(&self.c),
        };
        if silenced {
            n.c.gamma = silence(n.c.gamma);
        }
        n
    }

    /// [B, cin, H, W] -> [B, cout, ceil(H / stride), ceil(W / stride)]
    pub(super) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(x, None, 1.0)
    }

    /// `forward` with the residual branch normalised by `norms` instead of the block's own,
    /// and its convolutions' gradients scaled by `grad`.
    pub(super) fn forward_with(
        &self,
        x: Tensor<4>,
        norms: Option<&StepNorms>,
        grad: f64,
    ) -> Tensor<4> {
        let (na, nb, nc) = match norms {
            Some(n) => (&n.a, &n.b, &n.c),
            None => (&self.a.bn, &self.b.bn, &self.c.bn),
        };
        let y = leaky_relu(na.forward(self.a.conv_scaled(x.clone(), grad)), SLOPE);
        let y = leaky_relu(nb.forward(self.b.conv_scaled(y, grad)), SLOPE);
        let y = nc.forward(self.c.conv_scaled(y, grad));
        let s = match &self.shortcut {
            Some(sc) => sc.forward(x),
            None => x,
        };
        leaky_relu(y + s, SLOPE)
    }
}

/// `t` in the forward pass, `grad` times its gradient in the backward pass.
fn grad_scaled<const D: usize>(t: Tensor<D>, grad: f64) -> Tensor<D> {
    if grad == 1.0 {
        return t;
    }
    t.clone().mul_scalar(grad) + t.detach().mul_scalar(1.0 - grad)
}

/// A 1x1 head, its weights' gradients scaled by `grad`.
pub(super) fn head_scaled(head: &Conv2d, x: Tensor<4>, grad: f64) -> Tensor<4> {
    if grad == 1.0 {
        return head.forward(x);
    }
    let opts = burn::tensor::ops::ConvOptions::new([1, 1], [0, 0], [1, 1], 1);
    let bias = head.bias.as_ref().map(|b| grad_scaled(b.val(), grad));
    burn::tensor::module::conv2d(x, grad_scaled(head.weight.val(), grad), bias, opts)
}

pub(super) fn silence(gamma: burn::module::Param<Tensor<1>>) -> burn::module::Param<Tensor<1>> {
    burn::module::Param::from_tensor(gamma.val().zeros_like())
}

/// One step's norms of a propagation block whose convolutions all steps share.
#[derive(Module, Debug)]
pub(super) struct StepNorms {
    a: BatchNorm,
    b: BatchNorm,
    pub(super) c: BatchNorm,
}
