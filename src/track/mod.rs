//! The online people tracker: people found and tracked from what a robot has at time t, and the
//! constant-velocity prediction a practitioner would build on them.
//!
//! The reference code has no prediction baseline (reference-implementation.md section 4); the
//! paper compares against a constant-velocity extrapolation without saying how its velocities
//! were found. Reading them off the annotation would let the baseline see the future: ray
//! tracing labels a point dynamic from the whole session. So the baseline here works from the
//! sweeps up to t only:
//! 1. **Candidates** (`Detector`): points of the sweep in a band above the floor (the floor
//!    height is read off the sweep itself), minus those over the permanent map of earlier
//!    sessions, minus cells occupied in most of the last sweeps (the background: furniture the
//!    map does not hold), thinned on the 2D cache's 3 cm grid.
//! 2. **Clusters**: candidates linked within `link_m`, person-sized ones kept.
//! 3. **Tracks**: each cluster centroid is associated with the nearest predicted track (greedy,
//!    gated) and filtered with a constant-velocity Kalman filter (white-noise acceleration);
//!    tracks start unmatched, are confirmed after a few hits and dropped after a few misses.
//! 4. **Prediction**: the points of every confirmed track that has moved are carried forward
//!    with its filtered velocity, also for a track missed in the last sweeps (a person behind
//!    an obstacle is still foreseen).
//!
//! The same tracker fed with the annotation's dynamic points instead of the candidates is the
//! `constant_velocity_annotated` reference, which sees the future through those labels.

use nalgebra::{Matrix2, Matrix2x4, Matrix4, Vector2, Vector4};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Tracker settings (`[tracker]` in a pipeline file). The defaults were chosen on the main job's
/// training sessions, never on its validation session (BENCHMARKS.md, "Honest baselines").
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Band above the floor where people are looked for (m). The lower bound is the SOGM
    /// cache's ground clearance, so candidates and ground truth see the same heights.
    pub min_height_m: f32,
    pub max_height_m: f32,
    /// Cell of the permanent-map and background masks (m).
    pub mask_cell_m: f32,
    /// Permanent-map cells grown by this many mask cells (localisation error, map thinning).
    pub map_dilation: i32,
    /// Background: a mask cell occupied in at least `background_share` of the last
    /// `background_sweeps` sweeps holds something static (only once that many were seen).
    pub background_sweeps: usize,
    pub background_share: f32,
    /// Candidates thinned to one barycentre per cell of this size (the 2D cache's 3 cm).
    pub point_cell_m: f32,
    /// Candidates closer than this belong to one cluster.
    pub link_m: f32,
    /// A person-sized cluster: at least this many thinned points, at most this extent (m).
    pub min_points: usize,
    pub max_extent_m: f32,
    /// A cluster farther than this from a track's predicted position starts a new track (m).
    pub gate_m: f64,
    /// Kalman filter: standard deviation of the white-noise acceleration (m/s²), of a centroid
    /// measurement (m) and of a new track's velocity (m/s).
    pub accel_sigma: f64,
    pub meas_sigma_m: f64,
    pub init_speed_sigma: f64,
    /// Predicted speeds are capped at this (m/s; people walk at about 1 m/s).
    pub max_speed: f64,
    /// Hits before a track is used, misses after which it is dropped.
    pub confirm_hits: u32,
    pub max_misses: u32,
    /// A track counts as a moving person once its filtered speed has exceeded this (m/s) or it
    /// has left its first position by `moving_distance_m`; static clusters are never predicted.
    pub moving_speed: f64,
    pub moving_distance_m: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            min_height_m: 0.2,
            max_height_m: 2.0,
            mask_cell_m: 0.1,
            map_dilation: 0,
            background_sweeps: 10,
            background_share: 0.6,
            point_cell_m: 0.03,
            link_m: 0.3,
            min_points: 4,
            max_extent_m: 1.4,
            gate_m: 0.7,
            accel_sigma: 5.0,
            meas_sigma_m: 0.08,
            init_speed_sigma: 1.0,
            max_speed: 2.5,
            confirm_hits: 3,
            max_misses: 5,
            moving_speed: 0.3,
            moving_distance_m: 0.4,
        }
    }
}

/// Integer 2D cell of `p` at `inv` cells per metre.
#[inline]
fn cell2(p: [f32; 2], inv: f32) -> (i32, i32) {
    (
        crate::geom::voxel::ffloor(p[0] * inv),
        crate::geom::voxel::ffloor(p[1] * inv),
    )
}

/// The mask cells over a permanent map (grown by `map_dilation`), built once and shared by
/// every detector that runs against that map.
#[derive(Debug, Default)]
pub struct PermanentMask {
    cells: std::collections::HashSet<(i32, i32)>,
}

impl PermanentMask {
    /// `permanent`: map-frame points of the permanent map of earlier sessions (empty when none);
    /// only those in the height band over `floor_z` mask anything (None: the map's floor is its
    /// fullest 2 cm height bin, the floor being its largest level surface).
    pub fn new(cfg: &TrackerConfig, permanent: &[[f32; 3]], floor_z: Option<f32>) -> PermanentMask {
        let inv = 1.0 / cfg.mask_cell_m;
        let floor_z = floor_z.or_else(|| {
            let mut hist: HashMap<i32, u32> = HashMap::new();
            for p in permanent {
                *hist
                    .entry(crate::geom::voxel::ffloor(p[2] / 0.02))
                    .or_default() += 1;
            }
            hist.into_iter()
                .max_by_key(|(b, n)| (*n, std::cmp::Reverse(*b)))
                .map(|(b, _)| (b as f32 + 0.5) * 0.02)
        });
        let mut cells = std::collections::HashSet::new();
        let d = cfg.map_dilation.max(0);
        for p in permanent {
            if let Some(fz) = floor_z {
                let h = p[2] - fz;
                if h < cfg.min_height_m || h > cfg.max_height_m {
                    continue;
                }
            }
            let (i, j) = cell2([p[0], p[1]], inv);
            for di in -d..=d {
                for dj in -d..=d {
                    cells.insert((i + di, j + dj));
                }
            }
        }
        PermanentMask { cells }
    }
}

/// Turns sweeps into candidate person points, from the sweeps so far and the permanent map.
pub struct Detector {
    cfg: TrackerConfig,
    inv: f32,
    permanent: std::sync::Arc<PermanentMask>,
    /// Occupied mask cells of the last `background_sweeps` sweeps, and per cell in how many.
    recent: std::collections::VecDeque<Vec<(i32, i32)>>,
    occupied: HashMap<(i32, i32), u32>,
    /// Running estimate of the floor height below the sensor (m, negative).
    floor_below_sensor: Option<f32>,
}

impl Detector {
    /// A detector over the permanent map `permanent` (see `PermanentMask::new`).
    pub fn new(cfg: &TrackerConfig, permanent: &[[f32; 3]], floor_z: Option<f32>) -> Detector {
        Detector::with_mask(
            cfg,
            std::sync::Arc::new(PermanentMask::new(cfg, permanent, floor_z)),
        )
    }

    /// A detector over a mask built before.
    pub fn with_mask(cfg: &TrackerConfig, permanent: std::sync::Arc<PermanentMask>) -> Detector {
        Detector {
            cfg: cfg.clone(),
            inv: 1.0 / cfg.mask_cell_m,
            permanent,
            recent: Default::default(),
            occupied: HashMap::new(),
            floor_below_sensor: None,
        }
    }

    /// The floor height below the sensor, smoothed over sweeps (`floor_below`).
    fn floor(&mut self, pts: &[[f32; 3]], sensor: [f32; 3]) -> f32 {
        let f = match (
            self.floor_below_sensor,
            crate::geom::plane::floor_below(pts, sensor),
        ) {
            (Some(prev), Some(now)) => 0.8 * prev + 0.2 * now,
            (None, Some(now)) => now,
            (Some(prev), None) => prev,
            (None, None) => -0.6,
        };
        self.floor_below_sensor = Some(f);
        f
    }

    /// The candidate points of one sweep (map frame, `sensor` its origin), thinned to
    /// `point_cell_m`; updates the background with this sweep.
    pub fn candidates(&mut self, pts: &[[f32; 3]], sensor: [f32; 3]) -> Vec<[f32; 2]> {
        let floor = sensor[2] + self.floor(pts, sensor);
        let (lo, hi) = (floor + self.cfg.min_height_m, floor + self.cfg.max_height_m);
        let full = self.recent.len() >= self.cfg.background_sweeps.max(1);
        let need = (self.cfg.background_share * self.recent.len() as f32).ceil() as u32;
        let inv_pt = 1.0 / self.cfg.point_cell_m;
        let mut thin: HashMap<(i32, i32), ([f64; 2], u32)> = HashMap::new();
        let mut seen_cells: std::collections::HashSet<(i32, i32)> = Default::default();
        for p in pts {
            if p[2] <= lo || p[2] >= hi {
                continue;
            }
            let xy = [p[0], p[1]];
            let c = cell2(xy, self.inv);
            seen_cells.insert(c);
            if self.permanent.cells.contains(&c) {
                continue;
            }
            if full && self.occupied.get(&c).copied().unwrap_or(0) >= need.max(1) {
                continue;
            }
            let e = thin.entry(cell2(xy, inv_pt)).or_insert(([0.0; 2], 0));
            e.0[0] += p[0] as f64;
            e.0[1] += p[1] as f64;
            e.1 += 1;
        }
        // The background learns from every occupied cell of the band, candidates or not.
        let mut cells: Vec<(i32, i32)> = seen_cells.into_iter().collect();
        cells.sort_unstable();
        for c in &cells {
            *self.occupied.entry(*c).or_default() += 1;
        }
        self.recent.push_back(cells);
        if self.recent.len() > self.cfg.background_sweeps.max(1) {
            if let Some(old) = self.recent.pop_front() {
                for c in old {
                    if let Some(n) = self.occupied.get_mut(&c) {
                        *n -= 1;
                        if *n == 0 {
                            self.occupied.remove(&c);
                        }
                    }
                }
            }
        }
        let mut out: Vec<((i32, i32), [f32; 2])> = thin
            .into_iter()
            .map(|(k, (s, n))| (k, [(s[0] / n as f64) as f32, (s[1] / n as f64) as f32]))
            .collect();
        // Cell order, so the result does not depend on the hash map's iteration order.
        out.sort_unstable_by_key(|x| x.0);
        out.into_iter().map(|x| x.1).collect()
    }
}

/// A cluster of candidate points.
#[derive(Debug, Clone)]
pub struct Cluster {
    pub centroid: [f64; 2],
    pub points: Vec<[f32; 2]>,
}

/// Candidates linked within `cfg.link_m` (union-find over a grid of that cell), person-sized
/// clusters kept, in order of their first point.
pub fn clusters(points: &[[f32; 2]], cfg: &TrackerConfig) -> Vec<Cluster> {
    let n = points.len();
    let inv = 1.0 / cfg.link_m;
    let mut grid: HashMap<(i32, i32), Vec<u32>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        grid.entry(cell2(*p, inv)).or_default().push(i as u32);
    }
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn root(parent: &mut [u32], mut i: u32) -> u32 {
        while parent[i as usize] != i {
            parent[i as usize] = parent[parent[i as usize] as usize];
            i = parent[i as usize];
        }
        i
    }
    let l2 = cfg.link_m * cfg.link_m;
    for (i, p) in points.iter().enumerate() {
        let (ci, cj) = cell2(*p, inv);
        for di in -1..=1 {
            for dj in -1..=1 {
                let Some(others) = grid.get(&(ci + di, cj + dj)) else {
                    continue;
                };
                for &j in others {
                    if j as usize <= i {
                        continue;
                    }
                    let q = points[j as usize];
                    if (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= l2 {
                        let (a, b) = (root(&mut parent, i as u32), root(&mut parent, j));
                        if a != b {
                            parent[a.max(b) as usize] = a.min(b);
                        }
                    }
                }
            }
        }
    }
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); n];
    for i in 0..n as u32 {
        let r = root(&mut parent, i);
        members[r as usize].push(i);
    }
    let mut out = Vec::new();
    for m in members
        .into_iter()
        .filter(|m| m.len() >= cfg.min_points.max(1))
    {
        let pts: Vec<[f32; 2]> = m.iter().map(|&i| points[i as usize]).collect();
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        let mut s = [0.0f64; 2];
        for p in &pts {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
                s[a] += p[a] as f64;
            }
        }
        if (hi[0] - lo[0]).max(hi[1] - lo[1]) > cfg.max_extent_m {
            continue;
        }
        let k = pts.len() as f64;
        out.push(Cluster {
            centroid: [s[0] / k, s[1] / k],
            points: pts,
        });
    }
    out
}

/// One tracked object: a constant-velocity Kalman filter over its centroid.
#[derive(Debug, Clone)]
pub struct Track {
    pub id: u32,
    /// State (x, y, vx, vy) at `time`, and its covariance.
    pub x: Vector4<f64>,
    p: Matrix4<f64>,
    time: f64,
    pub hits: u32,
    pub misses: u32,
    first: [f64; 2],
    pub moving: bool,
    /// The latest detection's points relative to the filtered centroid.
    shape: Vec<[f32; 2]>,
}

impl Track {
    pub fn velocity(&self, cap: f64) -> [f64; 2] {
        let v = [self.x[2], self.x[3]];
        let s = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if s > cap && s > 0.0 {
            [v[0] * cap / s, v[1] * cap / s]
        } else {
            v
        }
    }
}

/// Tracks clusters over sweeps (section 3 of the module doc).
pub struct Tracker {
    cfg: TrackerConfig,
    /// Predict only tracks that have moved (the online baseline); false when every input point
    /// is already known to be dynamic (the annotated reference).
    require_motion: bool,
    tracks: Vec<Track>,
    next_id: u32,
}

impl Tracker {
    pub fn new(cfg: &TrackerConfig, require_motion: bool) -> Tracker {
        Tracker {
            cfg: cfg.clone(),
            require_motion,
            tracks: Vec::new(),
            next_id: 0,
        }
    }

    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// Moves every track's state to `time` (prediction step).
    fn predict_to(&mut self, time: f64) {
        let q = self.cfg.accel_sigma.powi(2);
        for t in &mut self.tracks {
            let dt = (time - t.time).max(0.0);
            if dt == 0.0 {
                continue;
            }
            let mut f = Matrix4::identity();
            f[(0, 2)] = dt;
            f[(1, 3)] = dt;
            let (d2, d3, d4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
            let mut qm = Matrix4::zeros();
            for a in 0..2 {
                qm[(a, a)] = d4 / 4.0 * q;
                qm[(a, a + 2)] = d3 / 2.0 * q;
                qm[(a + 2, a)] = d3 / 2.0 * q;
                qm[(a + 2, a + 2)] = d2 * q;
            }
            t.x = f * t.x;
            t.p = f * t.p * f.transpose() + qm;
            t.time = time;
        }
    }

    /// One raw sweep at `time` (s), map-frame points seen from `sensor`: the online baseline's
    /// whole chain, the detector's candidates clustered into people, then `step`.
    pub fn sweep(&mut self, det: &mut Detector, time: f64, pts: &[[f32; 3]], sensor: [f32; 3]) {
        let c = det.candidates(pts, sensor);
        let people = clusters(&c, &self.cfg);
        self.step(time, &people);
    }

    /// One sweep at `time` (s) with its clusters.
    pub fn step(&mut self, time: f64, clusters: &[Cluster]) {
        self.predict_to(time);
        // Greedy association by increasing distance within the gate.
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (ti, t) in self.tracks.iter().enumerate() {
            for (ci, c) in clusters.iter().enumerate() {
                let d =
                    ((t.x[0] - c.centroid[0]).powi(2) + (t.x[1] - c.centroid[1]).powi(2)).sqrt();
                if d <= self.cfg.gate_m {
                    pairs.push((d, ti, ci));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut track_of: Vec<Option<usize>> = vec![None; clusters.len()];
        let mut taken = vec![false; self.tracks.len()];
        for (_, ti, ci) in pairs {
            if !taken[ti] && track_of[ci].is_none() {
                taken[ti] = true;
                track_of[ci] = Some(ti);
            }
        }
        let r = self.cfg.meas_sigma_m.powi(2);
        let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
        for (ci, c) in clusters.iter().enumerate() {
            let z = Vector2::new(c.centroid[0], c.centroid[1]);
            match track_of[ci] {
                Some(ti) => {
                    let t = &mut self.tracks[ti];
                    let s = h * t.p * h.transpose() + Matrix2::identity() * r;
                    let Some(si) = s.try_inverse() else { continue };
                    let k = t.p * h.transpose() * si;
                    t.x += k * (z - h * t.x);
                    t.p = (Matrix4::identity() - k * h) * t.p;
                    t.hits += 1;
                    t.misses = 0;
                    let speed = (t.x[2].powi(2) + t.x[3].powi(2)).sqrt();
                    let gone =
                        ((t.x[0] - t.first[0]).powi(2) + (t.x[1] - t.first[1]).powi(2)).sqrt();
                    if t.hits >= self.cfg.confirm_hits
                        && (speed > self.cfg.moving_speed || gone > self.cfg.moving_distance_m)
                    {
                        t.moving = true;
                    }
                    t.shape = shape(c, [t.x[0], t.x[1]]);
                }
                None => {
                    let v = self.cfg.init_speed_sigma.powi(2);
                    self.tracks.push(Track {
                        id: self.next_id,
                        x: Vector4::new(c.centroid[0], c.centroid[1], 0.0, 0.0),
                        p: Matrix4::from_diagonal(&Vector4::new(r, r, v, v)),
                        time,
                        hits: 1,
                        misses: 0,
                        first: c.centroid,
                        moving: false,
                        shape: shape(c, c.centroid),
                    });
                    self.next_id += 1;
                }
            }
        }
        for (ti, t) in self.tracks.iter_mut().enumerate() {
            if ti < taken.len() && !taken[ti] {
                t.misses += 1;
            }
        }
        let max = self.cfg.max_misses;
        self.tracks.retain(|t| t.misses <= max);
    }

    /// The tracks matched in the last sweep: id, filtered centroid and the detection's points.
    pub fn seen(&self) -> Vec<(u32, [f64; 2], Vec<[f32; 2]>)> {
        self.tracks
            .iter()
            .filter(|t| t.misses == 0)
            .map(|t| {
                let c = [t.x[0], t.x[1]];
                let pts = t
                    .shape
                    .iter()
                    .map(|d| [(c[0] + d[0] as f64) as f32, (c[1] + d[1] as f64) as f32])
                    .collect();
                (t.id, c, pts)
            })
            .collect()
    }

    /// The people the tracker foresees now: each predicted track's (capped) velocity and its
    /// latest shape at its filtered position (a track missed in the last sweeps included).
    pub fn people(&self) -> Vec<Person> {
        self.tracks
            .iter()
            .filter(|t| self.predicted(t))
            .map(|t| {
                let v = t.velocity(self.cfg.max_speed);
                Person {
                    velocity: [v[0] as f32, v[1] as f32],
                    points: t
                        .shape
                        .iter()
                        .map(|d| [(t.x[0] + d[0] as f64) as f32, (t.x[1] + d[1] as f64) as f32])
                        .collect(),
                }
            })
            .collect()
    }

    /// The tracks the baseline foresees now: id, filtered position and (capped) velocity.
    pub fn foreseen_tracks(&self) -> Vec<(u32, [f64; 2], [f64; 2])> {
        self.tracks
            .iter()
            .filter(|t| self.predicted(t))
            .map(|t| (t.id, [t.x[0], t.x[1]], t.velocity(self.cfg.max_speed)))
            .collect()
    }

    fn predicted(&self, t: &Track) -> bool {
        t.hits >= self.cfg.confirm_hits && (t.moving || !self.require_motion)
    }

    /// The points the tracks foresee `ahead` seconds after the last sweep: each predicted
    /// track's latest shape at its filtered position moved with its (capped) velocity. With
    /// `ahead = 0` and `seen_now`, only the tracks matched in the last sweep (the present).
    pub fn points_at(&self, ahead: f64, seen_now: bool) -> Vec<[f32; 2]> {
        let mut out = Vec::new();
        for t in self.tracks.iter().filter(|t| self.predicted(t)) {
            if seen_now && t.misses > 0 {
                continue;
            }
            let v = t.velocity(self.cfg.max_speed);
            let c = [t.x[0] + v[0] * ahead, t.x[1] + v[1] * ahead];
            out.extend(
                t.shape
                    .iter()
                    .map(|d| [(c[0] + d[0] as f64) as f32, (c[1] + d[1] as f64) as f32]),
            );
        }
        out
    }
}

/// A person the online tracker follows: its velocity (m/s, map frame) and points now.
#[derive(Debug, Clone, PartialEq)]
pub struct Person {
    pub velocity: [f32; 2],
    pub points: Vec<[f32; 2]>,
}

/// The online tracker run afresh over a short window of sweeps (time s, sensor, map-frame
/// points), oldest first: the people it follows after the last one. What a network that reads
/// the tracker sees at a frame depends on that window only, so a sample is the same whoever
/// builds it and in whatever order.
pub fn people_after<'a>(
    cfg: &TrackerConfig,
    permanent: std::sync::Arc<PermanentMask>,
    sweeps: impl Iterator<Item = (f64, [f32; 3], &'a [[f32; 3]])>,
) -> Vec<Person> {
    let mut det = Detector::with_mask(cfg, permanent);
    let mut tr = Tracker::new(cfg, true);
    for (t, sensor, pts) in sweeps {
        tr.sweep(&mut det, t, pts, sensor);
    }
    tr.people()
}

fn shape(c: &Cluster, centre: [f64; 2]) -> Vec<[f32; 2]> {
    c.points
        .iter()
        .map(|p| {
            [
                (p[0] as f64 - centre[0]) as f32,
                (p[1] as f64 - centre[1]) as f32,
            ]
        })
        .collect()
}

/// A predictor's points for one evaluated frame: the present (`steps[0]`, t = 0) and each
/// future step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Foreseen {
    pub present: Vec<[f32; 2]>,
    pub future: Vec<Vec<[f32; 2]>>,
}

/// What the two online predictors say after the last sweep: `static` repeats the present,
/// `constant_velocity` moves it.
pub fn foresee(tracker: &Tracker, steps: usize, dt: f64) -> Foreseen {
    Foreseen {
        present: tracker.points_at(0.0, true),
        future: (1..=steps)
            .map(|s| tracker.points_at(s as f64 * dt, false))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A square of thinned points around `c`, as a person's lidar footprint.
    fn blob(c: [f64; 2]) -> Vec<[f32; 2]> {
        let mut v = Vec::new();
        for i in -3..=3 {
            for j in -3..=3 {
                v.push([
                    (c[0] + i as f64 * 0.03) as f32,
                    (c[1] + j as f64 * 0.03) as f32,
                ]);
            }
        }
        v
    }

    #[test]
    fn a_walker_is_tracked_and_foreseen_with_its_velocity() {
        let cfg = TrackerConfig::default();
        let mut tr = Tracker::new(&cfg, true);
        let v = [0.8, -0.5];
        for k in 0..30 {
            let t = k as f64 * 0.1;
            let mut pts = blob([1.0 + v[0] * t, 2.0 + v[1] * t]);
            // A static box nearby: tracked, never predicted.
            pts.extend(blob([-2.0, 0.0]));
            tr.step(t, &clusters(&pts, &cfg));
        }
        let moving: Vec<&Track> = tr.tracks().iter().filter(|t| t.moving).collect();
        assert_eq!(moving.len(), 1, "only the walker moves");
        let est = moving[0].velocity(10.0);
        assert!(
            (est[0] - v[0]).abs() < 0.05 && (est[1] - v[1]).abs() < 0.05,
            "{est:?}"
        );
        // One second ahead of the last sweep (t = 2.9 s), the walker's centre is at t = 3.9 s.
        let f = foresee(&tr, 10, 0.1);
        let c = |pts: &[[f32; 2]]| {
            let n = pts.len() as f64;
            [
                pts.iter().map(|p| p[0] as f64).sum::<f64>() / n,
                pts.iter().map(|p| p[1] as f64).sum::<f64>() / n,
            ]
        };
        let at = c(&f.future[9]);
        assert!((at[0] - (1.0 + v[0] * 3.9)).abs() < 0.1, "{at:?}");
        assert!((at[1] - (2.0 + v[1] * 3.9)).abs() < 0.1, "{at:?}");
        assert_eq!(
            f.present.len(),
            blob([0.0, 0.0]).len(),
            "the box is not in the present"
        );
        assert!(f.future.iter().all(|s| s.len() == f.present.len()));
    }

    #[test]
    fn a_track_missed_for_a_few_sweeps_is_still_foreseen_then_dropped() {
        let cfg = TrackerConfig::default();
        let mut tr = Tracker::new(&cfg, true);
        for k in 0..10 {
            let t = k as f64 * 0.1;
            tr.step(t, &clusters(&blob([t, 0.0]), &cfg));
        }
        // Hidden: no cluster for three sweeps; it coasts.
        for k in 10..13 {
            tr.step(k as f64 * 0.1, &[]);
        }
        let ahead = tr.points_at(0.5, false);
        assert!(!ahead.is_empty());
        let x = ahead.iter().map(|p| p[0] as f64).sum::<f64>() / ahead.len() as f64;
        assert!((x - 1.7).abs() < 0.15, "coasting at 1 m/s: {x}");
        assert!(
            tr.points_at(0.0, true).is_empty(),
            "not in the present sweep"
        );
        for k in 13..20 {
            tr.step(k as f64 * 0.1, &[]);
        }
        assert!(tr.tracks().is_empty(), "dropped after max_misses");
    }

    #[test]
    fn clusters_split_people_and_drop_walls() {
        let cfg = TrackerConfig::default();
        let mut pts = blob([0.0, 0.0]);
        pts.extend(blob([1.0, 0.0]));
        // A 3 m wall segment: one cluster, too long for a person.
        pts.extend((0..100).map(|i| [-2.0f32, i as f32 * 0.03]));
        // Two stray points: too few.
        pts.extend([[5.0f32, 5.0], [5.02, 5.0]]);
        let c = clusters(&pts, &cfg);
        assert_eq!(c.len(), 2);
        assert!((c[0].centroid[0] - 0.0).abs() < 1e-6 && (c[1].centroid[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_detector_masks_the_permanent_map_and_the_background() {
        let cfg = TrackerConfig {
            background_sweeps: 5,
            ..TrackerConfig::default()
        };
        // Sensor at z = 0.6 over a floor at z = 0; a wall in the permanent map at x = 3.
        let floor: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                [
                    1.0 + (i % 50) as f32 * 0.1,
                    -2.0 + (i / 50) as f32 * 0.1,
                    0.0,
                ]
            })
            .collect();
        let wall: Vec<[f32; 3]> = (0..40).map(|i| [3.0, i as f32 * 0.05, 1.0]).collect();
        let mut det = Detector::new(&cfg, &wall, Some(0.0));
        let chair: Vec<[f32; 3]> = (0..10)
            .map(|i| [2.0, -1.0 + i as f32 * 0.02, 0.5])
            .collect();
        let mut sweep = |person_x: f32| {
            let mut pts = floor.clone();
            pts.extend(wall.iter().copied());
            pts.extend(chair.iter().copied());
            pts.extend((0..10).map(|i| [person_x, 1.0 + i as f32 * 0.02, 1.0]));
            det.candidates(&pts, [0.0, 0.0, 0.6])
        };
        let first = sweep(1.5);
        assert!(
            first.iter().all(|p| p[0] < 2.9),
            "the wall is masked: {first:?}"
        );
        assert!(
            first.iter().any(|p| (p[0] - 2.0).abs() < 0.05),
            "the chair is a candidate"
        );
        for k in 0..6 {
            sweep(1.5 + 0.1 * k as f32);
        }
        let later = sweep(2.3);
        assert!(
            later
                .iter()
                .all(|p| (p[0] - 2.0).abs() > 0.05 || p[1] > 0.5),
            "the chair is background by now: {later:?}"
        );
        assert!(
            later.iter().any(|p| (p[0] - 2.3).abs() < 0.05),
            "the walker is not"
        );
    }
}
