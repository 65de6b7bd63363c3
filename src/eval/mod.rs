//! `sogm eval`: measurements of a warehouse against simulator truth.
//!
//! `labels`: the SLAM trajectory error (RMSE of the absolute trajectory error after one rigid
//! alignment of all annotated sessions to the truth, so sessions must agree with each other),
//! the same for the drifting wheel odometry, and per-class IoU of the point labels against the
//! simulator's classes. Truth mapping: floor → ground; walls and fixed furniture → permanent;
//! furniture drawn per session (present in some sessions, jittered in all: `MovableFurniture`)
//! → movable; people → dynamic. Every lidar point counts; a point labelled uncertain counts as a
//! miss of its true class.

pub mod calibration;
pub mod models;
pub mod panels;
pub mod report;
pub mod request;
pub mod sogm;

use crate::geom::label::NAMES;
use crate::geom::pose::interpolate;
use crate::slam::SlamConfig;
use crate::slam::input::SessionInput;
use crate::warehouse::{Table, Warehouse, WarehouseError, column};
use arrow::array::{Array, Int8Array, Int32Array};
use nalgebra::{Isometry3, Matrix3, Vector3};
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Slam(#[from] crate::slam::SlamError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error("nothing to evaluate: {0}")]
    Nothing(String),
    /// A stored evaluation that cannot be read back (`sogm::SogmEval::read`).
    #[error("{path}: {msg}")]
    Stored { path: String, msg: String },
}

#[derive(Debug, Clone, Serialize)]
pub struct LabelEval {
    pub sessions: usize,
    pub frames: usize,
    pub points: u64,
    pub ate_rmse_m: f64,
    pub odom_ate_rmse_m: f64,
    pub iou: BTreeMap<String, f64>,
    /// Rows: truth class, columns: predicted label (uncertain, ground, permanent, movable, dynamic).
    pub confusion: BTreeMap<String, [u64; 5]>,
    pub per_session_ate_m: BTreeMap<String, f64>,
}

/// Simulator truth class → label id (None: not scored).
pub(crate) fn truth_label(c: i8) -> Option<usize> {
    crate::geom::Label::of_truth_class(c).map(|l| l.id() as usize)
}

/// Rigid alignment (Kabsch/Umeyama without scale) of `a` onto `b`.
pub(crate) fn align(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Isometry3<f64> {
    let n = a.len().max(1) as f64;
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (p - ca) * (q - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Isometry3::identity();
    };
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rot = nalgebra::UnitQuaternion::from_matrix(&r);
    let t = cb - rot * ca;
    Isometry3::from_parts(nalgebra::Translation3::from(t), rot)
}

fn rmse(a: &[Vector3<f64>], b: &[Vector3<f64>], t: &Isometry3<f64>) -> f64 {
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (t * nalgebra::Point3::from(*p) - nalgebra::Point3::from(*q)).norm_squared())
        .sum();
    (s / a.len().max(1) as f64).sqrt()
}

/// Evaluates poses and labels of every annotated session.
pub fn labels(
    wh: &Warehouse,
    slam_cfg: &SlamConfig,
    truth_topic: &str,
) -> Result<LabelEval, EvalError> {
    let sessions = crate::annotate::annotated_sessions(wh)?;
    if sessions.is_empty() {
        return Err(EvalError::Nothing(
            "no annotated session; run `sogm annotate` first".into(),
        ));
    }
    let (mut est, mut odo, mut gt) = (Vec::new(), Vec::new(), Vec::new());
    let mut per_session = Vec::new();
    let mut conf = [[0u64; 5]; 5];
    let (mut frames, mut points) = (0usize, 0u64);
    for s in &sessions {
        let input = SessionInput::load(wh, s, slam_cfg, Isometry3::identity())?;
        // Truth track of the base.
        let (truth, _) = crate::slam::input::odometry_track(wh, s, truth_topic)?;
        let lo = est.len();
        for p in crate::session::poses(wh, s)? {
            let (Some(g), Some(o)) = (
                interpolate(&truth, p.stamp_ns),
                input.odometry_lidar(p.stamp_ns),
            ) else {
                continue;
            };
            let g = g * input.base_to_lidar;
            est.push(p.pose.translation.vector);
            odo.push(o.translation.vector);
            gt.push(g.translation.vector);
            frames += 1;
        }
        per_session.push((s.clone(), lo, est.len()));
        // Labels against truth, row by row.
        let lab: Vec<i8> = wh
            .read_session_columns(Table::Labels, s, None, &["label"])?
            .iter()
            .map(|b| column::<Int8Array>(Table::Labels, b, "label").map(|a| a.values().to_vec()))
            .collect::<Result<Vec<_>, _>>()?
            .concat();
        let mut row = 0usize;
        for b in wh.read_session_columns(Table::LidarPoints, s, None, &["frame", "truth_class"])? {
            let tc = column::<Int8Array>(Table::LidarPoints, &b, "truth_class")?;
            let _ = column::<Int32Array>(Table::LidarPoints, &b, "frame")?;
            for i in 0..b.num_rows() {
                let (Some(tl), Some(&p)) = (
                    (!tc.is_null(i)).then(|| truth_label(tc.value(i))).flatten(),
                    lab.get(row),
                ) else {
                    row += 1;
                    continue;
                };
                conf[tl][(p.clamp(0, 4)) as usize] += 1;
                points += 1;
                row += 1;
            }
        }
    }
    if est.is_empty() {
        return Err(EvalError::Nothing(format!(
            "no poses with truth on {truth_topic} (is this a simulated warehouse?)"
        )));
    }
    let a = align(&est, &gt);
    let ate = rmse(&est, &gt, &a);
    let ao = align(&odo, &gt);
    let odom_ate = rmse(&odo, &gt, &ao);
    let per_session_ate_m = per_session
        .iter()
        .map(|(s, lo, hi)| (s.clone(), rmse(&est[*lo..*hi], &gt[*lo..*hi], &a)))
        .collect();
    let mut iou = BTreeMap::new();
    let mut confusion = BTreeMap::new();
    for c in 1..5 {
        let tp = conf[c][c] as f64;
        let fn_: f64 = conf[c].iter().sum::<u64>() as f64 - tp;
        let fp: f64 = (1..5).filter(|r| *r != c).map(|r| conf[r][c]).sum::<u64>() as f64;
        iou.insert(
            NAMES[c].to_string(),
            if tp + fn_ + fp > 0.0 {
                tp / (tp + fn_ + fp)
            } else {
                f64::NAN
            },
        );
        confusion.insert(NAMES[c].to_string(), conf[c]);
    }
    Ok(LabelEval {
        sessions: sessions.len(),
        frames,
        points,
        ate_rmse_m: ate,
        odom_ate_rmse_m: odom_ate,
        iou,
        confusion,
        per_session_ate_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_simulator_class_is_scored_against_the_label_it_stands_for() {
        use crate::geom::Label;
        use crate::sim::world::Class;
        let expect = [
            (Class::Ground, Label::Ground),
            (Class::Wall, Label::Permanent),
            (Class::Furniture, Label::Permanent),
            (Class::Actor, Label::Dynamic),
            (Class::MovableFurniture, Label::Movable),
        ];
        for (c, l) in expect {
            assert_eq!(truth_label(c as i8), Some(l.id() as usize), "{c:?}");
        }
        assert_eq!(truth_label(-1), None);
    }

    #[test]
    fn alignment_recovers_a_rigid_motion() {
        let t = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.0, 0.0, 0.7));
        let a: Vec<Vector3<f64>> = (0..50)
            .map(|i| Vector3::new(i as f64 * 0.1, (i as f64 * 0.3).sin(), 0.01 * i as f64))
            .collect();
        let b: Vec<Vector3<f64>> = a
            .iter()
            .map(|p| (t * nalgebra::Point3::from(*p)).coords)
            .collect();
        let r = align(&a, &b);
        assert!(rmse(&a, &b, &r) < 1e-9);
    }
}
