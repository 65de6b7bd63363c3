//! Bytes as a ROS 2 (CDR, either endianness by its header) sensor_msgs/PointCloud2 message,
//! then the cloud decoder: any layout, datatype, count, step or padding the bytes describe.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    sogm_fuzz::run(0, sogm_fuzz::ros::decode::Wire::Cdr, data);
});
