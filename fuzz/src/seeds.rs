//! Writes a starting corpus of valid messages (encoded by sogm's own simulator encoders) to
//! fuzz/corpus/<target>/, so that fuzzing starts from well-formed clouds and mutates them.

use sogm_fuzz::ros::encode::{CloudRef, point_cloud2};

fn main() -> std::io::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    for t in ["pointcloud2", "ros_message"] {
        std::fs::create_dir_all(root.join(t))?;
    }
    for n in [0usize, 1, 3, 64] {
        let x: Vec<f32> = (0..n).map(|i| i as f32 * 0.5).collect();
        let y: Vec<f32> = (0..n)
            .map(|i| if i == 1 { f32::NAN } else { 1.0 })
            .collect();
        let z = vec![0.25f32; n];
        let ring: Vec<u16> = (0..n).map(|i| (i % 32) as u16).collect();
        let time: Vec<f32> = (0..n).map(|i| i as f32 * 1e-4).collect();
        let msg = point_cloud2(&CloudRef {
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "lidar",
            x: &x,
            y: &y,
            z: &z,
            intensity: &z,
            ring: &ring,
            time: &time,
        });
        std::fs::write(root.join("pointcloud2").join(format!("cloud-{n}")), &msg)?;
        let mut tagged = vec![0u8];
        tagged.extend_from_slice(&msg);
        std::fs::write(root.join("ros_message").join(format!("cloud-{n}")), &tagged)?;
    }
    println!("seeds in {}", root.display());
    Ok(())
}
