//! Samples into tensors: what the network reads (`model::kpfcnn::CloudTensors` for the 3D
//! back-end, the grids of `Batch` for the 2D front-end) and what the losses compare against,
//! from a `sogm::sample::SogmSample`. It sits between the two, so the model knows tensors and
//! the sample builder knows no network; training and evaluation both feed the network here.

use crate::model::kpfcnn::{CloudTensors, LevelTensors};
use crate::sogm::sample::SogmSample;
use burn::tensor::{Device, Int, Tensor, TensorData};

/// A batch of samples as tensors: input [B, C, G, G], history grids [B, H, G, G] (one empty
/// channel without them), t = 0 GT [B, 3, G, G], merged GT, and the future GT per step
/// [B, 3, G, G].
pub struct Batch {
    pub input: Tensor<4>,
    pub history: Tensor<4>,
    /// The people's velocity targets and where they apply [B, 3, G, G] (`velocity_2d`).
    pub velocity: Tensor<4>,
    /// The online tracker's input [B, 4, G, G] (`tracked_2d`; zeros without it).
    pub tracked: Tensor<4>,
    pub gt0: Tensor<4>,
    pub merged: Tensor<4>,
    pub future: Vec<Tensor<4>>,
}

/// Channels of the tracker input (`SogmSample::tracked_2d`).
const TRACKED: usize = 4;

/// Stacks samples into tensors (channel-first).
pub fn batch(samples: &[SogmSample], device: &Device) -> Batch {
    let b = samples.len();
    let g = samples[0].grid;
    let cells = g * g;
    let n_st = samples[0].stamps.len();
    let now = samples[0]
        .stamps
        .iter()
        .position(|t| t.abs() < 1e-6)
        .unwrap_or(0);
    let cin = samples[0].input_2d.len() / cells;
    let input: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.input_2d.iter().copied())
        .collect();
    // [stamp][cell][ch] -> [ch][cell] for one stamp.
    let grid_at = |s: &SogmSample, st: usize| -> Vec<f32> {
        let mut v = vec![0f32; 3 * cells];
        for c in 0..cells {
            for ch in 0..3 {
                v[ch * cells + c] = s.sogm[(st * cells + c) * 3 + ch];
            }
        }
        v
    };
    let mut gt0 = Vec::with_capacity(b * 3 * cells);
    let mut merged = Vec::with_capacity(b * 3 * cells);
    for s in samples {
        let g0 = grid_at(s, now);
        let mut m = g0.clone();
        for c in 0..cells {
            m[2 * cells + c] = (0..n_st)
                .map(|st| s.sogm[(st * cells + c) * 3 + 2])
                .fold(0.0, f32::max);
        }
        gt0.extend(g0);
        merged.extend(m);
    }
    let t =
        |v: Vec<f32>, c: usize| Tensor::<4>::from_data(TensorData::new(v, [b, c, g, g]), device);
    let h = samples[0].history_2d.len() / cells;
    let history = if h == 0 {
        t(vec![0.0; b * cells], 1)
    } else {
        t(
            samples
                .iter()
                .flat_map(|s| s.history_2d.iter().copied())
                .collect(),
            h,
        )
    };
    let future = (now + 1..n_st)
        .map(|st| t(samples.iter().flat_map(|s| grid_at(s, st)).collect(), 3))
        .collect();
    let velocity = t(
        samples
            .iter()
            .flat_map(|s| {
                if s.velocity_2d.len() == 3 * cells {
                    s.velocity_2d.clone()
                } else {
                    vec![0.0; 3 * cells]
                }
            })
            .collect(),
        3,
    );
    let tracked = t(
        samples
            .iter()
            .flat_map(|s| {
                if s.tracked_2d.len() == TRACKED * cells {
                    s.tracked_2d.clone()
                } else {
                    vec![0.0; TRACKED * cells]
                }
            })
            .collect(),
        TRACKED,
    );
    Batch {
        input: t(input, cin),
        history,
        velocity,
        tracked,
        gt0: t(gt0, 3),
        merged: t(merged, 3),
        future,
    }
}

/// A level's points, flattened, with the far shadow row that padded neighbour lists point at.
pub(crate) fn padded_points(points: &[[f32; 3]]) -> Vec<f32> {
    let mut p: Vec<f32> = points.iter().flatten().copied().collect();
    p.extend([1e6, 1e6, 1e6]);
    p
}

/// Level-0 class targets 0..3 (ground, permanent, movable, dynamic) and their mask (0 for
/// uncertain points, label 0).
pub(crate) fn class_targets(labels: &[i8]) -> (Vec<i64>, Vec<f32>) {
    labels
        .iter()
        .map(|&l| ((i64::from(l) - 1).max(0), if l >= 1 { 1.0 } else { 0.0 }))
        .unzip()
}

/// A sample's 3D inputs (its pyramid, frame features and level-0 class targets) as tensors.
pub fn cloud(s: &SogmSample, device: &Device) -> CloudTensors {
    let levels = s
        .pyramid
        .iter()
        .map(|l| {
            let n = l.points.len();
            let p = padded_points(&l.points);
            let ints = |v: &[u32]| {
                Tensor::<1, Int>::from_data(
                    TensorData::new(v.iter().map(|x| *x as i64).collect::<Vec<i64>>(), [v.len()]),
                    device,
                )
            };
            LevelTensors {
                pts: Tensor::<2>::from_data(TensorData::new(p, [n + 1, 3]), device),
                n,
                neighbors: ints(&l.neighbors),
                k: l.limit,
                pools: (!l.pools.is_empty()).then(|| (ints(&l.pools), l.pool_limit)),
                upsamples: (!l.upsamples.is_empty()).then(|| ints(&l.upsamples)),
            }
        })
        .collect();
    let n0 = s.points.len();
    let f: Vec<f32> = s.features.iter().flatten().copied().collect();
    let (targets, mask) = class_targets(&s.labels);
    let m = s.pools_2d.len() / (s.grid * s.grid).max(1);
    CloudTensors {
        levels,
        features: Tensor::<2>::from_data(TensorData::new(f, [n0, 3]), device),
        targets: Tensor::<1, Int>::from_data(TensorData::new(targets, [n0]), device),
        target_mask: Tensor::<1>::from_data(TensorData::new(mask, [n0]), device),
        pools_2d: Tensor::<1, Int>::from_data(
            TensorData::new(
                s.pools_2d.iter().map(|x| *x as i64).collect::<Vec<i64>>(),
                [s.pools_2d.len()],
            ),
            device,
        ),
        grid: s.grid,
        max_2d_pools: m,
    }
}
