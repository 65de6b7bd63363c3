//! Built-in ROS 2 definitions of the standard messages sogm reads and writes.
//!
//! Used to write self-describing MCAP schemas and to decode ROS 2 db3 bags, which usually carry
//! type names only. ROS 1 bags always embed their definitions, so no ROS 1 variants live here.

const DEFS: &[(&str, &str)] = &[
    ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n"),
    ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    ("std_msgs/String", "string data\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/Pose",
        "Point position\nQuaternion orientation\n",
    ),
    (
        "geometry_msgs/PoseStamped",
        "std_msgs/Header header\nPose pose\n",
    ),
    (
        "geometry_msgs/PoseWithCovariance",
        "Pose pose\nfloat64[36] covariance\n",
    ),
    ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n"),
    (
        "geometry_msgs/TwistWithCovariance",
        "Twist twist\nfloat64[36] covariance\n",
    ),
    (
        "geometry_msgs/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    ),
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    ),
    (
        "tf2_msgs/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "nav_msgs/Odometry",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n\
         geometry_msgs/TwistWithCovariance twist\n",
    ),
    (
        "std_msgs/ColorRGBA",
        "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    ),
    // The ROS 2 Foxy layout of Marker (later distributions append texture and mesh fields):
    // viewers decode by the schema the file carries.
    (
        "visualization_msgs/Marker",
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n\
         int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n\
         int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ADD=0\n\
         int32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\nstd_msgs/Header header\nstring ns\n\
         int32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\n\
         std_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\n\
         geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n\
         string mesh_resource\nbool mesh_use_embedded_materials\n",
    ),
    ("visualization_msgs/MarkerArray", "Marker[] markers\n"),
    (
        "nav_msgs/MapMetaData",
        "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\n\
         geometry_msgs/Pose origin\n",
    ),
    (
        "nav_msgs/OccupancyGrid",
        "std_msgs/Header header\nMapMetaData info\nint8[] data\n",
    ),
    (
        "sensor_msgs/PointField",
        "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n\
         uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    ),
    (
        "sensor_msgs/PointCloud2",
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n\
         uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
    ),
    (
        "sensor_msgs/LaserScan",
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n\
         float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n\
         float32[] ranges\nfloat32[] intensities\n",
    ),
    // Simulator truth, aligned point by point with the /velodyne_points message of the same stamp.
    (
        "sogm_msgs/PointTruth",
        "# Class per point: 0 ground, 1 wall, 2 furniture, 3 actor.\n\
         std_msgs/Header header\nuint8[] class\nuint32[] object_id\n",
    ),
    // Simulator truth: actor states at the header stamp.
    (
        "sogm_msgs/ActorStates",
        "# behaviour: 0 bouncer, 1 wanderer, 2 flow follower.\n\
         std_msgs/Header header\nuint32[] id\nfloat32[] x\nfloat32[] y\nfloat32[] vx\nfloat32[] vy\n\
         uint8[] behaviour\n",
    ),
];

/// The built-in definition text of `pkg/Name` (also accepts `pkg/msg/Name`).
pub fn definition(name: &str) -> Option<&'static str> {
    let name = super::msgdef::normalize_type_name(name);
    DEFS.iter().find(|(n, _)| *n == name).map(|(_, d)| *d)
}

/// A complete `ros2msg` schema text: the definition followed by every dependency, as
/// `ros2 bag record` embeds them in MCAP.
pub fn ros2msg_schema(top: &str) -> Option<String> {
    let mut out = definition(top)?.to_string();
    let mut seen: Vec<String> = vec![super::msgdef::normalize_type_name(top)];
    let mut queue = vec![super::msgdef::normalize_type_name(top)];
    while let Some(name) = queue.pop() {
        let pkg = name.split('/').next().unwrap_or("");
        for dep in deps(definition(&name)?, pkg) {
            if !seen.contains(&dep) {
                out.push_str(&"=".repeat(80));
                out.push_str(&format!("\nMSG: {dep}\n"));
                out.push_str(definition(&dep)?);
                seen.push(dep.clone());
                queue.insert(0, dep);
            }
        }
    }
    Some(out)
}

fn deps(text: &str, pkg: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let Some(ty) = line.split_whitespace().next() else {
            continue;
        };
        if line.contains('=') {
            continue;
        }
        let base = ty.split('[').next().unwrap_or(ty);
        let prim = matches!(
            base,
            "bool"
                | "int8"
                | "uint8"
                | "byte"
                | "char"
                | "int16"
                | "uint16"
                | "int32"
                | "uint32"
                | "int64"
                | "uint64"
                | "float32"
                | "float64"
                | "string"
        );
        if !prim {
            out.push(if base.contains('/') {
                base.to_string()
            } else {
                format!("{pkg}/{base}")
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::msgdef::Schema;

    #[test]
    fn every_builtin_schema_resolves_from_its_own_text() {
        for (name, _) in DEFS {
            let text = ros2msg_schema(name).expect("schema");
            let s = Schema::parse(name, &text).expect("parse");
            assert_eq!(s.types[0].name, *name);
        }
    }
}
