//! A session's day map: its points with their ray counts, each lidar point's nearest day-map
//! point (back-projection), and their labels, given to a new session or brought up to date in an
//! earlier one after the permanent map shrank (reference-implementation.md section 1.6 steps 3
//! and 4).

use super::{AnnotateConfig, AnnotateReport, labels};
use crate::geom::grid::Grid;
use crate::slam::{self, map::PointMap};
use labels::DayMap;
use nalgebra::Isometry3;
use rayon::prelude::*;
use std::collections::BTreeMap;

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
    pub(super) fn day_map(&self) -> DayMap<'_> {
        DayMap {
            pts: &self.pts,
            normals: &self.normals,
            perm_id: &self.perm_id,
            seen: &self.seen,
            passes: &self.passes,
        }
    }
}

/// Nearest day-map point of every frame point. Most points lie within one voxel of a map point
/// (frames built the map), so the voxel neighbourhood answers exactly when its best is within
/// one voxel size; the rest search a coarse grid.
pub(super) fn backproject(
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

/// What relabelling one earlier session changed: frames, and points per new label.
#[derive(Default)]
pub(super) struct Relabelled {
    pub(super) frames: u64,
    pub(super) points: BTreeMap<String, u64>,
}

/// Gives the lidar points of `st` whose day-map point is in `changed` that point's new label.
pub(super) fn relabel_points(st: &mut DayState, changed: &[u32]) -> Relabelled {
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
                .entry(crate::geom::label::NAMES[lab[j as usize] as usize].to_string())
                .or_default() += 1;
        }
    }
    out.frames = frames.len() as u64;
    out
}

/// Labels a new session's day map and its points against the final permanent map.
pub(super) fn label_session(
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
                crate::geom::label::UNCERTAIN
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
