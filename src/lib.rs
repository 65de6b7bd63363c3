//! sogm: an offline lifelong-learning platform for spatiotemporal occupancy grid maps (SOGMs),
//! after Thomas et al., "Learning Spatiotemporal Occupancy Grid Maps for Lifelong Navigation in
//! Dynamic Scenes" (ICRA 2022).
//!
//! ```text
//! robot logs (.mcap/.bag/.db3) ──ingest──▶ warehouse: sessions, topics, lidar_frames,
//!   ▲                                        lidar_points, odometry, transforms, actors
//!   └── sim (`sogm simulate`)                 │
//!                                             ├─slam+annotate──▶ poses, map_points,
//!                                             │                  permanent_map, labels
//!                                             ├─sogm (cache)──▶ frames_2d; samples in memory
//!                                             └─train/eval/risk (track: the online
//!                                               people tracker of the baselines)
//! ```
//!
//! Stages talk through warehouse tables only (`warehouse`), each a Delta Lake table of Parquet
//! files whose schema is declared in `schemas/`.

pub mod annotate;
pub mod batch;
pub mod bench;
pub mod cli;
pub mod eval;
pub mod export;
pub mod geom;
pub mod ingest;
pub mod model;
pub mod pipeline;
pub mod plot;
pub mod risk;
pub mod ros;
pub mod serve;
pub mod session;
pub mod sim;
pub mod slam;
pub mod sogm;
pub mod track;
pub mod train;
pub mod warehouse;
