//! The decoders under fuzzing, compiled from sogm's own sources (no copy): the ROS message
//! layer and the point-cloud decoders, plus the checks every decoded value must pass.
#![allow(dead_code, unreachable_pub)]

#[path = "../../src/ros/mod.rs"]
pub mod ros;

#[path = "../../src/ingest/pointcloud.rs"]
pub mod pointcloud;

use pointcloud::Cloud;
use ros::decode::{Wire, decode};
use ros::msgdef::Schema;

/// The message types sogm decodes from logs, with their built-in definitions.
pub const TYPES: [&str; 4] = [
    "sensor_msgs/PointCloud2",
    "sensor_msgs/LaserScan",
    "nav_msgs/Odometry",
    "tf2_msgs/TFMessage",
];

/// The parsed schemas of `TYPES`, once per process.
fn schemas() -> &'static [Option<Schema>] {
    static S: std::sync::OnceLock<Vec<Option<Schema>>> = std::sync::OnceLock::new();
    S.get_or_init(|| {
        TYPES
            .iter()
            .map(|name| {
                let text = ros::builtin::ros2msg_schema(name)?;
                Schema::parse(name, &text).ok()
            })
            .collect()
    })
}

/// What a decoded cloud must satisfy, whatever the bytes: columns of one length.
pub fn check_cloud(c: &Cloud) {
    let n = c.x.len();
    assert_eq!(c.y.len(), n);
    assert_eq!(c.z.len(), n);
    for col in [&c.intensity, &c.time] {
        if let Some(v) = col {
            assert_eq!(v.len(), n);
        }
    }
    if let Some(r) = &c.ring {
        assert_eq!(r.len(), n);
    }
    assert!(c.x.iter().chain(&c.y).chain(&c.z).all(|v| v.is_finite()));
}

/// Decodes `data` as a message of `TYPES[which]` on `wire`, and a cloud from it where the
/// type carries one. Must never panic; errors are fine.
pub fn run(which: usize, wire: Wire, data: &[u8]) {
    let name = TYPES[which % TYPES.len()];
    let Some(s) = &schemas()[which % TYPES.len()] else {
        return;
    };
    let Ok(m) = decode(s, wire, data) else { return };
    let cloud = match name {
        "sensor_msgs/PointCloud2" => pointcloud::decode(&m.root()),
        "sensor_msgs/LaserScan" => pointcloud::from_laserscan(&m.root()),
        _ => return,
    };
    if let Ok(c) = cloud {
        check_cloud(&c);
    }
}
