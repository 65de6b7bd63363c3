//! Planes as [nx, ny, nz, d] with a unit normal: the RANSAC fit that finds the ground
//! (reference `dev_slam.py: extract_ground`), the signed distance to one, and the floor height
//! under a sensor from one sweep.

use rand::{Rng, SeedableRng};

/// RANSAC plane (3-point draws, most inliers within `thresh`) over the points `cand` of `pts`;
/// inliers are counted on a stride of at most 20 000 candidates. Deterministic for a seed.
pub(crate) fn ransac_plane(
    pts: &[[f32; 3]],
    cand: &[u32],
    draws: usize,
    thresh: f32,
    seed: u64,
) -> Option<[f32; 4]> {
    if cand.len() < 3 {
        return None;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<([f32; 4], usize)> = None;
    // Inliers are counted on a stride of the candidates: 100 draws over millions of points.
    let stride = (cand.len() / 20_000).max(1);
    for _ in 0..draws {
        let pick =
            |rng: &mut rand_chacha::ChaCha8Rng| pts[cand[rng.random_range(0..cand.len())] as usize];
        let (a, b, c) = (pick(&mut rng), pick(&mut rng), pick(&mut rng));
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if len < 1e-6 {
            continue;
        }
        let n = [n[0] / len, n[1] / len, n[2] / len];
        let plane = [n[0], n[1], n[2], -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2])];
        let count = cand
            .iter()
            .step_by(stride)
            .filter(|&&i| plane_dist(&plane, pts[i as usize]).abs() < thresh)
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((plane, count));
        }
    }
    best.map(|b| b.0)
}

/// Signed distance of `p` to the plane `pl`.
#[inline]
pub(crate) fn plane_dist(pl: &[f32; 4], p: [f32; 3]) -> f32 {
    pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] + pl[3]
}

/// The floor height below the sensor in one sweep (negative, m): the fullest 2 cm height bin
/// of the points 1 to 8 m away and at least 0.2 m below the sensor (a robot on a flat floor
/// sees most of its returns there on the floor). None without such points.
pub fn floor_below(pts: &[[f32; 3]], sensor: [f32; 3]) -> Option<f32> {
    const BIN: f32 = 0.02;
    let mut hist: std::collections::HashMap<i32, u32> = std::collections::HashMap::new();
    for p in pts.iter().step_by(4) {
        let (dx, dy, dz) = (p[0] - sensor[0], p[1] - sensor[1], p[2] - sensor[2]);
        let r2 = dx * dx + dy * dy;
        if !(1.0..=64.0).contains(&r2) || dz > -0.2 {
            continue;
        }
        *hist
            .entry(crate::geom::voxel::ffloor(dz / BIN))
            .or_default() += 1;
    }
    hist.into_iter()
        .max_by_key(|(b, n)| (*n, std::cmp::Reverse(*b)))
        .map(|(b, _)| (b as f32 + 0.5) * BIN)
}
