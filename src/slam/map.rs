//! The point map: a voxel hash (3 cm cells, the first point of a cell is kept and its normal is
//! replaced when a better-scored one arrives; reference `pointmap.h: PointMap`) plus a coarse
//! index of a thinned subset that ICP searches for nearest neighbours.
//!
//! Keys are three 21-bit cell coordinates packed in a u64 and hashed by one multiply, which is
//! what lets the ray tracer and the back-projection do hundreds of millions of lookups.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A multiply-shift hasher for packed voxel keys.
#[derive(Default, Clone, Copy)]
pub(crate) struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ *b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.0;
        self.0 ^= self.0 >> 32;
    }
}

pub(crate) type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

/// Packs integer cell coordinates (each within ±2^20) into one key.
#[inline]
pub(crate) fn pack(c: [i32; 3]) -> u64 {
    let m = (1u64 << 21) - 1;
    ((c[0] as u64 & m) << 42) | ((c[1] as u64 & m) << 21) | (c[2] as u64 & m)
}

/// Floor without a libm call (baseline x86-64 has no SSE4.1 rounding instruction).
#[inline]
pub(crate) fn ffloor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

#[inline]
pub(crate) fn cell(p: [f32; 3], inv: f32) -> [i32; 3] {
    [ffloor(p[0] * inv), ffloor(p[1] * inv), ffloor(p[2] * inv)]
}

#[inline]
pub(crate) fn d2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// Block of a voxel and the voxel's slot in it.
#[inline]
fn block_of(c: [i32; 3]) -> ([i32; 3], usize) {
    let b = [c[0].div_euclid(3), c[1].div_euclid(3), c[2].div_euclid(3)];
    let l = [c[0] - b[0] * 3, c[1] - b[1] * 3, c[2] - b[2] * 3];
    (b, (l[0] * 9 + l[1] * 3 + l[2]) as usize)
}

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

/// The SLAM / day map.
pub(crate) struct PointMap {
    pub dl: f32,
    pub pts: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub scores: Vec<f32>,
    /// Frame that created the point; -1 for points of the permanent map it started from.
    pub first_frame: Vec<i32>,
    /// Id in the permanent map for points that came from it, else -1.
    pub perm_id: Vec<i64>,
    /// Voxels in blocks of 3x3x3: a voxel's 27 neighbours lie in at most 8 blocks, so the ray
    /// tracer's neighbourhood test is a few cache lines instead of 27 random probes.
    blocks: KeyMap<[u32; 27]>,
    /// ICP targets: map points thinned to one per `reg_dl` cell, indexed by a coarse grid.
    reg_dl: f32,
    reg_voxels: KeyMap<()>,
    pub reg_pts: Vec<[f32; 3]>,
    pub reg_map: Vec<u32>,
    pub reg_grid: Grid,
}

impl PointMap {
    pub fn new(dl: f32, reg_dl: f32, search_m: f32) -> PointMap {
        PointMap {
            dl,
            pts: vec![],
            normals: vec![],
            scores: vec![],
            first_frame: vec![],
            perm_id: vec![],
            blocks: KeyMap::default(),
            reg_dl,
            reg_voxels: KeyMap::default(),
            reg_pts: vec![],
            reg_map: vec![],
            reg_grid: Grid::new(search_m),
        }
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// Index of the map point in voxel `c`.
    #[cfg(test)]
    pub fn voxel(&self, c: [i32; 3]) -> Option<u32> {
        let (b, l) = block_of(c);
        self.blocks
            .get(&pack(b))
            .map(|v| v[l])
            .filter(|&i| i != u32::MAX)
    }

    /// Calls `f` with every map point in the 3x3x3 voxel neighbourhood of voxel `c`.
    #[inline]
    pub fn for_each_neighbour(&self, c: [i32; 3], mut f: impl FnMut(u32)) {
        let lo = [
            (c[0] - 1).div_euclid(3),
            (c[1] - 1).div_euclid(3),
            (c[2] - 1).div_euclid(3),
        ];
        let hi = [
            (c[0] + 1).div_euclid(3),
            (c[1] + 1).div_euclid(3),
            (c[2] + 1).div_euclid(3),
        ];
        for bx in lo[0]..=hi[0] {
            for by in lo[1]..=hi[1] {
                for bz in lo[2]..=hi[2] {
                    let Some(v) = self.blocks.get(&pack([bx, by, bz])) else {
                        continue;
                    };
                    // Voxels of this block inside the neighbourhood.
                    let r = |b: i32, k: usize| {
                        ((c[k] - 1).max(b * 3) - b * 3)..=((c[k] + 1).min(b * 3 + 2) - b * 3)
                    };
                    for lx in r(bx, 0) {
                        for ly in r(by, 1) {
                            for lz in r(bz, 2) {
                                let i = v[(lx * 9 + ly * 3 + lz) as usize];
                                if i != u32::MAX {
                                    f(i);
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[inline]
    pub fn cell_of(&self, p: [f32; 3]) -> [i32; 3] {
        cell(p, 1.0 / self.dl)
    }

    /// Adds a point (world frame) with its normal and score. Returns true when a new voxel was
    /// created. Points with a score at most `min_reg_score` are mapped but never ICP targets.
    pub fn insert(
        &mut self,
        p: [f32; 3],
        n: [f32; 3],
        score: f32,
        frame: i32,
        perm_id: i64,
        min_reg_score: f32,
    ) -> bool {
        let (b, l) = block_of(self.cell_of(p));
        let slot = &mut self.blocks.entry(pack(b)).or_insert([u32::MAX; 27])[l];
        if *slot != u32::MAX {
            let i = *slot as usize;
            if score > self.scores[i] + 0.1 {
                self.normals[i] = n;
                self.scores[i] = score;
            }
            return false;
        }
        let i = self.pts.len() as u32;
        *slot = i;
        self.pts.push(p);
        self.normals.push(n);
        self.scores.push(score);
        self.first_frame.push(frame);
        self.perm_id.push(perm_id);
        if score > min_reg_score {
            let rk = pack(cell(p, 1.0 / self.reg_dl));
            if !self.reg_voxels.contains_key(&rk) {
                self.reg_voxels.insert(rk, ());
                self.reg_grid.insert(p, self.reg_pts.len() as u32);
                self.reg_pts.push(p);
                self.reg_map.push(i);
            }
        }
        true
    }

    /// Nearest ICP target of `q` within `r`: (map point index, squared distance).
    #[inline]
    pub fn nearest_target(&self, q: [f32; 3], r: f32) -> Option<(u32, f32)> {
        self.reg_grid
            .nearest(&self.reg_pts, q, r)
            .map(|(j, d)| (self.reg_map[j as usize], d))
    }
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

    #[test]
    fn map_keeps_first_point_per_voxel_and_best_normal() {
        let mut m = PointMap::new(0.03, 0.06, 0.25);
        assert!(m.insert([0.01, 0.01, 0.01], [0.0, 0.0, 1.0], 0.2, 0, -1, 0.1));
        assert!(!m.insert([0.02, 0.02, 0.02], [1.0, 0.0, 0.0], 0.5, 1, -1, 0.1));
        assert!(m.insert([0.04, 0.01, 0.01], [0.0, 0.0, 1.0], 0.9, 1, -1, 0.1));
        assert_eq!(m.len(), 2);
        assert_eq!(m.pts[0], [0.01, 0.01, 0.01]);
        assert_eq!(m.normals[0], [1.0, 0.0, 0.0]);
        // Both points are in the same 6 cm registration cell: one target.
        assert_eq!(m.reg_pts.len(), 1);
        assert_eq!(
            m.nearest_target([0.05, 0.0, 0.0], 0.2).map(|x| x.0),
            Some(0)
        );
    }

    #[test]
    fn neighbourhood_visits_exactly_the_27_voxels() {
        let mut m = PointMap::new(0.03, 0.06, 0.25);
        // One point in every voxel of a 7x7x7 cube around the origin, negative cells included.
        for x in -3..=3 {
            for y in -3..=3 {
                for z in -3..=3 {
                    m.insert(
                        [
                            (x as f32 + 0.5) * 0.03,
                            (y as f32 + 0.5) * 0.03,
                            (z as f32 + 0.5) * 0.03,
                        ],
                        [0.0, 0.0, 1.0],
                        0.5,
                        0,
                        -1,
                        0.1,
                    );
                }
            }
        }
        for c in [[0, 0, 0], [-1, 2, -3], [2, -2, 1], [-3, -3, -3]] {
            let mut got = Vec::new();
            m.for_each_neighbour(c, |i| got.push(i));
            got.sort();
            let mut want: Vec<u32> = Vec::new();
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(i) = m.voxel([c[0] + dx, c[1] + dy, c[2] + dz]) {
                            want.push(i);
                        }
                    }
                }
            }
            want.sort();
            assert_eq!(got, want, "{c:?}");
            assert!(got.iter().all(|&i| {
                let v = m.cell_of(m.pts[i as usize]);
                (0..3).all(|k| (v[k] - c[k]).abs() <= 1)
            }));
        }
    }
}
