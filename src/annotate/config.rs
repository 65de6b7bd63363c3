//! The `[annotate]` settings of a pipeline file: the ray-tracing frustum and grazing guard, the
//! labelling thresholds, ground extraction, permanent-map refinement and back-projection
//! (reference-implementation.md sections 1.4 to 1.6, whose values are the defaults).

use serde::{Deserialize, Serialize};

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
