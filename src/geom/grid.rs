//! Neighbour search over points bucketed in cubic cells: `Grid` for radius and nearest
//! queries, `Reach` for the one-lookup test that nothing is near; and the barycentre
//! subsampling of a cloud on such cells.

use super::voxel::{KeyMap, cell, d2, pack};

/// The cells within one cell of some point: one lookup tells that a query has no point within
/// one cell size, where `Grid::nearest` looks up 27 cells. (A point within one cell size of a
/// query lies in the query's cell or a neighbour of it.)
pub(crate) struct Reach {
    inv: f32,
    cells: KeyMap<()>,
}

impl Reach {
    pub fn new(cell_m: f32, pts: &[[f32; 3]]) -> Reach {
        let inv = 1.0 / cell_m;
        let mut cells = KeyMap::default();
        for p in pts {
            let c = cell(*p, inv);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        cells.insert(pack([c[0] + dx, c[1] + dy, c[2] + dz]), ());
                    }
                }
            }
        }
        Reach { inv, cells }
    }
    /// False when no point is within one cell size of `q`.
    #[inline]
    pub fn may_reach(&self, q: [f32; 3]) -> bool {
        !self.cells.is_empty() && self.cells.contains_key(&pack(cell(q, self.inv)))
    }
}

/// Points bucketed in cubic cells for radius and nearest-neighbour queries. Built at once
/// (`build`: one flat index array, no allocation per cell) or grown point by point (`new` +
/// `insert`, for the SLAM map's ICP targets).
pub(crate) struct Grid {
    inv: f32,
    /// Built grids: cell -> range of `items`.
    flat: KeyMap<(u32, u32)>,
    items: Vec<u32>,
    /// Grown grids: cell -> its points.
    cells: KeyMap<Vec<u32>>,
}

impl Grid {
    pub fn new(cell_m: f32) -> Grid {
        Grid {
            inv: 1.0 / cell_m,
            flat: KeyMap::default(),
            items: vec![],
            cells: KeyMap::default(),
        }
    }
    pub fn cell_m(&self) -> f32 {
        1.0 / self.inv
    }
    pub fn build(cell_m: f32, pts: &[[f32; 3]]) -> Grid {
        let inv = 1.0 / cell_m;
        let mut keyed: Vec<(u64, u32)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (pack(cell(*p, inv)), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut flat = KeyMap::default();
        flat.reserve(keyed.len() / 4);
        let mut lo = 0;
        while lo < keyed.len() {
            let mut hi = lo + 1;
            while hi < keyed.len() && keyed[hi].0 == keyed[lo].0 {
                hi += 1;
            }
            flat.insert(keyed[lo].0, (lo as u32, (hi - lo) as u32));
            lo = hi;
        }
        Grid {
            inv,
            flat,
            items: keyed.into_iter().map(|k| k.1).collect(),
            cells: KeyMap::default(),
        }
    }
    pub fn insert(&mut self, p: [f32; 3], i: u32) {
        self.cells
            .entry(pack(cell(p, self.inv)))
            .or_default()
            .push(i);
    }
    #[inline]
    fn cell_items(&self, key: u64) -> &[u32] {
        if let Some(&(a, n)) = self.flat.get(&key) {
            return &self.items[a as usize..(a + n) as usize];
        }
        self.cells.get(&key).map(|v| v.as_slice()).unwrap_or(&[])
    }
    /// Calls `f` with every point index within `r` (at most one cell size) of `q`.
    pub fn for_each_within(
        &self,
        pts: &[[f32; 3]],
        q: [f32; 3],
        r: f32,
        mut f: impl FnMut(u32, f32),
    ) {
        let c = cell(q, self.inv);
        let r2 = r * r;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &i in self.cell_items(pack([c[0] + dx, c[1] + dy, c[2] + dz])) {
                        let d = d2(pts[i as usize], q);
                        if d <= r2 {
                            f(i, d);
                        }
                    }
                }
            }
        }
    }
    /// Nearest point within `r` (at most one cell size), searching the query's own cell first and
    /// skipping neighbour cells that cannot hold anything closer.
    pub fn nearest(&self, pts: &[[f32; 3]], q: [f32; 3], r: f32) -> Option<(u32, f32)> {
        let s = self.cell_m();
        let c = cell(q, self.inv);
        let mut best = (u32::MAX, r * r);
        for &i in self.cell_items(pack(c)) {
            let d = d2(pts[i as usize], q);
            if d < best.1 {
                best = (i, d);
            }
        }
        let lo = [c[0] as f32 * s, c[1] as f32 * s, c[2] as f32 * s];
        for dx in -1i32..=1 {
            for dy in -1i32..=1 {
                for dz in -1i32..=1 {
                    if dx == 0 && dy == 0 && dz == 0 {
                        continue;
                    }
                    // Distance from q to the neighbour cell's box.
                    let gap = |d: i32, k: usize| match d {
                        -1 => q[k] - lo[k],
                        1 => lo[k] + s - q[k],
                        _ => 0.0,
                    };
                    let g2 = gap(dx, 0).powi(2) + gap(dy, 1).powi(2) + gap(dz, 2).powi(2);
                    if g2 >= best.1 {
                        continue;
                    }
                    for &i in self.cell_items(pack([c[0] + dx, c[1] + dy, c[2] + dz])) {
                        let d = d2(pts[i as usize], q);
                        if d < best.1 {
                            best = (i, d);
                        }
                    }
                }
            }
        }
        (best.0 != u32::MAX).then_some(best)
    }
    /// Nearest point at any distance up to `rings` cells away (growing shells), exact: a shell
    /// is only trusted once the best distance is inside the searched cube.
    pub fn nearest_far(&self, pts: &[[f32; 3]], q: [f32; 3], rings: i32) -> Option<(u32, f32)> {
        let c = cell(q, self.inv);
        let s = self.cell_m();
        let mut best = (u32::MAX, f32::INFINITY);
        for k in 0..=rings {
            for dx in -k..=k {
                for dy in -k..=k {
                    for dz in -k..=k {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != k {
                            continue;
                        }
                        for &i in self.cell_items(pack([c[0] + dx, c[1] + dy, c[2] + dz])) {
                            let d = d2(pts[i as usize], q);
                            if d < best.1 {
                                best = (i, d);
                            }
                        }
                    }
                }
            }
            // Everything within k cells of q's cell is searched: distance k*s from q is covered.
            if best.1 <= (k as f32 * s).powi(2) {
                break;
            }
        }
        (best.0 != u32::MAX).then_some(best)
    }
}

/// Barycentres of the points in each `dl` cell, in first-seen cell order (deterministic).
pub(crate) fn grid_subsample(
    pts: &[[f32; 3]],
    dl: f32,
    min_range: f32,
    max_range: f32,
) -> Vec<[f32; 3]> {
    let inv = 1.0 / dl;
    let mut index: KeyMap<u32> = KeyMap::default();
    let mut acc: Vec<([f64; 3], u32)> = Vec::new();
    let (r0, r1) = (min_range * min_range, max_range * max_range);
    for p in pts {
        let r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        if !(r2 >= r0 && r2 <= r1) {
            continue;
        }
        let k = pack(cell(*p, inv));
        let i = *index.entry(k).or_insert_with(|| {
            acc.push(([0.0; 3], 0));
            (acc.len() - 1) as u32
        }) as usize;
        let a = &mut acc[i];
        for d in 0..3 {
            a.0[d] += p[d] as f64;
        }
        a.1 += 1;
    }
    acc.iter()
        .map(|(s, n)| {
            [
                (s[0] / *n as f64) as f32,
                (s[1] / *n as f64) as f32,
                (s[2] / *n as f64) as f32,
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn reach_turns_away_only_queries_with_nothing_near() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut pt = || {
            [
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-1.0..1.0),
            ]
        };
        let pts: Vec<[f32; 3]> = (0..200).map(|_| pt()).collect();
        let queries: Vec<[f32; 3]> = (0..20000).map(|_| pt()).collect();
        let (r, reach) = (0.1, Reach::new(0.1, &pts));
        let mut turned_away = 0;
        for q in queries {
            let near = pts.iter().any(|p| d2(*p, q) <= r * r);
            if !reach.may_reach(q) {
                assert!(!near, "{q:?} has a point within {r}");
                turned_away += 1;
            }
        }
        assert!(turned_away > 15000, "only {turned_away} turned away");
        assert!(!Reach::new(0.1, &[]).may_reach([0.0; 3]));
    }

    #[test]
    fn grid_nearest_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                [
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-1.0..1.0),
                ]
            })
            .collect();
        let g = Grid::build(0.25, &pts);
        for _ in 0..500 {
            let q = [
                rng.random_range(-2.5..2.5),
                rng.random_range(-2.5..2.5),
                rng.random_range(-1.2..1.2),
            ];
            let brute = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i as u32, d2(*p, q)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let (bi, bd) = brute.expect("points");
            match g.nearest(&pts, q, 0.25) {
                Some((i, d)) => {
                    assert!((d - bd).abs() < 1e-9 && (i == bi || (d - bd).abs() < 1e-9))
                }
                None => assert!(bd > 0.25f32 * 0.25),
            }
            let (i, d) = g.nearest_far(&pts, q, 8).expect("far");
            assert!((d - bd).abs() < 1e-9, "{i} {d} {bi} {bd}");
            let mut n = 0;
            g.for_each_within(&pts, q, 0.2, |_, _| n += 1);
            assert_eq!(n, pts.iter().filter(|p| d2(**p, q) <= 0.04).count());
        }
    }
}
