//! `sogm export`: what sogm knows, in the files robotics viewers open (issue 23).
//!
//! - `raw.rs`: a time and topic slice of a recorded log, with its own schemas (`--raw`).
//! - `session.rs`: an annotated session as a ROS 2 MCAP: the labelled frames in the map frame,
//!   the SLAM poses as `/tf`, the permanent map as a latched cloud, the 2D cache as grids.
//! - `layout.rs`: the Foxglove / Lichtblick layout written beside a session export.

mod layout;
mod raw;
mod session;

pub use raw::{Slice, SliceReport, slice_raw};
pub use session::{Selection, SessionReport, Settings, export_session};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {msg}")]
    Unreadable { path: String, msg: String },
    #[error("writing {path}: {msg}")]
    Write { path: String, msg: String },
    #[error(transparent)]
    Ingest(#[from] crate::ingest::IngestError),
    #[error(transparent)]
    Sogm(#[from] crate::sogm::SogmError),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error("{0}")]
    Usage(String),
}
