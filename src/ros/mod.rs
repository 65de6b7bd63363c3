//! ROS message layer shared by the simulator (which writes) and ingest (which reads): message
//! definitions, CDR and ROS 1 serialization, schema-driven decoding.

pub mod builtin;
pub(crate) mod cdr;
pub mod decode;
pub mod encode;
pub mod msgdef;
