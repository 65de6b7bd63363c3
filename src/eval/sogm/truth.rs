//! What a validation sample is scored against (reference section 4): the future steps of its
//! target's dynamic channel, its grid laid on the map, and which cells the sweep at t sees (the
//! visible / occluded split of `PredictorScore`).

use crate::session::LabelledFrame;
use crate::sogm::SogmConfig;
use crate::sogm::sample::{GridFrame, SogmSample};

/// The dynamic channel of the future stamps: (probability-free GT booleans per step).
pub(super) fn future_gt(s: &SogmSample) -> (Vec<Vec<bool>>, Vec<f32>) {
    let cells = s.grid * s.grid;
    let now = s.stamps.iter().position(|t| t.abs() < 1e-6).unwrap_or(0);
    let gt = (now + 1..s.stamps.len())
        .map(|st| {
            (0..cells)
                .map(|c| s.sogm[(st * cells + c) * 3 + 2] > 0.01)
                .collect()
        })
        .collect();
    let now_map = (0..cells)
        .map(|c| {
            if s.sogm[(now * cells + c) * 3 + 2] > 0.01 {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    (gt, now_map)
}

/// The sample's grid, laid on the map.
pub(super) fn grid_of(sample: &SogmSample, sc: &SogmConfig) -> GridFrame {
    GridFrame::new(
        sc,
        [sample.origin[0] as f32, sample.origin[1] as f32],
        sample.rotation,
        sample.scale,
    )
}

/// Which cells of the sample's grid the sweep at t sees: a cell is occluded when, in its
/// direction from the sensor, something in the band 0.2 to 2 m above the floor was hit more
/// than one cell nearer (its azimuth and the two next to it, in 0.5 degree bins). The floor is
/// read off the sweep as the tracker does.
pub(super) fn visibility(frame: &LabelledFrame, grid: &GridFrame) -> Vec<bool> {
    const BINS: usize = 720;
    let o = frame.pose.translation.vector;
    let sensor = [o.x as f32, o.y as f32, o.z as f32];
    let floor = sensor[2] + crate::geom::plane::floor_below(&frame.pts, sensor).unwrap_or(-0.6);
    let bin = |dx: f32, dy: f32| {
        let a = dy.atan2(dx) + std::f32::consts::PI;
        ((a / std::f32::consts::TAU * BINS as f32) as usize).min(BINS - 1)
    };
    let mut near = vec![f32::INFINITY; BINS];
    for p in &frame.pts {
        let h = p[2] - floor;
        if !(0.2..=2.0).contains(&h) {
            continue;
        }
        let (dx, dy) = (p[0] - sensor[0], p[1] - sensor[1]);
        let r = (dx * dx + dy * dy).sqrt();
        if r < 0.3 {
            continue;
        }
        let b = bin(dx, dy);
        near[b] = near[b].min(r);
    }
    let margin = grid.dl();
    let g = grid.size();
    (0..g * g)
        .map(|c| {
            let q = grid.centre(c / g, c % g);
            let (dx, dy) = (q[0] - sensor[0], q[1] - sensor[1]);
            let r = (dx * dx + dy * dy).sqrt();
            let b = bin(dx, dy);
            (0..3).any(|k| r <= near[(b + BINS - 1 + k) % BINS] + margin)
        })
        .collect()
}
