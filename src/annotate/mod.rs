//! `sogm annotate`: self-supervised labels for every lidar point (ground, permanent, movable,
//! dynamic, uncertain), incremental across sessions.
//!
//! Follows reference-implementation.md sections 1.4 to 1.6:
//! - the mapping session (the first one, or the one named) is mapped by SLAM and ray-traced
//!   against its own map; its non-dynamic points are the first permanent map (section 1.4, the
//!   re-SLAM with shortT points dropped);
//! - every later session is localised against the current permanent map, keeps mapping (its day
//!   map), is ray-traced against that day map, and refines the permanent map: a permanent point
//!   seen through in at least 90% of some session's observations (at least 10 rays; max over
//!   sessions) is removed, ground protected (section 1.5);
//! - day-map points are labelled (section 1.6 step 3) and frame points take the label of their
//!   nearest day-map point (step 4).
//!
//! What makes it incremental: a session's day map and ray counts do not depend on later
//! sessions, only its "permanent" test does. So the `map_points` table keeps each session's ray
//! counts and the `labels` table keeps each lidar point's nearest day-map point; when a new
//! session shrinks the permanent map, an earlier session is relabelled by re-running only the
//! labelling of its day map and looking its points up, and its files are rewritten only if
//! something changed.
//!
//! Commit order (each table one Delta commit): poses, map_points, labels, permanent_map, then
//! the `annotation_runs` row. A session is annotated exactly when a committed run lists it;
//! files of other sessions are removed at the start of the next run, and the permanent map is
//! read at the version the last run recorded.

pub(crate) mod labels;
pub mod plot;
pub(crate) mod raytrace;
mod tables;

pub(crate) use tables::written_by_run;

use crate::geom::grid::Grid;
use crate::slam::input::SessionInput;
use crate::slam::map::PointMap;
use crate::slam::{self, SlamConfig, SlamError};
use crate::warehouse::{Table, Warehouse, WarehouseError};
use labels::DayMap;
use nalgebra::Isometry3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Slam(#[from] SlamError),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error("mapping session {0} is not in the warehouse (see `sogm sessions`)")]
    NoMappingSession(String),
    #[error("{0}")]
    Usage(String),
    #[error("writing {path}: {msg}")]
    Write { path: String, msg: String },
    #[error("annotation table {table}: {msg}")]
    Corrupt { table: String, msg: String },
}

/// Annotation settings (`[annotate]` in a pipeline file), reference values by default.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnnotateConfig {
    /// The session that fixes the map frame; the earliest one when unset.
    pub mapping_session: Option<String>,
    /// Lidar rings: the vertical step of the polar frustum is the field of view over lines - 1
    /// (1.29 degrees for 32 beams over 40 degrees); 0 uses `theta_dl_deg`.
    pub lidar_lines: u32,
    pub theta_dl_deg: f32,
    /// Azimuth step of the frustum (reference 0.1 degree).
    pub phi_dl_deg: f32,
    /// Normals this far from vertical or more are walls for the grazing guard (|n_z| <= cos 60).
    pub vertical_normal_deg: f32,
    /// Rays at this angle to a wall's normal or more do not pass through it (reference 75).
    pub grazing_deg: f32,
    /// Fewer observations leave a point uncertain.
    pub min_rays: u32,
    /// Seen through in more than this fraction: dynamic.
    pub dynamic_threshold: f32,
    /// Occupied in more than this fraction: movable (unless permanent).
    pub movable_threshold: f32,
    /// Permanent-map proximity margin (reference double_still_reproj margin).
    pub still_margin_m: f32,
    /// Ground: RANSAC over normals within this of vertical...
    pub vertical_normal_ground_deg: f32,
    /// ... every point within this of the plane (the reference uses 0.12 m on its day maps; 0.05 m
    /// keeps the bottom of walls, furniture and legs out of the ground and still holds the floor
    /// under 8 mm lidar noise; the SOGM cache removes everything within 0.2 m of the floor anyway) ...
    pub ground_dist_m: f32,
    /// ... minus those within this of a non-ground point.
    pub ground_remove_m: f32,
    pub ransac_draws: usize,
    /// Permanent points seen through in at least this fraction of a session are removed.
    pub refine_threshold: f32,
    /// Back-projection search: cell size and how many cells out.
    pub backproject_cell_m: f32,
    pub backproject_rings: i32,
    pub seed: u64,
}

impl Default for AnnotateConfig {
    fn default() -> Self {
        AnnotateConfig {
            mapping_session: None,
            lidar_lines: 32,
            theta_dl_deg: 1.29,
            phi_dl_deg: 0.1,
            vertical_normal_deg: 60.0,
            grazing_deg: 75.0,
            min_rays: 10,
            dynamic_threshold: 0.7,
            movable_threshold: 0.6,
            still_margin_m: 0.1,
            vertical_normal_ground_deg: 10.0,
            ground_dist_m: 0.05,
            ground_remove_m: 0.01,
            ransac_draws: 100,
            refine_threshold: 0.9,
            backproject_cell_m: 0.1,
            backproject_rings: 5,
            seed: 0,
        }
    }
}

/// What a run did, per class where it says so.
#[derive(Debug, Clone, Default, Serialize)]
pub struct AnnotateReport {
    pub run: i64,
    pub sessions: Vec<String>,
    pub mapping_session: Option<String>,
    pub added: Vec<String>,
    pub failed: Vec<FailedSession>,
    pub frames_labelled: u64,
    pub frames_relabelled: u64,
    pub points_changed: BTreeMap<String, u64>,
    pub permanent_points: u64,
    pub permanent_removed: u64,
    pub slam: Vec<SlamSummary>,
    pub warnings: Vec<String>,
    pub seconds: f64,
    /// Time spent per part, for the benchmark.
    pub timings: BTreeMap<String, f64>,
    pub ray_checks: u64,
}

impl AnnotateReport {
    /// The run's summary as log lines: one per SLAM session, failure and warning, then totals.
    pub fn log_lines(&self) -> Vec<String> {
        let mut out: Vec<String> = self
            .slam
            .iter()
            .map(|s| {
                format!(
                    "slam: {} {} frames at {:.0} frames/s, {:.1} ICP iterations, {} untrusted, path {:.1} m, {} map points",
                    &s.session[..8.min(s.session.len())],
                    s.frames,
                    s.frames_per_s,
                    s.mean_iterations,
                    s.untrusted_frames,
                    s.path_length_m,
                    s.map_points
                )
            })
            .collect();
        out.extend(
            self.failed
                .iter()
                .map(|f| format!("annotate: session {} FAILED: {}", f.session, f.reason)),
        );
        out.extend(self.warnings.iter().map(|w| format!("warning: {w}")));
        out.push(format!(
            "annotate: run {}: {} sessions added, {} frames labelled, {} frames relabelled, points changed {:?}; permanent map {} points ({} removed) in {:.1} s",
            self.run,
            self.added.len(),
            self.frames_labelled,
            self.frames_relabelled,
            self.points_changed,
            self.permanent_points,
            self.permanent_removed,
            self.seconds
        ));
        out
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct FailedSession {
    pub session: String,
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct SlamSummary {
    pub session: String,
    pub frames: usize,
    pub frames_per_s: f64,
    pub mean_iterations: f64,
    pub untrusted_frames: usize,
    pub path_length_m: f64,
    pub map_points: usize,
}

/// The permanent map in memory.
#[derive(Default, Clone)]
pub(crate) struct Permanent {
    pub id: Vec<i64>,
    pub pts: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub scores: Vec<f32>,
    pub session: Vec<String>,
    pub max_ratio: Vec<f32>,
}

/// A session's day map with its ray counts and, per lidar point, the nearest day-map point.
pub(crate) struct DayState {
    pub session: String,
    pub pts: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub scores: Vec<f32>,
    pub first_frame: Vec<i32>,
    pub perm_id: Vec<i64>,
    pub seen: Vec<u32>,
    pub passes: Vec<u32>,
    /// Day-map labels: the stored ones until relabelled (None for a new session), then current.
    pub map_labels: Option<Vec<i8>>,
    /// Lidar point rows: frame and nearest day-map point.
    pub point_frame: Vec<i32>,
    pub point_map: Vec<i32>,
    pub point_labels: Option<Vec<i8>>,
    /// Poses for new sessions (old sessions keep their committed poses).
    pub poses: Option<(Vec<i32>, Vec<i64>, Vec<Isometry3<f64>>, Vec<slam::FrameFit>)>,
}

impl DayState {
    /// The day map as the labelling reads it.
    fn day_map(&self) -> DayMap<'_> {
        DayMap {
            pts: &self.pts,
            normals: &self.normals,
            perm_id: &self.perm_id,
            seen: &self.seen,
            passes: &self.passes,
        }
    }
}

/// The latest permanent map (the version the last annotation run recorded), the points of every
/// session; empty before any run.
pub fn permanent_map(wh: &Warehouse) -> Result<Vec<[f32; 3]>, AnnotateError> {
    let Some(last) = tables::last_run(wh)? else {
        return Ok(vec![]);
    };
    Ok(tables::read_permanent(wh, last.permanent_version)?.pts)
}

/// The permanent map a robot driving `session` would have had: the points of the latest
/// permanent map (the version the last annotation run recorded) that earlier sessions built,
/// none of `session`'s own. Empty before any run, and for the mapping session itself, whose
/// map was derived from its own frames. The latest version may miss points that `session`
/// itself saw through (its refinement): that can only help a baseline using it.
pub fn permanent_map_before(wh: &Warehouse, session: &str) -> Result<Vec<[f32; 3]>, AnnotateError> {
    let Some(last) = tables::last_run(wh)? else {
        return Ok(vec![]);
    };
    let p = tables::read_permanent(wh, last.permanent_version)?;
    Ok(p.pts
        .into_iter()
        .zip(p.session)
        .filter(|(_, s)| s != session)
        .map(|(x, _)| x)
        .collect())
}

/// Sessions of the warehouse with lidar frames, by start time.
pub(crate) fn lidar_sessions(wh: &Warehouse) -> Result<Vec<String>, AnnotateError> {
    use crate::warehouse::column;
    use arrow::array::{Int64Array, StringArray};
    let mut v: Vec<(i64, String)> = Vec::new();
    if wh.version(Table::Sessions)?.is_none() {
        return Ok(vec![]);
    }
    for b in wh.read(Table::Sessions, None)? {
        let t = Table::Sessions;
        let (id, start, frames) = (
            column::<StringArray>(t, &b, "session_id")?,
            column::<Int64Array>(t, &b, "start_ns")?,
            column::<Int64Array>(t, &b, "lidar_frames")?,
        );
        for i in 0..b.num_rows() {
            if frames.value(i) > 0 {
                v.push((start.value(i), id.value(i).to_string()));
            }
        }
    }
    v.sort();
    Ok(v.into_iter().map(|x| x.1).collect())
}

/// Runs annotation over every session not annotated yet and relabels earlier ones.
pub fn annotate(
    wh: &Warehouse,
    slam_cfg: &SlamConfig,
    cfg: &AnnotateConfig,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<AnnotateReport, AnnotateError> {
    let started = std::time::Instant::now();
    let mut rep = AnnotateReport::default();
    let last = tables::last_run(wh)?;
    let done: Vec<String> = last
        .as_ref()
        .map(|r| r.sessions.clone())
        .unwrap_or_default();
    tables::remove_unlisted(wh, &done)?;
    let all = lidar_sessions(wh)?;
    let mut mapping = last
        .as_ref()
        .map(|r| r.mapping_session.clone())
        .filter(|s| !s.is_empty());
    let mut todo: Vec<String> = all.iter().filter(|s| !done.contains(s)).cloned().collect();
    if mapping.is_none() {
        let m = match &cfg.mapping_session {
            Some(m) if all.contains(m) => m.clone(),
            Some(m) => return Err(AnnotateError::NoMappingSession(m.clone())),
            None => match todo.first() {
                Some(s) => s.clone(),
                None => return Ok(rep),
            },
        };
        // The mapping session goes first.
        todo.retain(|s| *s != m);
        todo.insert(0, m.clone());
        mapping = Some(m);
    }
    rep.mapping_session = mapping.clone();
    rep.run = last.as_ref().map(|r| r.run + 1).unwrap_or(1);
    if todo.is_empty() {
        rep.sessions = done;
        return Ok(rep);
    }
    let mut perm = match &last {
        Some(r) => tables::read_permanent(wh, r.permanent_version)?,
        None => Permanent::default(),
    };
    let perm_before = perm.id.len();
    let perm_start: Vec<(i64, [f32; 3])> = perm
        .id
        .iter()
        .copied()
        .zip(perm.pts.iter().copied())
        .collect();
    let mut perm_created = 0usize;
    let mut states: Vec<DayState> = Vec::new();
    let time = |k: &str, t: f64, rep: &mut AnnotateReport| {
        *rep.timings.entry(k.to_string()).or_default() += t
    };
    for (ord, s) in todo.iter().enumerate() {
        let ordinal = (done.len() + ord) as i64;
        let t0 = std::time::Instant::now();
        let input = SessionInput::load(wh, s, slam_cfg, Isometry3::identity())?;
        let mut map = PointMap::new(
            slam_cfg.map_dl_m,
            slam_cfg.target_dl_m,
            slam_cfg.max_pairing_m,
        );
        for i in 0..perm.id.len() {
            map.insert(
                perm.pts[i],
                perm.normals[i],
                perm.scores[i],
                -1,
                perm.id[i],
                slam_cfg.min_target_score,
            );
        }
        let nf = input.frames.len() as u64;
        let r = slam::run(slam_cfg, &input, map, &|k| {
            progress(&format!("slam {}", &s[..8.min(s.len())]), k as u64, nf)
        });
        time("load", t0.elapsed().as_secs_f64() - r.seconds, &mut rep);
        time("slam", r.seconds, &mut rep);
        for (k, v) in &r.parts {
            time(&format!("slam.{k}"), *v, &mut rep);
        }
        rep.warnings.extend(
            r.warnings
                .iter()
                .map(|w| format!("{}: {w}", &s[..8.min(s.len())])),
        );
        if let Some(reason) = r.failure {
            rep.failed.push(FailedSession {
                session: s.clone(),
                reason,
            });
            if perm.id.is_empty() {
                // Without the mapping session there is no map frame to localise the rest in.
                break;
            }
            continue;
        }
        let t1 = std::time::Instant::now();
        let desk = slam::deskew_with_poses(&input, &r.poses);
        let traced = std::sync::atomic::AtomicU64::new(0);
        let counts = raytrace::trace(cfg, &r.map, &desk, &r.poses, &|| {
            let k = traced.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(&format!("raytrace {}", &s[..8.min(s.len())]), k, nf);
        });
        rep.ray_checks += counts.checks;
        time("raytrace", t1.elapsed().as_secs_f64(), &mut rep);
        let t2 = std::time::Instant::now();
        // Back-projection index: nearest day-map point of every lidar point.
        let per_frame = backproject(cfg, &r.map, &desk, &r.poses);
        let map = r.map;
        let mut st = DayState {
            session: s.clone(),
            pts: map.pts,
            normals: map.normals,
            scores: map.scores,
            first_frame: map.first_frame,
            perm_id: map.perm_id,
            seen: counts.seen,
            passes: counts.passes,
            map_labels: None,
            point_frame: vec![],
            point_map: vec![],
            point_labels: None,
            poses: None,
        };
        for (k, v) in per_frame.into_iter().enumerate() {
            st.point_frame
                .extend(std::iter::repeat_n(input.frames[k].index, v.len()));
            st.point_map.extend(v);
        }
        time("backproject", t2.elapsed().as_secs_f64(), &mut rep);
        let t3 = std::time::Instant::now();
        if perm.id.is_empty() {
            // Mapping session: its non-dynamic points are the first permanent map.
            let d = st.day_map();
            let lab = labels::label_map(&d, &labels::PermIndex::new(&[], &[], cfg), cfg, cfg.seed);
            for i in 0..st.pts.len() {
                if lab[i] != labels::DYNAMIC {
                    let id = (ordinal << 32) | i as i64;
                    st.perm_id[i] = id;
                    perm.id.push(id);
                    perm.pts.push(st.pts[i]);
                    perm.normals.push(st.normals[i]);
                    perm.scores.push(st.scores[i]);
                    perm.session.push(s.clone());
                    perm.max_ratio
                        .push(labels::pass_ratio(st.seen[i], st.passes[i], cfg.min_rays));
                    perm_created += 1;
                }
            }
        } else {
            refine(&mut perm, &st, cfg);
        }
        time("refine", t3.elapsed().as_secs_f64(), &mut rep);
        let fits = r.fits.clone();
        let path: f64 = r
            .poses
            .windows(2)
            .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
            .sum();
        rep.slam.push(SlamSummary {
            session: s.clone(),
            frames: r.poses.len(),
            frames_per_s: r.poses.len() as f64 / r.seconds.max(1e-9),
            mean_iterations: fits.iter().map(|f| f.iterations as f64).sum::<f64>()
                / fits.len().max(1) as f64,
            untrusted_frames: fits.iter().filter(|f| !f.trusted).count(),
            path_length_m: path,
            map_points: st.pts.len(),
        });
        st.poses = Some((
            input.frames.iter().map(|f| f.index).collect(),
            input.frames.iter().map(|f| f.stamp_ns).collect(),
            r.poses,
            fits,
        ));
        rep.added.push(s.clone());
        states.push(st);
    }
    if rep.added.is_empty() {
        rep.sessions = done;
        rep.seconds = started.elapsed().as_secs_f64();
        return Ok(rep);
    }
    // Final labels of every annotated session against the final permanent map.
    let t4 = std::time::Instant::now();
    let perm_index = labels::PermIndex::new(&perm.id, &perm.pts, cfg);
    let mut sessions: Vec<String> = done.clone();
    sessions.extend(rep.added.iter().cloned());
    let writes = tables::Writes::new(wh, rep.run);
    // Earlier sessions were labelled against the map as the last run left it; this run only
    // removed points from it, so each is brought up to date locally and rewritten only if a
    // label changed.
    let (ids, pts): (std::collections::HashSet<i64>, Vec<[f32; 3]>) = perm_start
        .into_iter()
        .filter(|(id, _)| !perm_index.ids.contains(id))
        .unzip();
    let removed = labels::Removed { ids, pts };
    // Two sessions at a time on two cores: reading and writing Parquet is single-threaded.
    let relabelled: Vec<Relabelled> = done
        .par_iter()
        .with_max_len(1)
        .map(|s| {
            progress(&format!("relabel {}", &s[..8.min(s.len())]), 0, 1);
            let mut st = tables::read_day_map(wh, s)?;
            let mut lab = st.map_labels.take().unwrap_or_default();
            let d = st.day_map();
            let changed = labels::relabel_after_removal(&d, &mut lab, &perm_index, &removed, cfg);
            st.map_labels = Some(lab);
            let mut out = Relabelled::default();
            if !changed.is_empty() {
                tables::read_point_index(wh, &mut st)?;
                out = relabel_points(&mut st, &changed);
                writes.day(&st)?;
            }
            Ok(out)
        })
        .collect::<Result<_, AnnotateError>>()?;
    for r in relabelled {
        rep.frames_relabelled += r.frames;
        for (k, v) in r.points {
            *rep.points_changed.entry(k).or_default() += v;
        }
    }
    for st in &mut states {
        label_session(st, &perm_index, cfg, &mut rep, progress);
        writes.day(st)?;
    }
    time("label", t4.elapsed().as_secs_f64(), &mut rep);
    rep.permanent_removed = (perm_before + perm_created).saturating_sub(perm.id.len()) as u64;
    rep.permanent_points = perm.id.len() as u64;
    rep.sessions = sessions;
    rep.seconds = started.elapsed().as_secs_f64();
    writes.commit(&perm, &rep)?;
    Ok(rep)
}

/// Nearest day-map point of every frame point. Most points lie within one voxel of a map point
/// (frames built the map), so the voxel neighbourhood answers exactly when its best is within
/// one voxel size; the rest search a coarse grid.
fn backproject(
    cfg: &AnnotateConfig,
    map: &PointMap,
    frames: &[Vec<[f32; 3]>],
    poses: &[Isometry3<f64>],
) -> Vec<Vec<i32>> {
    let grid = Grid::build(cfg.backproject_cell_m, &map.pts);
    let dl2 = map.dl * map.dl;
    frames
        .par_iter()
        .zip(poses.par_iter())
        .map(|(pts, pose)| {
            pts.iter()
                .map(|p| {
                    let q = slam::transform(pose, *p);
                    let mut best = (-1i32, f32::INFINITY);
                    map.for_each_neighbour(map.cell_of(q), |j| {
                        let d = crate::geom::voxel::d2(map.pts[j as usize], q);
                        if d < best.1 {
                            best = (j as i32, d);
                        }
                    });
                    if best.1 <= dl2 {
                        return best.0;
                    }
                    grid.nearest_far(&map.pts, q, cfg.backproject_rings)
                        .map(|(i, _)| i as i32)
                        .unwrap_or(-1)
                })
                .collect()
        })
        .collect()
}

/// Section 1.5: max pass ratio over sessions per permanent point, removal at the threshold,
/// ground protected.
fn refine(perm: &mut Permanent, st: &DayState, cfg: &AnnotateConfig) {
    let pos: std::collections::HashMap<i64, usize> =
        perm.id.iter().enumerate().map(|(i, id)| (*id, i)).collect();
    for i in 0..st.pts.len() {
        if st.perm_id[i] >= 0 {
            if let Some(&j) = pos.get(&st.perm_id[i]) {
                let r = labels::pass_ratio(st.seen[i], st.passes[i], cfg.min_rays);
                perm.max_ratio[j] = perm.max_ratio[j].max(r);
            }
        }
    }
    let (ground, _) = labels::ground(&perm.pts, &perm.normals, cfg, cfg.seed);
    let keep: Vec<bool> = (0..perm.id.len())
        .map(|j| ground[j] || perm.max_ratio[j] < cfg.refine_threshold)
        .collect();
    let mut k = 0;
    for j in 0..perm.id.len() {
        if keep[j] {
            perm.id[k] = perm.id[j];
            perm.pts[k] = perm.pts[j];
            perm.normals[k] = perm.normals[j];
            perm.scores[k] = perm.scores[j];
            perm.session[k] = perm.session[j].clone();
            perm.max_ratio[k] = perm.max_ratio[j];
            k += 1;
        }
    }
    perm.id.truncate(k);
    perm.pts.truncate(k);
    perm.normals.truncate(k);
    perm.scores.truncate(k);
    perm.session.truncate(k);
    perm.max_ratio.truncate(k);
}

/// What relabelling one earlier session changed: frames, and points per new label.
#[derive(Default)]
struct Relabelled {
    frames: u64,
    points: BTreeMap<String, u64>,
}

/// Gives the lidar points of `st` whose day-map point is in `changed` that point's new label.
fn relabel_points(st: &mut DayState, changed: &[u32]) -> Relabelled {
    let mut out = Relabelled::default();
    let (Some(lab), Some(point_labels)) = (&st.map_labels, st.point_labels.as_mut()) else {
        return out;
    };
    let mut mark = vec![false; lab.len()];
    for &j in changed {
        mark[j as usize] = true;
    }
    let mut frames = std::collections::BTreeSet::new();
    for (i, &j) in st.point_map.iter().enumerate() {
        if j >= 0 && mark[j as usize] && point_labels[i] != lab[j as usize] {
            point_labels[i] = lab[j as usize];
            frames.insert(st.point_frame[i]);
            *out.points
                .entry(labels::NAMES[lab[j as usize] as usize].to_string())
                .or_default() += 1;
        }
    }
    out.frames = frames.len() as u64;
    out
}

/// Labels a new session's day map and its points against the final permanent map.
fn label_session(
    st: &mut DayState,
    perm: &labels::PermIndex,
    cfg: &AnnotateConfig,
    rep: &mut AnnotateReport,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) {
    progress(
        &format!("label {}", &st.session[..8.min(st.session.len())]),
        0,
        1,
    );
    let d = st.day_map();
    let lab = labels::label_map(&d, perm, cfg, cfg.seed);
    let point_labels: Vec<i8> = st
        .point_map
        .par_iter()
        .map(|&j| {
            if j >= 0 {
                lab[j as usize]
            } else {
                labels::UNCERTAIN
            }
        })
        .collect();
    let frames: std::collections::BTreeSet<i32> = st.point_frame.iter().copied().collect();
    rep.frames_labelled += frames.len() as u64;
    st.map_labels = Some(lab);
    st.point_labels = Some(point_labels);
    progress(
        &format!("label {}", &st.session[..8.min(st.session.len())]),
        1,
        1,
    );
}

/// Sessions the last committed annotation run lists, in annotation order.
pub fn annotated_sessions(wh: &Warehouse) -> Result<Vec<String>, AnnotateError> {
    Ok(tables::last_run(wh)?
        .map(|r| r.sessions)
        .unwrap_or_default())
}

/// An annotated session by id prefix, or by default the first (`last == false`) or the last.
pub fn annotated_session(
    wh: &Warehouse,
    prefix: Option<&str>,
    last: bool,
) -> Result<String, AnnotateError> {
    let sessions = annotated_sessions(wh)?;
    match prefix {
        Some(p) => sessions
            .iter()
            .find(|s| s.starts_with(p))
            .cloned()
            .ok_or_else(|| {
                AnnotateError::Usage(format!(
                    "no annotated session starts with {p:?} (see `sogm sessions`)"
                ))
            }),
        None => if last {
            sessions.last()
        } else {
            sessions.first()
        }
        .cloned()
        .ok_or_else(|| {
            AnnotateError::Usage(format!(
                "no annotated session in {}: run `sogm annotate` and `sogm cache` first",
                wh.root().display()
            ))
        }),
    }
}

/// Number of the last committed annotation run (0 when none).
pub fn last_run_number(wh: &Warehouse) -> Result<i64, AnnotateError> {
    Ok(tables::last_run(wh)?.map(|r| r.run).unwrap_or(0))
}
