//! One file per stage: what it reads (its inputs in the stage key), its parameters, what it
//! writes (its recorded outputs) and how it runs, each through `Runner::stage`, which alone
//! keys, skips and records. Compositions (`pipeline::run`, `pipeline::nightly`) call them in
//! order.

pub mod annotate;
pub mod cache;
pub mod eval;
pub mod ingest;
pub mod promote;
pub mod simulate;
pub mod train;

use crate::warehouse::Table;

/// Every table the cache reads, recorded so that `sogm rerun` can replay it at these versions.
/// Frames are deskewed with the recorded poses (`session`): odometry and transforms are SLAM's
/// inputs alone.
pub const CACHE_IN: [Table; 6] = [
    Table::LidarFrames,
    Table::LidarPoints,
    Table::Poses,
    Table::MapPoints,
    Table::Labels,
    Table::AnnotationRuns,
];

/// Every table a training sample is built from, so that `sogm rerun` can read them all at the
/// recorded versions.
pub const SAMPLES_IN: [Table; 7] = [
    Table::Frames2d,
    Table::Labels,
    Table::Poses,
    Table::AnnotationRuns,
    Table::LidarPoints,
    Table::LidarFrames,
    // The tracker input's detector masks the permanent map of earlier sessions.
    Table::PermanentMap,
];
