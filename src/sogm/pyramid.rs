//! KPConv inputs (reference section 3.1): a pyramid of grid subsamplings from the first cell,
//! doubling, with radius neighbours per level (conv radius = 2.5 cells), pooling neighbours
//! from each level into the next, nearest-upsampling indices back, all truncated to neighbour
//! limits and padded with a shadow index (= the level's point count), as `batch_neighbors` does.

use crate::slam::frame::grid_subsample;
use crate::slam::map::{Grid, d2};
use serde::{Deserialize, Serialize};

/// One level of the pyramid.
#[derive(Debug, Clone, Default)]
pub struct Level {
    pub dl: f32,
    pub radius: f32,
    pub points: Vec<[f32; 3]>,
    /// Row-major [points.len() x limit]; shadow index = points.len().
    pub neighbors: Vec<u32>,
    pub limit: usize,
    /// Row-major [next level's points x pool_limit] into this level (empty at the last level).
    pub pools: Vec<u32>,
    pub pool_limit: usize,
    /// For each point of this level, its nearest point of the next level (empty at the last).
    pub upsamples: Vec<u32>,
}

/// Neighbour limits per level: convolution neighbours and pooling neighbours.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub neighbors: Vec<usize>,
    pub pools: Vec<usize>,
}

/// For every query, its neighbours among `pts` within `r` (at most one grid cell); beyond
/// `limit`, the closest `limit` (ties by index). Order does not matter to a KPConv sum, so lists
/// under the limit stay unsorted. Row-major [queries x limit], padded with `pts.len()`.
fn radius_lists(grid: &Grid, pts: &[[f32; 3]], queries: &[[f32; 3]], r: f32, limit: usize) -> Vec<u32> {
    let shadow = pts.len() as u32;
    let mut out = vec![shadow; queries.len() * limit];
    let r2 = r * r;
    let mut buf: Vec<(u32, f32)> = Vec::new();
    grid.batched(queries, |qi, cells| {
        buf.clear();
        let q = queries[qi];
        for c in cells {
            for &i in *c {
                let d = d2(pts[i as usize], q);
                if d <= r2 {
                    buf.push((i, d));
                }
            }
        }
        if buf.len() > limit && limit > 0 {
            buf.select_nth_unstable_by(limit - 1, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            buf.truncate(limit);
        }
        for (k, (j, _)) in buf.iter().enumerate() {
            out[qi * limit + k] = *j;
        }
    });
    out
}

/// Nearest point of `pts` to every query within `r` (one grid cell), else the shadow index.
fn nearest_lists(grid: &Grid, pts: &[[f32; 3]], queries: &[[f32; 3]], r: f32) -> Vec<u32> {
    let mut out = vec![pts.len() as u32; queries.len()];
    grid.batched(queries, |qi, cells| {
        let q = queries[qi];
        let mut best = (u32::MAX, r * r);
        for c in cells {
            for &i in *c {
                let d = d2(pts[i as usize], q);
                if d < best.1 || (d == best.1 && i < best.0) {
                    best = (i, d);
                }
            }
        }
        if best.0 != u32::MAX {
            out[qi] = best.0;
        }
    });
    out
}

/// Builds the pyramid over `points` (already subsampled at `first_dl`).
pub fn build(points: Vec<[f32; 3]>, first_dl: f32, conv_radius: f32, limits: &Limits) -> Vec<Level> {
    let n_levels = limits.neighbors.len();
    let mut levels: Vec<Level> = Vec::with_capacity(n_levels);
    let mut pts = points;
    for l in 0..n_levels {
        let dl = first_dl * (1u32 << l) as f32;
        let r = conv_radius * dl;
        let grid = Grid::build(r, &pts);
        let limit = limits.neighbors[l];
        let neighbors = radius_lists(&grid, &pts, &pts, r, limit);
        let mut level = Level { dl, radius: r, points: pts.clone(), neighbors, limit, ..Default::default() };
        if l + 1 < n_levels {
            let next = grid_subsample(&pts, 2.0 * dl, 0.0, f32::INFINITY);
            let pool_limit = limits.pools[l];
            level.pools = radius_lists(&grid, &pts, &next, r, pool_limit);
            level.pool_limit = pool_limit;
            // Nearest coarse point of every fine point: coarse points are barycentres of 2·dl
            // cells, so one lies within a cell diagonal; search twice the radius.
            let ngrid = Grid::build(2.0 * r, &next);
            level.upsamples = nearest_lists(&ngrid, &next, &pts, 2.0 * r);
            levels.push(level);
            pts = next;
        } else {
            levels.push(level);
        }
    }
    levels
}

/// Neighbourhood sizes of every level without limits (for calibration).
pub fn sizes(points: &[[f32; 3]], first_dl: f32, conv_radius: f32, n_levels: usize) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
    let mut pts = points.to_vec();
    let (mut nb, mut pl) = (Vec::new(), Vec::new());
    for l in 0..n_levels {
        let dl = first_dl * (1u32 << l) as f32;
        let r = conv_radius * dl;
        let grid = Grid::build(r, &pts);
        let mut s = Vec::with_capacity(pts.len());
        for p in &pts {
            let mut n = 0;
            grid.for_each_within(&pts, *p, r, |_, _| n += 1);
            s.push(n);
        }
        nb.push(s);
        if l + 1 < n_levels {
            let next = grid_subsample(&pts, 2.0 * dl, 0.0, f32::INFINITY);
            let mut s = Vec::with_capacity(next.len());
            for p in &next {
                let mut n = 0;
                grid.for_each_within(&pts, *p, r, |_, _| n += 1);
                s.push(n);
            }
            pl.push(s);
            pts = next;
        }
    }
    (nb, pl)
}

/// The `q` quantile of a list of sizes (at least 1).
pub fn quantile(mut v: Vec<usize>, q: f32) -> usize {
    if v.is_empty() {
        return 1;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f32 * q).round() as usize].max(1)
}

/// Brute-force radius neighbours, for tests.
#[cfg(test)]
fn brute(pts: &[[f32; 3]], q: [f32; 3], r: f32) -> Vec<u32> {
    let mut v: Vec<(u32, f32)> = pts.iter().enumerate().map(|(i, p)| (i as u32, d2(*p, q))).filter(|x| x.1 <= r * r).collect();
    v.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    v.into_iter().map(|x| x.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn neighbour_lists_match_brute_force_and_are_padded() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let raw: Vec<[f32; 3]> = (0..4000).map(|_| [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(0.0..1.0)]).collect();
        let pts = grid_subsample(&raw, 0.06, 0.0, f32::INFINITY);
        let limits = Limits { neighbors: vec![12, 30, 30], pools: vec![15, 30] };
        let lv = build(pts.clone(), 0.06, 2.5, &limits);
        assert_eq!(lv.len(), 3);
        for l in 0..3 {
            let p = &lv[l].points;
            for i in (0..p.len()).step_by(37) {
                let mut want: Vec<u32> = brute(p, p[i], lv[l].radius).into_iter().take(lv[l].limit).collect();
                let row = &lv[l].neighbors[i * lv[l].limit..(i + 1) * lv[l].limit];
                let mut got = row[..want.len()].to_vec();
                got.sort_unstable();
                want.sort_unstable();
                assert_eq!(got, want, "level {l} point {i}: the closest neighbours, as a set");
                assert!(row[want.len()..].iter().all(|&j| j == p.len() as u32), "padding is the shadow index");
            }
            if l < 2 {
                let next = &lv[l + 1].points;
                assert_eq!(lv[l].pools.len(), next.len() * lv[l].pool_limit);
                for (i, &u) in lv[l].upsamples.iter().enumerate().step_by(53) {
                    let best = (0..next.len()).min_by(|a, b| d2(next[*a], p[i]).total_cmp(&d2(next[*b], p[i]))).unwrap_or(0);
                    assert!((d2(next[u as usize], p[i]) - d2(next[best], p[i])).abs() < 1e-9);
                }
            }
        }
        // Coarser levels have fewer points.
        assert!(lv[1].points.len() < lv[0].points.len() && lv[2].points.len() < lv[1].points.len());
    }

    #[test]
    fn quantile_picks_the_ninetieth_percentile() {
        assert_eq!(quantile((1..=100).collect(), 0.9), 90);
        assert_eq!(quantile(vec![], 0.9), 1);
    }
}
