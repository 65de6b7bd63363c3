//! The training loss (reference section 3.5): BCE with logits on the t = 0 and merged maps, plus
//! `prop_weight` x the mean over the future steps of the masked BCE (masks: none, GT-Mask,
//! Active-Mask), the 3D head's cross-entropy and the flow head's velocity error.

use super::{Batch, Mask, TrainConfig};
use crate::model::SogmNet;
use crate::model::kpfcnn::{CloudTensors, cross_entropy_3d};
use burn::tensor::{Tensor, TensorData};

/// Loss of a forward pass: (total, init part, propagation part, 3D part).
pub fn loss(
    net: &SogmNet,
    b: &Batch,
    clouds: &[CloudTensors],
    cfg: &TrainConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> (Tensor<1>, Tensor<1>, Tensor<1>, Tensor<1>) {
    let o = net.forward(
        b.input.clone(),
        b.history.clone(),
        b.tracked.clone(),
        clouds,
        b.future.len(),
    );
    let out = o.out;
    let mut ce: Option<Tensor<1>> = None;
    for (l, c) in o.logits_3d.into_iter().zip(clouds) {
        let t = cross_entropy_3d(l, c);
        ce = Some(match ce {
            Some(a) => a + t,
            None => t,
        });
    }
    let init = weighted_bce(out.init, b.gt0.clone(), cfg).mean()
        + weighted_bce(out.merged, b.merged.clone(), cfg).mean();
    let mut prop: Option<Tensor<1>> = None;
    for (x, y) in out.future.into_iter().zip(&b.future) {
        let term = masked_bce(x, y.clone(), cfg, rng);
        prop = Some(match prop {
            Some(p) => p + term,
            None => term,
        });
    }
    let steps = b.future.len().max(1) as f64;
    let prop = prop
        .map(|p| p.div_scalar(steps))
        .unwrap_or_else(|| init.clone().mul_scalar(0.0));
    let ce = ce
        .map(|c| c.div_scalar(clouds.len().max(1) as f64))
        .unwrap_or_else(|| init.clone().mul_scalar(0.0));
    let mut total = init.clone() + prop.clone().mul_scalar(cfg.prop_weight);
    if cfg.loss_3d && net.has_back_end() {
        total = total + ce.clone();
    }
    // The flow head's velocity against the annotation's people (squared error in (m/s)^2,
    // where a person is at t).
    if let (Some(v), true) = (out.velocity, cfg.velocity_weight > 0.0) {
        let target = b.velocity.clone().narrow(1, 0, 2);
        let mask = b.velocity.clone().narrow(1, 2, 1);
        let n = mask.clone().sum().add_scalar(1e-6);
        let err = ((v - target).powi_scalar(2) * mask).sum().div(n);
        total = total + err.mul_scalar(cfg.velocity_weight);
    }
    (total, init, prop, ce)
}

/// Element-wise BCE with logits, `cfg.dynamic_weight` times at occupied dynamic cells.
fn weighted_bce(x: Tensor<4>, y: Tensor<4>, cfg: &TrainConfig) -> Tensor<4> {
    let map = crate::model::bce_logits_map(x, y.clone());
    if (cfg.dynamic_weight - 1.0).abs() < f32::EPSILON {
        return map;
    }
    let [b, c, h, w] = y.dims();
    let device = y.device();
    let dynamic = Tensor::<4>::from_data(
        TensorData::new(
            (0..c).map(|k| if k == 2 { 1.0f32 } else { 0.0 }).collect(),
            [1, c, 1, 1],
        ),
        &device,
    )
    .expand([b, c, h, w]);
    let weight = (y.greater_elem(0.01).float() * dynamic)
        .mul_scalar(cfg.dynamic_weight - 1.0)
        .add_scalar(1.0);
    map * weight
}

/// BCE averaged over the mask: every pixel (None), pixels with ground truth (Gt) or with ground
/// truth or a predicted probability over 0.03 (Active), plus random negatives about
/// `neg_pos_ratio` times the positives (reference section 3.5; the GT-Mask's 1-pixel dilation is
/// not applied).
fn masked_bce(
    x: Tensor<4>,
    y: Tensor<4>,
    cfg: &TrainConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Tensor<1> {
    if cfg.mask == Mask::None {
        return weighted_bce(x, y, cfg).mean();
    }
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let gt_any = y.clone().sum_dim(1).greater_elem(0.01);
    let pos = match cfg.mask {
        Mask::Active => {
            let p = burn::tensor::activation::sigmoid(x.clone().detach())
                .sum_dim(1)
                .greater_elem(0.03);
            gt_any.bool_or(p)
        }
        _ => gt_any,
    };
    let n = (b * h * w) as f32;
    let ratio_pos: f32 = pos.clone().float().sum().into_scalar::<f32>() / n;
    let thresh: f32 = if ratio_pos >= 0.99 {
        0.0
    } else {
        (1.0 - ratio_pos * cfg.neg_pos_ratio / (1.0 - ratio_pos)).min(0.99)
    };
    // Random negatives drawn on the host from the seeded run generator (reproducible).
    let draws: Vec<f32> = (0..b * h * w)
        .map(|_| rand::Rng::random::<f32>(rng))
        .collect();
    let noise = Tensor::<4>::from_data(TensorData::new(draws, [b, 1, h, w]), &device);
    let mask = pos
        .bool_or(noise.greater_elem(thresh))
        .float()
        .repeat_dim(1, c);
    (weighted_bce(x, y, cfg) * mask.clone())
        .sum()
        .div(mask.sum().add_scalar(1e-6))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use rand::SeedableRng;

    /// The masked future loss under each mask: autodiff against central finite differences
    /// (the same generator state for every evaluation, so the random negatives do not move).
    #[test]
    fn masked_bce_gradients_match_finite_differences() {
        let device = Device::default().autodiff();
        let shape = [1, 1, 3, 4];
        let x0: Vec<f32> = vec![
            -2.0, -0.3, 0.4, 1.5, -4.0, -1.2, 0.9, -3.0, 2.2, -0.8, -5.0, 0.1,
        ];
        let y = Tensor::<4>::from_data(
            TensorData::new(
                vec![
                    0.0f32, 0.0, 0.75, 1.0, 0.0, 0.0, 0.6, 0.0, 0.9, 0.0, 0.0, 0.0,
                ],
                shape,
            ),
            &device,
        );
        for mask in [Mask::None, Mask::Gt, Mask::Active] {
            let cfg = TrainConfig {
                mask,
                ..TrainConfig::default()
            };
            let f = |x: &[f32], grad: bool| {
                let mut t = Tensor::<4>::from_data(TensorData::new(x.to_vec(), shape), &device);
                if grad {
                    t = t.require_grad();
                }
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
                (masked_bce(t.clone(), y.clone(), &cfg, &mut rng), t)
            };
            let (l, t) = f(&x0, true);
            let grads = l.backward();
            let g = t
                .grad(&grads)
                .map(|t| t.into_data().try_to_vec::<f32>().unwrap_or_default())
                .unwrap_or_default();
            assert_eq!(g.len(), x0.len());
            let eps = 1e-3f32;
            for i in 0..x0.len() {
                let (mut a, mut b) = (x0.clone(), x0.clone());
                a[i] += eps;
                b[i] -= eps;
                let fd = (f(&a, false).0.into_scalar::<f32>()
                    - f(&b, false).0.into_scalar::<f32>())
                    / (2.0 * eps);
                assert!(
                    (fd - g[i]).abs() < 2e-3 * (1.0 + fd.abs()),
                    "{mask:?} pixel {i}: autodiff {} vs finite difference {fd}",
                    g[i]
                );
            }
            // Under the GT mask, pixels outside it (and not drawn as negatives) carry no gradient.
            if mask == Mask::Gt {
                assert!(
                    g.iter().filter(|v| v.abs() < 1e-12).count() > 0,
                    "some pixels are masked out"
                );
            }
        }
    }
}
