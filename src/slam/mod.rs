//! Point-cloud SLAM: each lidar frame is registered to a 3 cm voxel map by point-to-plane ICP,
//! initialised from wheel odometry (or a constant-velocity guess when a log has none), then
//! added to the map.
//!
//! Follows reference-implementation.md section 1.3 (the offline `pointmap_slam` and `PointMap`):
//! 3 cm map voxels, 9 cm frame subsampling, point-to-plane pairs rejected beyond a pairing and a
//! planar distance, a convergence test on the pose increment, and the reference's sanity stop
//! (a frame whose pose leaves its prediction by more than 1 m or 10 degrees is not trusted).
//! From KISS-ICP it takes per-sweep deskewing with the predicted motion and a robust kernel
//! instead of hard thresholds inside the pairing distance. Later sessions start from the current
//! permanent map and so are localised in the mapping session's frame.

pub(crate) mod frame;
pub(crate) mod icp;
pub(crate) mod input;
pub(crate) mod map;

use frame::LidarFrame;
use map::PointMap;
use nalgebra::{Isometry3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Errors of SLAM.
#[derive(Debug, thiserror::Error)]
pub enum SlamError {
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error("session {session}: {msg}")]
    Input { session: String, msg: String },
}

/// SLAM settings (`[slam]` in a pipeline file). Defaults are the reference's offline values
/// where it has one.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// Map voxel size (reference map_voxel 0.03 m).
    pub map_dl_m: f32,
    /// Frame subsampling cell (reference frame_voxel 0.09 m for annotation).
    pub frame_dl_m: f32,
    /// Thinning of the map for ICP targets (one target per cell).
    pub target_dl_m: f32,
    /// Radius of the PCA neighbourhood for frame normals.
    pub normal_radius_m: f32,
    /// Points closer than this are the robot itself.
    pub min_range_m: f32,
    pub max_range_m: f32,
    /// Pairs farther apart are rejected (also the search cell of the target index).
    pub max_pairing_m: f32,
    /// After `planar_after` iterations, pairs with a larger point-to-plane residual are rejected
    /// (reference max_planar_dist 0.3 m then 0.08 m once converged).
    pub max_planar_m: f32,
    pub planar_after: usize,
    /// Scale of the Geman-McClure kernel on point-to-plane residuals.
    pub kernel_m: f32,
    pub max_iterations: usize,
    /// Frame points used per ICP iteration (reference: 600 to 1000 samples).
    pub icp_samples: usize,
    /// Convergence: translation and rotation increments below these stop the iterations.
    pub converge_m: f64,
    pub converge_rad: f64,
    /// Frames with fewer paired samples than this fraction are not trusted.
    pub min_inlier_ratio: f32,
    /// Reference sanity stop: a pose farther than this from its prediction is not trusted.
    pub max_jump_m: f64,
    pub max_jump_deg: f64,
    /// A session with more untrusted frames than this fraction cannot be localised.
    pub max_bad_fraction: f64,
    /// Odometry topic for the initial guess; ground-truth topics are never used for it.
    pub odometry_topic: String,
    /// Minimum ICP score (planarity) for a map point to be an ICP target.
    pub min_target_score: f32,
}

impl Default for SlamConfig {
    fn default() -> Self {
        SlamConfig {
            map_dl_m: 0.03,
            frame_dl_m: 0.09,
            target_dl_m: 0.06,
            normal_radius_m: 0.2,
            min_range_m: 0.5,
            max_range_m: 30.0,
            max_pairing_m: 0.3,
            max_planar_m: 0.1,
            planar_after: 3,
            kernel_m: 0.05,
            max_iterations: 30,
            icp_samples: 1500,
            converge_m: 2e-4,
            converge_rad: 2e-4,
            min_inlier_ratio: 0.3,
            max_jump_m: 1.0,
            max_jump_deg: 10.0,
            max_bad_fraction: 0.2,
            odometry_topic: "/odom".into(),
            min_target_score: 0.3,
        }
    }
}

/// Per-frame registration outcome.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub(crate) struct FrameFit {
    pub iterations: u16,
    pub inlier_ratio: f32,
    pub rmse_m: f32,
    pub trusted: bool,
}

/// What SLAM produced for one session.
pub(crate) struct SlamResult {
    /// Pose of the lidar in the map frame at each frame's stamp.
    pub poses: Vec<Isometry3<f64>>,
    pub fits: Vec<FrameFit>,
    /// The session's map: the map it started from plus its own frames.
    pub map: PointMap,
    pub warnings: Vec<String>,
    /// Why the session could not be localised, if it could not.
    pub failure: Option<String>,
    pub seconds: f64,
    /// Seconds per part of the frame loop (deskew, subsample, normals, icp, insert).
    pub parts: std::collections::BTreeMap<&'static str, f64>,
}

pub(crate) use crate::geom::pose::transform;

fn rotate(t: &Isometry3<f64>, n: [f32; 3]) -> [f32; 3] {
    let q = t.rotation * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}

/// Runs SLAM over a session's frames starting from `map` (empty for the mapping session).
pub(crate) fn run(
    cfg: &SlamConfig,
    input: &input::SessionInput,
    mut map: PointMap,
    progress: &(dyn Fn(usize) + Sync),
) -> SlamResult {
    let started = std::time::Instant::now();
    let mut warnings = input.warnings.clone();
    let n = input.frames.len();
    let mut poses: Vec<Isometry3<f64>> = Vec::with_capacity(n);
    let mut mids: Vec<Isometry3<f64>> = Vec::with_capacity(n);
    let mut fits = Vec::with_capacity(n);
    let localising = map.len() > 0;
    let mut bad = 0usize;
    let mut failure = None;
    let mut parts = std::collections::BTreeMap::new();
    for (k, f) in input.frames.iter().enumerate() {
        // Prediction: odometry increment when there is odometry, else constant velocity.
        let (pred_mid, motion) = predict(input, &mids, k);
        let period = input.period_s(k);
        // Registered at mid-sweep: an error in the predicted motion then distorts the sweep
        // symmetrically instead of shifting it, which keeps a constant-velocity model from
        // feeding its own errors back (frames are stamped at the sweep start).
        // Untimed sweeps are instantaneous at their stamp: nothing to centre.
        let centre = if input.timed { 0.5 } else { 0.0 };
        let mut clock = std::time::Instant::now();
        let mut lap =
            |name: &'static str, parts: &mut std::collections::BTreeMap<&'static str, f64>| {
                *parts.entry(name).or_default() += clock.elapsed().as_secs_f64();
                clock = std::time::Instant::now();
            };
        let desk = frame::deskew(f, &motion, period, centre);
        lap("deskew", &mut parts);
        let pts = crate::geom::grid::grid_subsample(
            &desk,
            cfg.frame_dl_m,
            cfg.min_range_m,
            cfg.max_range_m,
        );
        lap("subsample", &mut parts);
        let (normals, scores) = frame::normals(&pts, cfg.normal_radius_m);
        lap("normals", &mut parts);
        let (mid, fit) = if map.len() == 0 {
            (
                pred_mid,
                FrameFit {
                    trusted: true,
                    inlier_ratio: 1.0,
                    ..Default::default()
                },
            )
        } else {
            let r = icp::register(
                cfg,
                &map,
                &pts,
                &scores,
                pred_mid,
                if k == 0 { 3 } else { 1 },
            );
            let jump = pred_mid.inverse() * r.pose;
            let jump_ok = jump.translation.vector.norm() <= cfg.max_jump_m
                && jump.rotation.angle().to_degrees() <= cfg.max_jump_deg;
            let trusted = jump_ok && r.inlier_ratio >= cfg.min_inlier_ratio;
            let fit = FrameFit {
                iterations: r.iterations as u16,
                inlier_ratio: r.inlier_ratio,
                rmse_m: r.rmse_m,
                trusted,
            };
            (if trusted { r.pose } else { pred_mid }, fit)
        };
        // Back to the stamp with the motion the registered poses imply (no odometry) or the
        // odometry's, never with the prediction, whose error would feed back.
        let post = if input.odometry.is_empty() && k >= 1 {
            sweep_motion(input, &mids[k - 1], &mid, k - 1, k)
        } else {
            motion
        };
        let pose = mid * scale(&post, -centre);
        lap("icp", &mut parts);
        if !fit.trusted {
            bad += 1;
            if k == 0 && localising {
                failure = Some(format!(
                    "the first frame does not match the permanent map (paired {:.0}% of points, rmse {:.3} m): \
                     the session does not start where the mapping session did; give [slam] an initial pose",
                    fit.inlier_ratio * 100.0,
                    fit.rmse_m
                ));
            }
        } else {
            for i in 0..pts.len() {
                map.insert(
                    transform(&mid, pts[i]),
                    rotate(&mid, normals[i]),
                    scores[i],
                    f.index,
                    -1,
                    cfg.min_target_score,
                );
            }
        }
        lap("insert", &mut parts);
        poses.push(pose);
        mids.push(mid);
        fits.push(fit);
        progress(k + 1);
        if failure.is_some() {
            break;
        }
    }
    if failure.is_none() && n > 0 && bad as f64 > cfg.max_bad_fraction * n as f64 {
        failure = Some(format!(
            "{bad} of {n} frames could not be registered (fewer than {:.0}% of points paired, or a jump over {} m / {} deg): \
             the session cannot be localised",
            cfg.min_inlier_ratio * 100.0,
            cfg.max_jump_m,
            cfg.max_jump_deg
        ));
    } else if bad > 0 {
        warnings.push(format!(
            "{bad} of {n} frames were not registered and kept their predicted pose"
        ));
    }
    SlamResult {
        poses,
        fits,
        map,
        warnings,
        failure,
        seconds: started.elapsed().as_secs_f64(),
        parts,
    }
}

/// Predicted mid-sweep pose of frame `k` and the predicted sensor motion over its sweep, from the
/// registered mid-sweep poses `poses` of the frames before it.
fn predict(
    input: &input::SessionInput,
    poses: &[Isometry3<f64>],
    k: usize,
) -> (Isometry3<f64>, Isometry3<f64>) {
    let f = &input.frames[k];
    let period = input.period_s(k);
    let odo = |t: i64| input.odometry_lidar(t);
    let sweep = match (odo(f.stamp_ns), odo(f.stamp_ns + (period * 1e9) as i64)) {
        (Some(a), Some(b)) => a.inverse() * b,
        _ => match poses.len() {
            n if n >= 2 => {
                // Constant velocity: the last increment, as one sweep.
                sweep_motion(input, &poses[n - 2], &poses[n - 1], k - 2, k - 1)
            }
            _ => Isometry3::identity(),
        },
    };
    let pose = match poses.last() {
        None => input.initial_pose() * scale(&sweep, if input.timed { 0.5 } else { 0.0 }),
        Some(last) => {
            let prev = &input.frames[k - 1];
            match (odo(prev.stamp_ns), odo(f.stamp_ns)) {
                (Some(a), Some(b)) => last * (a.inverse() * b),
                _ => {
                    let dt_prev = (f.stamp_ns - prev.stamp_ns) as f64 * 1e-9;
                    let per = if period > 0.0 { dt_prev / period } else { 1.0 };
                    last * scale(&sweep, per)
                }
            }
        }
    };
    (pose, sweep)
}

/// The motion `d` scaled by `s` along its screw (translation linearly, rotation by angle).
fn scale(d: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::from(d.translation.vector * s),
        nalgebra::UnitQuaternion::from_scaled_axis(d.rotation.scaled_axis() * s),
    )
}

/// The motion from pose `a` of frame `i` to pose `b` of frame `j`, rescaled to one sweep period.
fn sweep_motion(
    input: &input::SessionInput,
    a: &Isometry3<f64>,
    b: &Isometry3<f64>,
    i: usize,
    j: usize,
) -> Isometry3<f64> {
    let dt = (input.frames[j].stamp_ns - input.frames[i].stamp_ns) as f64 * 1e-9;
    let period = input.period_s(j);
    scale(&(a.inverse() * b), if dt > 0.0 { period / dt } else { 1.0 })
}

/// Frames deskewed with the SLAM trajectory itself (the motion from each pose to the next),
/// which is what annotation ray-traces and back-projects.
pub(crate) fn deskew_with_poses(
    input: &input::SessionInput,
    poses: &[Isometry3<f64>],
) -> Vec<Vec<[f32; 3]>> {
    (0..input.frames.len().min(poses.len()))
        .into_par_iter()
        .map(|k| {
            let f: &LidarFrame = &input.frames[k];
            let period = input.period_s(k);
            let motion = if k + 1 < poses.len() {
                sweep_motion(input, &poses[k], &poses[k + 1], k, k + 1)
            } else if k >= 1 {
                sweep_motion(input, &poses[k - 1], &poses[k], k - 1, k)
            } else {
                Isometry3::identity()
            };
            frame::deskew(f, &motion, period, 0.0)
        })
        .collect()
}
