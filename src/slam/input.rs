//! What SLAM reads of a session from the warehouse: its lidar frames and points, its odometry
//! and the static transform from the odometry's child frame to the lidar.

use super::frame::LidarFrame;
use super::{SlamConfig, SlamError};
use crate::geom::pose::{interpolate, iso};
use crate::warehouse::{Table, Warehouse, column};
use arrow::array::{
    Array, BooleanArray, Float32Array, Float64Array, Int32Array, Int64Array, StringArray,
};
use nalgebra::Isometry3;

pub(crate) struct SessionInput {
    pub frames: Vec<LidarFrame>,
    /// Odometry poses of the base in the odometry frame, sorted by stamp.
    pub odometry: Vec<(i64, Isometry3<f64>)>,
    /// Base to lidar (static transform), identity when the log has none.
    pub base_to_lidar: Isometry3<f64>,
    /// Median sweep period.
    pub period: f64,
    /// Whether points carry times within the sweep (else sweeps are taken as instantaneous).
    pub timed: bool,
    pub warnings: Vec<String>,
    /// Pose of the lidar in the map frame at the first frame, before ICP.
    pub initial: Isometry3<f64>,
}

impl SessionInput {
    pub fn period_s(&self, _k: usize) -> f64 {
        self.period
    }
    pub fn initial_pose(&self) -> Isometry3<f64> {
        self.initial
    }
    /// Odometry pose of the lidar (odometry frame) at stamp `t`.
    pub fn odometry_lidar(&self, t: i64) -> Option<Isometry3<f64>> {
        interpolate(&self.odometry, t).map(|p| p * self.base_to_lidar)
    }

    /// Loads a session. `initial_base` is the base pose in the map frame at the start (the
    /// mapping session's odometry frame; robots start from the same dock).
    pub fn load(
        wh: &Warehouse,
        session: &str,
        cfg: &SlamConfig,
        initial_base: Isometry3<f64>,
    ) -> Result<SessionInput, SlamError> {
        Self::load_frames(wh, session, cfg, initial_base, None)
    }

    /// `load` with the points of the frames `only` alone (every frame is listed, the others
    /// empty): what rebuilding a few frames needs, without decoding the rest of the session.
    /// Whether points carry usable sweep times is judged on the frames loaded.
    pub fn load_frames(
        wh: &Warehouse,
        session: &str,
        cfg: &SlamConfig,
        initial_base: Isometry3<f64>,
        only: Option<&std::collections::BTreeSet<i32>>,
    ) -> Result<SessionInput, SlamError> {
        let (sweeps, lidar_frame_id) = Self::read_sweeps(wh, session, only)?;
        let SessionInput {
            frames,
            period,
            timed,
            mut warnings,
            ..
        } = sweeps;
        let (odometry, odom_child) = odometry_track(wh, session, &cfg.odometry_topic)?;
        if odometry.is_empty() {
            warnings.push(format!(
                "no odometry on {}: ICP starts from identity and a constant-velocity guess",
                cfg.odometry_topic
            ));
        }
        let mut base_to_lidar = None;
        for b in wh.read_session(Table::Transforms, session, None)? {
            let t = Table::Transforms;
            let (parent, child, stat) = (
                column::<StringArray>(t, &b, "parent")?,
                column::<StringArray>(t, &b, "child")?,
                column::<BooleanArray>(t, &b, "is_static")?,
            );
            let c: Vec<&Float64Array> = ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]
                .iter()
                .map(|n| column::<Float64Array>(t, &b, n))
                .collect::<Result<_, _>>()?;
            for i in 0..b.num_rows() {
                let parent_ok = odom_child.is_empty() || parent.value(i) == odom_child;
                if stat.value(i)
                    && child.value(i) == lidar_frame_id
                    && parent_ok
                    && base_to_lidar.is_none()
                {
                    base_to_lidar = Some(iso(
                        [c[0].value(i), c[1].value(i), c[2].value(i)],
                        [c[3].value(i), c[4].value(i), c[5].value(i), c[6].value(i)],
                    ));
                }
            }
        }
        let base_to_lidar = base_to_lidar.unwrap_or_else(|| {
            warnings.push(format!("no static transform to the lidar frame {lidar_frame_id:?}: the lidar is taken to be at the base"));
            Isometry3::identity()
        });
        // The map frame is the mapping session's odometry frame; every session's odometry starts
        // at the same dock, so its first pose maps through `initial_base`.
        let first_odo =
            interpolate(&odometry, frames[0].stamp_ns).or_else(|| odometry.first().map(|o| o.1));
        let initial = match first_odo {
            Some(o) => initial_base * o * base_to_lidar,
            None => initial_base * base_to_lidar,
        };
        Ok(SessionInput {
            frames,
            odometry,
            base_to_lidar,
            period,
            timed,
            warnings,
            initial,
        })
    }

    /// The lidar sweeps of a session alone (frames `only`, the others listed empty), without
    /// odometry or transforms: what re-deskewing frames with the recorded SLAM trajectory needs
    /// (`slam::deskew_with_poses`), so readers after annotation need no SLAM settings.
    pub fn load_sweeps(
        wh: &Warehouse,
        session: &str,
        only: Option<&std::collections::BTreeSet<i32>>,
    ) -> Result<SessionInput, SlamError> {
        Ok(Self::read_sweeps(wh, session, only)?.0)
    }

    /// `load_sweeps`, with the frame id the lidar points are stamped in.
    fn read_sweeps(
        wh: &Warehouse,
        session: &str,
        only: Option<&std::collections::BTreeSet<i32>>,
    ) -> Result<(SessionInput, String), SlamError> {
        let mut warnings = Vec::new();
        let mut frames: Vec<LidarFrame> = Vec::new();
        let mut lidar_frame_id = String::new();
        for b in wh.read_session(Table::LidarFrames, session, None)? {
            let t = Table::LidarFrames;
            let (fr, st, id) = (
                column::<Int32Array>(t, &b, "frame")?,
                column::<Int64Array>(t, &b, "stamp_ns")?,
                column::<StringArray>(t, &b, "frame_id")?,
            );
            for i in 0..b.num_rows() {
                frames.push(LidarFrame {
                    index: fr.value(i),
                    stamp_ns: st.value(i),
                    pts: vec![],
                    time: vec![],
                });
                lidar_frame_id = id.value(i).to_string();
            }
        }
        if frames.is_empty() {
            return Err(SlamError::Input {
                session: session.into(),
                msg: "no lidar frames (was a PointCloud2 topic ingested?)".into(),
            });
        }
        frames.sort_by_key(|f| f.index);
        let order: Vec<i32> = frames.iter().map(|f| f.index).collect();
        let pos = |idx: i32| order.binary_search(&idx).ok();
        let mut any_time = false;
        let cols = ["frame", "x", "y", "z", "time_offset_s"];
        for b in wh.read_session_columns(Table::LidarPoints, session, only, &cols)? {
            let t = Table::LidarPoints;
            let fr = column::<Int32Array>(t, &b, "frame")?;
            let (x, y, z) = (
                column::<Float32Array>(t, &b, "x")?,
                column::<Float32Array>(t, &b, "y")?,
                column::<Float32Array>(t, &b, "z")?,
            );
            let tm = column::<Float32Array>(t, &b, "time_offset_s")?;
            let (x, y, z) = (x.values(), y.values(), z.values());
            for (index, rows) in crate::warehouse::runs(fr.values()) {
                if only.is_some_and(|o| !o.contains(&index)) {
                    continue;
                }
                let Some(k) = pos(index) else { continue };
                let f = &mut frames[k];
                f.pts.extend(rows.clone().map(|i| [x[i], y[i], z[i]]));
                let times = rows.map(|i| if tm.is_null(i) { 0.0 } else { tm.value(i) });
                let before = f.time.len();
                f.time.extend(times);
                any_time |= f.time[before..].iter().any(|&tau| tau != 0.0);
            }
        }
        // Per-point times that are not offsets within a sweep (absolute stamps) cannot deskew.
        let bad_time = frames
            .iter()
            .flat_map(|f| f.time.iter())
            .any(|t| !(0.0..=0.5).contains(t) && t.is_finite());
        let timed = !(bad_time || !any_time);
        if !timed {
            warnings.push(
                if bad_time {
                    "per-point times are not offsets within the sweep: frames are not deskewed"
                } else {
                    "no per-point times: frames are not deskewed"
                }
                .into(),
            );
            for f in &mut frames {
                f.time.iter_mut().for_each(|t| *t = 0.0);
            }
        }
        let mut stamps: Vec<i64> = frames
            .windows(2)
            .map(|w| w[1].stamp_ns - w[0].stamp_ns)
            .filter(|d| *d > 0)
            .collect();
        stamps.sort_unstable();
        let period = stamps
            .get(stamps.len() / 2)
            .map(|d| *d as f64 * 1e-9)
            .unwrap_or(0.1);

        Ok((
            SessionInput {
                frames,
                odometry: Vec::new(),
                base_to_lidar: Isometry3::identity(),
                period,
                timed,
                warnings,
                initial: Isometry3::identity(),
            },
            lidar_frame_id,
        ))
    }
}

/// The odometry poses of `topic` in a session, sorted by stamp (one per stamp), and the child
/// frame they move (empty without any).
pub(crate) fn odometry_track(
    wh: &Warehouse,
    session: &str,
    topic: &str,
) -> Result<(Vec<(i64, Isometry3<f64>)>, String), SlamError> {
    let mut odometry = Vec::new();
    let mut odom_child = String::new();
    for b in wh.read_session(Table::Odometry, session, None)? {
        let t = Table::Odometry;
        let topics = column::<StringArray>(t, &b, "topic")?;
        let st = column::<Int64Array>(t, &b, "stamp_ns")?;
        let child = column::<StringArray>(t, &b, "child_frame_id")?;
        let c: Vec<&Float64Array> = ["x", "y", "z", "qx", "qy", "qz", "qw"]
            .iter()
            .map(|n| column::<Float64Array>(t, &b, n))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            if topics.value(i) != topic {
                continue;
            }
            odom_child = child.value(i).to_string();
            odometry.push((
                st.value(i),
                iso(
                    [c[0].value(i), c[1].value(i), c[2].value(i)],
                    [c[3].value(i), c[4].value(i), c[5].value(i), c[6].value(i)],
                ),
            ));
        }
    }
    odometry.sort_by_key(|(s, _)| *s);
    odometry.dedup_by_key(|(s, _)| *s);
    Ok((odometry, odom_child))
}
