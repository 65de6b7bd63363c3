//! Per-frame preprocessing: motion deskewing, barycentre grid subsampling and PCA normals.

use super::map::{Grid, KeyMap, cell, pack};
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
pub(crate) fn deskew(f: &LidarFrame, motion: &Isometry3<f64>, period_s: f64, centre: f64) -> Vec<[f32; 3]> {
    if period_s <= 0.0 || f.time.len() != f.pts.len() {
        return f.pts.clone();
    }
    const STEPS: usize = 64;
    let (axis, t) = (motion.rotation.scaled_axis(), motion.translation.vector);
    let table: Vec<Isometry3<f64>> = (0..=STEPS)
        .map(|k| {
            let s = k as f64 / STEPS as f64 - centre;
            Isometry3::from_parts(Translation3::from(t * s), UnitQuaternion::from_scaled_axis(axis * s))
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

/// Barycentres of the points in each `dl` cell, in first-seen cell order (deterministic).
pub(crate) fn grid_subsample(pts: &[[f32; 3]], dl: f32, min_range: f32, max_range: f32) -> Vec<[f32; 3]> {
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
    acc.iter().map(|(s, n)| [(s[0] / *n as f64) as f32, (s[1] / *n as f64) as f32, (s[2] / *n as f64) as f32]).collect()
}

/// Normal and planarity score of every point from a PCA of its neighbours within `radius`
/// (reference: local PCA; score 1 - λ0/λ2 filtered by planarity). Normals point to the sensor.
pub(crate) fn normals(pts: &[[f32; 3]], radius: f32) -> (Vec<[f32; 3]>, Vec<f32>) {
    let g = Grid::build(radius, pts);
    let mut ns = Vec::with_capacity(pts.len());
    let mut sc = Vec::with_capacity(pts.len());
    for p in pts {
        let mut sum = Vector3::<f64>::zeros();
        let mut outer = Matrix3::<f64>::zeros();
        let mut n = 0usize;
        g.for_each_within(pts, *p, radius, |i, _| {
            let q = pts[i as usize];
            let v = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            sum += v;
            outer += v * v.transpose();
            n += 1;
        });
        if n < 5 {
            ns.push([0.0, 0.0, 1.0]);
            sc.push(0.0);
            continue;
        }
        let mean = sum / n as f64;
        let cov = outer / n as f64 - mean * mean.transpose();
        let eig = cov.symmetric_eigen();
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|a, b| eig.eigenvalues[*a].total_cmp(&eig.eigenvalues[*b]));
        let (l0, l1, l2) = (eig.eigenvalues[idx[0]].max(0.0), eig.eigenvalues[idx[1]].max(0.0), eig.eigenvalues[idx[2]].max(1e-12));
        let mut nv = eig.eigenvectors.column(idx[0]).into_owned();
        // Towards the sensor at the origin.
        if nv.dot(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) > 0.0 {
            nv = -nv;
        }
        ns.push([nv.x as f32, nv.y as f32, nv.z as f32]);
        // Planarity: high for planes, low for lines (l1 small) and blobs (l0 close to l1).
        sc.push(((l1 - l0) / l2) as f32);
    }
    (ns, sc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsampling_gives_cell_barycentres() {
        let pts = [[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.15, 0.0, 0.0], [50.0, 0.0, 0.0]];
        let s = grid_subsample(&pts, 0.1, 0.0, 30.0);
        assert_eq!(s.len(), 2);
        assert!((s[0][0] - 0.02).abs() < 1e-6 && (s[0][1] - 0.03).abs() < 1e-6 && (s[0][2] - 0.04).abs() < 1e-6);
        assert_eq!(s[1], [0.15, 0.0, 0.0]);
    }

    #[test]
    fn plane_normals_point_to_the_sensor() {
        // A wall at x = 2 seen from the origin.
        let pts: Vec<[f32; 3]> = (0..400).map(|i| [2.0, (i % 20) as f32 * 0.05, (i / 20) as f32 * 0.05]).collect();
        let (n, s) = normals(&pts, 0.2);
        assert!((n[210][0] + 1.0).abs() < 1e-3, "{:?}", n[210]);
        assert!(s[210] > 0.9);
    }

    #[test]
    fn deskew_undoes_motion_during_the_sweep() {
        // The sensor moves +1 m in x over the sweep; a static point 5 m ahead seen at the end of
        // the sweep reads 4 m; deskewed it must read 5 m from the stamp pose.
        let f = LidarFrame { index: 0, stamp_ns: 0, pts: vec![[4.0, 0.0, 0.0], [5.0, 0.0, 0.0]], time: vec![0.1, 0.0] };
        let m = Isometry3::translation(1.0, 0.0, 0.0);
        let d = deskew(&f, &m, 0.1, 0.0);
        let mid = deskew(&f, &m, 0.1, 0.5);
        assert!((mid[0][0] - 4.5).abs() < 1e-5 && (mid[1][0] - 4.5).abs() < 1e-5, "{mid:?}");
        assert!((d[0][0] - 5.0).abs() < 1e-5 && (d[1][0] - 5.0).abs() < 1e-5, "{d:?}");
    }
}
