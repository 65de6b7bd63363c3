//! The point map: a voxel hash (3 cm cells, the first point of a cell is kept and its normal is
//! replaced when a better-scored one arrives; reference `pointmap.h: PointMap`) plus a coarse
//! index of a thinned subset that ICP searches for nearest neighbours.
//!
//! Keys and the neighbour grids are `geom::voxel` and `geom::grid`.

use crate::geom::grid::Grid;
use crate::geom::voxel::{KeyMap, cell, pack};

/// Block of a voxel and the voxel's slot in it.
#[inline]
fn block_of(c: [i32; 3]) -> ([i32; 3], usize) {
    let b = [c[0].div_euclid(3), c[1].div_euclid(3), c[2].div_euclid(3)];
    let l = [c[0] - b[0] * 3, c[1] - b[1] * 3, c[2] - b[2] * 3];
    (b, (l[0] * 9 + l[1] * 3 + l[2]) as usize)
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
