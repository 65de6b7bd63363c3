//! sensor_msgs/PointCloud2 in full generality: any field datatype and count, offsets with gaps,
//! point_step and row_step padding, organized clouds, either endianness. Points with a
//! non-finite coordinate are dropped and counted, as a lidar driver's "no return" points are.
//! sensor_msgs/LaserScan becomes a planar cloud of the same shape (`from_laserscan`).

use crate::ros::decode::{DecodeError, View};

/// A decoded cloud, columnar. Optional columns are `None` when the cloud has no such field.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Cloud {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub intensity: Option<Vec<f32>>,
    pub ring: Option<Vec<i16>>,
    /// Seconds from the header stamp.
    pub time: Option<Vec<f32>>,
    pub dropped: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    #[error(transparent)]
    Decode(#[from] DecodeError),
    #[error("PointCloud2 has no {0} field")]
    MissingField(&'static str),
    #[error("PointCloud2 field {name} has unknown datatype {datatype}")]
    Datatype { name: String, datatype: u64 },
    #[error("PointCloud2 layout is inconsistent: {0}")]
    Layout(String),
}

#[derive(Clone, Copy, Debug)]
struct Reader {
    offset: usize,
    datatype: u8,
    big: bool,
}

fn size_of(datatype: u8) -> usize {
    match datatype {
        1 | 2 => 1,
        3 | 4 => 2,
        5..=7 => 4,
        _ => 8,
    }
}

impl Reader {
    fn end(&self) -> usize {
        self.offset + size_of(self.datatype)
    }

    #[inline]
    fn read(&self, p: &[u8]) -> f64 {
        let o = self.offset;
        macro_rules! get {
            ($t:ty, $n:literal) => {{
                let mut b = [0u8; $n];
                b.copy_from_slice(&p[o..o + $n]);
                if self.big {
                    <$t>::from_be_bytes(b)
                } else {
                    <$t>::from_le_bytes(b)
                }
            }};
        }
        match self.datatype {
            1 => p[o] as i8 as f64,
            2 => p[o] as f64,
            3 => get!(i16, 2) as f64,
            4 => get!(u16, 2) as f64,
            5 => get!(i32, 4) as f64,
            6 => get!(u32, 4) as f64,
            7 => get!(f32, 4) as f64,
            _ => get!(f64, 8),
        }
    }
}

#[inline(always)]
fn le32(p: &[u8], o: usize) -> f32 {
    let mut b = [0u8; 4];
    b.copy_from_slice(&p[o..o + 4]);
    f32::from_le_bytes(b)
}

/// Where the points of a checked cloud lie in its data bytes.
#[derive(Clone, Copy)]
struct Layout<'a> {
    data: &'a [u8],
    rows: usize,
    width: usize,
    row_stride: usize,
    point_step: usize,
    /// Bytes each point needs: the point step, or the fields' extent when that is larger.
    step: usize,
}

impl Layout<'_> {
    /// One value per point, in row-major order.
    fn column<T>(&self, get: impl Fn(&[u8]) -> T) -> Vec<T> {
        let mut out = Vec::with_capacity(self.rows * self.width);
        for row in 0..self.rows {
            let base = row * self.row_stride;
            out.extend((0..self.width).map(|col| {
                let s = base + col * self.point_step;
                get(&self.data[s..s + self.step])
            }));
        }
        out
    }
}

/// Decodes a PointCloud2 message view.
pub fn decode(m: &View) -> Result<Cloud, CloudError> {
    let header = m.msg("header")?;
    let stamp_ns = header.stamp_ns("stamp")?;
    let frame_id = header.str("frame_id")?.to_string();
    let height = m.u64("height")? as usize;
    let width = m.u64("width")? as usize;
    let big = m.bool("is_bigendian")?;
    let point_step = m.u64("point_step")? as usize;
    let row_step = m.u64("row_step")? as usize;
    let data = m.bytes("data")?;
    let mut fields: Vec<(String, Reader)> = Vec::new();
    for f in m.msgs("fields")? {
        let name = f.str("name")?.to_string();
        let datatype = f.u64("datatype")?;
        if !(1..=8).contains(&datatype) {
            return Err(CloudError::Datatype { name, datatype });
        }
        let r = Reader {
            offset: f.u64("offset")? as usize,
            datatype: datatype as u8,
            big,
        };
        fields.push((name, r));
    }
    let find = |names: &[&str]| {
        fields
            .iter()
            .find(|(n, _)| names.contains(&n.as_str()))
            .map(|(_, r)| *r)
    };
    let fx = find(&["x"]).ok_or(CloudError::MissingField("x"))?;
    let fy = find(&["y"]).ok_or(CloudError::MissingField("y"))?;
    let fz = find(&["z"]).ok_or(CloudError::MissingField("z"))?;
    let fi = find(&["intensity", "i", "reflectivity"]);
    let fr = find(&["ring", "channel", "laser_id"]);
    let ft = fields
        .iter()
        .find(|(n, _)| matches!(n.as_str(), "time" | "t" | "timestamp" | "time_offset"))
        .cloned();
    let max_end = fields.iter().map(|(_, r)| r.end()).max().unwrap_or(0);
    let n = height
        .checked_mul(width)
        .ok_or_else(|| CloudError::Layout("height x width overflows".into()))?;
    if n > 0 {
        if point_step < max_end {
            return Err(CloudError::Layout(format!(
                "point_step {point_step} is smaller than the fields ({max_end} bytes)"
            )));
        }
        let row_len = width
            .checked_mul(point_step)
            .ok_or_else(|| CloudError::Layout("width x point_step overflows".into()))?;
        let row_stride = if height > 1 {
            row_step
        } else {
            row_step.max(row_len)
        };
        if height > 1 && row_step < row_len {
            return Err(CloudError::Layout(format!(
                "row_step {row_step} < width {width} x point_step {point_step}"
            )));
        }
        let need = (height - 1)
            .checked_mul(row_stride)
            .and_then(|v| v.checked_add(row_len));
        if need.is_none_or(|need| need > data.len()) {
            return Err(CloudError::Layout(format!(
                "{height} x {width} points of {point_step} bytes need more than the {} data bytes",
                data.len()
            )));
        }
    }
    // Time fields differ by driver: velodyne `time` (f32 s from the sweep start), ouster `t`
    // (u32 ns), hesai `timestamp` (f64 absolute s).
    let time_scale = ft
        .as_ref()
        .map(|(name, r)| match (name.as_str(), r.datatype) {
            ("t", 5 | 6) => (1e-9, 0.0),
            ("timestamp", 8) => (1.0, stamp_ns as f64 * 1e-9),
            _ => (1.0, 0.0),
        });
    // An empty cloud may still claim billions of rows of zero width.
    let rows = if n == 0 { 0 } else { height };
    let layout = Layout {
        data,
        rows,
        width,
        row_stride: if height > 1 { row_step } else { 0 },
        point_step,
        step: point_step.max(max_end),
    };
    // Column by column, each a tight loop over the points; nearly every driver writes
    // little-endian float32 coordinates and intensity, which read straight from the bytes.
    let f32s = |r: Reader| -> Vec<f32> {
        if r.datatype == 7 && !r.big {
            layout.column(|p| le32(p, r.offset))
        } else {
            layout.column(|p| r.read(p) as f32)
        }
    };
    let mut c = Cloud {
        stamp_ns,
        frame_id,
        // Checked as stored: a finite float64 beyond f32's range would become infinite.
        x: f32s(fx),
        y: f32s(fy),
        z: f32s(fz),
        intensity: fi.map(f32s),
        ring: fr.map(|r| layout.column(|p| r.read(p) as i16)),
        time: ft
            .as_ref()
            .zip(time_scale)
            .map(|((_, r), (scale, origin))| {
                layout.column(|p| (r.read(p) * scale - origin) as f32)
            }),
        dropped: 0,
    };
    let keep: Vec<bool> = (0..c.x.len())
        .map(|i| c.x[i].is_finite() && c.y[i].is_finite() && c.z[i].is_finite())
        .collect();
    let kept = keep.iter().filter(|k| **k).count();
    if kept < keep.len() {
        c.dropped = keep.len() - kept;
        fn retain<T>(v: &mut Vec<T>, keep: &[bool]) {
            let mut k = keep.iter();
            v.retain(|_| *k.next().unwrap_or(&false));
        }
        retain(&mut c.x, &keep);
        retain(&mut c.y, &keep);
        retain(&mut c.z, &keep);
        if let Some(v) = c.intensity.as_mut() {
            retain(v, &keep);
        }
        if let Some(v) = c.ring.as_mut() {
            retain(v, &keep);
        }
        if let Some(v) = c.time.as_mut() {
            retain(v, &keep);
        }
    }
    Ok(c)
}

/// A sensor_msgs/LaserScan as a planar cloud in the scan's frame: range `r_i` at angle
/// `angle_min + i * angle_increment` gives (r cos a, r sin a, 0), with ring 0, the intensity
/// when the scan has one per range, and time offset `i * time_increment`. Ranges outside
/// [range_min, range_max] or not finite are "no return": dropped and counted.
pub fn from_laserscan(m: &View) -> Result<Cloud, CloudError> {
    let header = m.msg("header")?;
    let stamp_ns = header.stamp_ns("stamp")?;
    let frame_id = header.str("frame_id")?.to_string();
    let (a0, da) = (m.f64("angle_min")?, m.f64("angle_increment")?);
    let dt = m.f64("time_increment")?;
    let (rmin, rmax) = (m.f64("range_min")?, m.f64("range_max")?);
    let ranges = m.floats("ranges")?;
    let intensities = m.floats("intensities")?;
    let with_intensity = intensities.len() == ranges.len() && !ranges.is_empty();
    let mut c = Cloud {
        stamp_ns,
        frame_id,
        intensity: with_intensity.then(Vec::new),
        ring: Some(Vec::new()),
        time: Some(Vec::new()),
        ..Cloud::default()
    };
    for (i, &r) in ranges.iter().enumerate() {
        if !(r.is_finite() && r >= rmin && r <= rmax) {
            c.dropped += 1;
            continue;
        }
        let a = a0 + i as f64 * da;
        let (x, y) = ((r * a.cos()) as f32, (r * a.sin()) as f32);
        // A non-finite angle (NaN or infinite angle_min or increment) places nothing.
        if !(x.is_finite() && y.is_finite()) {
            c.dropped += 1;
            continue;
        }
        c.x.push(x);
        c.y.push(y);
        c.z.push(0.0);
        if let Some(v) = c.intensity.as_mut() {
            v.push(intensities[i] as f32);
        }
        if let Some(v) = c.ring.as_mut() {
            v.push(0);
        }
        if let Some(v) = c.time.as_mut() {
            v.push((i as f64 * dt) as f32);
        }
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::decode::{Wire, decode as decode_msg};
    use crate::ros::encode::{CloudRef, point_cloud2};
    use crate::ros::msgdef::Schema;

    fn schema() -> Schema {
        let text = crate::ros::builtin::ros2msg_schema("sensor_msgs/PointCloud2").expect("builtin");
        Schema::parse("sensor_msgs/PointCloud2", &text).expect("parse")
    }

    fn sample() -> Vec<u8> {
        let x = [1.0f32, f32::NAN, 3.0];
        point_cloud2(&CloudRef {
            stamp_ns: 5_000_000_123,
            frame_id: "lidar",
            x: &x,
            y: &[4.0, 5.0, 6.0],
            z: &[7.0, 8.0, 9.0],
            intensity: &[0.5, 0.6, 0.7],
            ring: &[1, 2, 3],
            time: &[0.0, 0.01, 0.02],
        })
    }

    #[test]
    fn decodes_fields_and_drops_non_finite_points() {
        let s = schema();
        let bytes = sample();
        let m = decode_msg(&s, Wire::Cdr, &bytes).expect("cdr");
        let c = decode(&m.root()).expect("cloud");
        assert_eq!(c.x, vec![1.0, 3.0]);
        assert_eq!(c.ring, Some(vec![1, 3]));
        assert_eq!(c.time, Some(vec![0.0, 0.02]));
        assert_eq!(c.dropped, 1);
        assert_eq!(c.stamp_ns, 5_000_000_123);
    }

    /// Found by `cargo fuzz run ros_message` (fuzz/): a LaserScan whose angles are not finite
    /// gave NaN points; they are dropped as no returns now.
    #[test]
    fn laserscans_with_non_finite_angles_place_no_points() {
        let bytes = include_bytes!("../../tests/data/fuzz/laserscan-infinite-point.bin");
        let text = crate::ros::builtin::ros2msg_schema("sensor_msgs/LaserScan").expect("builtin");
        let s = Schema::parse("sensor_msgs/LaserScan", &text).expect("parse");
        // The fuzz target's first byte picks the type; the message follows.
        let m = decode_msg(&s, Wire::Cdr, &bytes[1..]).expect("cdr");
        let c = from_laserscan(&m.root()).expect("scan");
        assert!(c.x.iter().chain(&c.y).all(|v| v.is_finite()), "{c:?}");
        assert_eq!(
            c.x.len() + c.dropped,
            m.root().floats("ranges").expect("ranges").len()
        );
    }

    /// A cheap stand-in for fuzzing: thousands of truncations and bit flips of a valid cloud
    /// must decode or fail, never panic.
    #[test]
    fn mutated_clouds_never_panic() {
        let s = schema();
        let good = sample();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for k in 0..5000 {
            let mut b = good.clone();
            if k % 3 == 0 {
                b.truncate((next() as usize) % good.len());
            } else {
                for _ in 0..1 + k % 4 {
                    let i = (next() as usize) % b.len();
                    b[i] = next() as u8;
                }
            }
            if let Ok(m) = decode_msg(&s, Wire::Cdr, &b) {
                let _ = decode(&m.root());
            }
        }
    }
}
