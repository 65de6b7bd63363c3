//! `sogm cache`: the 2D frame cache and the training samples built from it.
//!
//! Follows reference-implementation.md section 2.1 for the cache and sections 2.2 and 3.1 for the
//! samples (see `sample`). This file holds what they share: their settings (`SogmConfig`), their
//! errors and the tracker input's permanent map. The 2D frame itself (flattening, reading back)
//! is in `frame_2d`, building the cache in `cache`, the neighbour limits in `limits`, and the
//! top-down picture of a sample in `png`.

mod cache;
mod frame_2d;
mod limits;
mod png;
pub(crate) mod pyramid;
pub mod sample;

pub use cache::{CacheReport, build_cache};
pub(crate) use frame_2d::flatten;
pub use frame_2d::{Frame2d, read_frames_2d};
pub use limits::{calibration_keys, neighbour_limits, neighbour_limits_read_only};
pub use png::sample_png;

use crate::warehouse::{Warehouse, WarehouseError};
use serde::{Deserialize, Serialize};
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
