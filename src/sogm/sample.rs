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

use super::pyramid::{self, Level, Limits};
use super::{Frame2d, LabelledFrame, SogmConfig, SogmError};
use crate::geom::voxel::{KeyMap, cell, ffloor, pack};
use crate::warehouse::Warehouse;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use std::collections::BTreeSet;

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

/// Cell centres of the SOGM grid along one axis (reference `grid_ticks`).
pub fn ticks(cfg: &SogmConfig) -> Vec<f32> {
    let half = cfg.in_radius_m / std::f32::consts::SQRT_2;
    let mut v = Vec::new();
    let mut k = 0;
    loop {
        let t = -half + k as f32 * cfg.dl_2d_m;
        if t >= half - 1e-6 {
            break;
        }
        v.push(t);
        k += 1;
    }
    v
}

/// Stamps of the SOGM relative to the current frame: n_frames-1 past ones, 0, then the future.
pub fn stamps(cfg: &SogmConfig) -> Vec<f32> {
    let dt = cfg.horizon_s / cfg.n_2d_layers as f32;
    let n_past = cfg.n_frames.saturating_sub(1);
    (0..n_past + 1 + cfg.n_2d_layers)
        .map(|k| (k as f32 - n_past as f32) * dt)
        .collect()
}

/// The SOGM grid laid on the map for one sample (its origin, rotation and scale), and the cells
/// a map-frame 2D point counts in: every cell whose centre is within dl/√2 of it, the
/// reference's membership disk.
pub(crate) struct GridFrame {
    ticks: Vec<f32>,
    dl: f32,
    r2: f32,
    origin: [f32; 2],
    cos: f32,
    sin: f32,
    scale: f32,
}

impl GridFrame {
    pub fn new(cfg: &SogmConfig, origin: [f32; 2], rotation: f32, scale: f32) -> GridFrame {
        GridFrame {
            ticks: ticks(cfg),
            dl: cfg.dl_2d_m,
            r2: (cfg.dl_2d_m / std::f32::consts::SQRT_2).powi(2),
            origin,
            cos: rotation.cos(),
            sin: rotation.sin(),
            scale,
        }
    }

    /// Cells per side.
    pub fn size(&self) -> usize {
        self.ticks.len()
    }

    /// Cell side in the map (m).
    pub fn dl(&self) -> f32 {
        self.dl / self.scale
    }

    /// The map-frame centre of cell (i, j): `for_cells` undone.
    pub fn centre(&self, i: usize, j: usize) -> [f32; 2] {
        let (x, y) = (self.ticks[i], self.ticks[j]);
        let (dx, dy) = (self.cos * x + self.sin * y, -self.sin * x + self.cos * y);
        [
            self.origin[0] + dx / self.scale,
            self.origin[1] + dy / self.scale,
        ]
    }

    /// Calls `f` with the index (i * size + j) of every cell `p` (map frame) counts in.
    #[inline]
    pub fn for_cells(&self, p: [f32; 2], mut f: impl FnMut(usize)) {
        let g = self.ticks.len() as i64;
        let (dx, dy) = (
            (p[0] - self.origin[0]) * self.scale,
            (p[1] - self.origin[1]) * self.scale,
        );
        let (x, y) = (self.cos * dx - self.sin * dy, self.sin * dx + self.cos * dy);
        // Centres within dl/√2 are at most 0.71 cells away per axis: one or two per axis.
        let (u, v) = ((x - self.ticks[0]) / self.dl, (y - self.ticks[0]) / self.dl);
        let ((i0, i1), (j0, j1)) = (reach(u, g as usize), reach(v, g as usize));
        for i in i0..=i1 {
            for j in j0..=j1 {
                let (i, j) = (i as usize, j as usize);
                if (x - self.ticks[i]).powi(2) + (y - self.ticks[j]).powi(2) < self.r2 {
                    f(i * g as usize + j);
                }
            }
        }
    }
}

/// The first and last of `g` cell centres along an axis within dl/√2 (a cell's membership
/// disk) of fractional cell coordinate `u`: one or two, or none (first > last) off the grid.
fn reach(u: f32, g: usize) -> (i32, i32) {
    const REACH: f32 = std::f32::consts::FRAC_1_SQRT_2;
    (
        (-ffloor(-(u - REACH))).max(0),
        ffloor(u + REACH).min(g as i32 - 1),
    )
}

pub(crate) use crate::geom::label::channel;

/// A session's frames, ready to cut samples from.
pub struct SampleSource {
    pub session: String,
    pub frames: Vec<LabelledFrame>,
    pub frames_2d: Vec<Frame2d>,
    /// Each frame's points reduced to map-aligned input cells, built on first use: a sample
    /// then merges three frames' cells instead of hashing every raw point of three frames.
    cells: Vec<std::sync::OnceLock<FrameCells>>,
    /// Which frames hold their points: all, except in a source cut down by `with_points`.
    loaded: Vec<bool>,
    /// Per frame, the people of the annotation with their velocities, built on first use.
    motion: std::sync::OnceLock<Vec<Vec<Motion>>>,
    /// The permanent map of earlier sessions as the tracker input's detector masks it.
    permanent: std::sync::Arc<crate::track::PermanentMask>,
}

/// One person of the annotation at a frame: its 2D points and its velocity.
#[derive(Debug, Clone)]
pub struct Motion {
    pub velocity: [f32; 2],
    pub points: Vec<[f32; 2]>,
}

/// Frames on each side of t over which a person's velocity target is measured (0.3 s).
const MOTION_FRAMES: usize = 3;

/// One frame's points in map-aligned cells of the input subsampling: sums, counts, label votes.
///
/// The cells are shifted down half a cell in z: a map's z = 0 is usually the floor, and floor
/// points straddling a cell boundary would fill two layers of cells (16% more input points on
/// the simulated office).
struct FrameCells {
    dl: f32,
    cells: Vec<(u64, [f64; 3], u32, [u32; 5])>,
}

impl FrameCells {
    fn new(f: &LabelledFrame, dl: f32) -> FrameCells {
        let inv = 1.0 / dl;
        let mut idx: KeyMap<usize> = KeyMap::default();
        let mut cells: Vec<(u64, [f64; 3], u32, [u32; 5])> = Vec::new();
        for (p, &l) in f.pts.iter().zip(&f.labels) {
            let key = pack(cell([p[0], p[1], p[2] + 0.5 * dl], inv));
            let i = *idx.entry(key).or_insert_with(|| {
                cells.push((key, [0.0; 3], 0, [0; 5]));
                cells.len() - 1
            });
            let c = &mut cells[i];
            for a in 0..3 {
                c.1[a] += p[a] as f64;
            }
            c.2 += 1;
            c.3[l.clamp(0, 4) as usize] += 1;
        }
        FrameCells { dl, cells }
    }
}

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
    pub fn load(wh: &Warehouse, session: &str) -> Result<SampleSource, SogmError> {
        Self::load_frames(wh, session, None, None)
    }

    /// `load`, with what samples built by `cfg` read besides: the permanent map of earlier
    /// sessions that the tracker input's detector masks (`tracker_frames > 0`), as on the robot.
    pub fn load_for(
        wh: &Warehouse,
        session: &str,
        cfg: &SogmConfig,
    ) -> Result<SampleSource, SogmError> {
        let mut src = Self::load(wh, session)?;
        if cfg.tracker_frames > 0 {
            src.set_permanent(super::tracker_mask(wh, session)?);
        }
        Ok(src)
    }

    /// The session's frames without their points (stamps, poses and the 2D cache only): enough
    /// to choose samples (`valid`, `calibration_keys`) before `with_points` reads what they need.
    pub fn skeleton(wh: &Warehouse, session: &str) -> Result<SampleSource, SogmError> {
        Self::load_frames(wh, session, Some(&BTreeSet::new()), None)
    }

    /// This session again, with the points of the frames that the samples `keys` read (see
    /// `input_frames`); cutting any other sample from it is a bug and panics.
    pub fn with_points(
        self,
        wh: &Warehouse,
        cfg: &SogmConfig,
        keys: &BTreeSet<usize>,
    ) -> Result<SampleSource, SogmError> {
        let mut wanted = BTreeSet::new();
        for &k in keys {
            for j in Self::input_frames(k, cfg) {
                if let Some(f) = self.frames.get(j) {
                    wanted.insert(f.frame);
                }
            }
        }
        let mut src = Self::load_frames(wh, &self.session, Some(&wanted), Some(self.frames_2d))?;
        if cfg.tracker_frames > 0 {
            src.set_permanent(super::tracker_mask(wh, &src.session)?);
        }
        Ok(src)
    }

    fn load_frames(
        wh: &Warehouse,
        session: &str,
        only: Option<&BTreeSet<i32>>,
        frames_2d: Option<Vec<Frame2d>>,
    ) -> Result<SampleSource, SogmError> {
        let frames = crate::session::labelled_frames_of(wh, session, only, true)?;
        let frames_2d = match frames_2d {
            Some(f) => f,
            None => super::read_frames_2d(wh, session)?,
        };
        if frames_2d.len() != frames.len() {
            return Err(SogmError::Session {
                session: session.into(),
                msg: format!(
                    "2D cache has {} frames for {} annotated frames: run `sogm cache`",
                    frames_2d.len(),
                    frames.len()
                ),
            });
        }
        let loaded = frames
            .iter()
            .map(|f| only.is_none_or(|o| o.contains(&f.frame)))
            .collect();
        let mut src = SampleSource::new(session.into(), frames, frames_2d);
        src.loaded = loaded;
        Ok(src)
    }

    /// The frames whose points the sample of frame `k` reads: it and the `n_frames - 1` before,
    /// and those its history grids reach back to.
    pub fn input_frames(k: usize, cfg: &SogmConfig) -> std::ops::RangeInclusive<usize> {
        k.saturating_sub(Self::frames_back(cfg))..=k
    }

    /// How many frames before the current one a sample reads.
    pub fn frames_back(cfg: &SogmConfig) -> usize {
        cfg.n_frames
            .saturating_sub(1)
            .max(cfg.history_frames.saturating_sub(1) * cfg.history_stride)
            .max(cfg.tracker_frames.saturating_sub(1))
    }

    pub fn new(
        session: String,
        frames: Vec<LabelledFrame>,
        frames_2d: Vec<Frame2d>,
    ) -> SampleSource {
        let cells = frames.iter().map(|_| std::sync::OnceLock::new()).collect();
        let loaded = vec![true; frames.len()];
        SampleSource {
            session,
            frames,
            frames_2d,
            cells,
            loaded,
            motion: std::sync::OnceLock::new(),
            permanent: Default::default(),
        }
    }

    /// The permanent map the tracker input's detector masks (`annotate::permanent_map_before`
    /// of this session; none by default).
    pub fn set_permanent(&mut self, mask: std::sync::Arc<crate::track::PermanentMask>) {
        self.permanent = mask;
    }

    /// The annotation's people at every frame with their velocities: the tracker of the
    /// `constant_velocity_annotated` reference run over the cache's dynamic points, each
    /// track's velocity at t its centroid's displacement from MOTION_FRAMES before t to as many
    /// after (as far as the track reaches). It reads frames after t: a training target only.
    pub fn motion(&self) -> &[Vec<Motion>] {
        self.motion.get_or_init(|| {
            use crate::geom::label::DYNAMIC;
            let cfg = crate::track::TrackerConfig::default();
            let mut tr = crate::track::Tracker::new(&cfg, false);
            let mut seen = Vec::with_capacity(self.frames_2d.len());
            for f in &self.frames_2d {
                let pts: Vec<[f32; 2]> =
                    f.xy.iter()
                        .zip(&f.label)
                        .filter(|(_, l)| **l == DYNAMIC)
                        .map(|(p, _)| *p)
                        .collect();
                tr.step(
                    f.stamp_ns as f64 * 1e-9,
                    &crate::track::clusters(&pts, &cfg),
                );
                seen.push(tr.seen());
            }
            let at = |k: usize, id: u32| {
                seen.get(k)
                    .and_then(|s: &Vec<(u32, [f64; 2], Vec<[f32; 2]>)>| {
                        s.iter().find(|x| x.0 == id)
                    })
                    .map(|x| (x.1, self.frames_2d[k].stamp_ns))
            };
            (0..seen.len())
                .map(|k| {
                    seen[k]
                        .iter()
                        .filter_map(|(id, _, pts)| {
                            let ends = |range: &mut dyn Iterator<Item = usize>| {
                                range.filter_map(|j| at(j, *id)).last()
                            };
                            let before = ends(&mut (k.saturating_sub(MOTION_FRAMES)..=k).rev());
                            let after = ends(&mut (k..=k + MOTION_FRAMES));
                            let ((c0, t0), (c1, t1)) = (before?, after?);
                            let dt = (t1 - t0) as f64 * 1e-9;
                            (dt > 0.05).then(|| Motion {
                                velocity: [
                                    ((c1[0] - c0[0]) / dt) as f32,
                                    ((c1[1] - c0[1]) / dt) as f32,
                                ],
                                points: pts.clone(),
                            })
                        })
                        .collect()
                })
                .collect()
        })
    }

    /// Frames with the past frames and the whole horizon available (the reference's samples
    /// skip the first and last seconds of a session the same way).
    pub fn valid(&self, cfg: &SogmConfig) -> Vec<usize> {
        let past = cfg.n_frames.saturating_sub(1);
        let Some(last) = self.frames_2d.last().map(|f| f.stamp_ns) else {
            return vec![];
        };
        (past..self.frames.len())
            .filter(|&k| {
                self.frames[k].stamp_ns + (cfg.horizon_s as f64 * 1e9) as i64 <= last + 10_000_000
            })
            .collect()
    }

    /// The input cloud of frame `k` before augmentation, centred on the current lidar
    /// position: the three frames' map-aligned cells merged (barycentres, averaged one-hot
    /// frame features, voted labels), cells whose barycentre lies outside the sphere dropped.
    fn cloud(&self, k: usize, cfg: &SogmConfig) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<i8>) {
        let o = self.frames[k].pose.translation.vector;
        let r2 = (cfg.in_radius_m as f64).powi(2);
        let mut idx: KeyMap<usize> = KeyMap::default();
        // sum xyz, n, per-age counts, label votes
        let mut acc: Vec<([f64; 3], u32, [u32; 3], [u32; 5])> = Vec::new();
        let mut scratch;
        for age in 0..cfg.n_frames.min(k + 1) {
            let j = k - age;
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let mut fc =
                self.cells[j].get_or_init(|| FrameCells::new(&self.frames[j], cfg.first_dl_m));
            if fc.dl != cfg.first_dl_m {
                scratch = FrameCells::new(&self.frames[j], cfg.first_dl_m);
                fc = &scratch;
            }
            for (key, sum, n, votes) in &fc.cells {
                let nf = *n as f64;
                let d = [sum[0] / nf - o.x, sum[1] / nf - o.y, sum[2] / nf - o.z];
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > r2 {
                    continue;
                }
                let i = *idx.entry(*key).or_insert_with(|| {
                    acc.push(([0.0; 3], 0, [0; 3], [0; 5]));
                    acc.len() - 1
                });
                let a = &mut acc[i];
                for c in 0..3 {
                    a.0[c] += sum[c];
                }
                a.1 += n;
                a.2[age.min(2)] += n;
                for c in 0..5 {
                    a.3[c] += votes[c];
                }
            }
        }
        let mut pts = Vec::with_capacity(acc.len());
        let mut feats = Vec::with_capacity(acc.len());
        let mut labels = Vec::with_capacity(acc.len());
        for (s, n, f, v) in acc {
            let n = n as f64;
            pts.push([
                (s[0] / n - o.x) as f32,
                (s[1] / n - o.y) as f32,
                (s[2] / n - o.z) as f32,
            ]);
            feats.push([
                (f[0] as f64 / n) as f32,
                (f[1] as f64 / n) as f32,
                (f[2] as f64 / n) as f32,
            ]);
            labels.push(
                (0..5)
                    .max_by_key(|&c| (v[c], std::cmp::Reverse(c)))
                    .unwrap_or(0) as i8,
            );
        }
        (pts, feats, labels)
    }

    /// The ground-truth SOGM of frame `k` on `grid`.
    fn sogm(&self, k: usize, cfg: &SogmConfig, grid: &GridFrame) -> (Vec<f32>, usize, Vec<f32>) {
        let g = grid.size();
        let st = stamps(cfg);
        let t0 = self.frames[k].stamp_ns;
        // One output buffer: dynamic counts per stamp go straight into it, static counts are
        // summed over all stamps in a small side buffer (they are merged over time anyway).
        let ns = st.len();
        let cells = g * g;
        let mut out = vec![0f32; ns * cells * 3];
        let mut stat = vec![0f32; cells * 2];
        for (s, &ts) in st.iter().enumerate() {
            let target = t0 + (ts as f64 * 1e9).round() as i64;
            // Frames within the stamp's window; the window grows while empty.
            let mut chosen: Vec<&Frame2d> = Vec::new();
            for e in 0..=cfg.window_extensions {
                let hw = (cfg.stamp_half_window_s as f64 * (1 + e) as f64 * 1e9) as i64;
                chosen = self
                    .frames_2d
                    .iter()
                    .filter(|f| (f.stamp_ns - target).abs() < hw)
                    .collect();
                if !chosen.is_empty() {
                    break;
                }
            }
            for f in chosen {
                for (p, &l) in f.xy.iter().zip(&f.label) {
                    let Some(ch) = channel(l) else { continue };
                    grid.for_cells(*p, |c| {
                        if ch == 2 {
                            out[(s * cells + c) * 3 + 2] += 1.0;
                        } else {
                            stat[c * 2 + ch] += 1.0;
                        }
                    });
                }
            }
        }
        // Reference conventions: static channels merged over all stamps, dynamic clipped and
        // scaled, each channel divided by its max when that exceeds 1, occupied cells in [0.5, 1].
        let soft = |v: f32, max: f32| {
            let v = if max > 1.0 { v / max } else { v };
            if v > 0.01 { 0.5 * (v + 1.0) } else { 0.0 }
        };
        for ch in 0..2 {
            let max = (0..cells)
                .map(|c| stat[c * 2 + ch] / ns as f32)
                .fold(0.0f32, f32::max);
            for c in 0..cells {
                let v = soft(stat[c * 2 + ch] / ns as f32, max);
                for s in 0..ns {
                    out[(s * cells + c) * 3 + ch] = v;
                }
            }
        }
        let mut max = 0.0f32;
        for k in 0..ns * cells {
            let v = &mut out[k * 3 + 2];
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
            max = max.max(*v);
        }
        for k in 0..ns * cells {
            out[k * 3 + 2] = soft(out[k * 3 + 2], max);
        }
        (out, g, st)
    }

    /// The input frames' 2D points per frame and class, channel-first, on `grid`.
    fn past_grids(&self, k: usize, cfg: &SogmConfig, grid: &GridFrame) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let n = cfg.n_frames;
        let mut out = vec![0f32; n * 3 * cells];
        for slot in 0..n {
            let age = n - 1 - slot;
            let Some(f) = k.checked_sub(age).and_then(|i| self.frames_2d.get(i)) else {
                continue;
            };
            for (p, &l) in f.xy.iter().zip(&f.label) {
                let Some(ch) = channel(l) else { continue };
                grid.for_cells(*p, |c| out[(slot * 3 + ch) * cells + c] += 1.0);
            }
        }
        for v in &mut out {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }

    /// The history grids of frame `k` (`SogmConfig::history_frames`): every point of each
    /// sweep in the band 0.2 to 2 m above the floor that sweep shows, in its grid cells, with
    /// no label; frames before the session's start are empty.
    fn history_grids(&self, k: usize, cfg: &SogmConfig, grid: &GridFrame) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let mut out = vec![0f32; cfg.history_frames * cells];
        for h in 0..cfg.history_frames {
            let Some(j) = k.checked_sub(h * cfg.history_stride) else {
                continue;
            };
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let f = &self.frames[j];
            let o = f.pose.translation.vector;
            let sensor = [o.x as f32, o.y as f32, o.z as f32];
            let floor = sensor[2] + crate::geom::plane::floor_below(&f.pts, sensor).unwrap_or(-0.6);
            let layer = &mut out[h * cells..(h + 1) * cells];
            for p in &f.pts {
                let z = p[2] - floor;
                if (0.2..2.0).contains(&z) {
                    grid.for_cells([p[0], p[1]], |c| layer[c] += 1.0);
                }
            }
        }
        for v in &mut out {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }

    /// The velocity targets of frame `k` on `grid` (see `SogmSample::velocity_2d`), rotated and
    /// scaled with it.
    fn velocity_grid(&self, k: usize, grid: &GridFrame, theta: f32, scale: f32) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let mut out = vec![0f32; 3 * cells];
        let (c, s) = (theta.cos(), theta.sin());
        for m in self.motion().get(k).into_iter().flatten() {
            let v = [
                scale * (c * m.velocity[0] - s * m.velocity[1]),
                scale * (s * m.velocity[0] + c * m.velocity[1]),
            ];
            for p in &m.points {
                grid.for_cells(*p, |cell| {
                    out[cell] = v[0];
                    out[cells + cell] = v[1];
                    out[2 * cells + cell] = 1.0;
                });
            }
        }
        out
    }

    /// The tracker input of frame `k` on `grid` (see `SogmSample::tracked_2d`), rotated and
    /// scaled with it; empty without `tracker_frames`.
    fn tracked_grid(
        &self,
        k: usize,
        cfg: &SogmConfig,
        grid: &GridFrame,
        theta: f32,
        scale: f32,
    ) -> Vec<f32> {
        if cfg.tracker_frames == 0 {
            return vec![];
        }
        let first = k.saturating_sub(cfg.tracker_frames - 1);
        let sweeps = (first..=k).map(|j| {
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let f = &self.frames[j];
            let o = f.pose.translation.vector;
            (
                f.stamp_ns as f64 * 1e-9,
                [o.x as f32, o.y as f32, o.z as f32],
                f.pts.as_slice(),
            )
        });
        let people = crate::track::people_after(
            &crate::track::TrackerConfig::default(),
            self.permanent.clone(),
            sweeps,
        );
        let g = grid.size();
        let cells = g * g;
        let mut out = vec![0f32; 4 * cells];
        let (c, s) = (theta.cos(), theta.sin());
        for person in &people {
            for p in &person.points {
                grid.for_cells(*p, |cell| out[3 * cells + cell] += 1.0);
            }
            let v = [
                scale * (c * person.velocity[0] - s * person.velocity[1]),
                scale * (s * person.velocity[0] + c * person.velocity[1]),
            ];
            let mut mine = vec![false; cells];
            for p in &person.points {
                grid.for_cells(*p, |cell| mine[cell] = true);
            }
            // The cells next to the person's carry its velocity too: the network's own
            // estimate of where the person is need not match the tracker's to the cell.
            for cell in 0..cells {
                let (i, j) = ((cell / g) as i64, (cell % g) as i64);
                let near = (-1..=1).any(|di| {
                    (-1..=1).any(|dj| {
                        let (a, b) = (i + di, j + dj);
                        a >= 0
                            && b >= 0
                            && (a as usize) < g
                            && (b as usize) < g
                            && mine[a as usize * g + b as usize]
                    })
                });
                if near && out[2 * cells + cell] == 0.0 {
                    out[cell] = v[0];
                    out[cells + cell] = v[1];
                    out[2 * cells + cell] = 1.0;
                }
            }
        }
        for v in &mut out[3 * cells..] {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }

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

    /// The samples `calibrate` cuts: `n` valid frames spread over the session.
    pub fn calibration_keys(&self, cfg: &SogmConfig, n: usize) -> Vec<usize> {
        let valid = self.valid(cfg);
        let step = (valid.len() / n.max(1)).max(1);
        valid.into_iter().step_by(step).collect()
    }

    /// Neighbour limits: the configured quantile of neighbourhood sizes over up to `n` samples.
    pub fn calibrate(&self, cfg: &SogmConfig, n: usize) -> Limits {
        let per: Vec<(Vec<Vec<usize>>, Vec<Vec<usize>>)> = self
            .calibration_keys(cfg, n)
            .par_iter()
            .map(|&k| {
                let (pts, _, _) = self.cloud(k, cfg);
                pyramid::sizes(&pts, cfg.first_dl_m, cfg.conv_radius, cfg.levels)
            })
            .collect();
        let mut nb = vec![Vec::new(); cfg.levels];
        let mut pl = vec![Vec::new(); cfg.levels.saturating_sub(1)];
        for (a, b) in per {
            for (l, v) in a.into_iter().enumerate() {
                nb[l].extend(v);
            }
            for (l, v) in b.into_iter().enumerate() {
                pl[l].extend(v);
            }
        }
        Limits {
            neighbors: nb
                .into_iter()
                .map(|v| pyramid::quantile(v, cfg.neighbour_quantile))
                .collect(),
            pools: pl
                .into_iter()
                .map(|v| pyramid::quantile(v, cfg.neighbour_quantile))
                .collect(),
        }
    }
}

fn cell_order(
    pts: Vec<[f32; 3]>,
    f: Vec<[f32; 3]>,
    l: Vec<i8>,
    cell_m: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<i8>) {
    let inv = 1.0 / cell_m;
    let mut idx: Vec<(u64, u32)> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| (pack(cell(*p, inv)), i as u32))
        .collect();
    idx.sort_unstable();
    (
        idx.iter().map(|x| pts[x.1 as usize]).collect(),
        idx.iter().map(|x| f[x.1 as usize]).collect(),
        idx.iter().map(|x| l[x.1 as usize]).collect(),
    )
}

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

/// Up to `max_2d_pools` level-0 points (z ignored) within dl/√2 of each SOGM cell centre,
/// closest first (ties by index), padded with the shadow index.
///
/// Each point is scattered to the at most four cell centres within reach, then each cell sorts
/// its few entries: one pass over the points instead of a radius search per cell.
pub fn pools_2d(pts: &[[f32; 3]], cfg: &SogmConfig) -> Vec<u32> {
    let ticks = ticks(cfg);
    let g = ticks.len();
    let m = cfg.max_2d_pools;
    let mut out = vec![pts.len() as u32; g * g * m];
    let (Some(&t0), dl) = (ticks.first(), cfg.dl_2d_m) else {
        return out;
    };
    let r2 = dl * dl / 2.0;
    let mut entries: Vec<(u32, f32, u32)> = Vec::with_capacity(pts.len() * 2);
    for (k, p) in pts.iter().enumerate() {
        let (u, v) = ((p[0] - t0) / dl, (p[1] - t0) / dl);
        let ((i0, i1), (j0, j1)) = (reach(u, g), reach(v, g));
        for i in i0..=i1 {
            for j in j0..=j1 {
                let (dx, dy) = (p[0] - ticks[i as usize], p[1] - ticks[j as usize]);
                let d = dx * dx + dy * dy;
                if d <= r2 {
                    entries.push(((i as usize * g + j as usize) as u32, d, k as u32));
                }
            }
        }
    }
    entries.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut lo = 0;
    while lo < entries.len() {
        let c = entries[lo].0;
        let mut n = 0;
        while lo < entries.len() && entries[lo].0 == c {
            if n < m {
                out[c as usize * m + n] = entries[lo].2;
                n += 1;
            }
            lo += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::label::{DYNAMIC, MOVABLE, PERMANENT};
    use nalgebra::Isometry3;

    #[test]
    fn pools_2d_match_a_search_around_every_cell_centre() {
        use rand::{Rng, SeedableRng};
        let cfg = SogmConfig {
            max_2d_pools: 6,
            ..SogmConfig::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        // Dense enough that many cells overflow the limit; a few points sit outside the grid.
        let pts: Vec<[f32; 3]> = (0..30_000)
            .map(|_| {
                [
                    rng.random_range(-6.0..6.0),
                    rng.random_range(-6.0..6.0),
                    rng.random_range(0.0..2.0),
                ]
            })
            .collect();
        let got = pools_2d(&pts, &cfg);
        let t = ticks(&cfg);
        let (g, m, r2) = (t.len(), cfg.max_2d_pools, cfg.dl_2d_m * cfg.dl_2d_m / 2.0);
        for i in (0..g).step_by(7) {
            for j in (0..g).step_by(5) {
                let mut want: Vec<(f32, u32)> = pts
                    .iter()
                    .enumerate()
                    .map(|(k, p)| ((p[0] - t[i]).powi(2) + (p[1] - t[j]).powi(2), k as u32))
                    .filter(|x| x.0 <= r2)
                    .collect();
                want.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let want: Vec<u32> = want
                    .into_iter()
                    .map(|x| x.1)
                    .take(m)
                    .chain(std::iter::repeat(pts.len() as u32))
                    .take(m)
                    .collect();
                assert_eq!(
                    &got[(i * g + j) * m..(i * g + j + 1) * m],
                    &want[..],
                    "cell ({i}, {j})"
                );
            }
        }
    }

    #[test]
    fn grid_and_stamps_follow_the_reference_code() {
        let cfg = SogmConfig::default();
        let t = ticks(&cfg);
        assert_eq!(
            t.len(),
            95,
            "arange(-5.657, 5.657, 0.12) has 95 ticks; the paper's 94 does not match the code"
        );
        assert!((t[0] + 5.657).abs() < 1e-3 && (t[94] - 5.623).abs() < 1e-3);
        let s = stamps(&cfg);
        assert_eq!(s.len(), 33);
        assert!((s[0] + 0.2).abs() < 1e-6 && s[2].abs() < 1e-6 && (s[32] - 3.0).abs() < 1e-5);
    }

    fn source(frames: usize, dynamic_at: impl Fn(usize) -> [f32; 2]) -> SampleSource {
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

    #[test]
    fn cloud_is_cropped_to_the_input_sphere_and_features_are_one_hot_averages() {
        let cfg = SogmConfig::default();
        let mut src = source(5, |_| [0.0, 0.0]);
        src.frames[4].pts.push([20.0, 0.0, 0.0]);
        src.frames[4].labels.push(PERMANENT);
        let (pts, feats, _) = src.cloud(4, &cfg);
        assert!(
            pts.iter()
                .all(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 8.0)
        );
        // Every point is seen in frames 4, 3, 2: features average to one third each.
        for f in &feats {
            assert!(
                (f[0] - 1.0 / 3.0).abs() < 1e-6
                    && (f[1] - 1.0 / 3.0).abs() < 1e-6
                    && (f[2] - 1.0 / 3.0).abs() < 1e-6,
                "{f:?}"
            );
        }
    }
}
