//! The SOGM grid (reference section 2.2): its cell centres and stamps, its placement on the map
//! for one sample (`GridFrame`), and the level-0 points pooled into each of its cells.

use crate::geom::voxel::ffloor;
use crate::sogm::SogmConfig;

/// Cell centres of the SOGM grid along one axis (reference `grid_ticks`).
pub fn ticks(cfg: &SogmConfig) -> Vec<f32> {
    let half = cfg.in_radius_m / std::f32::consts::SQRT_2;
    let mut v = Vec::new();
    let mut k = 0;
    loop {
        let t = -half + k as f32 * cfg.dl_2d_m;
        if t >= half - 1e-6 {
            break;
        }
        v.push(t);
        k += 1;
    }
    v
}

/// Stamps of the SOGM relative to the current frame: n_frames-1 past ones, 0, then the future.
pub fn stamps(cfg: &SogmConfig) -> Vec<f32> {
    let dt = cfg.horizon_s / cfg.n_2d_layers as f32;
    let n_past = cfg.n_frames.saturating_sub(1);
    (0..n_past + 1 + cfg.n_2d_layers)
        .map(|k| (k as f32 - n_past as f32) * dt)
        .collect()
}

/// The SOGM grid laid on the map for one sample (its origin, rotation and scale), and the cells
/// a map-frame 2D point counts in: every cell whose centre is within dl/√2 of it, the
/// reference's membership disk.
pub(crate) struct GridFrame {
    ticks: Vec<f32>,
    dl: f32,
    r2: f32,
    origin: [f32; 2],
    cos: f32,
    sin: f32,
    scale: f32,
}

impl GridFrame {
    pub fn new(cfg: &SogmConfig, origin: [f32; 2], rotation: f32, scale: f32) -> GridFrame {
        GridFrame {
            ticks: ticks(cfg),
            dl: cfg.dl_2d_m,
            r2: (cfg.dl_2d_m / std::f32::consts::SQRT_2).powi(2),
            origin,
            cos: rotation.cos(),
            sin: rotation.sin(),
            scale,
        }
    }

    /// Cells per side.
    pub fn size(&self) -> usize {
        self.ticks.len()
    }

    /// Cell side in the map (m).
    pub fn dl(&self) -> f32 {
        self.dl / self.scale
    }

    /// The map-frame centre of cell (i, j): `for_cells` undone.
    pub fn centre(&self, i: usize, j: usize) -> [f32; 2] {
        let (x, y) = (self.ticks[i], self.ticks[j]);
        let (dx, dy) = (self.cos * x + self.sin * y, -self.sin * x + self.cos * y);
        [
            self.origin[0] + dx / self.scale,
            self.origin[1] + dy / self.scale,
        ]
    }

    /// Calls `f` with the index (i * size + j) of every cell `p` (map frame) counts in.
    #[inline]
    pub fn for_cells(&self, p: [f32; 2], mut f: impl FnMut(usize)) {
        let g = self.ticks.len() as i64;
        let (dx, dy) = (
            (p[0] - self.origin[0]) * self.scale,
            (p[1] - self.origin[1]) * self.scale,
        );
        let (x, y) = (self.cos * dx - self.sin * dy, self.sin * dx + self.cos * dy);
        // Centres within dl/√2 are at most 0.71 cells away per axis: one or two per axis.
        let (u, v) = ((x - self.ticks[0]) / self.dl, (y - self.ticks[0]) / self.dl);
        let ((i0, i1), (j0, j1)) = (reach(u, g as usize), reach(v, g as usize));
        for i in i0..=i1 {
            for j in j0..=j1 {
                let (i, j) = (i as usize, j as usize);
                if (x - self.ticks[i]).powi(2) + (y - self.ticks[j]).powi(2) < self.r2 {
                    f(i * g as usize + j);
                }
            }
        }
    }
}

/// The first and last of `g` cell centres along an axis within dl/√2 (a cell's membership
/// disk) of fractional cell coordinate `u`: one or two, or none (first > last) off the grid.
fn reach(u: f32, g: usize) -> (i32, i32) {
    const REACH: f32 = std::f32::consts::FRAC_1_SQRT_2;
    (
        (-ffloor(-(u - REACH))).max(0),
        ffloor(u + REACH).min(g as i32 - 1),
    )
}

/// Up to `max_2d_pools` level-0 points (z ignored) within dl/√2 of each SOGM cell centre,
/// closest first (ties by index), padded with the shadow index.
///
/// Each point is scattered to the at most four cell centres within reach, then each cell sorts
/// its few entries: one pass over the points instead of a radius search per cell.
pub fn pools_2d(pts: &[[f32; 3]], cfg: &SogmConfig) -> Vec<u32> {
    let ticks = ticks(cfg);
    let g = ticks.len();
    let m = cfg.max_2d_pools;
    let mut out = vec![pts.len() as u32; g * g * m];
    let (Some(&t0), dl) = (ticks.first(), cfg.dl_2d_m) else {
        return out;
    };
    let r2 = dl * dl / 2.0;
    let mut entries: Vec<(u32, f32, u32)> = Vec::with_capacity(pts.len() * 2);
    for (k, p) in pts.iter().enumerate() {
        let (u, v) = ((p[0] - t0) / dl, (p[1] - t0) / dl);
        let ((i0, i1), (j0, j1)) = (reach(u, g), reach(v, g));
        for i in i0..=i1 {
            for j in j0..=j1 {
                let (dx, dy) = (p[0] - ticks[i as usize], p[1] - ticks[j as usize]);
                let d = dx * dx + dy * dy;
                if d <= r2 {
                    entries.push(((i as usize * g + j as usize) as u32, d, k as u32));
                }
            }
        }
    }
    entries.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut lo = 0;
    while lo < entries.len() {
        let c = entries[lo].0;
        let mut n = 0;
        while lo < entries.len() && entries[lo].0 == c {
            if n < m {
                out[c as usize * m + n] = entries[lo].2;
                n += 1;
            }
            lo += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pools_2d_match_a_search_around_every_cell_centre() {
        use rand::{Rng, SeedableRng};
        let cfg = SogmConfig {
            max_2d_pools: 6,
            ..SogmConfig::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        // Dense enough that many cells overflow the limit; a few points sit outside the grid.
        let pts: Vec<[f32; 3]> = (0..30_000)
            .map(|_| {
                [
                    rng.random_range(-6.0..6.0),
                    rng.random_range(-6.0..6.0),
                    rng.random_range(0.0..2.0),
                ]
            })
            .collect();
        let got = pools_2d(&pts, &cfg);
        let t = ticks(&cfg);
        let (g, m, r2) = (t.len(), cfg.max_2d_pools, cfg.dl_2d_m * cfg.dl_2d_m / 2.0);
        for i in (0..g).step_by(7) {
            for j in (0..g).step_by(5) {
                let mut want: Vec<(f32, u32)> = pts
                    .iter()
                    .enumerate()
                    .map(|(k, p)| ((p[0] - t[i]).powi(2) + (p[1] - t[j]).powi(2), k as u32))
                    .filter(|x| x.0 <= r2)
                    .collect();
                want.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let want: Vec<u32> = want
                    .into_iter()
                    .map(|x| x.1)
                    .take(m)
                    .chain(std::iter::repeat(pts.len() as u32))
                    .take(m)
                    .collect();
                assert_eq!(
                    &got[(i * g + j) * m..(i * g + j + 1) * m],
                    &want[..],
                    "cell ({i}, {j})"
                );
            }
        }
    }

    #[test]
    fn grid_and_stamps_follow_the_reference_code() {
        let cfg = SogmConfig::default();
        let t = ticks(&cfg);
        assert_eq!(
            t.len(),
            95,
            "arange(-5.657, 5.657, 0.12) has 95 ticks; the paper's 94 does not match the code"
        );
        assert!((t[0] + 5.657).abs() < 1e-3 && (t[94] - 5.623).abs() < 1e-3);
        let s = stamps(&cfg);
        assert_eq!(s.len(), 33);
        assert!((s[0] + 0.2).abs() < 1e-6 && s[2].abs() < 1e-6 && (s[32] - 3.0).abs() < 1e-5);
    }
}
