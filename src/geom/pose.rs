//! Rigid poses: built from the stored translation and quaternion columns, interpolated along a
//! stamped track, applied to f32 points.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};

/// The pose of a stored row: translation and quaternion (x, y, z, w), as ROS orders them.
pub(crate) fn iso(t: [f64; 3], q: [f64; 4]) -> Isometry3<f64> {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), q)
}

/// Linear interpolation of poses sorted by stamp (slerp for rotations); None outside the range.
pub(crate) fn interpolate(track: &[(i64, Isometry3<f64>)], t: i64) -> Option<Isometry3<f64>> {
    let i = track.partition_point(|(s, _)| *s <= t);
    if i == 0 {
        return (track.first()?.0 == t).then(|| track[0].1);
    }
    if i == track.len() {
        let (s, p) = track[i - 1];
        return (s == t).then_some(p);
    }
    let ((a, pa), (b, pb)) = (track[i - 1], track[i]);
    let w = if b > a {
        (t - a) as f64 / (b - a) as f64
    } else {
        0.0
    };
    let tr = pa.translation.vector.lerp(&pb.translation.vector, w);
    let rot = pa.rotation.slerp(&pb.rotation, w);
    Some(Isometry3::from_parts(Translation3::from(tr), rot))
}

/// `p` moved by `t`, computed in f64.
pub(crate) fn transform(t: &Isometry3<f64>, p: [f32; 3]) -> [f32; 3] {
    let q = t * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}
