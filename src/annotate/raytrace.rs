//! Ray tracing of frames against a day map (reference `polar_processing.cpp:
//! compare_map_to_frame`, section 1.6 step 2).
//!
//! A map point is *seen* by a frame when a frame point falls in its 3x3x3 voxel neighbourhood,
//! and *passed through* when it lies in front of the first return of the frame's polar cell that
//! contains it (one lidar ring by `phi_dl` in azimuth, the range shrunk by max(map_dl, r·θ_dl/2)).
//! Near-vertical surfaces hit at grazing angles are not passed through (the reference's guard
//! against eroding walls).

use super::AnnotateConfig;
use crate::geom::voxel::{cell, pack};
use crate::slam::map::PointMap;
use nalgebra::Isometry3;
use rayon::prelude::*;

/// Seen / passed-through counts per map point.
#[derive(Debug, Clone, Default)]
pub(crate) struct RayCounts {
    pub seen: Vec<u32>,
    pub passes: Vec<u32>,
    /// Map points examined for a pass (the work measure of the benchmark).
    pub checks: u64,
}

/// Four-quadrant arctangent with a 1e-5 rad error, a few times faster than `atan2`.
#[inline]
pub(crate) fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if mx == 0.0 {
        return 0.0;
    }
    let a = mn / mx;
    let s = a * a;
    // Minimax polynomial for atan on [0, 1] (Abramowitz-Stegun 4.4.49 form, error ~1e-5).
    let mut r =
        a * (0.999_866 + s * (-0.330_299_5 + s * (0.180_141 + s * (-0.085_133 + s * 0.020_835_1))));
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 { -r } else { r }
}

/// The frame's polar range image: minimum range per (ring, azimuth) cell.
struct Frustum {
    theta0: f32,
    theta_dl: f32,
    phi_dl: f32,
    n_theta: usize,
    n_phi: usize,
    range: Vec<f32>,
}

impl Frustum {
    #[inline]
    fn cell(&self, p: [f32; 3]) -> Option<(usize, f32)> {
        let rxy = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let rho = (rxy * rxy + p[2] * p[2]).sqrt();
        // Polar angle from +z.
        let theta = fast_atan2(rxy, p[2]);
        let it = (theta - self.theta0) / self.theta_dl + 0.5;
        // Truncation is the floor here: negative values were rejected.
        if !(it >= 0.0) || it as usize >= self.n_theta {
            return None;
        }
        let phi = fast_atan2(p[1], p[0]) + std::f32::consts::PI;
        let ip = ((phi / self.phi_dl) as usize).min(self.n_phi - 1);
        Some((it as usize * self.n_phi + ip, rho))
    }

    fn build(pts: &[[f32; 3]], cfg: &AnnotateConfig) -> Option<Frustum> {
        let mut thetas: Vec<f32> = pts
            .iter()
            .map(|p| fast_atan2((p[0] * p[0] + p[1] * p[1]).sqrt(), p[2]))
            .collect();
        if thetas.is_empty() {
            return None;
        }
        thetas.sort_by(f32::total_cmp);
        // Robust extremes of the vertical field of view (a few stray points do not stretch it).
        let lo = thetas[thetas.len() / 2000];
        let hi = thetas[thetas.len() - 1 - thetas.len() / 2000];
        let theta_dl = if cfg.lidar_lines > 1 {
            ((hi - lo) / (cfg.lidar_lines - 1) as f32).max(1e-4)
        } else {
            cfg.theta_dl_deg.to_radians()
        };
        let n_theta = (((hi - lo) / theta_dl).round() as usize + 1).max(1);
        let phi_dl = cfg.phi_dl_deg.to_radians();
        let n_phi = (std::f32::consts::TAU / phi_dl).ceil() as usize;
        let mut f = Frustum {
            theta0: lo,
            theta_dl,
            phi_dl,
            n_theta,
            n_phi,
            range: vec![0.0; n_theta * n_phi],
        };
        for p in pts {
            if let Some((c, rho)) = f.cell(*p) {
                let r = &mut f.range[c];
                if *r == 0.0 || rho < *r {
                    *r = rho;
                }
            }
        }
        Some(f)
    }
}

/// Map points grouped in 1 m cells and stored contiguously cell by cell (position, normal),
/// so a frame streams through the map near it instead of jumping around memory.
pub(crate) struct Buckets {
    /// (box min, box max, range in `order`).
    cells: Vec<([f32; 3], [f32; 3], std::ops::Range<usize>)>,
    /// Map point index of each slot, and slot of each map point.
    order: Vec<u32>,
    slot: Vec<u32>,
    pts: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
}

impl Buckets {
    pub fn new(map: &PointMap) -> Buckets {
        let mut keyed: Vec<(u64, u32)> = map
            .pts
            .iter()
            .enumerate()
            .map(|(i, p)| (pack(cell(*p, 1.0)), i as u32))
            .collect();
        keyed.sort_unstable();
        let order: Vec<u32> = keyed.iter().map(|k| k.1).collect();
        let mut slot = vec![0u32; map.len()];
        for (s, &i) in order.iter().enumerate() {
            slot[i as usize] = s as u32;
        }
        let pts: Vec<[f32; 3]> = order.iter().map(|&i| map.pts[i as usize]).collect();
        let normals: Vec<[f32; 3]> = order.iter().map(|&i| map.normals[i as usize]).collect();
        let mut cells = Vec::new();
        let mut lo = 0;
        while lo < keyed.len() {
            let mut hi = lo;
            let (mut a, mut b) = ([f32::MAX; 3], [f32::MIN; 3]);
            while hi < keyed.len() && keyed[hi].0 == keyed[lo].0 {
                for d in 0..3 {
                    a[d] = a[d].min(pts[hi][d]);
                    b[d] = b[d].max(pts[hi][d]);
                }
                hi += 1;
            }
            cells.push((a, b, lo..hi));
            lo = hi;
        }
        Buckets {
            cells,
            order,
            slot,
            pts,
            normals,
        }
    }
}

/// Ray-traces every frame (lidar-frame points, deskewed) at its pose against `map`.
pub(crate) fn trace(
    cfg: &AnnotateConfig,
    map: &PointMap,
    frames: &[Vec<[f32; 3]>],
    poses: &[Isometry3<f64>],
    progress: &(dyn Fn() + Sync),
) -> RayCounts {
    let n = map.len();
    let buckets = Buckets::new(map);
    let threads = rayon::current_num_threads().max(1);
    let per = frames.len().div_ceil(threads).max(1);
    let ks: Vec<usize> = (0..frames.len().min(poses.len())).collect();
    ks.par_chunks(per)
        .map(|chunk| {
            // Counts here are by bucket slot; mapped back to map points below.
            let mut acc = RayCounts {
                seen: vec![0; n],
                passes: vec![0; n],
                checks: 0,
            };
            let mut hit_at = vec![u32::MAX; n];
            for &k in chunk {
                trace_frame(
                    cfg,
                    map,
                    &buckets,
                    &frames[k],
                    &poses[k],
                    k as u32,
                    &mut hit_at,
                    &mut acc,
                );
                progress();
            }
            acc
        })
        .reduce(
            || RayCounts {
                seen: vec![0; n],
                passes: vec![0; n],
                checks: 0,
            },
            |mut a, b| {
                for i in 0..n {
                    a.seen[i] += b.seen[i];
                    a.passes[i] += b.passes[i];
                }
                a.checks += b.checks;
                a
            },
        )
        .unslot(&buckets)
}

impl RayCounts {
    fn unslot(self, b: &Buckets) -> RayCounts {
        let n = b.order.len();
        let (mut seen, mut passes) = (vec![0; n], vec![0; n]);
        for (s, &i) in b.order.iter().enumerate() {
            seen[i as usize] = self.seen[s];
            passes[i as usize] = self.passes[s];
        }
        RayCounts {
            seen,
            passes,
            checks: self.checks,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn trace_frame(
    cfg: &AnnotateConfig,
    map: &PointMap,
    buckets: &Buckets,
    pts: &[[f32; 3]],
    pose: &Isometry3<f64>,
    k: u32,
    hit_at: &mut [u32],
    acc: &mut RayCounts,
) {
    let Some(fr) = Frustum::build(pts, cfg) else {
        return;
    };
    let dl = map.dl;
    // Hits: the 3x3x3 voxel neighbourhood of every frame point.
    let rot = pose.rotation.to_rotation_matrix();
    let (r, t) = (
        rot.matrix().cast::<f32>(),
        pose.translation.vector.cast::<f32>(),
    );
    // The box of the frame includes the sensor: rays start there.
    let (mut lo, mut hi) = ([t.x, t.y, t.z], [t.x, t.y, t.z]);
    for p in pts {
        let v = r * nalgebra::Vector3::new(p[0], p[1], p[2]) + t;
        let w = [v.x, v.y, v.z];
        for d in 0..3 {
            lo[d] = lo[d].min(w[d]);
            hi[d] = hi[d].max(w[d]);
        }
        map.for_each_neighbour(map.cell_of(w), |j| {
            let j = buckets.slot[j as usize] as usize;
            if hit_at[j] != k {
                hit_at[j] = k;
                acc.seen[j] += 1;
            }
        });
    }
    // Frees: map points in the frame's box, in the lidar frame.
    let inv = pose.inverse();
    let ri = inv.rotation.to_rotation_matrix().matrix().cast::<f32>();
    let ti = inv.translation.vector.cast::<f32>();
    let cos_vertical = cfg.vertical_normal_deg.to_radians().cos();
    let cos_grazing = cfg.grazing_deg.to_radians().cos();
    for (blo, bhi, range) in &buckets.cells {
        if (0..3).any(|d| bhi[d] < lo[d] - dl || blo[d] > hi[d] + dl) {
            continue;
        }
        for j in range.clone() {
            if hit_at[j] == k {
                continue;
            }
            let m = buckets.pts[j];
            let v = ri * nalgebra::Vector3::new(m[0], m[1], m[2]) + ti;
            acc.checks += 1;
            let Some((c, rho)) = fr.cell([v.x, v.y, v.z]) else {
                continue;
            };
            let first = fr.range[c];
            if first <= 0.0 {
                continue;
            }
            let free = first - dl.max(rho * fr.theta_dl / 2.0);
            if !(rho > 2.0 * dl && rho < free) {
                continue;
            }
            let nn = buckets.normals[j];
            if nn[2].abs() <= cos_vertical {
                // Ray direction in the world frame against the normal.
                let d = r * (v / rho);
                let cosang = (d.x * nn[0] + d.y * nn[1] + d.z * nn[2]).abs();
                if cosang <= cos_grazing {
                    continue;
                }
            }
            acc.seen[j] += 1;
            acc.passes[j] += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_accurate() {
        for i in 0..1000 {
            let a = i as f32 * 0.0137 - 6.8;
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            assert!((fast_atan2(y, x) - y.atan2(x)).abs() < 2e-5, "{a}");
        }
    }

    /// A wall 5 m ahead seen from the origin, and a map point at 3 m in front of it: the point
    /// is passed through; a point behind the wall is not; a wall point is seen.
    #[test]
    fn points_in_front_of_returns_are_passed_through() {
        let cfg = AnnotateConfig {
            lidar_lines: 0,
            ..Default::default()
        };
        let mut frame = Vec::new();
        for i in 0..200 {
            for j in 0..9 {
                let az = (i as f32 - 100.0) * 0.1f32.to_radians();
                let el = (j as f32 - 4.0) * 1.29f32.to_radians();
                let r = 5.0 / (az.cos() * el.cos());
                frame.push([
                    r * el.cos() * az.cos(),
                    r * el.cos() * az.sin(),
                    r * el.sin(),
                ]);
            }
        }
        let mut map = PointMap::new(0.03, 0.06, 0.3);
        map.insert([3.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.9, 0, -1, 0.3); // in front: passed
        map.insert([7.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.9, 0, -1, 0.3); // behind: unknown
        map.insert([5.0, 0.0, 0.0], [-1.0, 0.0, 0.0], 0.9, 0, -1, 0.3); // on the wall: seen
        map.insert([3.0, 0.05, 0.0], [0.0, 1.0, 0.0], 0.9, 0, -1, 0.3); // vertical, grazed: guarded
        let c = trace(&cfg, &map, &[frame], &[Isometry3::identity()], &|| {});
        assert_eq!((c.seen[0], c.passes[0]), (1, 1));
        assert_eq!((c.seen[1], c.passes[1]), (0, 0));
        assert_eq!((c.seen[2], c.passes[2]), (1, 0));
        assert_eq!((c.seen[3], c.passes[3]), (0, 0));
    }
}
