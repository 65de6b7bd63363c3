//! `sogm annotate`: self-supervised labels for every lidar point (ground, permanent, movable,
//! dynamic, uncertain), incremental across sessions.
//!
//! Follows reference-implementation.md sections 1.4 to 1.6:
//! - the mapping session (the first one, or the one named) is mapped by SLAM and ray-traced
//!   against its own map; its non-dynamic points are the first permanent map (section 1.4, the
//!   re-SLAM with shortT points dropped);
//! - every later session is localised against the current permanent map, keeps mapping (its day
//!   map), is ray-traced against that day map, and refines the permanent map: a permanent point
//!   seen through in at least 90% of some session's observations (at least 10 rays; max over
//!   sessions) is removed, ground protected (section 1.5);
//! - day-map points are labelled (section 1.6 step 3) and frame points take the label of their
//!   nearest day-map point (step 4).
//!
//! What makes it incremental: a session's day map and ray counts do not depend on later
//! sessions, only its "permanent" test does. So the `map_points` table keeps each session's ray
//! counts and the `labels` table keeps each lidar point's nearest day-map point; when a new
//! session shrinks the permanent map, an earlier session is relabelled by re-running only the
//! labelling of its day map and looking its points up, and its files are rewritten only if
//! something changed.
//!
//! Commit order (each table one Delta commit): poses, map_points, labels, permanent_map, then
//! the `annotation_runs` row. A session is annotated exactly when a committed run lists it;
//! files of other sessions are removed at the start of the next run, and the permanent map is
//! read at the version the last run recorded.

mod config;
mod day;
pub(crate) mod labels;
mod permanent;
pub mod plot;
pub(crate) mod raytrace;
mod report;
mod run;
mod sessions;
mod tables;

pub use config::AnnotateConfig;
pub(crate) use day::DayState;
pub(crate) use permanent::Permanent;
pub use permanent::{permanent_map, permanent_map_before};
pub use report::{AnnotateReport, FailedSession, SlamSummary};
pub use run::annotate;
pub(crate) use sessions::lidar_sessions;
pub use sessions::{annotated_session, annotated_sessions, last_run_sessions};
pub(crate) use tables::written_by_run;

use crate::slam::SlamError;
use crate::warehouse::WarehouseError;

#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Slam(#[from] SlamError),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error("mapping session {0} is not in the warehouse (see `sogm sessions`)")]
    NoMappingSession(String),
    #[error("{0}")]
    Usage(String),
    #[error("writing {path}: {msg}")]
    Write { path: String, msg: String },
    #[error("annotation table {table}: {msg}")]
    Corrupt { table: String, msg: String },
}
