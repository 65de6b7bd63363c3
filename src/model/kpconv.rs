//! Rigid KPConv (reference section 3.1 and 9; Thomas et al. 2019): every output point sums,
//! over its neighbours and over 15 kernel points, the neighbour's features weighted by the
//! linear influence max(0, 1 - |neighbour - kernel point| / σ) and multiplied by that kernel
//! point's weight matrix. The kernel points sit in a sphere of the conv radius, the first fixed
//! at the centre, the others placed by a repulsion optimisation (deterministic, computed once).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

/// Kernel point dispositions in the unit sphere: `n` points, the first at the centre, the
/// others repelling each other (1/d potential) and pulled towards the centre, kept inside the
/// sphere. Deterministic (fixed start on a Fibonacci sphere).
pub fn kernel_points(n: usize) -> Vec<[f32; 3]> {
    let m = n.saturating_sub(1);
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let mut p: Vec<[f64; 3]> = (0..m)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / m.max(1) as f64;
            let r = (1.0 - y * y).sqrt();
            let th = golden * i as f64;
            [0.7 * r * th.cos(), 0.7 * y, 0.7 * r * th.sin()]
        })
        .collect();
    for it in 0..400 {
        let step = 0.01 * (1.0 - it as f64 / 400.0) + 1e-3;
        let mut f = vec![[0.0f64; 3]; m];
        for i in 0..m {
            // Repulsion from the other kernel points and from the fixed centre.
            for j in 0..=m {
                let q = if j == m { [0.0; 3] } else { p[j] };
                if j == i {
                    continue;
                }
                let d = [p[i][0] - q[0], p[i][1] - q[1], p[i][2] - q[2]];
                let r2 = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).max(1e-6);
                let inv = 1.0 / (r2 * r2.sqrt());
                for k in 0..3 {
                    f[i][k] += d[k] * inv;
                }
            }
            // Gravity towards the centre (KPConv's attraction term).
            for k in 0..3 {
                f[i][k] -= p[i][k] * (m as f64);
            }
        }
        for i in 0..m {
            let norm = (f[i][0].powi(2) + f[i][1].powi(2) + f[i][2].powi(2))
                .sqrt()
                .max(1e-12);
            for k in 0..3 {
                p[i][k] += step * f[i][k] / norm;
            }
            let r = (p[i][0].powi(2) + p[i][1].powi(2) + p[i][2].powi(2)).sqrt();
            if r > 1.0 {
                for k in 0..3 {
                    p[i][k] /= r;
                }
            }
        }
    }
    std::iter::once([0.0f32; 3])
        .chain(p.iter().map(|v| [v[0] as f32, v[1] as f32, v[2] as f32]))
        .take(n)
        .collect()
}

/// A KPConv layer.
#[derive(Module, Debug)]
pub struct KpConv {
    /// Kernel points (conv radius units applied), [K, 3]; not trained.
    kernel: Tensor<2>,
    /// The 15 weight matrices as one linear map from [K * c_in] to c_out.
    weights: Linear,
    sigma: f32,
    n_kernel: usize,
    c_in: usize,
}

impl KpConv {
    /// `radius`: conv radius (2.5 cells); `sigma`: kernel point influence extent (1.2 cells).
    pub fn new(
        c_in: usize,
        c_out: usize,
        radius: f32,
        sigma: f32,
        n_kernel: usize,
        device: &Device,
    ) -> KpConv {
        let kp: Vec<f32> = kernel_points(n_kernel)
            .iter()
            .flat_map(|p| p.map(|v| v * radius))
            .collect();
        KpConv {
            kernel: Tensor::<2>::from_data(TensorData::new(kp, [n_kernel, 3]), device),
            weights: LinearConfig::new(n_kernel * c_in, c_out)
                .with_bias(false)
                .init(device),
            sigma,
            n_kernel,
            c_in,
        }
    }

    /// `q`: [Nq, 3] output points; `s`: [Ns + 1, 3] support points whose last row is the shadow
    /// (far away); `x`: [Ns + 1, c_in] features, last row zero; `neighbors`: [Nq * K] support
    /// indices, K per output point, padded with the shadow index. Returns [Nq, c_out].
    pub fn forward(
        &self,
        q: Tensor<2>,
        s: Tensor<2>,
        x: Tensor<2>,
        neighbors: Tensor<1, Int>,
        k: usize,
    ) -> Tensor<2> {
        let [nq, _] = q.dims();
        let nk = self.n_kernel;
        let rel = (s.select(0, neighbors.clone()).reshape([nq, k, 3]) - q.reshape([nq, 1, 3]))
            .reshape([nq * k, 3]);
        // Distances [Nq * K, nk] as |r|² - 2 r·p + |p|²: one [Nq K, 3] x [3, nk] product
        // instead of a [Nq, K, nk, 3] broadcast (a third of the memory traffic of the step).
        // Points carry no gradient, so the expansion's form does not matter to autodiff.
        let r2 = rel.clone().powi_scalar(2).sum_dim(1); // [Nq K, 1]
        let p2 = self
            .kernel
            .clone()
            .powi_scalar(2)
            .sum_dim(1)
            .reshape([1, nk]);
        let d = (rel.matmul(self.kernel.clone().transpose()).mul_scalar(-2.0) + r2 + p2)
            .clamp_min(0.0)
            .sqrt()
            .reshape([nq, k, nk]);
        let w = d
            .div_scalar(self.sigma)
            .neg()
            .add_scalar(1.0)
            .clamp_min(0.0);
        let f = x.select(0, neighbors).reshape([nq, k, self.c_in]);
        // [Nq, c_in, K] x [Nq, K, nk] -> [Nq, c_in, nk]: the transposed operand is the features
        // rather than the influences, c_in (3 to 16 on the dense levels) rows per point instead
        // of 15. The weights, stored [nk * c_in, c_out] kernel point major, are reordered to
        // match, a copy of a few thousand values.
        let wf = f.swap_dims(1, 2).matmul(w).reshape([nq, self.c_in * nk]);
        let [_, cout] = self.weights.weight.dims();
        let wt = self
            .weights
            .weight
            .val()
            .reshape([nk, self.c_in, cout])
            .swap_dims(0, 1)
            .reshape([self.c_in * nk, cout]);
        wf.matmul(wt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_points_are_spread_in_the_sphere_with_a_fixed_centre() {
        let kp = kernel_points(15);
        assert_eq!(kp.len(), 15);
        assert_eq!(kp[0], [0.0; 3]);
        let r: Vec<f32> = kp[1..]
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .collect();
        assert!(r.iter().all(|r| *r <= 1.0 + 1e-5 && *r > 0.3), "{r:?}");
        let mut min = f32::MAX;
        for i in 0..15 {
            for j in i + 1..15 {
                let d = ((kp[i][0] - kp[j][0]).powi(2)
                    + (kp[i][1] - kp[j][1]).powi(2)
                    + (kp[i][2] - kp[j][2]).powi(2))
                .sqrt();
                min = min.min(d);
            }
        }
        assert!(
            min > 0.3,
            "kernel points repel each other (closest pair {min})"
        );
        assert_eq!(kernel_points(15), kp, "deterministic");
    }

    /// Autodiff gradients of the layer with respect to its input features against central
    /// finite differences of the loss sum(out * r).
    #[test]
    fn feature_gradients_match_finite_differences() {
        let device = Device::default().autodiff();
        device.seed(11);
        let conv = KpConv::new(2, 3, 0.3, 0.15, 15, &device);
        let s: Vec<f32> = vec![
            0.0, 0.0, 0.0, 0.05, 0.02, 0.0, -0.04, 0.06, 0.03, 0.1, -0.05, 0.02, 1e6, 1e6, 1e6,
        ];
        let q: Vec<f32> = vec![0.0, 0.0, 0.0, 0.03, 0.01, 0.01];
        let nb: Vec<i64> = vec![0, 1, 2, 4, 1, 2, 3, 0];
        let x0: Vec<f32> = vec![0.3, -0.2, 1.0, 0.5, -0.7, 0.1, 0.2, 0.9, 0.0, 0.0];
        let r: Vec<f32> = vec![0.4, -1.0, 0.7, 0.2, 0.5, -0.3];
        let loss = |x: &[f32], grad: bool| {
            let mut xt = Tensor::<2>::from_data(TensorData::new(x.to_vec(), [5, 2]), &device);
            if grad {
                xt = xt.require_grad();
            }
            let out = conv.forward(
                Tensor::<2>::from_data(TensorData::new(q.clone(), [2, 3]), &device),
                Tensor::<2>::from_data(TensorData::new(s.clone(), [5, 3]), &device),
                xt.clone(),
                Tensor::<1, Int>::from_data(TensorData::new(nb.clone(), [8]), &device),
                4,
            );
            (
                (out * Tensor::<2>::from_data(TensorData::new(r.clone(), [2, 3]), &device)).sum(),
                xt,
            )
        };
        let (l, xt) = loss(&x0, true);
        let grads = l.backward();
        let g = xt
            .grad(&grads)
            .map(|t| t.into_data().try_to_vec::<f32>().unwrap_or_default())
            .unwrap_or_default();
        assert_eq!(g.len(), x0.len());
        let eps = 1e-2f32;
        for i in 0..8 {
            let (mut a, mut b) = (x0.clone(), x0.clone());
            a[i] += eps;
            b[i] -= eps;
            let fd = (loss(&a, false).0.into_scalar::<f32>()
                - loss(&b, false).0.into_scalar::<f32>())
                / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() < 1e-3 * (1.0 + fd.abs()),
                "feature {i}: autodiff {} vs finite difference {fd}",
                g[i]
            );
        }
        // The shadow row's features never matter.
        assert!(g[8].abs() < 1e-9 && g[9].abs() < 1e-9);
    }

    /// The tensor layer (f32) against a direct float64 evaluation of the KPConv sum on a random
    /// cloud with random neighbour lists, padding included.
    #[test]
    fn forward_matches_a_float64_kpconv_sum_on_random_clouds() {
        use rand::{Rng, SeedableRng};
        let device = Device::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (c_in, c_out, radius, sigma, nk) = (3usize, 4usize, 0.3f32, 0.15f32, 15usize);
        let conv = KpConv::new(c_in, c_out, radius, sigma, nk, &device);
        let (ns, nq, k) = (40usize, 12usize, 9usize);
        let support: Vec<[f32; 3]> = (0..ns)
            .map(|_| {
                [
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                ]
            })
            .collect();
        let feats: Vec<Vec<f32>> = (0..ns)
            .map(|_| (0..c_in).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let queries: Vec<[f32; 3]> = (0..nq)
            .map(|_| {
                [
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                ]
            })
            .collect();
        // Random neighbours; about one in five slots is padding (the shadow index ns).
        let nb: Vec<i64> = (0..nq * k)
            .map(|_| {
                if rng.random_bool(0.2) {
                    ns as i64
                } else {
                    rng.random_range(0..ns as i64)
                }
            })
            .collect();
        let mut s_flat: Vec<f32> = support.iter().flatten().copied().collect();
        s_flat.extend([1e6, 1e6, 1e6]);
        let mut x_flat: Vec<f32> = feats.iter().flatten().copied().collect();
        x_flat.extend(std::iter::repeat_n(0.0, c_in));
        let out = conv.forward(
            Tensor::<2>::from_data(
                TensorData::new(
                    queries.iter().flatten().copied().collect::<Vec<f32>>(),
                    [nq, 3],
                ),
                &device,
            ),
            Tensor::<2>::from_data(TensorData::new(s_flat, [ns + 1, 3]), &device),
            Tensor::<2>::from_data(TensorData::new(x_flat, [ns + 1, c_in]), &device),
            Tensor::<1, Int>::from_data(TensorData::new(nb.clone(), [nq * k]), &device),
            k,
        );
        let got = out.into_data().try_to_vec::<f32>().unwrap_or_default();
        // Weight of the linear map: [nk * c_in, c_out] as Burn stores it ([d_input, d_output]).
        let w = conv
            .weights
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let kp: Vec<[f64; 3]> = kernel_points(nk)
            .iter()
            .map(|p| p.map(|v| v as f64 * radius as f64))
            .collect();
        let mut checked = 0;
        for (qi, q) in queries.iter().enumerate() {
            for o in 0..c_out {
                let mut sum = 0.0f64;
                for kk in 0..k {
                    let j = nb[qi * k + kk] as usize;
                    if j >= ns {
                        continue;
                    }
                    let rel: [f64; 3] = std::array::from_fn(|a| support[j][a] as f64 - q[a] as f64);
                    for (m, p) in kp.iter().enumerate() {
                        let d = ((rel[0] - p[0]).powi(2)
                            + (rel[1] - p[1]).powi(2)
                            + (rel[2] - p[2]).powi(2))
                        .sqrt();
                        let infl = (1.0 - d / sigma as f64).max(0.0);
                        for c in 0..c_in {
                            sum += infl * feats[j][c] as f64 * w[(m * c_in + c) * c_out + o] as f64;
                        }
                    }
                }
                let g = got[qi * c_out + o] as f64;
                assert!(
                    (g - sum).abs() < 1e-5 + 1e-4 * sum.abs(),
                    "query {qi} out {o}: {g} vs {sum}"
                );
                checked += (sum != 0.0) as usize;
            }
        }
        assert!(
            checked > nq * c_out / 2,
            "most outputs are non-zero, so the comparison means something"
        );
    }
}
