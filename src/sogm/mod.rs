//! `sogm cache`: the 2D frame cache and the training samples built from it.
//!
//! Follows reference-implementation.md section 2.1 for the cache (each annotated frame in the map
//! frame, ground within 0.2 m of the session's ground plane and uncertain points dropped, z set to
//! 0, 3 cm grid subsampling with a majority label) and sections 2.2 and 3.1 for the samples (see
//! `sample`). The cache is one warehouse table, `frames_2d`; a frame is rebuilt only when the
//! digest of its labels changed, so relabelling a few frames of a session costs those frames.

pub(crate) mod pyramid;
pub mod sample;

use crate::geom::label::{DYNAMIC, GROUND, MOVABLE, PERMANENT};
use crate::warehouse::{Table, Warehouse, WarehouseError, column};
use arrow::array::{ArrayRef, Float32Array, Int8Array, Int32Array, Int64Array, RecordBatch};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum SogmError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Slam(#[from] crate::slam::SlamError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Frames(#[from] crate::session::SessionError),
    #[error("session {session}: {msg}")]
    Session { session: String, msg: String },
    #[error("{0}")]
    Usage(String),
}

/// Cache and sample settings (`[sogm]` in a pipeline file); reference values by default.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SogmConfig {
    /// 2D cache subsampling cell (reference dl_2D 0.03 m in collision_annotation).
    pub cache_dl_m: f32,
    /// Points closer than this to the ground plane are dropped (reference 0.2 m).
    pub ground_clearance_m: f32,
    /// RANSAC inlier distance of the ground plane fit (reference threshold_in 0.1).
    pub ground_ransac_m: f32,
    /// Input sphere radius around the current lidar position (in_radius 8 m).
    pub in_radius_m: f32,
    /// Frames merged into the input cloud (f, f-1, f-2).
    pub n_frames: usize,
    /// First subsampling cell of the 3D input (first_subsampling_dl 0.06 m).
    pub first_dl_m: f32,
    /// SOGM cell (dl_2D 0.12 m) and horizon (T_2D 3 s in n_2D_layers 30 steps).
    pub dl_2d_m: f32,
    pub horizon_s: f32,
    pub n_2d_layers: usize,
    /// Half width of a stamp's window of GT points, and how many times it may grow by itself
    /// when no point qualifies (reference 0.025 s, up to 5 extensions).
    pub stamp_half_window_s: f32,
    pub window_extensions: usize,
    /// Dynamic counts are clipped at this and scaled to [0, 1] (the reference's hard-coded 10).
    pub dynamic_clip: f32,
    /// Augmentation: rotation about z, isotropic scale range, Gaussian noise (3D points only).
    pub augment_rotation: bool,
    pub augment_scale: [f32; 2],
    pub augment_noise_m: f32,
    /// KPConv pyramid: levels, conv radius in cells, neighbour-limit quantile.
    pub levels: usize,
    pub conv_radius: f32,
    pub neighbour_quantile: f32,
    /// Level-0 points kept per 2D cell for the 3D-to-2D projection (max_2D_pools).
    pub max_2d_pools: usize,
    /// History grids (not in the reference): this many past sweeps, `history_stride` frames
    /// apart and the current one first, rasterised without labels (every point 0.2 to 2 m over
    /// the floor the sweep itself shows), as extra input channels of the 2D front-end. Three 3D
    /// frames span 0.2 s, too short to read a walker's velocity better than a tracker that
    /// integrates a second; the grids give the network that second. 0: none (the paper). Set
    /// from the model's settings (`model.history_frames`) by training and evaluation.
    pub history_frames: usize,
    pub history_stride: usize,
    /// Sweeps over which the online tracker (`track`, the constant-velocity baseline's) runs
    /// afresh for a sample whose network reads it (`model.tracker_input`): the current one and
    /// the ones before, 1.5 s by default. 0: no tracker input. Set from the model's settings.
    pub tracker_frames: usize,
    pub seed: u64,
}

impl Default for SogmConfig {
    fn default() -> Self {
        SogmConfig {
            cache_dl_m: 0.03,
            ground_clearance_m: 0.2,
            ground_ransac_m: 0.1,
            in_radius_m: 8.0,
            n_frames: 3,
            first_dl_m: 0.06,
            dl_2d_m: 0.12,
            horizon_s: 3.0,
            n_2d_layers: 30,
            stamp_half_window_s: 0.025,
            window_extensions: 5,
            dynamic_clip: 10.0,
            augment_rotation: true,
            augment_scale: [0.99, 1.01],
            augment_noise_m: 0.001,
            levels: 5,
            conv_radius: 2.5,
            neighbour_quantile: 0.9,
            max_2d_pools: 20,
            history_frames: 0,
            history_stride: 2,
            tracker_frames: 0,
            seed: 0,
        }
    }
}

/// Sweeps the tracker input of a sample covers (`SogmConfig::tracker_frames`): 1.5 s, enough
/// for the background mask (10 sweeps) and the Kalman filter to settle.
pub const TRACKER_FRAMES: usize = 15;

/// The permanent map a robot driving `session` would have had (`annotate::
/// permanent_map_before`), as the online tracker's detector masks it.
pub fn tracker_mask(
    wh: &Warehouse,
    session: &str,
) -> Result<Arc<crate::track::PermanentMask>, SogmError> {
    let pts = crate::annotate::permanent_map_before(wh, session)?;
    Ok(Arc::new(crate::track::PermanentMask::new(
        &crate::track::TrackerConfig::default(),
        &pts,
        None,
    )))
}

pub use crate::session::LabelledFrame;

/// A frame of the 2D cache.
#[derive(Debug, Clone, Default)]
pub struct Frame2d {
    pub frame: i32,
    pub stamp_ns: i64,
    pub xy: Vec<[f32; 2]>,
    pub label: Vec<i8>,
    pub digest: i64,
}

/// The session's ground plane: RANSAC over its day map's ground points.
fn ground_plane(
    wh: &Warehouse,
    session: &str,
    cfg: &SogmConfig,
) -> Result<Option<[f32; 4]>, SogmError> {
    let t = Table::MapPoints;
    let mut pts = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let (x, y, z, l) = (
            column::<Float32Array>(t, &b, "x")?,
            column::<Float32Array>(t, &b, "y")?,
            column::<Float32Array>(t, &b, "z")?,
            column::<Int8Array>(t, &b, "label")?,
        );
        for i in 0..b.num_rows() {
            if l.value(i) == GROUND {
                pts.push([x.value(i), y.value(i), z.value(i)]);
            }
        }
    }
    let cand: Vec<u32> = (0..pts.len() as u32).collect();
    Ok(crate::geom::plane::ransac_plane(
        &pts,
        &cand,
        100,
        cfg.ground_ransac_m,
        cfg.seed,
    ))
}

/// One frame of the 2D cache (reference collision_annotation steps 1 to 4).
pub(crate) fn flatten(f: &LabelledFrame, plane: Option<[f32; 4]>, cfg: &SogmConfig) -> Frame2d {
    let inv = 1.0 / cfg.cache_dl_m;
    let mut cells: crate::geom::voxel::KeyMap<usize> = Default::default();
    // (sum x, sum y, n, votes for permanent / movable / dynamic)
    let mut acc: Vec<([f64; 2], u32, [u32; 3])> = Vec::new();
    for (p, &l) in f.pts.iter().zip(&f.labels) {
        if !(l == PERMANENT || l == MOVABLE || l == DYNAMIC) {
            continue;
        }
        if let Some(pl) = plane {
            if crate::geom::plane::plane_dist(&pl, *p).abs() <= cfg.ground_clearance_m {
                continue;
            }
        }
        let key = crate::geom::voxel::pack([
            crate::geom::voxel::ffloor(p[0] * inv),
            crate::geom::voxel::ffloor(p[1] * inv),
            0,
        ]);
        let i = *cells.entry(key).or_insert_with(|| {
            acc.push(([0.0; 2], 0, [0; 3]));
            acc.len() - 1
        });
        let a = &mut acc[i];
        a.0[0] += p[0] as f64;
        a.0[1] += p[1] as f64;
        a.1 += 1;
        a.2[(l - PERMANENT) as usize] += 1;
    }
    let mut out = Frame2d {
        frame: f.frame,
        stamp_ns: f.stamp_ns,
        digest: labels_digest(&f.labels),
        ..Default::default()
    };
    for (s, n, v) in acc {
        out.xy
            .push([(s[0] / n as f64) as f32, (s[1] / n as f64) as f32]);
        // Majority vote; ties go to the more dynamic class (the one the network must not miss).
        let k = (0..3).rev().max_by_key(|&k| v[k]).unwrap_or(0);
        out.label.push(PERMANENT + k as i8);
    }
    out
}

pub(crate) fn labels_digest(l: &[i8]) -> i64 {
    let bytes: Vec<u8> = l.iter().map(|x| *x as u8).collect();
    let h = blake3::hash(&bytes);
    i64::from_le_bytes(h.as_bytes()[..8].try_into().unwrap_or([0; 8]))
}

/// Digest of each frame's labels, from the labels table (frames without points have no rows
/// there and no entry here).
fn frame_digests(wh: &Warehouse, session: &str) -> Result<BTreeMap<i32, i64>, SogmError> {
    let t = Table::Labels;
    let (mut frames, mut labels): (Vec<i32>, Vec<i8>) = (Vec::new(), Vec::new());
    for b in wh.read_session_columns(t, session, None, &["frame", "label"])? {
        frames.extend_from_slice(column::<Int32Array>(t, &b, "frame")?.values());
        labels.extend_from_slice(column::<Int8Array>(t, &b, "label")?.values());
    }
    Ok(crate::warehouse::runs(&frames)
        .map(|(f, rows)| (f, labels_digest(&labels[rows])))
        .collect())
}

/// Reads a session's 2D cache.
pub fn read_frames_2d(wh: &Warehouse, session: &str) -> Result<Vec<Frame2d>, SogmError> {
    let t = Table::Frames2d;
    let mut out: Vec<Frame2d> = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let (f, st, x, y, l, d) = (
            column::<Int32Array>(t, &b, "frame")?,
            column::<Int64Array>(t, &b, "stamp_ns")?,
            column::<Float32Array>(t, &b, "x")?,
            column::<Float32Array>(t, &b, "y")?,
            column::<Int8Array>(t, &b, "label")?,
            column::<Int64Array>(t, &b, "labels_digest")?,
        );
        for i in 0..b.num_rows() {
            if out.last().is_none_or(|fr| fr.frame != f.value(i)) {
                out.push(Frame2d {
                    frame: f.value(i),
                    stamp_ns: st.value(i),
                    digest: d.value(i),
                    ..Default::default()
                });
            }
            if let Some(fr) = out.last_mut() {
                // A frame with no point is stored as one row at NaN so its digest survives.
                if x.value(i).is_finite() {
                    fr.xy.push([x.value(i), y.value(i)]);
                    fr.label.push(l.value(i));
                }
            }
        }
    }
    Ok(out)
}

/// The session's lidar frame indices, in order.
fn frame_list(wh: &Warehouse, session: &str) -> Result<Vec<i32>, SogmError> {
    let t = Table::LidarFrames;
    let mut out = Vec::new();
    for b in wh.read_session(t, session, None)? {
        out.extend(
            column::<Int32Array>(t, &b, "frame")?
                .values()
                .iter()
                .copied(),
        );
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// What `sogm cache` did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CacheReport {
    pub sessions: usize,
    pub sessions_rewritten: usize,
    pub frames: usize,
    pub frames_rebuilt: usize,
    pub points_2d: u64,
    pub cache_bytes: u64,
    pub raw_points_bytes: u64,
    pub bytes_per_frame_2d: f64,
    pub bytes_per_frame_raw: f64,
    pub seconds: f64,
}

impl CacheReport {
    /// The build's summary as one log line.
    pub fn log_line(&self) -> String {
        format!(
            "cache: {} sessions ({} rewritten), {} frames ({} rebuilt), {} 2D points, {:.0} bytes/frame against {:.0} for the raw points, {:.1} s",
            self.sessions,
            self.sessions_rewritten,
            self.frames,
            self.frames_rebuilt,
            self.points_2d,
            self.bytes_per_frame_2d,
            self.bytes_per_frame_raw,
            self.seconds
        )
    }
}

/// Builds or updates the 2D cache of every annotated session.
pub fn build_cache(
    wh: &Warehouse,
    cfg: &SogmConfig,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<CacheReport, SogmError> {
    let started = std::time::Instant::now();
    let sessions = crate::annotate::annotated_sessions(wh)?;
    let run = crate::annotate::last_run_number(wh)?;
    let mut rep = CacheReport {
        sessions: sessions.len(),
        ..Default::default()
    };
    // Two sessions at a time on two cores: reading and writing Parquet is single-threaded.
    let done = std::sync::atomic::AtomicU64::new(0);
    let per: Vec<SessionCache> = sessions
        .par_iter()
        .with_max_len(1)
        .map(|s| {
            let c = cache_session(wh, s, cfg, run);
            let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress("cache", k, sessions.len() as u64);
            c
        })
        .collect::<Result<_, _>>()?;
    let (mut adds, mut removes) = (Vec::new(), Vec::new());
    for c in per {
        rep.frames += c.frames;
        rep.frames_rebuilt += c.rebuilt;
        rep.points_2d += c.points_2d;
        if let Some((add, remove)) = c.staged {
            adds.push(add);
            removes.extend(remove);
            rep.sessions_rewritten += 1;
        }
    }
    if !adds.is_empty() {
        wh.commit(Table::Frames2d, &adds, &removes)?;
    }
    let size = |t: Table| -> Result<u64, SogmError> {
        Ok(wh
            .files(t, None)?
            .iter()
            .filter(|p| sessions.iter().any(|s| p.contains(s.as_str())))
            .map(|p| wh.file_size(t, p))
            .sum())
    };
    rep.cache_bytes = size(Table::Frames2d)?;
    rep.raw_points_bytes = size(Table::LidarPoints)?;
    rep.bytes_per_frame_2d = rep.cache_bytes as f64 / rep.frames.max(1) as f64;
    rep.bytes_per_frame_raw = rep.raw_points_bytes as f64 / rep.frames.max(1) as f64;
    rep.seconds = started.elapsed().as_secs_f64();
    progress("cache", sessions.len() as u64, sessions.len() as u64);
    Ok(rep)
}

/// What caching one session did: its frames and 2D points, how many frames were rebuilt, and
/// the file staged to replace its old ones (None when nothing changed).
struct SessionCache {
    frames: usize,
    rebuilt: usize,
    points_2d: u64,
    staged: Option<(crate::warehouse::Staged, Vec<String>)>,
}

/// Brings one session's 2D cache up to date with its labels: stages its new `frames_2d` file
/// when a frame's labels changed.
fn cache_session(
    wh: &Warehouse,
    s: &str,
    cfg: &SogmConfig,
    run: i64,
) -> Result<SessionCache, SogmError> {
    let old: BTreeMap<i32, Frame2d> = read_frames_2d(wh, s)?
        .into_iter()
        .map(|f| (f.frame, f))
        .collect();
    let points = |frames: &mut dyn Iterator<Item = &Frame2d>| -> u64 {
        frames.map(|f| f.xy.len() as u64).sum()
    };
    // The labels alone say whether anything changed: only then are the points loaded.
    let digests = frame_digests(wh, s)?;
    if digests.len() == old.len()
        && digests
            .iter()
            .all(|(f, d)| old.get(f).is_some_and(|o| o.digest == *d))
    {
        return Ok(SessionCache {
            frames: old.len(),
            rebuilt: 0,
            points_2d: points(&mut old.values()),
            staged: None,
        });
    }
    // Only the frames whose labels changed (or that are not cached yet) are loaded and
    // flattened again: on a night that relabels a few frames per session, that is a few row
    // groups of each instead of every point.
    let listed = frame_list(wh, s)?;
    let stale: BTreeSet<i32> = listed
        .iter()
        .copied()
        .filter(|f| match (old.get(f), digests.get(f)) {
            (Some(o), Some(d)) => o.digest != *d,
            // A frame without points has no labels: as cached.
            (Some(_), None) => false,
            (None, _) => true,
        })
        .collect();
    let only = (!old.is_empty()).then_some(&stale);
    // Without a cache yet every frame is stale, and all of them are read.
    let fresh = crate::session::labelled_frames_of(wh, s, only, false)?;
    let plane = ground_plane(wh, s, cfg)?;
    let mut flat: BTreeMap<i32, Frame2d> = fresh
        .par_iter()
        .map(|f| (f.frame, flatten(f, plane, cfg)))
        .collect();
    drop(fresh);
    let rebuilt = flat.len();
    let built: Vec<Frame2d> = listed
        .iter()
        .filter_map(|f| flat.remove(f).or_else(|| old.get(f).cloned()))
        .collect();
    let mut out = SessionCache {
        frames: built.len(),
        rebuilt,
        points_2d: points(&mut built.iter()),
        staged: None,
    };
    if rebuilt == 0 && old.len() == built.len() {
        return Ok(out);
    }
    let batches = frames_2d_batches(s, &built, run)?;
    let attempt = format!("c{}", wh.attempts(Table::Frames2d, s)?.len());
    let add = wh.stage(Table::Frames2d, s, &attempt, 0, &mut batches.into_iter())?;
    out.staged = Some((add, wh.session_files(Table::Frames2d, s, None)?));
    Ok(out)
}

/// The `frames_2d` rows of `frames`, ten frames a batch. A batch that does not form (a frame
/// with more points than labels) fails the session: dropping it would commit a cache with
/// frames missing.
fn frames_2d_batches(
    session: &str,
    frames: &[Frame2d],
    run: i64,
) -> Result<Vec<RecordBatch>, SogmError> {
    let mut out = Vec::new();
    for chunk in frames.chunks(10) {
        let (mut f, mut st, mut x, mut y, mut l, mut d) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for fr in chunk {
            let n = fr.xy.len().max(1);
            f.extend(std::iter::repeat_n(fr.frame, n));
            st.extend(std::iter::repeat_n(fr.stamp_ns, n));
            d.extend(std::iter::repeat_n(fr.digest, n));
            if fr.xy.is_empty() {
                x.push(f32::NAN);
                y.push(f32::NAN);
                l.push(0);
            }
            x.extend(fr.xy.iter().map(|p| p[0]));
            y.extend(fr.xy.iter().map(|p| p[1]));
            l.extend(fr.label.iter().copied());
        }
        let n = f.len();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int32Array::from(f)),
            Arc::new(Int64Array::from(st)),
            Arc::new(Float32Array::from(x)),
            Arc::new(Float32Array::from(y)),
            Arc::new(Int8Array::from(l)),
            Arc::new(Int64Array::from(d)),
            Arc::new(Int64Array::from(vec![run; n])),
        ];
        let b = RecordBatch::try_new(Table::Frames2d.file_schema(), cols).map_err(|e| {
            SogmError::Session {
                session: session.to_string(),
                msg: format!(
                    "frames {}..{} of the 2D cache: {e}",
                    chunk.first().map_or(0, |f| f.frame),
                    chunk.last().map_or(0, |f| f.frame)
                ),
            }
        })?;
        out.push(b);
    }
    Ok(out)
}

fn limits_key(session: &str, cfg: &SogmConfig) -> String {
    let text = format!(
        "{}|{}|{}|{}|{}|{}",
        session,
        cfg.first_dl_m,
        cfg.conv_radius,
        cfg.levels,
        cfg.neighbour_quantile,
        cfg.in_radius_m
    );
    blake3::hash(text.as_bytes()).to_hex()[..16].to_string()
}

/// Samples of a session that calibrate its neighbour limits.
const CALIBRATION_SAMPLES: usize = 50;

fn limits_path(wh: &Warehouse, key: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = wh.root().join("calibration");
    let path = dir.join(format!("neighbour-limits-{key}.json"));
    (dir, path)
}

fn read_limits(path: &std::path::Path, cfg: &SogmConfig) -> Option<pyramid::Limits> {
    let text = std::fs::read_to_string(path).ok()?;
    let l = serde_json::from_str::<pyramid::Limits>(&text).ok()?;
    (l.neighbors.len() == cfg.levels).then_some(l)
}

/// The samples whose frames `neighbour_limits` reads from `source` (a skeleton, see
/// `SampleSource::with_points`): none once the session is calibrated.
pub fn calibration_keys(
    wh: &Warehouse,
    source: &sample::SampleSource,
    cfg: &SogmConfig,
) -> Vec<usize> {
    let (_, path) = limits_path(wh, &limits_key(&source.session, cfg));
    match read_limits(&path, cfg) {
        Some(_) => Vec::new(),
        None => source.calibration_keys(cfg, CALIBRATION_SAMPLES),
    }
}

/// Neighbour limits for a warehouse's annotated sessions: calibrated once (the configured
/// quantile over up to 50 samples of the first session) and cached in
/// `<warehouse>/calibration/` under a hash of the sessions and settings.
pub fn neighbour_limits(
    wh: &Warehouse,
    source: &sample::SampleSource,
    cfg: &SogmConfig,
) -> Result<pyramid::Limits, SogmError> {
    let key = limits_key(&source.session, cfg);
    let (dir, path) = limits_path(wh, &key);
    if let Some(l) = read_limits(&path, cfg) {
        return Ok(l);
    }
    let l = source.calibrate(cfg, CALIBRATION_SAMPLES);
    let werr = |e: std::io::Error| SogmError::Usage(format!("writing {}: {e}", path.display()));
    std::fs::create_dir_all(&dir).map_err(werr)?;
    let tmp = path.with_extension("json.partial");
    std::fs::write(&tmp, serde_json::to_string_pretty(&l).unwrap_or_default()).map_err(werr)?;
    std::fs::rename(&tmp, &path).map_err(werr)?;
    Ok(l)
}

/// `neighbour_limits` that never writes: the cached limits when there are some, else computed
/// here and kept in memory (the dashboard reads the warehouse without changing it).
pub fn neighbour_limits_read_only(
    wh: &Warehouse,
    source: &sample::SampleSource,
    cfg: &SogmConfig,
) -> pyramid::Limits {
    let (_, path) = limits_path(wh, &limits_key(&source.session, cfg));
    read_limits(&path, cfg).unwrap_or_else(|| source.calibrate(cfg, CALIBRATION_SAMPLES))
}

/// Top-down PNG of a sample: static channels in grey, the dynamic channel's time steps merged
/// and coloured from cyan (now) to green (+horizon), like the paper's figures.
pub fn sample_png(s: &sample::SogmSample, out: &std::path::Path) -> Result<(), SogmError> {
    let g = s.grid;
    let px = 6u32;
    let mut img =
        image::RgbImage::from_pixel(g as u32 * px, g as u32 * px, image::Rgb([255, 255, 255]));
    let now = s.stamps.iter().position(|t| t.abs() < 1e-6).unwrap_or(0);
    let n_future = s.stamps.len() - now;
    for i in 0..g {
        for j in 0..g {
            let stat = s.at(now, i, j, 0).max(s.at(now, i, j, 1));
            let mut col = if stat > 0.0 {
                let v = (200.0 - 150.0 * stat) as u8;
                [v, v, v]
            } else {
                [255, 255, 255]
            };
            // Latest future stamp wins, so the picture shows where people are going.
            for k in (now..s.stamps.len()).rev() {
                let v = s.at(k, i, j, 2);
                if v >= 0.5 {
                    let a = (k - now) as f32 / (n_future.max(2) - 1) as f32;
                    col = [0, 255, (255.0 * (1.0 - a)) as u8];
                    break;
                }
            }
            // Grid i is x (right), j is y (up).
            for dx in 0..px {
                for dy in 0..px {
                    img.put_pixel(
                        i as u32 * px + dx,
                        (g - 1 - j) as u32 * px + dy,
                        image::Rgb(col),
                    );
                }
            }
        }
    }
    // The robot at the centre.
    let c = g as u32 * px / 2;
    for d in 0..5 {
        for e in 0..5 {
            img.put_pixel(c + d - 2, c + e - 2, image::Rgb([220, 30, 60]));
        }
    }
    if let Some(dir) = out.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    img.save(out)
        .map_err(|e| SogmError::Usage(format!("writing {}: {e}", out.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    #[test]
    fn flattening_drops_ground_and_uncertain_and_votes_per_cell() {
        let f = LabelledFrame {
            frame: 0,
            stamp_ns: 0,
            pose: Isometry3::identity(),
            // Two dynamic and one movable point in one 3 cm cell at z = 1, a permanent one in
            // another; a low point and an uncertain one that must go.
            pts: vec![
                [0.01, 0.01, 1.0],
                [0.02, 0.02, 1.5],
                [0.015, 0.01, 1.2],
                [1.0, 1.0, 1.0],
                [2.0, 2.0, 0.1],
                [3.0, 3.0, 1.0],
            ],
            labels: vec![DYNAMIC, DYNAMIC, MOVABLE, PERMANENT, PERMANENT, 0],
        };
        let c = flatten(&f, Some([0.0, 0.0, 1.0, 0.0]), &SogmConfig::default());
        assert_eq!(c.xy.len(), 2);
        assert_eq!(c.label, vec![DYNAMIC, PERMANENT]);
        assert!((c.xy[0][0] - 0.015).abs() < 1e-6 && (c.xy[0][1] - 0.013_333).abs() < 1e-5);
    }

    #[test]
    fn a_cache_batch_that_does_not_form_fails_the_session_instead_of_vanishing() {
        let frame = |i: i32, n: usize, labels: usize| Frame2d {
            frame: i,
            stamp_ns: i64::from(i) * 100_000_000,
            xy: vec![[0.0, 0.0]; n],
            label: vec![DYNAMIC; labels],
            digest: 0,
        };
        let good: Vec<Frame2d> = (0..12).map(|i| frame(i, 3, 3)).collect();
        let b = frames_2d_batches("s", &good, 1).expect("rows");
        assert_eq!(b.iter().map(RecordBatch::num_rows).sum::<usize>(), 36);
        let mut bad = good;
        bad[11] = frame(11, 3, 2);
        let err = frames_2d_batches("s", &bad, 1).expect_err("a short label column");
        assert!(err.to_string().contains("frames 10..11"), "{err}");
    }
}
