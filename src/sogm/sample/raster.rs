//! The grids rasterised from the 2D cache and the sweeps for a sample (reference section 2.2):
//! the ground-truth SOGM, the input frames' own 2D grids and the unlabelled history grids.

use super::grid::{GridFrame, stamps};
use super::{SampleSource, channel};
use crate::sogm::{Frame2d, SogmConfig};

impl SampleSource {
    /// The ground-truth SOGM of frame `k` on `grid`.
    pub(super) fn sogm(
        &self,
        k: usize,
        cfg: &SogmConfig,
        grid: &GridFrame,
    ) -> (Vec<f32>, usize, Vec<f32>) {
        let g = grid.size();
        let st = stamps(cfg);
        let t0 = self.frames[k].stamp_ns;
        // One output buffer: dynamic counts per stamp go straight into it, static counts are
        // summed over all stamps in a small side buffer (they are merged over time anyway).
        let ns = st.len();
        let cells = g * g;
        let mut out = vec![0f32; ns * cells * 3];
        let mut stat = vec![0f32; cells * 2];
        for (s, &ts) in st.iter().enumerate() {
            let target = t0 + (ts as f64 * 1e9).round() as i64;
            // Frames within the stamp's window; the window grows while empty.
            let mut chosen: Vec<&Frame2d> = Vec::new();
            for e in 0..=cfg.window_extensions {
                let hw = (cfg.stamp_half_window_s as f64 * (1 + e) as f64 * 1e9) as i64;
                chosen = self
                    .frames_2d
                    .iter()
                    .filter(|f| (f.stamp_ns - target).abs() < hw)
                    .collect();
                if !chosen.is_empty() {
                    break;
                }
            }
            for f in chosen {
                for (p, &l) in f.xy.iter().zip(&f.label) {
                    let Some(ch) = channel(l) else { continue };
                    grid.for_cells(*p, |c| {
                        if ch == 2 {
                            out[(s * cells + c) * 3 + 2] += 1.0;
                        } else {
                            stat[c * 2 + ch] += 1.0;
                        }
                    });
                }
            }
        }
        // Reference conventions: static channels merged over all stamps, dynamic clipped and
        // scaled, each channel divided by its max when that exceeds 1, occupied cells in [0.5, 1].
        let soft = |v: f32, max: f32| {
            let v = if max > 1.0 { v / max } else { v };
            if v > 0.01 { 0.5 * (v + 1.0) } else { 0.0 }
        };
        for ch in 0..2 {
            let max = (0..cells)
                .map(|c| stat[c * 2 + ch] / ns as f32)
                .fold(0.0f32, f32::max);
            for c in 0..cells {
                let v = soft(stat[c * 2 + ch] / ns as f32, max);
                for s in 0..ns {
                    out[(s * cells + c) * 3 + ch] = v;
                }
            }
        }
        let mut max = 0.0f32;
        for k in 0..ns * cells {
            let v = &mut out[k * 3 + 2];
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
            max = max.max(*v);
        }
        for k in 0..ns * cells {
            out[k * 3 + 2] = soft(out[k * 3 + 2], max);
        }
        (out, g, st)
    }

    /// The input frames' 2D points per frame and class, channel-first, on `grid`.
    pub(super) fn past_grids(&self, k: usize, cfg: &SogmConfig, grid: &GridFrame) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let n = cfg.n_frames;
        let mut out = vec![0f32; n * 3 * cells];
        for slot in 0..n {
            let age = n - 1 - slot;
            let Some(f) = k.checked_sub(age).and_then(|i| self.frames_2d.get(i)) else {
                continue;
            };
            for (p, &l) in f.xy.iter().zip(&f.label) {
                let Some(ch) = channel(l) else { continue };
                grid.for_cells(*p, |c| out[(slot * 3 + ch) * cells + c] += 1.0);
            }
        }
        for v in &mut out {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }

    /// The history grids of frame `k` (`SogmConfig::history_frames`): every point of each
    /// sweep in the band 0.2 to 2 m above the floor that sweep shows, in its grid cells, with
    /// no label; frames before the session's start are empty.
    pub(super) fn history_grids(&self, k: usize, cfg: &SogmConfig, grid: &GridFrame) -> Vec<f32> {
        let cells = grid.size() * grid.size();
        let mut out = vec![0f32; cfg.history_frames * cells];
        for h in 0..cfg.history_frames {
            let Some(j) = k.checked_sub(h * cfg.history_stride) else {
                continue;
            };
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let f = &self.frames[j];
            let o = f.pose.translation.vector;
            let sensor = [o.x as f32, o.y as f32, o.z as f32];
            let floor = sensor[2] + crate::geom::plane::floor_below(&f.pts, sensor).unwrap_or(-0.6);
            let layer = &mut out[h * cells..(h + 1) * cells];
            for p in &f.pts {
                let z = p[2] - floor;
                if (0.2..2.0).contains(&z) {
                    grid.for_cells([p[0], p[1]], |c| layer[c] += 1.0);
                }
            }
        }
        for v in &mut out {
            *v = v.clamp(0.0, cfg.dynamic_clip) / cfg.dynamic_clip;
        }
        out
    }
}
