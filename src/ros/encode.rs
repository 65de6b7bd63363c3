//! CDR encoders for the messages the simulator records (ROS 2 layouts of `builtin.rs`).

use super::cdr::CdrWriter;

/// PointField datatypes (sensor_msgs/PointField constants).
pub const FLOAT32: u8 = 7;
pub const UINT16: u8 = 4;
pub const UINT8: u8 = 2;

fn header(w: &mut CdrWriter, stamp_ns: i64, frame: &str) {
    w.i32(stamp_ns.div_euclid(1_000_000_000) as i32);
    w.u32(stamp_ns.rem_euclid(1_000_000_000) as u32);
    w.string(frame);
}

/// A velodyne-style cloud: x, y, z, intensity (f32), ring (u16), time (f32), point_step 22,
/// unorganized (height 1), as the ROS 2 velodyne driver lays it out.
pub struct CloudRef<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub z: &'a [f32],
    pub intensity: &'a [f32],
    pub ring: &'a [u16],
    pub time: &'a [f32],
}

/// An unorganized little-endian PointCloud2 of `data` (`step` bytes a point, laid out as
/// `fields`: name, offset, datatype).
fn cloud(
    stamp_ns: i64,
    frame_id: &str,
    fields: &[(&str, u32, u8)],
    step: usize,
    data: &[u8],
) -> Vec<u8> {
    let n = data.len() / step;
    let mut w = CdrWriter::with_capacity(data.len() + 256);
    header(&mut w, stamp_ns, frame_id);
    w.u32(1);
    w.u32(n as u32);
    w.seq_len(fields.len());
    for &(name, off, ty) in fields {
        w.string(name);
        w.u32(off);
        w.u8(ty);
        w.u32(1);
    }
    w.bool(false);
    w.u32(step as u32);
    w.u32((n * step) as u32);
    w.bytes(data);
    w.bool(true);
    w.finish()
}

pub fn point_cloud2(c: &CloudRef) -> Vec<u8> {
    const STEP: usize = 22;
    const FIELDS: [(&str, u32, u8); 6] = [
        ("x", 0, FLOAT32),
        ("y", 4, FLOAT32),
        ("z", 8, FLOAT32),
        ("intensity", 12, FLOAT32),
        ("ring", 16, UINT16),
        ("time", 18, FLOAT32),
    ];
    let n = c.x.len();
    let mut data = Vec::with_capacity(n * STEP);
    for i in 0..n {
        data.extend_from_slice(&c.x[i].to_le_bytes());
        data.extend_from_slice(&c.y[i].to_le_bytes());
        data.extend_from_slice(&c.z[i].to_le_bytes());
        data.extend_from_slice(&c.intensity[i].to_le_bytes());
        data.extend_from_slice(&c.ring[i].to_le_bytes());
        data.extend_from_slice(&c.time[i].to_le_bytes());
    }
    cloud(c.stamp_ns, c.frame_id, &FIELDS, STEP, &data)
}

/// A labelled cloud: x, y, z (f32) and label (u8), point_step 13, unorganized; the layout
/// `sogm export` writes, so that a viewer can colour the points by their `label` field.
pub fn labelled_cloud(stamp_ns: i64, frame_id: &str, pts: &[[f32; 3]], labels: &[u8]) -> Vec<u8> {
    const STEP: usize = 13;
    const FIELDS: [(&str, u32, u8); 4] = [
        ("x", 0, FLOAT32),
        ("y", 4, FLOAT32),
        ("z", 8, FLOAT32),
        ("label", 12, UINT8),
    ];
    let n = pts.len().min(labels.len());
    let mut data = Vec::with_capacity(n * STEP);
    for (p, l) in pts.iter().zip(labels) {
        for v in p {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.push(*l);
    }
    cloud(stamp_ns, frame_id, &FIELDS, STEP, &data)
}

/// A `nav_msgs/OccupancyGrid`: `data` row-major from the origin cell (x fastest), values 0 to
/// 100 or -1 for unknown, origin an unrotated pose.
pub struct GridRef<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub resolution: f32,
    pub width: u32,
    pub height: u32,
    pub origin: [f64; 3],
    pub data: &'a [i8],
}

pub fn occupancy_grid(g: &GridRef) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(g.data.len() + 256);
    header(&mut w, g.stamp_ns, g.frame_id);
    // info.map_load_time
    w.i32(g.stamp_ns.div_euclid(1_000_000_000) as i32);
    w.u32(g.stamp_ns.rem_euclid(1_000_000_000) as u32);
    w.f32(g.resolution);
    w.u32(g.width);
    w.u32(g.height);
    for v in g.origin.iter().chain([0.0, 0.0, 0.0, 1.0].iter()) {
        w.f64(*v);
    }
    let bytes: Vec<u8> = g.data.iter().map(|&v| v as u8).collect();
    w.bytes(&bytes);
    w.finish()
}

/// One visualization_msgs/Marker of a MarkerArray (the Foxy layout of `ros::builtin`).
pub struct MarkerRef<'a> {
    pub ns: &'a str,
    pub id: i32,
    /// 0 arrow, 3 cylinder ...; `action` 0 add, 3 delete all.
    pub kind: i32,
    pub action: i32,
    pub position: [f64; 3],
    pub scale: [f64; 3],
    pub rgba: [f32; 4],
    /// Lifetime in seconds (0: until replaced).
    pub lifetime_s: f64,
    /// For arrows and lines: the points, in the marker's frame.
    pub points: &'a [[f64; 3]],
    pub text: &'a str,
}

/// A `visualization_msgs/MarkerArray` of markers stamped `stamp_ns` in `frame_id`.
pub fn marker_array(stamp_ns: i64, frame_id: &str, markers: &[MarkerRef]) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.seq_len(markers.len());
    for m in markers {
        header(&mut w, stamp_ns, frame_id);
        w.string(m.ns);
        w.i32(m.id);
        w.i32(m.kind);
        w.i32(m.action);
        for v in m.position.iter().chain([0.0, 0.0, 0.0, 1.0].iter()) {
            w.f64(*v);
        }
        for v in m.scale {
            w.f64(v);
        }
        for v in m.rgba {
            w.f32(v);
        }
        let ns = (m.lifetime_s * 1e9).round() as i64;
        w.i32(ns.div_euclid(1_000_000_000) as i32);
        w.u32(ns.rem_euclid(1_000_000_000) as u32);
        w.bool(false);
        w.seq_len(m.points.len());
        for p in m.points {
            for v in p {
                w.f64(*v);
            }
        }
        // colors[]: one colour for the whole marker.
        w.seq_len(0);
        w.string(m.text);
        w.string("");
        w.bool(false);
    }
    w.finish()
}

/// A rigid transform: translation and unit quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tf<'a> {
    pub stamp_ns: i64,
    pub parent: &'a str,
    pub child: &'a str,
    pub t: [f64; 3],
    pub q: [f64; 4],
}

pub fn tf_message(tfs: &[Tf]) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.seq_len(tfs.len());
    for tf in tfs {
        header(&mut w, tf.stamp_ns, tf.parent);
        w.string(tf.child);
        for v in tf.t.iter().chain(tf.q.iter()) {
            w.f64(*v);
        }
    }
    w.finish()
}

pub struct OdomRef<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub child: &'a str,
    pub t: [f64; 3],
    pub q: [f64; 4],
    pub linear: [f64; 3],
    pub angular: [f64; 3],
    /// Diagonal of the pose and twist covariances.
    pub pose_var: [f64; 6],
    pub twist_var: [f64; 6],
}

pub fn odometry(o: &OdomRef) -> Vec<u8> {
    let mut w = CdrWriter::new();
    header(&mut w, o.stamp_ns, o.frame_id);
    w.string(o.child);
    for v in o.t.iter().chain(o.q.iter()) {
        w.f64(*v);
    }
    for i in 0..36 {
        w.f64(if i % 7 == 0 { o.pose_var[i / 7] } else { 0.0 });
    }
    for v in o.linear.iter().chain(o.angular.iter()) {
        w.f64(*v);
    }
    for i in 0..36 {
        w.f64(if i % 7 == 0 { o.twist_var[i / 7] } else { 0.0 });
    }
    w.finish()
}

pub fn point_truth(stamp_ns: i64, frame: &str, class: &[u8], object: &[u32]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(class.len() * 5 + 64);
    header(&mut w, stamp_ns, frame);
    w.bytes(class);
    w.u32_seq(object);
    w.finish()
}

pub struct ActorsRef<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub id: &'a [u32],
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub vx: &'a [f32],
    pub vy: &'a [f32],
    pub behaviour: &'a [u8],
}

pub fn actor_states(a: &ActorsRef) -> Vec<u8> {
    let mut w = CdrWriter::new();
    header(&mut w, a.stamp_ns, a.frame_id);
    w.u32_seq(a.id);
    w.f32_seq(a.x);
    w.f32_seq(a.y);
    w.f32_seq(a.vx);
    w.f32_seq(a.vy);
    w.bytes(a.behaviour);
    w.finish()
}

/// Quaternion (x, y, z, w) of a rotation by `yaw` about z.
pub fn yaw_quat(yaw: f64) -> [f64; 4] {
    let (s, c) = (yaw / 2.0).sin_cos();
    [0.0, 0.0, s, c]
}
