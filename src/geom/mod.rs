//! Geometry every stage shares: voxel keys, neighbour grids, poses, planes and the point
//! labels with their encodings. It depends on nothing else in the crate, so SLAM, annotation,
//! the cache, the tracker and evaluation all build on it instead of on each other.

pub(crate) mod grid;
pub mod label;
pub(crate) mod plane;
pub(crate) mod pose;
pub(crate) mod voxel;

pub use label::Label;
