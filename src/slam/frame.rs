//! Per-frame preprocessing: motion deskewing, barycentre grid subsampling and PCA normals.

use crate::geom::grid::Grid;
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};

/// One lidar sweep as SLAM sees it: points in the lidar frame, each with its time after the
/// sweep's header stamp.
#[derive(Debug, Clone, Default)]
pub(crate) struct LidarFrame {
    pub index: i32,
    pub stamp_ns: i64,
    pub pts: Vec<[f32; 3]>,
    pub time: Vec<f32>,
}

/// Moves every point to where it would have been seen from the sensor pose at `centre` of the
/// sweep (0: the stamp, 0.5: mid-sweep), given the sensor's motion `motion` over the sweep period
/// `period_s` (constant velocity within a sweep, as KISS-ICP does). The motion is interpolated
/// in 64 steps of the sweep.
pub(crate) fn deskew(
    f: &LidarFrame,
    motion: &Isometry3<f64>,
    period_s: f64,
    centre: f64,
) -> Vec<[f32; 3]> {
    if period_s <= 0.0 || f.time.len() != f.pts.len() {
        return f.pts.clone();
    }
    const STEPS: usize = 64;
    let (axis, t) = (motion.rotation.scaled_axis(), motion.translation.vector);
    let table: Vec<Isometry3<f64>> = (0..=STEPS)
        .map(|k| {
            let s = k as f64 / STEPS as f64 - centre;
            Isometry3::from_parts(
                Translation3::from(t * s),
                UnitQuaternion::from_scaled_axis(axis * s),
            )
        })
        .collect();
    f.pts
        .iter()
        .zip(&f.time)
        .map(|(p, &tau)| {
            let s = (tau as f64 / period_s).clamp(0.0, 1.0);
            let m = &table[(s * STEPS as f64).round() as usize];
            let q = m * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect()
}

/// Eigenvalues (ascending) of a symmetric 3x3 matrix and the eigenvector of the smallest, in
/// closed form (trigonometric solution of the characteristic cubic): an iterative solver was a
/// third of the SLAM time.
pub(crate) fn eigen_smallest(a: &Matrix3<f64>) -> ([f64; 3], Vector3<f64>) {
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let mut l = if p1 <= 1e-30 {
        let mut d = [a[(0, 0)], a[(1, 1)], a[(2, 2)]];
        d.sort_by(f64::total_cmp);
        d
    } else {
        let q = a.trace() / 3.0;
        let p2 =
            (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let b = (a - Matrix3::identity() * q) / p;
        let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let hi = q + 2.0 * p * phi.cos();
        let lo = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        [lo, 3.0 * q - hi - lo, hi]
    };
    l.sort_by(f64::total_cmp);
    let m = a - Matrix3::identity() * l[0];
    let (r0, r1, r2) = (
        m.row(0).transpose(),
        m.row(1).transpose(),
        m.row(2).transpose(),
    );
    let c = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = c
        .iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))
        .copied()
        .unwrap_or(Vector3::z());
    let n = best.norm();
    (l, if n > 1e-30 { best / n } else { Vector3::z() })
}

/// Normal and planarity score of every point from a PCA of its neighbours within `radius`
/// (reference: local PCA; score 1 - λ0/λ2 filtered by planarity). Normals point to the sensor.
pub(crate) fn normals(pts: &[[f32; 3]], radius: f32) -> (Vec<[f32; 3]>, Vec<f32>) {
    use rayon::prelude::*;
    let g = Grid::build(radius, pts);
    pts.par_iter()
        .with_min_len(512)
        .map(|p| {
            let mut sum = Vector3::<f64>::zeros();
            let mut outer = Matrix3::<f64>::zeros();
            let mut n = 0usize;
            g.for_each_within(pts, *p, radius, |i, _| {
                let q = pts[i as usize];
                let v = Vector3::new(
                    (q[0] - p[0]) as f64,
                    (q[1] - p[1]) as f64,
                    (q[2] - p[2]) as f64,
                );
                sum += v;
                outer += v * v.transpose();
                n += 1;
            });
            if n < 5 {
                return ([0.0, 0.0, 1.0], 0.0);
            }
            let mean = sum / n as f64;
            let cov = outer / n as f64 - mean * mean.transpose();
            let (l, mut nv) = eigen_smallest(&cov);
            let (l0, l1, l2) = (l[0].max(0.0), l[1].max(0.0), l[2].max(1e-12));
            // Towards the sensor at the origin.
            if nv.dot(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) > 0.0 {
                nv = -nv;
            }
            // Planarity: high for planes, low for lines (l1 small) and blobs (l0 close to l1).
            (
                [nv.x as f32, nv.y as f32, nv.z as f32],
                ((l1 - l0) / l2) as f32,
            )
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::grid::grid_subsample;

    #[test]
    fn subsampling_gives_cell_barycentres() {
        let pts = [
            [0.01, 0.01, 0.01],
            [0.03, 0.05, 0.07],
            [0.15, 0.0, 0.0],
            [50.0, 0.0, 0.0],
        ];
        let s = grid_subsample(&pts, 0.1, 0.0, 30.0);
        assert_eq!(s.len(), 2);
        assert!(
            (s[0][0] - 0.02).abs() < 1e-6
                && (s[0][1] - 0.03).abs() < 1e-6
                && (s[0][2] - 0.04).abs() < 1e-6
        );
        assert_eq!(s[1], [0.15, 0.0, 0.0]);
    }

    #[test]
    fn plane_normals_point_to_the_sensor() {
        // A wall at x = 2 seen from the origin.
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|i| [2.0, (i % 20) as f32 * 0.05, (i / 20) as f32 * 0.05])
            .collect();
        let (n, s) = normals(&pts, 0.2);
        assert!((n[210][0] + 1.0).abs() < 1e-3, "{:?}", n[210]);
        assert!(s[210] > 0.9);
    }

    #[test]
    fn closed_form_eigen_matches_nalgebra() {
        let mut rng_state = 7u64;
        let mut r = || {
            rng_state = rng_state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng_state >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        for _ in 0..200 {
            let m = Matrix3::new(r(), r(), r(), r(), r(), r(), r(), r(), r());
            let a = m * m.transpose();
            let (l, v) = eigen_smallest(&a);
            let e = a.symmetric_eigen();
            let mut want: Vec<f64> = e.eigenvalues.iter().copied().collect();
            want.sort_by(f64::total_cmp);
            for k in 0..3 {
                assert!((l[k] - want[k]).abs() < 1e-9, "{l:?} {want:?}");
            }
            assert!((a * v - v * l[0]).norm() < 1e-6);
        }
    }

    #[test]
    fn deskew_undoes_motion_during_the_sweep() {
        // The sensor moves +1 m in x over the sweep; a static point 5 m ahead seen at the end of
        // the sweep reads 4 m; deskewed it must read 5 m from the stamp pose.
        let f = LidarFrame {
            index: 0,
            stamp_ns: 0,
            pts: vec![[4.0, 0.0, 0.0], [5.0, 0.0, 0.0]],
            time: vec![0.1, 0.0],
        };
        let m = Isometry3::translation(1.0, 0.0, 0.0);
        let d = deskew(&f, &m, 0.1, 0.0);
        let mid = deskew(&f, &m, 0.1, 0.5);
        assert!(
            (mid[0][0] - 4.5).abs() < 1e-5 && (mid[1][0] - 4.5).abs() < 1e-5,
            "{mid:?}"
        );
        assert!(
            (d[0][0] - 5.0).abs() < 1e-5 && (d[1][0] - 5.0).abs() < 1e-5,
            "{d:?}"
        );
    }
}
