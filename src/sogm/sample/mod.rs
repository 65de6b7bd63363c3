//! Training and evaluation samples (reference section 2.2 `get_input_2D` and 3.1).
//!
//! For a current frame f: the input cloud is frames f, f-1, f-2 merged in the map frame,
//! cropped to a sphere of `in_radius` around the current lidar position and subsampled on a
//! 6 cm grid (barycentres, one-hot frame features averaged, labels voted); the ground-truth SOGM
//! has 33 stamps (-0.2 s to 3.0 s every 0.1 s) on the 95 x 95 grid of 0.12 m cells inscribed in
//! the 8 m circle (the reference code's `arange(-R/√2, R/√2, 0.12)`; the paper says 94 x 94),
//! channels permanent, movable, dynamic. One random rotation about z and scale apply to the cloud
//! and the grid alike; the noise only to the cloud. Everything random comes from (seed, epoch,
//! session, frame), so a sample is the same bytes every time it is built.
//!
//! This file holds the sample and its assembly (`SampleSource::sample`); the session it is cut
//! from is in `source`, the input cloud in `cloud`, the SOGM grid in `grid`, the ground truth and
//! the input grids rasterised on it in `raster`, the velocity targets in `motion`, the tracker
//! input in `tracker_input`, and batching and building ahead in `loader`.

mod cloud;
mod grid;
mod loader;
mod motion;
mod raster;
mod source;
mod tracker_input;

pub(crate) use crate::geom::label::channel;
pub(crate) use grid::GridFrame;
pub use grid::{pools_2d, stamps, ticks};
pub use loader::{BatchRule, Loader, batches};
pub use motion::Motion;
pub use source::SampleSource;

use cloud::cell_order;

use crate::sogm::SogmConfig;
use crate::sogm::pyramid::{self, Level, Limits};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

/// Everything the network needs for one current frame.
pub struct SogmSample {
    pub session: String,
    pub frame: i32,
    /// Current lidar position in the map frame (the sample's origin).
    pub origin: [f64; 3],
    pub rotation: f32,
    pub scale: f32,
    /// Level-0 cloud (centred, augmented), its features (one-hot frame index, averaged) and
    /// labels (0 uncertain ... 4 dynamic, voted).
    pub points: Vec<[f32; 3]>,
    pub features: Vec<[f32; 3]>,
    pub labels: Vec<i8>,
    pub pyramid: Vec<Level>,
    /// [grid x grid x max_2d_pools] level-0 indices per 2D cell, shadow = points.len().
    pub pools_2d: Vec<u32>,
    /// [stamps x grid x grid x 3] soft targets in {0} ∪ [0.5, 1].
    pub sogm: Vec<f32>,
    /// [n_frames * 3 x grid x grid]: the input frames' own 2D points rasterised per frame
    /// (oldest first) and class, counts clipped at 10 and scaled (input of the 2D-only network;
    /// nothing from the future).
    pub input_2d: Vec<f32>,
    /// [history_frames x grid x grid]: the unlabelled history grids (`SogmConfig::
    /// history_frames`), the current sweep first, counts clipped at 10 and scaled.
    pub history_2d: Vec<f32>,
    /// [3 x grid x grid]: the velocity (m/s along the grid's axes) of the people at t, where a
    /// person is, and 1 there (0 elsewhere): a training target of the flow head, read off the
    /// annotation's dynamic points over the frames around t (`SampleSource::motion`).
    pub velocity_2d: Vec<f32>,
    /// [4 x grid x grid] when `SogmConfig::tracker_frames` > 0: what the online tracker
    /// (`track::people_after`) run over the last sweeps says at t: the velocity (m/s along the
    /// grid's axes) of each person it follows on its cells and the cells next to them, 1 there,
    /// and the people's points rasterised as the ground truth is (counts clipped at 10 and
    /// scaled). Nothing from after t.
    pub tracked_2d: Vec<f32>,
    pub grid: usize,
    pub stamps: Vec<f32>,
    /// Seconds spent on the cloud, the SOGM, the pyramid and the 2D pools (for the benchmark).
    pub timings: [f64; 4],
}

impl SogmSample {
    #[inline]
    pub fn at(&self, s: usize, i: usize, j: usize, c: usize) -> f32 {
        self.sogm[((s * self.grid + i) * self.grid + j) * 3 + c]
    }
}

/// The sample's random generator: everything random in a sample comes from (seed, epoch,
/// session, frame), each part length-prefixed so that no two tuples hash alike.
fn rng_for(cfg: &SogmConfig, epoch: u64, session: &str, frame: i32) -> rand_chacha::ChaCha8Rng {
    let mut h = blake3::Hasher::new();
    for part in [
        &cfg.seed.to_le_bytes()[..],
        &epoch.to_le_bytes()[..],
        session.as_bytes(),
        &frame.to_le_bytes()[..],
    ] {
        h.update(&(part.len() as u64).to_le_bytes());
        h.update(part);
    }
    rand_chacha::ChaCha8Rng::from_seed(*h.finalize().as_bytes())
}

impl SampleSource {
    /// Builds the sample of frame `k` for `epoch`.
    pub fn sample(
        &self,
        k: usize,
        cfg: &SogmConfig,
        epoch: u64,
        limits: &Limits,
        augment: bool,
    ) -> SogmSample {
        let f = &self.frames[k];
        let mut rng = rng_for(cfg, epoch, &self.session, f.frame);
        let theta = if augment && cfg.augment_rotation {
            rng.random_range(0.0..std::f32::consts::TAU)
        } else {
            0.0
        };
        let scale = if augment && cfg.augment_scale[1] > cfg.augment_scale[0] {
            rng.random_range(cfg.augment_scale[0]..cfg.augment_scale[1])
        } else {
            1.0
        };
        let noise = Normal::new(0.0f32, cfg.augment_noise_m.max(0.0)).ok();
        let (c, s) = (theta.cos(), theta.sin());
        let clock = std::time::Instant::now();
        let (mut pts, features, labels) = self.cloud(k, cfg);
        for p in &mut pts {
            let (x, y) = (p[0] * scale, p[1] * scale);
            *p = [c * x - s * y, s * x + c * y, p[2] * scale];
            if augment && cfg.augment_noise_m > 0.0 {
                if let Some(n) = &noise {
                    for v in p.iter_mut() {
                        *v += n.sample(&mut rng);
                    }
                }
            }
        }
        // Points in cell order: every later neighbour search then visits memory in order.
        let (pts, features, labels) =
            cell_order(pts, features, labels, cfg.conv_radius * cfg.first_dl_m);
        let t_cloud = clock.elapsed().as_secs_f64();
        let o = f.pose.translation.vector;
        let frame_grid = GridFrame::new(cfg, [o.x as f32, o.y as f32], theta, scale);
        let (sogm, grid, stamps) = self.sogm(k, cfg, &frame_grid);
        let input_2d = self.past_grids(k, cfg, &frame_grid);
        let history_2d = self.history_grids(k, cfg, &frame_grid);
        let velocity_2d = self.velocity_grid(k, &frame_grid, theta, scale);
        let tracked_2d = self.tracked_grid(k, cfg, &frame_grid, theta, scale);
        let t_sogm = clock.elapsed().as_secs_f64();
        let levels = pyramid::build(pts.clone(), cfg.first_dl_m, cfg.conv_radius, limits);
        let t_pyr = clock.elapsed().as_secs_f64();
        let pools_2d = pools_2d(&pts, cfg);
        let t_pools = clock.elapsed().as_secs_f64();
        SogmSample {
            session: self.session.clone(),
            frame: f.frame,
            origin: [o.x, o.y, o.z],
            rotation: theta,
            scale,
            points: pts,
            features,
            labels,
            pyramid: levels,
            pools_2d,
            sogm,
            input_2d,
            history_2d,
            velocity_2d,
            tracked_2d,
            grid,
            stamps,
            timings: [t_cloud, t_sogm - t_cloud, t_pyr - t_sogm, t_pools - t_pyr],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::label::{DYNAMIC, MOVABLE, PERMANENT};
    use crate::session::LabelledFrame;
    use crate::sogm::Frame2d;
    use nalgebra::Isometry3;

    /// A session of `frames` frames: a wall point 2 m away, a movable one and a dynamic one at
    /// `dynamic_at(frame)`.
    pub(super) fn source(frames: usize, dynamic_at: impl Fn(usize) -> [f32; 2]) -> SampleSource {
        let mut lf = Vec::new();
        let mut f2 = Vec::new();
        for k in 0..frames {
            let stamp = k as i64 * 100_000_000;
            let d = dynamic_at(k);
            // A wall point 2 m away and a moving dynamic point.
            let pts = vec![[2.0, 0.0, 1.0], [d[0], d[1], 1.0], [0.5, 0.5, 0.5]];
            let labels = vec![PERMANENT, DYNAMIC, MOVABLE];
            f2.push(Frame2d {
                frame: k as i32,
                stamp_ns: stamp,
                xy: vec![[2.0, 0.0], d, [0.5, 0.5]],
                label: labels.clone(),
                digest: 0,
            });
            lf.push(LabelledFrame {
                frame: k as i32,
                stamp_ns: stamp,
                pose: Isometry3::identity(),
                pts,
                labels,
            });
        }
        SampleSource::new("s".into(), lf, f2)
    }

    #[test]
    fn dynamic_channel_follows_the_track_and_static_channels_are_merged() {
        let cfg = SogmConfig::default();
        // Moves +0.12 m (one cell) in x per frame from x = -1.
        let src = source(40, |k| [-1.0 + 0.12 * k as f32, 0.0]);
        let limits = Limits {
            neighbors: vec![8; 5],
            pools: vec![8; 4],
        };
        let s = src.sample(2, &cfg, 0, &limits, false);
        let t = ticks(&cfg);
        let cell_of = |v: f32| {
            t.iter()
                .enumerate()
                .min_by(|a, b| (a.1 - v).abs().total_cmp(&(b.1 - v).abs()))
                .map(|x| x.0)
                .unwrap_or(0)
        };
        let j0 = cell_of(0.0);
        for (si, &ts) in s.stamps.iter().enumerate() {
            let frame = (2.0 + ts / 0.1).round() as usize;
            let x = -1.0 + 0.12 * frame as f32;
            let i = cell_of(x);
            assert!(
                s.at(si, i, j0, 2) >= 0.5,
                "stamp {ts}: dynamic occupancy at x = {x}"
            );
            // Two cells away from the track at that stamp: empty.
            if i >= 3 {
                assert_eq!(s.at(si, i - 3, j0, 2), 0.0);
            }
            // Static channels are the same at every stamp.
            assert_eq!(s.at(si, cell_of(2.0), j0, 0), s.at(0, cell_of(2.0), j0, 0));
            assert!(s.at(si, cell_of(2.0), j0, 0) >= 0.5);
            assert!(s.at(si, cell_of(0.5), cell_of(0.5), 1) >= 0.5);
        }
    }

    #[test]
    fn rotation_is_consistent_between_cloud_and_grid() {
        let cfg = SogmConfig {
            augment_noise_m: 0.0,
            augment_scale: [1.0, 1.0],
            ..SogmConfig::default()
        };
        let src = source(40, |_| [3.0, 0.0]);
        let limits = Limits {
            neighbors: vec![8; 5],
            pools: vec![8; 4],
        };
        let s = src.sample(5, &cfg, 7, &limits, true);
        assert!(s.rotation != 0.0);
        // The dynamic point's cloud position, rotated, must fall in an occupied dynamic cell.
        let k = s
            .labels
            .iter()
            .position(|l| *l == DYNAMIC)
            .expect("dynamic point in the cloud");
        let p = s.points[k];
        assert!((p[0].hypot(p[1]) - 3.0).abs() < 1e-4);
        let t = ticks(&cfg);
        let near = |v: f32| {
            t.iter()
                .enumerate()
                .min_by(|a, b| (a.1 - v).abs().total_cmp(&(b.1 - v).abs()))
                .map(|x| x.0)
                .unwrap_or(0)
        };
        assert!(
            s.at(2, near(p[0]), near(p[1]), 2) >= 0.5,
            "grid and cloud rotated alike"
        );
        // Same (seed, epoch, frame): same sample; another epoch: another rotation.
        let again = src.sample(5, &cfg, 7, &limits, true);
        assert_eq!(again.rotation, s.rotation);
        assert_eq!(again.sogm, s.sogm);
        assert_ne!(src.sample(5, &cfg, 8, &limits, true).rotation, s.rotation);
    }
}
