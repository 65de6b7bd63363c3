//! Point-to-plane ICP of a subsampled frame against the map's targets (Gauss-Newton on the
//! 6-DoF pose with a Geman-McClure kernel; reference `icp.cpp: PointToMapICP`).

use super::SlamConfig;
use super::map::PointMap;
use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

pub(crate) struct IcpResult {
    pub pose: Isometry3<f64>,
    pub iterations: usize,
    /// Fraction of samples that found a pair inside the final thresholds.
    pub inlier_ratio: f32,
    pub rmse_m: f32,
}

/// Samples spread evenly over the frame, preferring planar points (the reference draws samples
/// by ICP score): points with a score under 0.1 are skipped, then an even stride.
fn samples(scores: &[f32], n: usize) -> Vec<u32> {
    let good: Vec<u32> = (0..scores.len() as u32)
        .filter(|&i| scores[i as usize] > 0.1)
        .collect();
    if good.len() <= n {
        return good;
    }
    let step = good.len() as f64 / n as f64;
    (0..n).map(|k| good[(k as f64 * step) as usize]).collect()
}

/// Registers `pts` (lidar frame) to `map` starting from `init`. `widen` > 1 multiplies the
/// pairing distance for the first iterations (used for the first frame of a session).
pub(crate) fn register(
    cfg: &SlamConfig,
    map: &PointMap,
    pts: &[[f32; 3]],
    scores: &[f32],
    init: Isometry3<f64>,
    widen: usize,
) -> IcpResult {
    let idx = samples(scores, cfg.icp_samples);
    let mut pose = init;
    let mut last = (0usize, 0.0f64, 0usize);
    let search = map.reg_grid.cell_m();
    let mut iterations = 0;
    for it in 0..cfg.max_iterations {
        iterations = it + 1;
        let pairing = if it < 5 {
            (cfg.max_pairing_m * widen as f32).min(search)
        } else {
            cfg.max_pairing_m.min(search)
        };
        let planar = if it >= cfg.planar_after {
            cfg.max_planar_m as f64
        } else {
            f64::INFINITY
        };
        let k2 = (cfg.kernel_m as f64).powi(2);
        let rot = pose.rotation.to_rotation_matrix();
        let tr = pose.translation.vector;
        let (h, g, n, sse) = idx
            .par_chunks(256)
            .map(|chunk| {
                let mut h = Matrix6::<f64>::zeros();
                let mut g = Vector6::<f64>::zeros();
                let (mut n, mut sse) = (0usize, 0.0f64);
                for &i in chunk {
                    let p = pts[i as usize];
                    let q = rot * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + tr;
                    let qf = [q.x as f32, q.y as f32, q.z as f32];
                    let Some((j, _)) = map.nearest_target(qf, pairing) else {
                        continue;
                    };
                    let (m, nn) = (map.pts[j as usize], map.normals[j as usize]);
                    let nv = Vector3::new(nn[0] as f64, nn[1] as f64, nn[2] as f64);
                    let r = nv.dot(&(q - Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64)));
                    if r.abs() > planar {
                        continue;
                    }
                    let w = (k2 / (k2 + r * r)).powi(2);
                    let c = q.cross(&nv);
                    let jac = Vector6::new(c.x, c.y, c.z, nv.x, nv.y, nv.z);
                    h += w * jac * jac.transpose();
                    g += w * r * jac;
                    n += 1;
                    sse += r * r;
                }
                (h, g, n, sse)
            })
            .reduce(
                || (Matrix6::zeros(), Vector6::zeros(), 0, 0.0),
                |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3 + b.3),
            );
        last = (n, sse, idx.len());
        if n < 6 {
            break;
        }
        let Some(chol) = (h + Matrix6::identity() * 1e-9).cholesky() else {
            break;
        };
        let dx = -chol.solve(&g);
        let (w, v) = (
            Vector3::new(dx[0], dx[1], dx[2]),
            Vector3::new(dx[3], dx[4], dx[5]),
        );
        // Left-multiplied increment: rotation about the map origin, then translation.
        let inc = Isometry3::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(w));
        pose = inc * pose;
        if it >= cfg.planar_after && v.norm() < cfg.converge_m && w.norm() < cfg.converge_rad {
            break;
        }
    }
    let (n, sse, total) = last;
    IcpResult {
        pose,
        iterations,
        inlier_ratio: if total > 0 {
            n as f32 / total as f32
        } else {
            0.0
        },
        rmse_m: if n > 0 {
            (sse / n as f64).sqrt() as f32
        } else {
            f32::INFINITY
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box room: ICP recovers a known offset of a frame sampled from the map itself.
    #[test]
    fn recovers_a_small_offset_in_a_box_room() {
        let cfg = SlamConfig::default();
        let mut map = PointMap::new(0.03, 0.06, cfg.max_pairing_m);
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        let s = 0.05f32;
        for i in 0..160 {
            for j in 0..50 {
                let (u, v) = (-4.0 + i as f32 * s, j as f32 * s);
                for (p, n) in [
                    ([u, -3.0, v], [0.0, 1.0, 0.0]),
                    ([u, 3.0, v], [0.0, -1.0, 0.0]),
                    ([-4.0, u * 0.75, v], [1.0, 0.0, 0.0]),
                    ([4.0, u * 0.75, v], [-1.0, 0.0, 0.0]),
                ] {
                    pts.push(p);
                    nrm.push(n);
                }
            }
            for j in 0..120 {
                pts.push([-4.0 + i as f32 * s, -3.0 + j as f32 * s, 0.0]);
                nrm.push([0.0, 0.0, 1.0]);
            }
        }
        for (p, n) in pts.iter().zip(&nrm) {
            map.insert(*p, *n, 0.9, 0, -1, 0.3);
        }
        let truth = Isometry3::from_parts(
            Translation3::new(0.12, -0.08, 0.03),
            UnitQuaternion::from_euler_angles(0.01, -0.01, 0.05),
        );
        // The frame sees the map from `truth`: frame points are truth^-1 * map points.
        let inv = truth.inverse();
        let frame: Vec<[f32; 3]> = pts
            .iter()
            .step_by(7)
            .map(|p| super::super::transform(&inv, *p))
            .collect();
        let scores = vec![0.9; frame.len()];
        let r = register(&cfg, &map, &frame, &scores, Isometry3::identity(), 1);
        let err = truth.inverse() * r.pose;
        assert!(
            err.translation.vector.norm() < 0.01,
            "{:?}",
            err.translation
        );
        assert!(err.rotation.angle() < 0.002);
        assert!(r.inlier_ratio > 0.9);
    }
}
