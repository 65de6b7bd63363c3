//! Writes a simulated session as a ROS 2 MCAP log (profile `ros2`, `cdr` messages, `ros2msg`
//! schemas, zstd chunks), the same shape `ros2 bag record -s mcap` produces.
//!
//! The file is written under a temporary name and renamed into place, so an interrupted run
//! never leaves a truncated log behind. Compression runs single-threaded so that the bytes do
//! not depend on the machine's core count.

use super::{Session, SimConfig, SimError};
use crate::ros::{builtin, encode};
use mcap::records::{MessageHeader, Metadata};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

pub const LIDAR_TOPIC: &str = "/velodyne_points";
pub const TRUTH_TOPIC: &str = "/sogm/point_truth";
pub const ACTORS_TOPIC: &str = "/sogm/actors";
pub const LIDAR_FRAME: &str = "velodyne";

pub fn write_mcap(s: &Session, cfg: &SimConfig, path: &Path) -> Result<(), SimError> {
    let tmp = path.with_extension("mcap.partial");
    let err = |e: mcap::McapError| SimError::Mcap {
        path: path.display().to_string(),
        source: e,
    };
    let file = std::fs::File::create(&tmp).map_err(|e| SimError::Write {
        path: tmp.display().to_string(),
        source: e,
    })?;
    let opts = mcap::WriteOptions::new()
        .profile("ros2")
        .library(format!("sogm {}", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(1)
        .compression_threads(0)
        .chunk_size(Some(4 << 20));
    let mut w = opts
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(err)?;
    let channel = |w: &mut mcap::Writer<BufWriter<std::fs::File>>,
                   topic: &str,
                   ty: &str|
     -> Result<u16, SimError> {
        let text = builtin::ros2msg_schema(ty)
            .ok_or_else(|| SimError::Setting(format!("no schema for {ty}")))?;
        let sid = w
            .add_schema(&ty.replace('/', "/msg/"), "ros2msg", text.as_bytes())
            .map_err(err)?;
        w.add_channel(sid, topic, "cdr", &BTreeMap::new())
            .map_err(err)
    };
    let ch_cloud = channel(&mut w, LIDAR_TOPIC, "sensor_msgs/PointCloud2")?;
    let ch_tf = channel(&mut w, "/tf", "tf2_msgs/TFMessage")?;
    let ch_tf_static = channel(&mut w, "/tf_static", "tf2_msgs/TFMessage")?;
    let ch_odom = channel(&mut w, "/odom", "nav_msgs/Odometry")?;
    let ch_gt = channel(&mut w, "/ground_truth/state", "nav_msgs/Odometry")?;
    let ch_truth = channel(&mut w, TRUTH_TOPIC, "sogm_msgs/PointTruth")?;
    let ch_actors = channel(&mut w, ACTORS_TOPIC, "sogm_msgs/ActorStates")?;

    let mut meta = BTreeMap::new();
    meta.insert("world".to_string(), s.world.name.clone());
    meta.insert("world_file".to_string(), s.world.source.clone());
    meta.insert("scenario".to_string(), s.scenario.name().to_string());
    meta.insert("seed".to_string(), cfg.seed.to_string());
    meta.insert("session_seed".to_string(), s.seed.to_string());
    meta.insert("session".to_string(), s.name.clone());
    meta.insert("actors".to_string(), s.actor_ids.len().to_string());
    meta.insert(
        "sogm_version".to_string(),
        env!("CARGO_PKG_VERSION").to_string(),
    );
    w.write_metadata(&Metadata {
        name: "sogm_simulation".into(),
        metadata: meta,
    })
    .map_err(err)?;

    let mut seq: BTreeMap<u16, u32> = BTreeMap::new();
    let mut put = |w: &mut mcap::Writer<BufWriter<std::fs::File>>, ch: u16, t: i64, data: &[u8]| {
        let n = seq.entry(ch).or_insert(0);
        *n += 1;
        let h = MessageHeader {
            channel_id: ch,
            sequence: *n,
            log_time: t as u64,
            publish_time: t as u64,
        };
        w.write_to_known_channel(&h, data).map_err(err)
    };
    let dt_ns = (s.step_s * 1e9).round() as i64;
    let m = s.lidar.mount_m;
    let n_frames = s.frames.len();
    for (i, (truth, odom)) in s.truth.iter().zip(&s.odom).enumerate() {
        let t = s.t0_ns + i as i64 * dt_ns;
        if i == 0 {
            let tf = encode::Tf {
                stamp_ns: t,
                parent: "base_link",
                child: LIDAR_FRAME,
                t: m,
                q: [0.0, 0.0, 0.0, 1.0],
            };
            put(&mut w, ch_tf_static, t, &encode::tf_message(&[tf]))?;
        }
        let q = encode::yaw_quat(odom[2]);
        let tf = encode::Tf {
            stamp_ns: t,
            parent: "odom",
            child: "base_link",
            t: [odom[0], odom[1], 0.0],
            q,
        };
        put(&mut w, ch_tf, t, &encode::tf_message(&[tf]))?;
        let (v, wz) = s.odom_twist[i];
        let o = encode::OdomRef {
            stamp_ns: t,
            frame_id: "odom",
            child: "base_link",
            t: [odom[0], odom[1], 0.0],
            q,
            linear: [v, 0.0, 0.0],
            angular: [0.0, 0.0, wz],
            pose_var: [1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2],
            twist_var: [1e-3, 1e6, 1e6, 1e6, 1e6, 1e-2],
        };
        put(&mut w, ch_odom, t, &encode::odometry(&o))?;
        if i % s.frame_step == 0 && i / s.frame_step < n_frames {
            let (v, wz) = if i > 0 {
                let p = s.truth[i - 1];
                let d = ((truth[0] - p[0]).hypot(truth[1] - p[1])) / s.step_s;
                (d, super::robot::wrap(truth[2] - p[2]) / s.step_s)
            } else {
                (0.0, 0.0)
            };
            let g = encode::OdomRef {
                stamp_ns: t,
                frame_id: "world",
                child: "base_link",
                t: [truth[0], truth[1], 0.0],
                q: encode::yaw_quat(truth[2]),
                linear: [v, 0.0, 0.0],
                angular: [0.0, 0.0, wz],
                pose_var: [0.0; 6],
                twist_var: [0.0; 6],
            };
            put(&mut w, ch_gt, t, &encode::odometry(&g))?;
            let st = &s.actors[i];
            let pick = |f: fn(&([f64; 2], [f64; 2])) -> f64| {
                st.iter().map(|a| f(a) as f32).collect::<Vec<f32>>()
            };
            let behaviour: Vec<u8> = s.behaviours.iter().map(|b| *b as u8).collect();
            let a = encode::ActorsRef {
                stamp_ns: t,
                frame_id: "world",
                id: &s.actor_ids,
                x: &pick(|a| a.0[0]),
                y: &pick(|a| a.0[1]),
                vx: &pick(|a| a.1[0]),
                vy: &pick(|a| a.1[1]),
                behaviour: &behaviour,
            };
            put(&mut w, ch_actors, t, &encode::actor_states(&a))?;
        }
        // A sweep is published once it is complete, one sweep period after its stamp.
        if i >= s.frame_step && (i - s.frame_step) % s.frame_step == 0 {
            let f = (i - s.frame_step) / s.frame_step;
            if let Some(scan) = s.frames.get(f) {
                let stamp = t - s.frame_step as i64 * dt_ns;
                let c = encode::CloudRef {
                    stamp_ns: stamp,
                    frame_id: LIDAR_FRAME,
                    x: &scan.x,
                    y: &scan.y,
                    z: &scan.z,
                    intensity: &scan.intensity,
                    ring: &scan.ring,
                    time: &scan.time,
                };
                put(&mut w, ch_cloud, t, &encode::point_cloud2(&c))?;
                put(
                    &mut w,
                    ch_truth,
                    t,
                    &encode::point_truth(stamp, LIDAR_FRAME, &scan.class, &scan.object),
                )?;
            }
        }
    }
    w.finish().map_err(err)?;
    drop(w);
    std::fs::rename(&tmp, path).map_err(|e| SimError::Write {
        path: path.display().to_string(),
        source: e,
    })
}
