//! `sogm ingest`: robot logs (MCAP, ROS 1 bag, ROS 2 db3) into the warehouse tables.
//!
//! A reader (`mcap_src`, `bag`, `db3`) streams channels and messages into a [`Sink`]. The
//! [`session::SessionBuilder`] sink decodes the message types sogm knows (PointCloud2, TF,
//! Odometry, simulator truth), catalogues every topic, and stages Parquet files as it goes, so
//! memory stays bounded by one flush of lidar frames whatever the file size. Commits happen at
//! the end, `sessions` last (see `warehouse`). The session id is the BLAKE3 hash of the file bytes,
//! so ingesting a file twice adds nothing.

pub mod bag;
pub mod catalog;
pub mod db3;
pub mod mapped;
pub mod mcap_src;
pub mod pointcloud;
pub mod session;
pub mod tables;

use crate::warehouse::{Table, Warehouse, WarehouseError};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors of ingest.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{path}: {msg}")]
    Unreadable { path: String, msg: String },
    #[error("{path}: several lidar topics ({candidates}); choose one with --lidar-topic")]
    AmbiguousLidar { path: String, candidates: String },
    #[error(
        "{path}: lidar topic {topic} named by --lidar-topic is not a PointCloud2 or LaserScan topic of this log (lidar topics: {candidates})"
    )]
    NoSuchLidar {
        path: String,
        topic: String,
        candidates: String,
    },
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error("{path}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// Log formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Mcap,
    Bag,
    Db3,
}

impl Format {
    pub fn name(self) -> &'static str {
        match self {
            Format::Mcap => "mcap",
            Format::Bag => "bag",
            Format::Db3 => "db3",
        }
    }

    /// Detects the format from the first bytes (and the extension for db3 folders).
    pub fn detect(path: &Path) -> Option<Format> {
        let mut head = [0u8; 16];
        let n = std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
            .unwrap_or(0);
        let head = &head[..n];
        if head.starts_with(&mcap::MAGIC[..5]) {
            Some(Format::Mcap)
        } else if head.starts_with(b"#ROSBAG V2.0") {
            Some(Format::Bag)
        } else if head.starts_with(b"SQLite format 3") {
            Some(Format::Db3)
        } else {
            match path.extension().and_then(|e| e.to_str()) {
                Some("mcap") => Some(Format::Mcap),
                Some("bag") => Some(Format::Bag),
                Some("db3") => Some(Format::Db3),
                _ => None,
            }
        }
    }

    pub fn reader(self) -> Box<dyn LogReader> {
        match self {
            Format::Mcap => Box::new(mcap_src::McapReader),
            Format::Bag => Box::new(bag::BagReader),
            Format::Db3 => Box::new(db3::Db3Reader),
        }
    }
}

/// A channel (MCAP), connection (bag) or topic (db3) as the log declares it.
#[derive(Debug, Clone)]
pub struct SourceChannel {
    pub topic: String,
    /// Type name as written (`sensor_msgs/msg/PointCloud2` or `sensor_msgs/PointCloud2`).
    pub ty: String,
    pub message_encoding: String,
    pub schema_encoding: String,
    pub schema: Vec<u8>,
    pub source_id: u32,
}

/// Receives what a reader finds, in file order.
pub trait Sink {
    fn channel(&mut self, id: u32, c: SourceChannel);
    fn message(&mut self, id: u32, sequence: u32, log_time: i64, publish_time: i64, data: &[u8]);
    fn metadata(&mut self, _name: &str, _map: &BTreeMap<String, String>) {}
    fn profile(&mut self, _profile: &str) {}
}

/// How a read ended.
#[derive(Debug, Default, Clone)]
pub struct ReadEnd {
    /// Nothing could be read: the file is not a log of this format.
    pub fatal: bool,
    pub bytes_unread: u64,
    pub errors: Vec<String>,
}

impl ReadEnd {
    pub fn fatal(offset: u64, msg: &str) -> ReadEnd {
        ReadEnd {
            fatal: true,
            bytes_unread: 0,
            errors: vec![format!("at offset {offset}: {msg}")],
        }
    }
    /// A damaged region of `n` bytes was skipped.
    pub fn skip(&mut self, n: u64, msg: String) {
        self.bytes_unread += n;
        self.errors.push(msg);
    }
    /// The file ends (or becomes unreadable) at `pos`.
    pub fn cut(mut self, pos: u64, total: u64, msg: &str) -> ReadEnd {
        self.bytes_unread += total.saturating_sub(pos);
        self.errors.push(format!("at offset {pos}: {msg}"));
        self
    }
    pub fn finish(self, _total: u64) -> ReadEnd {
        self
    }
}

/// A log reader.
pub trait LogReader: Send + Sync {
    fn format(&self) -> Format;
    fn read(&self, path: &Path, total: u64, sink: &mut dyn Sink) -> ReadEnd;
}

/// Options of an ingest run.
#[derive(Debug, Clone, Default)]
pub struct IngestOptions {
    pub lidar_topic: Option<String>,
}

/// How the ingest of one input ended. The names are what `--json` and the run records store,
/// so they must not change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputStatus {
    /// Read whole; every known message decoded.
    Clean,
    /// Ingested, but part of the file could not be read or some messages not decoded.
    Lossy,
    /// Nothing ingested (see the report's error).
    Failed,
    /// Already in the warehouse (same file bytes); nothing added.
    Skipped,
}

impl InputStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            InputStatus::Clean => "clean",
            InputStatus::Lossy => "lossy",
            InputStatus::Failed => "failed",
            InputStatus::Skipped => "skipped",
        }
    }
}

impl std::fmt::Display for InputStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // `pad`, not `write_str`: the ingest table aligns the status with `{:<8}`.
        f.pad(self.as_str())
    }
}

/// Result for one input.
#[derive(Debug, Clone, Serialize)]
pub struct InputReport {
    pub path: String,
    pub session_id: Option<String>,
    pub status: InputStatus,
    pub messages: i64,
    pub lidar_frames: i64,
    pub lidar_points: i64,
    pub error: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Finds log files under `inputs` (files, or folders walked recursively), in sorted order.
pub fn collect_inputs(inputs: &[PathBuf]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    fn walk(p: &Path, out: &mut Vec<PathBuf>) {
        if p.is_dir() {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
                .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).collect())
                .unwrap_or_default();
            entries.sort();
            for e in entries {
                walk(&e, out);
            }
        } else if matches!(
            p.extension().and_then(|e| e.to_str()),
            Some("mcap" | "bag" | "db3")
        ) {
            out.push(p.to_path_buf());
        }
    }
    for i in inputs {
        if i.is_file() {
            out.push(i.clone());
        } else {
            walk(i, &mut out);
        }
    }
    out
}

/// BLAKE3 of the file bytes, hashed on every core (the ingest waits for the id) from mapped
/// windows (see `mapped`).
pub fn session_id(path: &Path) -> Result<String, IngestError> {
    let io = |e| IngestError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut h = blake3::Hasher::new();
    let mut off = 0;
    if let Some(mut windows) = mapped::Windows::new(&f, len) {
        while off < len {
            let n = (len - off).min(mapped::WINDOW);
            let Some(bytes) = windows.range(off, n) else {
                break;
            };
            h.update_rayon(bytes);
            off += n;
        }
    }
    // Whatever could not be mapped (a pipe, say) is read.
    if off < len || len == 0 {
        std::io::Seek::seek(&mut f, std::io::SeekFrom::Start(off)).map_err(io)?;
        h.update_reader(&mut f).map_err(io)?;
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Ingests every input in parallel; a failing input does not stop the others. The one error
/// for the whole call is a `sessions` table that cannot be read: without it no input can be
/// told apart from one already stored, and nothing is written.
pub fn ingest(
    wh: &Warehouse,
    inputs: &[PathBuf],
    opts: &IngestOptions,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<InputReport>, IngestError> {
    // Hash first, so that duplicates within one run are ingested once and in a stable order.
    let ids: Vec<(PathBuf, Result<String, IngestError>)> = inputs
        .par_iter()
        .map(|p| (p.clone(), session_id(p)))
        .collect();
    let known = session::committed_sessions(wh)?;
    let mut seen = std::collections::BTreeSet::new();
    let jobs: Vec<(PathBuf, Result<String, IngestError>, bool)> = ids
        .into_iter()
        .map(|(p, id)| {
            let dup = match &id {
                Ok(id) => known.contains(id) || !seen.insert(id.clone()),
                Err(_) => false,
            };
            (p, id, dup)
        })
        .collect();
    let reports: Vec<InputReport> = jobs
        .par_iter()
        .map(|(path, id, dup)| {
            let r = match id {
                Err(e) => failed(path, e.to_string()),
                Ok(id) if *dup => InputReport {
                    path: path.display().to_string(),
                    session_id: Some(id.clone()),
                    status: InputStatus::Skipped,
                    messages: 0,
                    lidar_frames: 0,
                    lidar_points: 0,
                    error: None,
                    note: Some("already in the warehouse (same file bytes); nothing added".into()),
                },
                Ok(id) => match session::ingest_one(wh, path, id, opts) {
                    Ok(r) => r,
                    Err(e) => failed(path, e.to_string()),
                },
            };
            progress();
            r
        })
        .collect();
    // The per-session tables gain a file per session: merged once enough accumulate, so that
    // reads stay flat however many sessions the warehouse holds (`warehouse::compact`).
    // Best effort: a concurrent writer's commit only defers it to the next ingest.
    if reports
        .iter()
        .any(|r| r.status != InputStatus::Skipped && r.session_id.is_some())
    {
        wh.compact_due(&Table::INGEST);
    }
    Ok(reports)
}

fn failed(path: &Path, error: String) -> InputReport {
    InputReport {
        path: path.display().to_string(),
        session_id: None,
        status: InputStatus::Failed,
        messages: 0,
        lidar_frames: 0,
        lidar_points: 0,
        error: Some(error),
        note: None,
    }
}

/// What `sogm inspect` prints: the catalogue of a log without ingesting it.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub path: String,
    pub format: Format,
    pub profile: String,
    pub messages: i64,
    pub start_ns: Option<i64>,
    pub end_ns: Option<i64>,
    pub topics: Vec<tables::TopicRow>,
    pub status: String,
    pub errors: Vec<String>,
    pub bytes_unread: u64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub message_list: Vec<MessageEntry>,
}

/// One message as catalogued (for conformance checks).
#[derive(Debug, Clone, Serialize)]
pub struct MessageEntry {
    pub topic: String,
    pub channel_id: u32,
    pub sequence: u32,
    pub log_time: i64,
    pub publish_time: i64,
    pub data_len: usize,
}

pub fn inspect(path: &Path, list_messages: bool) -> Result<Inspection, IngestError> {
    let format = Format::detect(path).ok_or_else(|| IngestError::Unreadable {
        path: path.display().to_string(),
        msg: "not an MCAP, ROS 1 bag or ROS 2 db3 file".into(),
    })?;
    let total = std::fs::metadata(path)
        .map_err(|e| IngestError::Io {
            path: path.display().to_string(),
            source: e,
        })?
        .len();
    let mut cat = session::Catalogue::new(list_messages);
    let end = format.reader().read(path, total, &mut cat);
    if end.fatal {
        return Err(IngestError::Unreadable {
            path: path.display().to_string(),
            msg: end.errors.join("; "),
        });
    }
    let status = if end.errors.is_empty() {
        "clean"
    } else {
        "lossy"
    };
    Ok(Inspection {
        path: path.display().to_string(),
        format,
        profile: cat.profile.clone(),
        messages: cat.messages,
        start_ns: cat.start,
        end_ns: cat.end,
        topics: cat.rows(),
        status: status.into(),
        errors: end.errors,
        bytes_unread: end.bytes_unread,
        message_list: cat.list,
    })
}

#[cfg(test)]
mod tests {
    use super::InputStatus;

    #[test]
    fn input_status_keeps_its_stored_names() {
        let all = [
            (InputStatus::Clean, "clean"),
            (InputStatus::Lossy, "lossy"),
            (InputStatus::Failed, "failed"),
            (InputStatus::Skipped, "skipped"),
        ];
        for (status, name) in all {
            assert_eq!(
                serde_json::to_string(&status).unwrap(),
                format!("\"{name}\"")
            );
            assert_eq!(status.as_str(), name);
            assert_eq!(status.to_string(), name);
        }
        assert_eq!(format!("{:<8}|", InputStatus::Lossy), "lossy   |");
    }
}
