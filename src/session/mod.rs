//! One reader of an annotated session: its lidar frames in the map frame, deskewed with the
//! trajectory SLAM recorded in `poses`, each point with the label annotation gave it (paper
//! section III-A; the reference's `collision_annotation` reloads its frames the same way).
//!
//! Every stage after annotation (the 2D cache, samples for training and evaluation, exports,
//! the viewer, the planner's replay) reads frames, the trajectory and the labelled day map
//! here. The deskew follows the recorded poses alone, so none of those stages depends on the
//! SLAM settings: changing an ICP parameter re-runs annotation, whose new tables then re-key
//! what reads them.

use crate::geom::pose::{iso, transform};
use crate::slam::input::SessionInput;
use crate::slam::{self, SlamError};
use crate::warehouse::{Table, Warehouse, WarehouseError, column};
use arrow::array::{Float32Array, Float64Array, Int8Array, Int32Array, Int64Array};
use nalgebra::Isometry3;
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Slam(#[from] SlamError),
    #[error("session {session}: {msg}")]
    Session { session: String, msg: String },
}

/// A lidar frame with its labels, in the map frame (deskewed with the SLAM trajectory).
pub struct LabelledFrame {
    pub frame: i32,
    pub stamp_ns: i64,
    /// Pose of the lidar in the map frame at the sweep start.
    pub pose: Isometry3<f64>,
    pub pts: Vec<[f32; 3]>,
    pub labels: Vec<i8>,
}

/// One row of the `poses` table: where SLAM put the lidar at a frame's stamp.
#[derive(Debug, Clone, Copy)]
pub struct RecordedPose {
    pub frame: i32,
    pub stamp_ns: i64,
    pub pose: Isometry3<f64>,
}

/// The SLAM trajectory of a session, sorted by frame (empty when it was never annotated).
pub fn poses(wh: &Warehouse, session: &str) -> Result<Vec<RecordedPose>, SessionError> {
    let t = Table::Poses;
    let mut out = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let (f, st) = (
            column::<Int32Array>(t, &b, "frame")?,
            column::<Int64Array>(t, &b, "stamp_ns")?,
        );
        let c: Vec<&Float64Array> = ["x", "y", "z", "qx", "qy", "qz", "qw"]
            .iter()
            .map(|n| column::<Float64Array>(t, &b, n))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            out.push(RecordedPose {
                frame: f.value(i),
                stamp_ns: st.value(i),
                pose: iso(
                    [c[0].value(i), c[1].value(i), c[2].value(i)],
                    [c[3].value(i), c[4].value(i), c[5].value(i), c[6].value(i)],
                ),
            });
        }
    }
    out.sort_by_key(|p| p.frame);
    Ok(out)
}

/// The session's day map (`map_points`, SLAM's map with the labels annotation gave it), each
/// point with its label.
pub fn map_points(wh: &Warehouse, session: &str) -> Result<Vec<([f32; 3], i8)>, SessionError> {
    let t = Table::MapPoints;
    let mut out = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let (x, y, z, l) = (
            column::<Float32Array>(t, &b, "x")?,
            column::<Float32Array>(t, &b, "y")?,
            column::<Float32Array>(t, &b, "z")?,
            column::<Int8Array>(t, &b, "label")?,
        );
        for i in 0..b.num_rows() {
            out.push(([x.value(i), y.value(i), z.value(i)], l.value(i)));
        }
    }
    Ok(out)
}

/// Every annotated frame of a session.
pub fn labelled_frames(wh: &Warehouse, session: &str) -> Result<Vec<LabelledFrame>, SessionError> {
    labelled_frames_of(wh, session, None, false)
}

/// `labelled_frames` of the frames `only` (all when None), reading only the row groups of the
/// lidar points and labels that hold them; the other frames are left out, or with
/// `placeholders` kept without points (training and evaluation cut samples from a few frames
/// of each session: reading every point first was a sixth of a nightly run).
pub fn labelled_frames_of(
    wh: &Warehouse,
    session: &str,
    only: Option<&BTreeSet<i32>>,
    placeholders: bool,
) -> Result<Vec<LabelledFrame>, SessionError> {
    let input = SessionInput::load_sweeps(wh, session, only)?;
    let poses: BTreeMap<i32, Isometry3<f64>> = poses(wh, session)?
        .into_iter()
        .map(|p| (p.frame, p.pose))
        .collect();
    let session_err = |msg: String| SessionError::Session {
        session: session.to_string(),
        msg,
    };
    if poses.len() != input.frames.len() {
        return Err(session_err(format!(
            "{} poses for {} lidar frames: annotate the session first (sogm annotate)",
            poses.len(),
            input.frames.len()
        )));
    }
    let mut pose_list = Vec::with_capacity(input.frames.len());
    for f in &input.frames {
        let Some(p) = poses.get(&f.index) else {
            return Err(session_err(format!(
                "lidar frame {} has no pose: the poses table does not match lidar_points; re-run sogm annotate",
                f.index
            )));
        };
        pose_list.push(*p);
    }
    let desk = slam::deskew_with_poses(&input, &pose_list);
    // Labels are stored frame by frame in lidar-point order.
    let t = Table::Labels;
    let mut labels: BTreeMap<i32, Vec<i8>> = BTreeMap::new();
    for b in &wh.read_session_columns(t, session, only, &["frame", "label"])? {
        let (fr, lab) = (
            column::<Int32Array>(t, b, "frame")?,
            column::<Int8Array>(t, b, "label")?,
        );
        for (f, rows) in crate::warehouse::runs(fr.values()) {
            if only.is_none_or(|o| o.contains(&f)) {
                labels
                    .entry(f)
                    .or_default()
                    .extend_from_slice(&lab.values()[rows]);
            }
        }
    }
    let mut out = Vec::with_capacity(desk.len());
    for (k, pts) in desk.into_iter().enumerate() {
        let frame = input.frames[k].index;
        let pose = pose_list[k];
        if only.is_some_and(|o| !o.contains(&frame)) {
            if placeholders {
                out.push(LabelledFrame {
                    frame,
                    stamp_ns: input.frames[k].stamp_ns,
                    pose,
                    pts: Vec::new(),
                    labels: Vec::new(),
                });
            }
            continue;
        }
        let lab = labels.remove(&frame).unwrap_or_default();
        if lab.len() != pts.len() {
            return Err(session_err(format!(
                "frame {frame}: {} labels for {} lidar points: the labels table does not match lidar_points; re-run sogm annotate",
                lab.len(),
                pts.len()
            )));
        }
        out.push(LabelledFrame {
            frame,
            stamp_ns: input.frames[k].stamp_ns,
            pose,
            pts: pts.iter().map(|p| transform(&pose, *p)).collect(),
            labels: lab,
        });
    }
    Ok(out)
}
