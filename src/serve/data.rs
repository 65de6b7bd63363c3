//! What the dashboard shows, read from the warehouse: session summaries with their label shares,
//! one session's per-frame timeline, the model registry, the reports on disk. Every read goes
//! through the warehouse's own readers (the `sessions` and `labels` tables through the SQL
//! engine of `sogm query`), so the pages show what the command line shows.

use super::ServeError;
use crate::geom::label::NAMES;
use crate::warehouse::query::{query, rows_json};
use crate::warehouse::{Table, Warehouse};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One row of the sessions page.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRow {
    pub session_id: String,
    pub source_path: String,
    pub status: String,
    pub format: String,
    pub frames: i64,
    pub points: i64,
    pub duration_s: f64,
    /// Share of the session's labelled points per label name (empty before annotation).
    pub label_shares: BTreeMap<String, f64>,
}

fn sql_rows(wh: &Warehouse, sql: &str) -> Result<Vec<serde_json::Value>, ServeError> {
    let r = query(wh, sql, &BTreeMap::new(), None).map_err(|e| ServeError::Read(e.to_string()))?;
    rows_json(&r.frame).map_err(|e| ServeError::Read(e.to_string()))
}

fn label_name(v: &serde_json::Value) -> String {
    v.as_i64()
        .and_then(|l| NAMES.get(l as usize))
        .map_or_else(|| v.to_string(), |n| n.to_string())
}

/// Every session with its counts, duration and label shares, in ingest order.
pub fn sessions(wh: &Warehouse) -> Result<Vec<SessionRow>, ServeError> {
    if wh.version(Table::Sessions)?.is_none() {
        return Ok(vec![]);
    }
    let mut shares: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    if wh.version(Table::Labels)?.is_some() {
        for r in sql_rows(
            wh,
            "SELECT session_id, label, COUNT(*) AS n FROM labels GROUP BY session_id, label",
        )? {
            let s = r["session_id"].as_str().unwrap_or_default().to_string();
            let n = r["n"].as_f64().unwrap_or(0.0);
            *shares
                .entry(s)
                .or_default()
                .entry(label_name(&r["label"]))
                .or_default() += n;
        }
    }
    for m in shares.values_mut() {
        let total: f64 = m.values().sum();
        for v in m.values_mut() {
            *v /= total.max(1.0);
        }
    }
    let rows = sql_rows(
        wh,
        "SELECT session_id, source_path, status, format, lidar_frames, lidar_points, start_ns, \
         end_ns FROM sessions",
    )?;
    Ok(rows
        .into_iter()
        .map(|r| {
            let id = r["session_id"].as_str().unwrap_or_default().to_string();
            let text = |k: &str| r[k].as_str().unwrap_or_default().to_string();
            let (a, b) = (
                r["start_ns"].as_i64().unwrap_or(0),
                r["end_ns"].as_i64().unwrap_or(0),
            );
            SessionRow {
                label_shares: shares.remove(&id).unwrap_or_default(),
                session_id: id,
                source_path: text("source_path"),
                status: text("status"),
                format: text("format"),
                frames: r["lidar_frames"].as_i64().unwrap_or(0),
                points: r["lidar_points"].as_i64().unwrap_or(0),
                duration_s: (b - a).max(0) as f64 * 1e-9,
            }
        })
        .collect())
}

/// The one session of `all` whose id is `id` or starts with it.
pub fn session(all: &[SessionRow], id: &str) -> Result<SessionRow, ServeError> {
    let mut m: Vec<SessionRow> = all
        .iter()
        .filter(|s| s.session_id.starts_with(id))
        .cloned()
        .collect();
    match m.len() {
        1 => Ok(m.remove(0)),
        0 => Err(ServeError::NotFound(format!("no session starts with {id}"))),
        _ => Err(ServeError::NotFound(format!(
            "{id} matches {} sessions: give more of the id",
            m.len()
        ))),
    }
}

/// One frame of a session's timeline: its time after the first frame and its points per label.
#[derive(Debug, Clone, Serialize)]
pub struct TimelineFrame {
    pub frame: i64,
    pub t_s: f64,
    pub points: BTreeMap<String, u64>,
}

/// The session's frames in order with their label counts (frames without labels have none).
pub fn timeline(wh: &Warehouse, session: &str) -> Result<Vec<TimelineFrame>, ServeError> {
    if wh.version(Table::LidarFrames)?.is_none() {
        return Ok(vec![]);
    }
    let frames = sql_rows(
        wh,
        &format!(
            "SELECT frame, stamp_ns FROM lidar_frames WHERE session_id = '{session}' ORDER BY frame"
        ),
    )?;
    let t0 = frames
        .first()
        .and_then(|r| r["stamp_ns"].as_i64())
        .unwrap_or(0);
    let mut out: BTreeMap<i64, TimelineFrame> = frames
        .iter()
        .map(|r| {
            let f = r["frame"].as_i64().unwrap_or(0);
            let t = (r["stamp_ns"].as_i64().unwrap_or(t0) - t0) as f64 * 1e-9;
            (
                f,
                TimelineFrame {
                    frame: f,
                    t_s: t,
                    points: BTreeMap::new(),
                },
            )
        })
        .collect();
    if wh.version(Table::Labels)?.is_some() {
        for r in sql_rows(
            wh,
            &format!(
                "SELECT frame, label, COUNT(*) AS n FROM labels WHERE session_id = '{session}' \
                 GROUP BY frame, label"
            ),
        )? {
            let f = r["frame"].as_i64().unwrap_or(-1);
            if let Some(tf) = out.get_mut(&f) {
                tf.points
                    .insert(label_name(&r["label"]), r["n"].as_u64().unwrap_or(0));
            }
        }
    }
    Ok(out.into_values().collect())
}

/// A report folder under `<warehouse>/reports/` with its files.
#[derive(Debug, Clone, Serialize)]
pub struct ReportDir {
    pub name: String,
    pub files: Vec<String>,
    pub pngs: Vec<String>,
    pub has_html: bool,
}

/// The report folders, newest first.
pub fn reports(root: &Path) -> Result<Vec<ReportDir>, ServeError> {
    let dir = root.join("reports");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(vec![]);
    };
    let mut out: Vec<(std::time::SystemTime, ReportDir)> = Vec::new();
    for e in entries.flatten() {
        let path = e.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(String::from) else {
            continue;
        };
        if !path.is_dir() || !super::safe_name(&name) {
            continue;
        }
        let mut files: Vec<String> = std::fs::read_dir(&path)
            .map_err(|e| ServeError::Read(format!("{}: {e}", path.display())))?
            .flatten()
            .filter_map(|f| f.file_name().to_str().map(String::from))
            .filter(|f| super::safe_name(f))
            .collect();
        files.sort();
        let modified = e
            .metadata()
            .and_then(|m| m.modified())
            .unwrap_or(std::time::UNIX_EPOCH);
        out.push((
            modified,
            ReportDir {
                pngs: files
                    .iter()
                    .filter(|f| f.ends_with(".png"))
                    .cloned()
                    .collect(),
                has_html: files.iter().any(|f| f == "report.html"),
                name,
                files,
            },
        ));
    }
    out.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.name.cmp(&b.1.name)));
    Ok(out.into_iter().map(|(_, r)| r).collect())
}

/// `<root>/<sub>/<name>` when `name` is a plain file name and the file is inside `<root>/<sub>`
/// once links are resolved: the one way a request path reaches the disk.
pub fn inside(root: &Path, sub: &[&str], name: &str) -> Result<PathBuf, ServeError> {
    if !super::safe_name(name) || sub.iter().any(|s| !super::safe_name(s)) {
        return Err(ServeError::Refused(format!(
            "{name:?} is not a file name here"
        )));
    }
    let mut base = root.to_path_buf();
    for s in sub {
        base.push(s);
    }
    let path = base.join(name);
    let (Ok(b), Ok(p)) = (base.canonicalize(), path.canonicalize()) else {
        return Err(ServeError::NotFound(format!("{name} is not there")));
    };
    let r = root
        .canonicalize()
        .map_err(|e| ServeError::Read(format!("{}: {e}", root.display())))?;
    if !b.starts_with(&r) || !p.starts_with(&b) {
        return Err(ServeError::Refused(format!(
            "{name} resolves outside the warehouse"
        )));
    }
    Ok(p)
}
