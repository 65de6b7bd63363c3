//! The velocity targets of a sample (not in the reference): the annotation's people tracked
//! over the 2D cache, each with its velocity around t, rasterised on the SOGM grid as the flow
//! head's training target.

use super::SampleSource;
use super::grid::GridFrame;

/// One person of the annotation at a frame: its 2D points and its velocity.
#[derive(Debug, Clone)]
pub struct Motion {
    pub velocity: [f32; 2],
    pub points: Vec<[f32; 2]>,
}

/// Frames on each side of t over which a person's velocity target is measured (0.3 s).
const MOTION_FRAMES: usize = 3;

impl SampleSource {
    /// The annotation's people at every frame with their velocities: the tracker of the
    /// `constant_velocity_annotated` reference run over the cache's dynamic points, each
    /// track's velocity at t its centroid's displacement from MOTION_FRAMES before t to as many
    /// after (as far as the track reaches). It reads frames after t: a training target only.
    pub fn motion(&self) -> &[Vec<Motion>] {
        self.motion.get_or_init(|| {
            use crate::geom::label::DYNAMIC;
            let cfg = crate::track::TrackerConfig::default();
            let mut tr = crate::track::Tracker::new(&cfg, false);
            let mut seen = Vec::with_capacity(self.frames_2d.len());
            for f in &self.frames_2d {
                let pts: Vec<[f32; 2]> =
                    f.xy.iter()
                        .zip(&f.label)
                        .filter(|(_, l)| **l == DYNAMIC)
                        .map(|(p, _)| *p)
                        .collect();
                tr.step(
                    f.stamp_ns as f64 * 1e-9,
                    &crate::track::clusters(&pts, &cfg),
                );
                seen.push(tr.seen());
            }
            let at = |k: usize, id: u32| {
                seen.get(k)
                    .and_then(|s: &Vec<(u32, [f64; 2], Vec<[f32; 2]>)>| {
                        s.iter().find(|x| x.0 == id)
                    })
                    .map(|x| (x.1, self.frames_2d[k].stamp_ns))
            };
            (0..seen.len())
                .map(|k| {
                    seen[k]
                        .iter()
                        .filter_map(|(id, _, pts)| {
                            let ends = |range: &mut dyn Iterator<Item = usize>| {
                                range.filter_map(|j| at(j, *id)).last()
                            };
                            let before = ends(&mut (k.saturating_sub(MOTION_FRAMES)..=k).rev());
                            let after = ends(&mut (k..=k + MOTION_FRAMES));
                            let ((c0, t0), (c1, t1)) = (before?, after?);
                            let dt = (t1 - t0) as f64 * 1e-9;
                            (dt > 0.05).then(|| Motion {
                                velocity: [
                                    ((c1[0] - c0[0]) / dt) as f32,
                                    ((c1[1] - c0[1]) / dt) as f32,
                                ],
                                points: pts.clone(),
                            })
                        })
                        .collect()
                })
                .collect()
        })
    }

    /// The velocity targets of frame `k` on `grid` (see `SogmSample::velocity_2d`), rotated and
    /// scaled with it.
    pub(super) fn velocity_grid(
        &self,
        k: usize,
        grid: &GridFrame,
        theta: f32,
        scale: f32,
    ) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let mut out = vec![0f32; 3 * cells];
        let (c, s) = (theta.cos(), theta.sin());
        for m in self.motion().get(k).into_iter().flatten() {
            let v = [
                scale * (c * m.velocity[0] - s * m.velocity[1]),
                scale * (s * m.velocity[0] + c * m.velocity[1]),
            ];
            for p in &m.points {
                grid.for_cells(*p, |cell| {
                    out[cell] = v[0];
                    out[cells + cell] = v[1];
                    out[2 * cells + cell] = 1.0;
                });
            }
        }
        out
    }
}
