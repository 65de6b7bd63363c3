//! Labels of day-map points from ray counts and the permanent map (reference section 1.6 step 3)
//! and their back-projection to frame points (step 4).

use super::AnnotateConfig;
use crate::geom::grid::{Grid, Reach};
use crate::geom::plane::{plane_dist, ransac_plane};
#[cfg(test)]
use crate::geom::voxel::d2;
use rayon::prelude::*;
use std::collections::HashSet;

use crate::geom::label::{DYNAMIC, GROUND, MOVABLE, PERMANENT, UNCERTAIN};

/// Fraction of observations in which a point was passed through; -2 under `min_rays`.
pub(crate) fn pass_ratio(seen: u32, passes: u32, min_rays: u32) -> f32 {
    if seen < min_rays.max(1) {
        -2.0
    } else {
        passes as f32 / seen as f32
    }
}

/// Ground points: RANSAC plane over points whose normal is within `vertical_deg` of vertical,
/// every point within `dist` of it, minus those within `remove` of a non-ground point
/// (reference `dev_slam.py: extract_ground`). Deterministic for a seed.
pub(crate) fn ground(
    pts: &[[f32; 3]],
    normals: &[[f32; 3]],
    cfg: &AnnotateConfig,
    seed: u64,
) -> (Vec<bool>, Option<[f32; 4]>) {
    let cosv = cfg.vertical_normal_ground_deg.to_radians().cos();
    let cand: Vec<u32> = (0..pts.len() as u32)
        .filter(|&i| normals[i as usize][2].abs() >= cosv)
        .collect();
    if cand.len() < 3 {
        return (vec![false; pts.len()], None);
    }
    let Some(plane) = ransac_plane(pts, &cand, cfg.ransac_draws, cfg.ground_dist_m, seed) else {
        return (vec![false; pts.len()], None);
    };
    let mut is_ground: Vec<bool> = pts
        .par_iter()
        .map(|p| plane_dist(&plane, *p).abs() < cfg.ground_dist_m)
        .collect();
    if cfg.ground_remove_m > 0.0 {
        let others: Vec<[f32; 3]> = pts
            .iter()
            .zip(&is_ground)
            .filter(|(_, g)| !**g)
            .map(|(p, _)| *p)
            .collect();
        let grid = Grid::build(cfg.ground_remove_m.max(0.01), &others);
        let r = cfg.ground_remove_m;
        is_ground
            .par_iter_mut()
            .zip(pts.par_iter())
            .for_each(|(g, p)| {
                if *g && grid.nearest(&others, *p, r).is_some() {
                    *g = false;
                }
            });
    }
    (is_ground, Some(plane))
}

/// Inputs of the labelling of one day map.
pub(crate) struct DayMap<'a> {
    pub pts: &'a [[f32; 3]],
    pub normals: &'a [[f32; 3]],
    pub perm_id: &'a [i64],
    pub seen: &'a [u32],
    pub passes: &'a [u32],
}

/// The current permanent map as the labelling needs it: ids, points and a grid of cell
/// `still_margin_m` over them, built once per run.
pub(crate) struct PermIndex<'a> {
    pub ids: HashSet<i64>,
    pub pts: &'a [[f32; 3]],
    pub grid: Grid,
}

impl<'a> PermIndex<'a> {
    pub fn new(ids: &[i64], pts: &'a [[f32; 3]], cfg: &AnnotateConfig) -> PermIndex<'a> {
        PermIndex {
            ids: ids.iter().copied().collect(),
            pts,
            grid: Grid::build(cfg.still_margin_m, pts),
        }
    }
}

/// The label of a day-map point from its ray counts alone, before the permanent and ground
/// tests: dynamic when mostly seen through, movable when mostly hit, else uncertain.
fn ray_label(seen: u32, passes: u32, cfg: &AnnotateConfig) -> i8 {
    let p = pass_ratio(seen, passes, cfg.min_rays);
    if p > cfg.dynamic_threshold {
        DYNAMIC
    } else if p >= 0.0 && 1.0 - p > cfg.movable_threshold {
        MOVABLE
    } else {
        UNCERTAIN
    }
}

/// Whether day-map point `i` is a permanent candidate: a point of the permanent map, or a new
/// point within the margin of it.
fn candidate(d: &DayMap, perm: &PermIndex, i: usize, margin: f32) -> bool {
    if d.perm_id[i] >= 0 {
        perm.ids.contains(&d.perm_id[i])
    } else {
        perm.grid.nearest(perm.pts, d.pts[i], margin).is_some()
    }
}

/// Labels every day-map point against the current permanent map.
pub(crate) fn label_map(d: &DayMap, perm: &PermIndex, cfg: &AnnotateConfig, seed: u64) -> Vec<i8> {
    let n = d.pts.len();
    let mut lab: Vec<i8> = (0..n)
        .map(|i| ray_label(d.seen[i], d.passes[i], cfg))
        .collect();
    // Permanent: points of the permanent map and new points within the margin of it, minus any
    // within the margin of a point that is neither (reference double_still_reproj).
    let margin = cfg.still_margin_m;
    let cand: Vec<bool> = (0..n)
        .into_par_iter()
        .map(|i| candidate(d, perm, i, margin))
        .collect();
    let non: Vec<[f32; 3]> = (0..n).filter(|&i| !cand[i]).map(|i| d.pts[i]).collect();
    let ngrid = Grid::build(margin, &non);
    let still: Vec<bool> = (0..n)
        .into_par_iter()
        .map(|i| cand[i] && ngrid.nearest(&non, d.pts[i], margin).is_none())
        .collect();
    for i in 0..n {
        if still[i] {
            lab[i] = PERMANENT;
        }
    }
    let (g, _) = ground(d.pts, d.normals, cfg, seed);
    for i in 0..n {
        if g[i] {
            lab[i] = GROUND;
        }
    }
    lab
}

/// The permanent-map points a refinement removed: their ids and positions.
pub(crate) struct Removed {
    pub ids: HashSet<i64>,
    pub pts: Vec<[f32; 3]>,
}

/// Brings `lab`, the labels `label_map` gave a day map against an earlier permanent map, up to
/// date with `perm`, that map less the points `removed` (refinement only ever removes), and
/// returns the day-map points whose label changed. Equal to `label_map` against `perm` but
/// local: the ray and ground labels do not depend on the permanent map, and removing points
/// only turns candidates into non-candidates, so only points labelled permanent within the
/// margin of a removed point, or of a point that stopped being a candidate, can change, and they
/// fall back to their ray label.
pub(crate) fn relabel_after_removal(
    d: &DayMap,
    lab: &mut [i8],
    perm: &PermIndex,
    removed: &Removed,
    cfg: &AnnotateConfig,
) -> Vec<u32> {
    if removed.pts.is_empty() && removed.ids.is_empty() {
        return vec![];
    }
    let margin = cfg.still_margin_m;
    let rgrid = Grid::build(margin, &removed.pts);
    // Removals are few and a day map is millions of points: most are turned away by one lookup.
    let rreach = Reach::new(margin, &removed.pts);
    let near_removed = |i: usize| {
        (d.perm_id[i] >= 0 && removed.ids.contains(&d.perm_id[i]))
            || (rreach.may_reach(d.pts[i])
                && rgrid.nearest(&removed.pts, d.pts[i], margin).is_some())
    };
    // Points that stopped being candidates are all near a removed point (their candidate test
    // found one there before); points that never were cannot be near a point still labelled
    // permanent, or it would not be.
    let (near, lost): (Vec<bool>, Vec<bool>) = (0..d.pts.len())
        .into_par_iter()
        .map(|i| {
            let near = near_removed(i);
            (near, near && !candidate(d, perm, i, margin))
        })
        .unzip();
    let non: Vec<[f32; 3]> = (0..d.pts.len())
        .filter(|&i| lost[i])
        .map(|i| d.pts[i])
        .collect();
    let ngrid = Grid::build(margin, &non);
    let nreach = Reach::new(margin, &non);
    let changed: Vec<u32> = (0..d.pts.len())
        .into_par_iter()
        .filter(|&i| {
            lab[i] == PERMANENT
                && ((near[i] && lost[i])
                    || (nreach.may_reach(d.pts[i])
                        && ngrid.nearest(&non, d.pts[i], margin).is_some()))
        })
        .map(|i| i as u32)
        .collect();
    let mut out = Vec::with_capacity(changed.len());
    for i in changed {
        let l = ray_label(d.seen[i as usize], d.passes[i as usize], cfg);
        if l != lab[i as usize] {
            lab[i as usize] = l;
            out.push(i);
        }
    }
    out
}

/// Index of the nearest day-map point of every world point (-1 when none within `rings` cells).
#[cfg(test)]
pub(crate) fn nearest_points(
    grid: &Grid,
    map_pts: &[[f32; 3]],
    world: &[[f32; 3]],
    rings: i32,
) -> Vec<i32> {
    world
        .par_iter()
        .with_min_len(4096)
        .map(|q| {
            grid.nearest_far(map_pts, *q, rings)
                .map(|(i, _)| i as i32)
                .unwrap_or(-1)
        })
        .collect()
}

/// Brute-force nearest neighbour, for tests.
#[cfg(test)]
pub(crate) fn brute_nearest(pts: &[[f32; 3]], q: [f32; 3]) -> usize {
    (0..pts.len())
        .min_by(|a, b| d2(pts[*a], q).total_cmp(&d2(pts[*b], q)))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ground_plane_is_found_and_walls_are_not_ground() {
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                pts.push([
                    i as f32 * 0.05,
                    j as f32 * 0.05,
                    0.003 * ((i * 7 + j) % 3) as f32,
                ]);
                nrm.push([0.0, 0.0, 1.0]);
            }
        }
        for i in 0..100 {
            for j in 1..80 {
                pts.push([i as f32 * 0.05, 5.0, j as f32 * 0.025]);
                nrm.push([0.0, -1.0, 0.0]);
            }
        }
        let cfg = AnnotateConfig {
            ground_remove_m: 0.0,
            ..Default::default()
        };
        let (g, plane) = ground(&pts, &nrm, &cfg, 1);
        let plane = plane.expect("plane");
        assert!(plane[2].abs() > 0.999);
        assert!(g[..10_000].iter().all(|x| *x));
        // Wall points clear of the band are not ground; those inside it are.
        for (p, g) in pts[10_000..].iter().zip(&g[10_000..]) {
            if p[2] > cfg.ground_dist_m + 0.01 {
                assert!(!*g, "{p:?}");
            } else if p[2] < cfg.ground_dist_m - 0.01 {
                assert!(*g, "{p:?}");
            }
        }
    }

    #[test]
    fn labels_follow_the_reference_rules() {
        let pts = [
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [2.0, 0.0, 1.0],
            [3.0, 0.0, 1.0],
            [3.05, 0.0, 1.0],
            [5.0, 0.0, 1.0],
        ];
        let normals = [[1.0, 0.0, 0.0]; 6];
        let perm_id = [7, -1, -1, -1, -1, 9];
        let seen = [20, 20, 20, 5, 20, 20];
        let passes = [19, 2, 10, 0, 1, 0];
        let d = DayMap {
            pts: &pts,
            normals: &normals,
            perm_id: &perm_id,
            seen: &seen,
            passes: &passes,
        };
        let cfg = AnnotateConfig::default();
        let p1 = [[0.0, 0.0, 1.0]];
        let l = label_map(&d, &PermIndex::new(&[7], &p1, &cfg), &cfg, 0);
        // 0: in the permanent map, permanent although seen through (refinement removes it, not labelling).
        // 1: occupied, not near the permanent map: movable. 2: half seen through: uncertain.
        // 3: too few rays: uncertain. 4: movable. 5: its id left the permanent map: movable.
        assert_eq!(
            l,
            vec![PERMANENT, MOVABLE, UNCERTAIN, UNCERTAIN, MOVABLE, MOVABLE]
        );
        let p2 = [[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]];
        let l2 = label_map(&d, &PermIndex::new(&[7], &p2, &cfg), &cfg, 0);
        // 3 and 4 are within 0.1 m of the permanent map but 3 is within 0.1 m of 4 and vice versa: both candidates.
        assert_eq!(l2[3], PERMANENT);
        assert_eq!(l2[4], PERMANENT);
    }

    #[test]
    fn relabelling_after_a_removal_equals_labelling_afresh() {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let cfg = AnnotateConfig::default();
        // A permanent map of 3000 points on a 3 x 3 m patch, a day map of those (with their ids)
        // plus 3000 new points, some near the permanent ones.
        let mut pts: Vec<[f32; 3]> = Vec::new();
        let mut perm_id = Vec::new();
        for k in 0..6000 {
            let p = [
                rng.random_range(0.0..3.0f32),
                rng.random_range(0.0..3.0f32),
                rng.random_range(0.2..1.5f32),
            ];
            pts.push(p);
            perm_id.push(if k < 3000 { k as i64 } else { -1 });
        }
        let normals = vec![[1.0, 0.0, 0.0]; pts.len()];
        let seen: Vec<u32> = (0..pts.len()).map(|_| rng.random_range(0..30)).collect();
        let passes: Vec<u32> = seen.iter().map(|&s| rng.random_range(0..=s)).collect();
        let d = DayMap {
            pts: &pts,
            normals: &normals,
            perm_id: &perm_id,
            seen: &seen,
            passes: &passes,
        };
        let ids0: Vec<i64> = (0..3000).collect();
        let before = label_map(&d, &PermIndex::new(&ids0, &pts[..3000], &cfg), &cfg, 3);
        assert!(before.iter().filter(|l| **l == PERMANENT).count() > 1000);
        // The refinement removes a patch of the permanent map and scattered points.
        let keep: Vec<usize> = (0..3000)
            .filter(|&k| !(pts[k][0] < 1.0 && pts[k][1] < 1.0) && k % 17 != 0)
            .collect();
        let ids1: Vec<i64> = keep.iter().map(|&k| k as i64).collect();
        let pts1: Vec<[f32; 3]> = keep.iter().map(|&k| pts[k]).collect();
        let removed = Removed {
            ids: (0..3000i64).filter(|k| !ids1.contains(k)).collect(),
            pts: (0..3000)
                .filter(|k| !keep.contains(k))
                .map(|k| pts[k])
                .collect(),
        };
        let perm1 = PermIndex::new(&ids1, &pts1, &cfg);
        let afresh = label_map(&d, &perm1, &cfg, 3);
        let mut lab = before.clone();
        let changed = relabel_after_removal(&d, &mut lab, &perm1, &removed, &cfg);
        assert_eq!(lab, afresh);
        let differ: Vec<u32> = (0..lab.len() as u32)
            .filter(|&i| before[i as usize] != afresh[i as usize])
            .collect();
        assert!(!differ.is_empty());
        assert_eq!(changed, differ);
        // Nothing removed: nothing to do.
        let mut same = afresh.clone();
        let none = Removed {
            ids: HashSet::new(),
            pts: vec![],
        };
        assert!(relabel_after_removal(&d, &mut same, &perm1, &none, &cfg).is_empty());
    }

    #[test]
    fn back_projection_matches_brute_force() {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let map: Vec<[f32; 3]> = (0..2000)
            .map(|_| {
                [
                    rng.random_range(0.0..3.0),
                    rng.random_range(0.0..3.0),
                    rng.random_range(0.0..1.0),
                ]
            })
            .collect();
        let q: Vec<[f32; 3]> = (0..300)
            .map(|_| {
                [
                    rng.random_range(0.0..3.0),
                    rng.random_range(0.0..3.0),
                    rng.random_range(0.0..1.0),
                ]
            })
            .collect();
        let g = Grid::build(0.1, &map);
        let nn = nearest_points(&g, &map, &q, 10);
        for (k, p) in q.iter().enumerate() {
            let b = brute_nearest(&map, *p);
            assert!((d2(map[nn[k] as usize], *p) - d2(map[b], *p)).abs() < 1e-9);
        }
    }
}
