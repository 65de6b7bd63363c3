//! KPConv inputs (reference section 3.1): a pyramid of grid subsamplings from the first cell,
//! doubling, with radius neighbours per level (conv radius = 2.5 cells), pooling neighbours
//! from each level into the next, nearest-upsampling indices back, all truncated to neighbour
//! limits and padded with a shadow index (= the level's point count), as `batch_neighbors` does.

use crate::geom::grid::grid_subsample;
#[cfg(test)]
use crate::geom::voxel::d2;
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

/// Points bucketed by counting sort into a dense box of cubic cells with a one-cell margin.
/// Cells are numbered z fastest, so the z-neighbours of a column are one contiguous run of
/// `items`: a 27-cell stencil is 9 slices found by array reads, no hashing. A sample's cloud lies in an 8 m sphere, so the finest level's box is under a
/// hundred thousand cells.
struct DenseGrid {
    inv: f32,
    lo: [f32; 3],
    /// Cells per axis, margins included.
    dims: [usize; 3],
    /// start[c]..start[c + 1] is cell c's run of `items`.
    start: Vec<u32>,
    items: Vec<u32>,
    /// The points in `items` order as [x, y, z, index bits], so gathering a run is one copy.
    packed: Vec<[f32; 4]>,
}

/// Most cells a dense grid may have; past it the cloud is not a sample's (a bug upstream).
const MAX_CELLS: usize = 1 << 25;

impl DenseGrid {
    /// Grid of cell `cell_m` over `pts`, sized to also hold `queries` with a cell around.
    fn build(cell_m: f32, pts: &[[f32; 3]], queries: &[[f32; 3]]) -> DenseGrid {
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in pts.iter().chain(queries) {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if !lo[0].is_finite() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let inv = 1.0 / cell_m;
        let mut dims = [0usize; 3];
        for a in 0..3 {
            dims[a] = ((hi[a] - lo[a]) * inv) as usize + 3;
        }
        assert!(
            dims.iter().product::<usize>() <= MAX_CELLS,
            "a sample cloud spans {dims:?} cells of {cell_m} m: its points are not cropped"
        );
        let mut g = DenseGrid {
            inv,
            lo,
            dims,
            start: vec![],
            items: vec![],
            packed: vec![],
        };
        let cells: Vec<u32> = pts.iter().map(|p| g.cell(*p)).collect();
        (g.start, g.items) = bucket(&cells, g.dims.iter().product());
        g.packed = g
            .items
            .iter()
            .map(|&i| pts[i as usize])
            .zip(&g.items)
            .map(|(p, &i)| [p[0], p[1], p[2], f32::from_bits(i)])
            .collect();
        g
    }
    #[inline]
    fn cell(&self, p: [f32; 3]) -> u32 {
        let i = |a: usize| ((p[a] - self.lo[a]) * self.inv) as usize + 1;
        ((i(0) * self.dims[1] + i(1)) * self.dims[2] + i(2)) as u32
    }
    /// The nine z-runs of the 27 cells around cell `c` (an interior cell).
    #[inline]
    fn stencil(&self, c: usize) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let (sx, sy) = (self.dims[1] * self.dims[2], self.dims[2]);
        (0..9).map(move |m| {
            let b = c + (m / 3) * sx + (m % 3) * sy - sx - sy;
            self.start[b - 1] as usize..self.start[b + 2] as usize
        })
    }
    /// Visits `queries` grouped by cell: `f(the queries of one cell, the candidates of its
    /// 27-cell stencil)`. Candidates are gathered once per cell into one contiguous array, so
    /// each query's distance loop runs over contiguous memory.
    fn groups(
        &self,
        pts: &[[f32; 3]],
        queries: &[[f32; 3]],
        mut f: impl FnMut(&[u32], &Candidates),
    ) {
        // Queries that are the points themselves are already bucketed.
        let owned;
        let (qstart, qitems) = if std::ptr::eq(pts, queries) {
            (&self.start, &self.items)
        } else {
            let cells: Vec<u32> = queries.iter().map(|q| self.cell(*q)).collect();
            owned = bucket(&cells, self.start.len() - 1);
            (&owned.0, &owned.1)
        };
        let mut cand = Candidates::default();
        for c in 0..qstart.len() - 1 {
            let members = &qitems[qstart[c] as usize..qstart[c + 1] as usize];
            if members.is_empty() {
                continue;
            }
            cand.gather(self, self.stencil(c));
            f(members, &cand);
        }
    }
}

/// Counting sort of item indices by cell: (start offsets, items), stable within a cell.
fn bucket(cells: &[u32], n_cells: usize) -> (Vec<u32>, Vec<u32>) {
    // Inclusive prefix counts, then items placed from the back: each cell's counter ends at
    // the cell's first slot, so no second offsets array is needed.
    let mut start = vec![0u32; n_cells + 1];
    for &c in cells {
        start[c as usize] += 1;
    }
    let mut sum = 0;
    for v in start.iter_mut() {
        sum += *v;
        *v = sum;
    }
    let mut items = vec![0u32; cells.len()];
    for (i, &c) in cells.iter().enumerate().rev() {
        start[c as usize] -= 1;
        items[start[c as usize] as usize] = i as u32;
    }
    (start, items)
}

/// The candidate points of one cell group, contiguous as [x, y, z, index bits].
#[derive(Default)]
struct Candidates(Vec<[f32; 4]>);

impl Candidates {
    fn gather(&mut self, grid: &DenseGrid, runs: impl Iterator<Item = std::ops::Range<usize>>) {
        self.0.clear();
        for r in runs {
            self.0.extend_from_slice(&grid.packed[r]);
        }
    }
    /// Squared distances of every candidate to `q`, into `d`.
    fn distances(&self, q: [f32; 3], d: &mut Vec<f32>) {
        d.clear();
        d.extend(self.0.iter().map(|p| {
            let (a, b, c) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
            a * a + b * b + c * c
        }));
    }
}

impl DenseGrid {
    /// For every query, its neighbours among `pts` (the points this grid holds) within `r` (at
    /// most a cell); beyond `limit`, the closest `limit` (ties by index). Order does not matter
    /// to a KPConv sum, so lists under the limit stay unsorted. Row-major [queries x limit],
    /// padded with `pts.len()`.
    fn radius_lists(
        &self,
        pts: &[[f32; 3]],
        queries: &[[f32; 3]],
        r: f32,
        limit: usize,
    ) -> Vec<u32> {
        let shadow = pts.len() as u32;
        let mut out = vec![shadow; queries.len() * limit];
        let r2 = r * r;
        let mut buf: Vec<(u32, f32)> = Vec::new();
        self.groups(pts, queries, |members, cand| {
            for &qi in members {
                let qi = qi as usize;
                // Distances and a branch-free compaction in one pass: about half the
                // candidates pass, so a branch per candidate would mispredict half the time.
                let q = queries[qi];
                buf.resize(cand.0.len(), (0, 0.0));
                let mut n = 0;
                for p in &cand.0 {
                    let (a, b, c) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                    let dj = a * a + b * b + c * c;
                    buf[n] = (p[3].to_bits(), dj);
                    n += (dj <= r2) as usize;
                }
                buf.truncate(n);
                if buf.len() > limit && limit > 0 {
                    buf.select_nth_unstable_by(limit - 1, |a, b| {
                        a.1.total_cmp(&b.1).then(a.0.cmp(&b.0))
                    });
                    buf.truncate(limit);
                }
                for (k, (j, _)) in buf.iter().enumerate() {
                    out[qi * limit + k] = *j;
                }
            }
        });
        out
    }

    /// Number of points within `r` of every query (for calibration).
    fn radius_counts(&self, pts: &[[f32; 3]], queries: &[[f32; 3]], r: f32) -> Vec<usize> {
        let mut out = vec![0; queries.len()];
        let mut d = Vec::new();
        self.groups(pts, queries, |members, cand| {
            for &qi in members {
                cand.distances(queries[qi as usize], &mut d);
                out[qi as usize] = d.iter().filter(|&&x| x <= r * r).count();
            }
        });
        out
    }

    /// Nearest point of `pts` to every query (ties by index), exact: a point outside a query's
    /// 27-cell stencil is at least a cell away, so a candidate nearer than a cell settles it;
    /// otherwise every point is searched. On a grid at the coarse spacing that fallback needs a
    /// fine point with no coarse point within one spacing; it never happened in 40 samples.
    fn nearest_lists(&self, pts: &[[f32; 3]], queries: &[[f32; 3]]) -> Vec<u32> {
        let mut out = vec![pts.len() as u32; queries.len()];
        if pts.is_empty() {
            return out;
        }
        let cell2 = 1.0 / (self.inv * self.inv);
        let argmin = |cand: &Candidates, q: [f32; 3], d: &mut Vec<f32>| {
            cand.distances(q, d);
            // Two passes that vectorise instead of one with a data-dependent branch.
            let m = d.iter().fold(f32::INFINITY, |a, &b| a.min(b));
            let j = cand
                .0
                .iter()
                .zip(d.iter())
                .filter(|x| *x.1 == m)
                .map(|x| x.0[3].to_bits())
                .min()
                .unwrap_or(u32::MAX);
            (j, m)
        };
        let mut d = Vec::new();
        let mut all = Candidates::default();
        self.groups(pts, queries, |members, cand| {
            for &qi in members {
                let q = queries[qi as usize];
                let mut best = argmin(cand, q, &mut d);
                if best.1 >= cell2 {
                    if all.0.is_empty() {
                        all.gather(self, std::iter::once(0..self.items.len()));
                    }
                    best = argmin(&all, q, &mut d);
                }
                out[qi as usize] = best.0;
            }
        });
        out
    }
}

/// Builds the pyramid over `points` (already subsampled at `first_dl`). One grid per level, at
/// the level's radius, serves its neighbours and its pooling lists into the next level; the
/// upsampling into the next level searches a grid at the coarse spacing.
pub fn build(
    points: Vec<[f32; 3]>,
    first_dl: f32,
    conv_radius: f32,
    limits: &Limits,
) -> Vec<Level> {
    let n_levels = limits.neighbors.len();
    let mut levels: Vec<Level> = Vec::with_capacity(n_levels);
    let mut pts = points;
    let mut grid = DenseGrid::build(conv_radius * first_dl, &pts, &[]);
    for l in 0..n_levels {
        let dl = first_dl * (1u32 << l) as f32;
        let r = conv_radius * dl;
        let limit = limits.neighbors[l];
        let neighbors = grid.radius_lists(&pts, &pts, r, limit);
        let mut level = Level {
            dl,
            radius: r,
            neighbors,
            limit,
            ..Default::default()
        };
        if l + 1 < n_levels {
            let next = grid_subsample(&pts, 2.0 * dl, 0.0, f32::INFINITY);
            let pool_limit = limits.pools[l];
            level.pools = grid.radius_lists(&pts, &next, r, pool_limit);
            level.pool_limit = pool_limit;
            // Nearest coarse point of every fine point, on a grid of the coarse spacing (about
            // one coarse point per cell, so a query weighs a dozen candidates).
            level.upsamples = DenseGrid::build(2.0 * dl, &next, &pts).nearest_lists(&next, &pts);
            grid = DenseGrid::build(2.0 * r, &next, &[]);
            level.points = std::mem::replace(&mut pts, next);
        } else {
            level.points = std::mem::take(&mut pts);
        }
        levels.push(level);
    }
    levels
}

/// Neighbourhood sizes of every level without limits (for calibration).
pub fn sizes(
    points: &[[f32; 3]],
    first_dl: f32,
    conv_radius: f32,
    n_levels: usize,
) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
    let mut pts = points.to_vec();
    let (mut nb, mut pl) = (Vec::new(), Vec::new());
    for l in 0..n_levels {
        let dl = first_dl * (1u32 << l) as f32;
        let r = conv_radius * dl;
        let grid = DenseGrid::build(r, &pts, &[]);
        nb.push(grid.radius_counts(&pts, &pts, r));
        if l + 1 < n_levels {
            let next = grid_subsample(&pts, 2.0 * dl, 0.0, f32::INFINITY);
            pl.push(grid.radius_counts(&pts, &next, r));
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
    let mut v: Vec<(u32, f32)> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| (i as u32, d2(*p, q)))
        .filter(|x| x.1 <= r * r)
        .collect();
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
        let raw: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                [
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(0.0..1.0),
                ]
            })
            .collect();
        let pts = grid_subsample(&raw, 0.06, 0.0, f32::INFINITY);
        let limits = Limits {
            neighbors: vec![12, 30, 30],
            pools: vec![15, 30],
        };
        let lv = build(pts.clone(), 0.06, 2.5, &limits);
        assert_eq!(lv.len(), 3);
        for l in 0..3 {
            let p = &lv[l].points;
            for i in (0..p.len()).step_by(37) {
                let mut want: Vec<u32> = brute(p, p[i], lv[l].radius)
                    .into_iter()
                    .take(lv[l].limit)
                    .collect();
                let row = &lv[l].neighbors[i * lv[l].limit..(i + 1) * lv[l].limit];
                let mut got = row[..want.len()].to_vec();
                got.sort_unstable();
                want.sort_unstable();
                assert_eq!(
                    got, want,
                    "level {l} point {i}: the closest neighbours, as a set"
                );
                assert!(
                    row[want.len()..].iter().all(|&j| j == p.len() as u32),
                    "padding is the shadow index"
                );
            }
            if l < 2 {
                let next = &lv[l + 1].points;
                assert_eq!(lv[l].pools.len(), next.len() * lv[l].pool_limit);
                for (i, &u) in lv[l].upsamples.iter().enumerate().step_by(53) {
                    let best = (0..next.len())
                        .min_by(|a, b| d2(next[*a], p[i]).total_cmp(&d2(next[*b], p[i])))
                        .unwrap_or(0);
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
