//! The first byte picks a message type and a wire format (CDR or ROS 1), the rest is the
//! message: the schema-driven decoder, and the cloud decoders where the type has a cloud.
#![no_main]

use sogm_fuzz::ros::decode::Wire;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((&pick, body)) = data.split_first() else {
        return;
    };
    let wire = if pick & 0x80 == 0 {
        Wire::Cdr
    } else {
        Wire::Ros1
    };
    sogm_fuzz::run((pick & 0x7f) as usize, wire, body);
});
