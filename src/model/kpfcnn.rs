//! The 3D back-end: a KP-FCNN encoder of strided and ResNet bottleneck KPConv blocks over the
//! sample's pyramid, a nearest-upsampling decoder with skip links, a 4-class 3D head, and the
//! max-pool projection of level-0 features to the SOGM grid (reference sections 3.1 and 3.2).
//! Channel widths follow the reference table scaled by `width / 100`.

use super::kpconv::KpConv;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::leaky_relu;
use burn::tensor::{Device, Int, Tensor};

const SLOPE: f64 = 0.1;
pub(crate) const N_KERNEL: usize = 15;
/// Convolution radius and kernel-point influence extent, in cells of the level (reference
/// `conv_radius`, `KP_extent`).
pub(crate) const CONV_RADIUS_CELLS: f32 = 2.5;
pub(crate) const KP_EXTENT_CELLS: f32 = 1.2;

/// Batch norm over point features [N, C].
#[derive(Module, Debug)]
struct PointBn {
    bn: BatchNorm,
}

impl PointBn {
    fn new(c: usize, momentum: f64, device: &Device) -> PointBn {
        PointBn {
            bn: BatchNormConfig::new(c).with_momentum(momentum).init(device),
        }
    }
    /// [N, C] -> [N, C]. Seen as [N, C, 1] the points are the batch axis, so burn's batch norm
    /// takes per-channel statistics over the points with no transpose (copy) either way.
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let [n, c] = x.dims();
        self.bn.forward(x.reshape([n, c, 1])).reshape([n, c])
    }
}

/// Linear + batch norm (+ LeakyReLU).
#[derive(Module, Debug)]
struct Unary {
    lin: Linear,
    bn: PointBn,
    relu: bool,
}

impl Unary {
    fn new(cin: usize, cout: usize, relu: bool, m: f64, device: &Device) -> Unary {
        Unary {
            lin: LinearConfig::new(cin, cout).with_bias(false).init(device),
            bn: PointBn::new(cout, m, device),
            relu,
        }
    }
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let y = self.bn.forward(self.lin.forward(x));
        if self.relu { leaky_relu(y, SLOPE) } else { y }
    }
}

/// One pyramid level as tensors: points with a far shadow row appended, neighbour lists.
pub struct LevelTensors {
    pub pts: Tensor<2>,
    pub n: usize,
    pub neighbors: Tensor<1, Int>,
    pub k: usize,
    pub pools: Option<(Tensor<1, Int>, usize)>,
    pub upsamples: Option<Tensor<1, Int>>,
}

/// A sample's 3D inputs as tensors.
pub struct CloudTensors {
    pub levels: Vec<LevelTensors>,
    /// [N0, 3] one-hot frame features.
    pub features: Tensor<2>,
    /// Level-0 class targets 0..3 (ground, permanent, movable, dynamic) and their mask.
    pub targets: Tensor<1, Int>,
    pub target_mask: Tensor<1>,
    pub pools_2d: Tensor<1, Int>,
    pub grid: usize,
    pub max_2d_pools: usize,
}

fn pad(x: Tensor<2>) -> Tensor<2> {
    let [_, c] = x.dims();
    let device = x.device();
    Tensor::cat(vec![x, Tensor::<2>::zeros([1, c], &device)], 0)
}

/// Max of the (padded) features over each row of neighbours: [Nq * K] -> [Nq, C].
fn max_pool(x: Tensor<2>, idx: Tensor<1, Int>, nq: usize, k: usize) -> Tensor<2> {
    let [_, c] = x.dims();
    pad(x)
        .select(0, idx)
        .reshape([nq, k, c])
        .max_dim(1)
        .reshape([nq, c])
}

/// ResNet bottleneck KPConv block, strided (level l -> l + 1 through the pooling lists) or not.
#[derive(Module, Debug)]
struct Resnetb {
    u1: Unary,
    conv: KpConv,
    bn: PointBn,
    u2: Unary,
    shortcut: Option<Unary>,
    strided: bool,
}

impl Resnetb {
    fn new(cin: usize, cout: usize, dl: f32, strided: bool, m: f64, device: &Device) -> Resnetb {
        let mid = (cout / 4).max(1);
        Resnetb {
            u1: Unary::new(cin, mid, true, m, device),
            conv: KpConv::new(
                mid,
                mid,
                CONV_RADIUS_CELLS * dl,
                KP_EXTENT_CELLS * dl,
                N_KERNEL,
                device,
            ),
            bn: PointBn::new(mid, m, device),
            u2: Unary::new(mid, cout, false, m, device),
            shortcut: (cin != cout).then(|| Unary::new(cin, cout, false, m, device)),
            strided,
        }
    }
    /// `x`: [N_l, cin] -> [N_l, cout], or [N_{l+1}, cout] when strided.
    fn forward(&self, x: Tensor<2>, lv: &LevelTensors, next: Option<&LevelTensors>) -> Tensor<2> {
        let y = self.u1.forward(x.clone());
        let (q, nq, idx, k) = match (self.strided, next, &lv.pools) {
            (true, Some(nx), Some((pools, pk))) => {
                (nx.pts.clone().narrow(0, 0, nx.n), nx.n, pools.clone(), *pk)
            }
            _ => (
                lv.pts.clone().narrow(0, 0, lv.n),
                lv.n,
                lv.neighbors.clone(),
                lv.k,
            ),
        };
        let y = self.conv.forward(q, lv.pts.clone(), pad(y), idx.clone(), k);
        let y = self.u2.forward(leaky_relu(self.bn.forward(y), SLOPE));
        let s = if self.strided {
            max_pool(x, idx, nq, k)
        } else {
            x
        };
        let s = match &self.shortcut {
            Some(u) => u.forward(s),
            None => s,
        };
        leaky_relu(y + s, SLOPE)
    }
}

/// Encoder, decoder, 3D head and 2D projection.
#[derive(Module, Debug)]
pub struct Kpfcnn {
    simple: KpConv,
    simple_bn: PointBn,
    strided: Vec<Resnetb>,
    blocks: Vec<Resnetb>,
    decoder: Vec<Unary>,
    head: Unary,
    head_out: Linear,
}

impl Kpfcnn {
    /// `width`: first-layer features (the reference's 100); `levels`: the pyramid's levels;
    /// `first_dl`: level-0 cell. Output features of `project` have `width` channels.
    pub fn new(width: usize, levels: usize, first_dl: f32, m: f64, device: &Device) -> Kpfcnn {
        let w = |l: usize| width << l; // output of level l: 2^l x width (level 0: width/2 skip)
        let half = (width / 2).max(1);
        let dl = |l: usize| first_dl * (1u32 << l) as f32;
        let strided = (1..levels)
            .map(|l| {
                Resnetb::new(
                    if l == 1 { half } else { w(l - 1) },
                    w(l - 1),
                    dl(l - 1),
                    true,
                    m,
                    device,
                )
            })
            .collect();
        let blocks = (1..levels)
            .map(|l| Resnetb::new(w(l - 1), w(l), dl(l), false, m, device))
            .collect();
        // Decoder: from level l (w(l)) up to l - 1, concatenated with its skip.
        let skip = |l: usize| if l == 0 { half } else { w(l) };
        let decoder = (1..levels)
            .rev()
            .map(|l| {
                let out = if l == 1 { width } else { w(l - 1) };
                // What leaves level l (the encoder's output at the top, the previous unary's
                // below) is w(l) wide in both cases.
                Unary::new(w(l) + skip(l - 1), out, true, m, device)
            })
            .collect();
        Kpfcnn {
            simple: KpConv::new(
                3,
                half,
                CONV_RADIUS_CELLS * first_dl,
                KP_EXTENT_CELLS * first_dl,
                N_KERNEL,
                device,
            ),
            simple_bn: PointBn::new(half, m, device),
            strided,
            blocks,
            decoder,
            head: Unary::new(width, width, true, m, device),
            head_out: LinearConfig::new(width, 4).init(device),
        }
    }

    /// The channels of the features `forward` returns (and `project` projects).
    pub fn width(&self) -> usize {
        self.head_out.weight.val().dims()[0]
    }

    /// Returns (level-0 features [N0, width], 3D logits [N0, 4]).
    pub fn forward(&self, c: &CloudTensors) -> (Tensor<2>, Tensor<2>) {
        let l0 = &c.levels[0];
        let q0 = l0.pts.clone().narrow(0, 0, l0.n);
        let mut x = leaky_relu(
            self.simple_bn.forward(self.simple.forward(
                q0,
                l0.pts.clone(),
                pad(c.features.clone()),
                l0.neighbors.clone(),
                l0.k,
            )),
            SLOPE,
        );
        let mut skips = vec![x.clone()];
        for l in 1..c.levels.len() {
            x = self.strided[l - 1].forward(x, &c.levels[l - 1], Some(&c.levels[l]));
            x = self.blocks[l - 1].forward(x, &c.levels[l], None);
            skips.push(x.clone());
        }
        let mut x = skips.pop().unwrap_or(x);
        for (i, unary) in self.decoder.iter().enumerate() {
            let l = c.levels.len() - 1 - i; // from level l to l - 1
            let fine = &c.levels[l - 1];
            let Some(up) = &fine.upsamples else { break };
            let upx = pad(x).select(0, up.clone());
            x = unary.forward(Tensor::cat(vec![upx, skips[l - 1].clone()], 1));
        }
        let logits = self.head_out.forward(self.head.forward(x.clone()));
        (x, logits)
    }

    /// Max-pools level-0 features into the SOGM grid: [N0, C] -> [1, C, G, G].
    pub fn project(feats: Tensor<2>, c: &CloudTensors) -> Tensor<4> {
        let [_, ch] = feats.dims();
        let g = c.grid;
        let pooled = max_pool(feats, c.pools_2d.clone(), g * g, c.max_2d_pools);
        pooled.swap_dims(0, 1).reshape([1, ch, g, g])
    }
}

/// 3D cross-entropy with uncertain points ignored.
pub fn cross_entropy_3d(logits: Tensor<2>, c: &CloudTensors) -> Tensor<1> {
    let [n, _] = logits.dims();
    let logp = burn::tensor::activation::log_softmax(logits, 1);
    let picked = logp
        .gather(1, c.targets.clone().reshape([n, 1]))
        .reshape([n]);
    let m = c.target_mask.clone();
    (picked * m.clone())
        .sum()
        .neg()
        .div(m.sum().add_scalar(1e-6))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// Central finite differences of `f` at `x0` against autodiff, on every coordinate.
    fn check_gradient(
        x0: &[f32],
        shape: [usize; 2],
        f: impl Fn(Tensor<2>) -> Tensor<1>,
        what: &str,
    ) {
        let device = Device::default().autodiff();
        let x = Tensor::<2>::from_data(TensorData::new(x0.to_vec(), shape), &device).require_grad();
        let grads = f(x.clone()).backward();
        let g = x
            .grad(&grads)
            .map(|t| t.into_data().try_to_vec::<f32>().unwrap_or_default())
            .unwrap_or_default();
        assert_eq!(g.len(), x0.len(), "{what}: a gradient for every input");
        let eps = 1e-3f32;
        for i in 0..x0.len() {
            let at = |d: f32| {
                let mut v = x0.to_vec();
                v[i] += d;
                f(Tensor::<2>::from_data(TensorData::new(v, shape), &device)).into_scalar::<f32>()
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() < 2e-3 * (1.0 + fd.abs()),
                "{what}, input {i}: autodiff {} vs finite difference {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn max_pool_projection_gradients_match_finite_differences() {
        let device = Device::default().autodiff();
        // 4 points, 2 channels, 3 cells of up to 2 points (index 4 is the shadow row); values
        // are distinct so every max is away from a tie.
        let x0: Vec<f32> = vec![0.3, -0.2, 1.1, 0.5, -0.7, 0.15, 0.25, 0.9];
        let idx =
            Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 1, 2, 4, 3, 1], [6]), &device);
        let r = Tensor::<2>::from_data(
            TensorData::new(vec![0.4f32, -1.0, 0.7, 0.2, 0.5, -0.3], [3, 2]),
            &device,
        );
        check_gradient(
            &x0,
            [4, 2],
            |x| (max_pool(x, idx.clone(), 3, 2) * r.clone()).sum(),
            "max pool",
        );
    }

    #[test]
    fn cross_entropy_3d_gradients_match_finite_differences_and_ignore_masked_points() {
        let device = Device::default().autodiff();
        let ints = |v: Vec<i64>| {
            Tensor::<1, Int>::from_data(TensorData::new(v.clone(), [v.len()]), &device)
        };
        let c = CloudTensors {
            levels: vec![],
            features: Tensor::<2>::zeros([3, 3], &device),
            targets: ints(vec![2, 0, 3]),
            // The second point is uncertain: ignored.
            target_mask: Tensor::<1>::from_data(
                TensorData::new(vec![1.0f32, 0.0, 1.0], [3]),
                &device,
            ),
            pools_2d: ints(vec![0]),
            grid: 1,
            max_2d_pools: 1,
        };
        let x0: Vec<f32> = vec![
            0.2, -0.4, 1.3, 0.1, 2.0, 0.3, -1.0, 0.5, -0.6, 0.8, 0.0, 1.7,
        ];
        check_gradient(&x0, [3, 4], |x| cross_entropy_3d(x, &c), "3D cross-entropy");
        // The value: mean over the two certain points of -log softmax at their targets.
        let ce = |row: &[f32], t: usize| {
            let m = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let lse = m + row.iter().map(|v| (v - m).exp()).sum::<f32>().ln();
            lse - row[t]
        };
        let want = (ce(&x0[0..4], 2) + ce(&x0[8..12], 3)) / 2.0;
        let got = cross_entropy_3d(
            Tensor::<2>::from_data(TensorData::new(x0.clone(), [3, 4]), &device),
            &c,
        )
        .into_scalar::<f32>();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
}
