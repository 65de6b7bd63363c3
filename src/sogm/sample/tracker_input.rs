//! The tracker input of a sample (not in the reference): the online tracker run over the
//! sweeps up to t, its people's velocities and points rasterised on the SOGM grid.

use super::SampleSource;
use super::grid::GridFrame;
use crate::sogm::SogmConfig;

impl SampleSource {
    /// The tracker input of frame `k` on `grid` (see `SogmSample::tracked_2d`), rotated and
    /// scaled with it; empty without `tracker_frames`.
    pub(super) fn tracked_grid(
        &self,
        k: usize,
        cfg: &SogmConfig,
        grid: &GridFrame,
        theta: f32,
        scale: f32,
    ) -> Vec<f32> {
        if cfg.tracker_frames == 0 {
            return vec![];
        }
        let first = k.saturating_sub(cfg.tracker_frames - 1);
        let sweeps = (first..=k).map(|j| {
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let f = &self.frames[j];
            let o = f.pose.translation.vector;
            (
                f.stamp_ns as f64 * 1e-9,
                [o.x as f32, o.y as f32, o.z as f32],
                f.pts.as_slice(),
            )
        });
        let people = crate::track::people_after(
            &crate::track::TrackerConfig::default(),
            self.permanent.clone(),
            sweeps,
        );
        let g = grid.size();
        let cells = g * g;
        let mut out = vec![0f32; 4 * cells];
        let (c, s) = (theta.cos(), theta.sin());
        for person in &people {
            for p in &person.points {
                grid.for_cells(*p, |cell| out[3 * cells + cell] += 1.0);
            }
            let v = [
                scale * (c * person.velocity[0] - s * person.velocity[1]),
                scale * (s * person.velocity[0] + c * person.velocity[1]),
            ];
            let mut mine = vec![false; cells];
            for p in &person.points {
                grid.for_cells(*p, |cell| mine[cell] = true);
            }
            // The cells next to the person's carry its velocity too: the network's own
            // estimate of where the person is need not match the tracker's to the cell.
            for cell in 0..cells {
                let (i, j) = ((cell / g) as i64, (cell % g) as i64);
                let near = (-1..=1).any(|di| {
                    (-1..=1).any(|dj| {
                        let (a, b) = (i + di, j + dj);
                        a >= 0
                            && b >= 0
                            && (a as usize) < g
                            && (b as usize) < g
                            && mine[a as usize * g + b as usize]
                    })
                });
                if near && out[2 * cells + cell] == 0.0 {
                    out[cell] = v[0];
                    out[cells + cell] = v[1];
                    out[2 * cells + cell] = 1.0;
                }
            }
        }
        for v in &mut out[3 * cells..] {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }
}
