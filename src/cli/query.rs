//! `sogm query SQL` and `sogm snapshots`: curation over the warehouse (`warehouse::query`)
//! and dataset snapshots (`warehouse::snapshot`); `sogm maintain`: checkpoints, vacuum and log
//! retention (`pipeline::maintenance`).

use super::{Ctx, Outcome, emit};
use crate::warehouse::Warehouse;
use crate::warehouse::query;
use crate::warehouse::snapshot::{self, Snapshot};
use serde_json::json;
use std::io::Write as _;
use std::path::PathBuf;

/// Example: `sogm query "SELECT session_id, count(*) AS n FROM labels WHERE label = 4 GROUP BY session_id" --format csv`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The SQL; tables are named as in `schemas/` (sessions, lidar_frames, labels, frames_2d,
    /// runs, ...) plus `models`.
    sql: String,
    /// Output: table (text), csv, json (an array of rows) or parquet (needs --out).
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json", "parquet"])]
    format: String,
    /// Write the result to this file instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Read a table at a version instead of its latest: TABLE@VERSION (repeatable).
    #[arg(long = "at")]
    at: Vec<String>,
    /// Read every table at the versions a snapshot pins.
    #[arg(long)]
    snapshot: Option<String>,
    /// Keep the selected sessions (column session_id) and frames (column frame, if present) as
    /// a dataset snapshot of this name, at the table versions the query read.
    #[arg(long)]
    save_as: Option<String>,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let mut pins = match &a.snapshot {
        Some(n) => Snapshot::load(wh.root(), n)?.pins(),
        None => Default::default(),
    };
    pins.extend(query::parse_pins(&a.at)?);
    let models = crate::eval::models::list(wh.root())?;
    let frame = crate::eval::models::frame(&models)
        .map_err(|e| query::QueryError::Polars(e.to_string()))?;
    let mut res = query::query(&wh, &a.sql, &pins, Some(frame))?;
    eprintln!("{}", res.log_line());
    if let Some(name) = &a.save_as {
        let (sessions, frames) = res.selection()?;
        // A snapshot pins the whole dataset, not only the tables the query read: training on
        // it reads the others at these versions too. Tables without rows stay unpinned, as
        // the query's own are (a cache built later is read at its latest).
        let mut tables = res.versions.clone();
        for t in crate::warehouse::Table::ALL {
            if !tables.contains_key(t.name())
                && let Some(v) = pins.get(&t).copied().or(wh.version(t)?)
                && !wh.files(t, Some(v))?.is_empty()
            {
                tables.insert(t.name().to_string(), v);
            }
        }
        let snap = Snapshot::new(name, Some(a.sql.clone()), tables, sessions, frames);
        let path = snap.save(wh.root())?;
        eprintln!(
            "snapshot {name}: {} sessions, {} frames, saved to {}; train on it with `sogm train --snapshot {name}`",
            snap.sessions.len(),
            snap.frames
                .as_ref()
                .map_or("all".to_string(), |f| f.len().to_string()),
            path.display()
        );
        // The selection itself is printed only when asked for (--out), not flooded to stdout.
        if ctx.json || a.out.is_none() {
            let v = json!({ "snapshot": snap.name, "path": path, "sessions": snap.sessions.len(), "frames": snap.frames.as_ref().map(Vec::len), "tables": snap.tables });
            emit(ctx, &v, || {
                format!("snapshot {name} saved: {}", path.display())
            });
            return Ok(Outcome::Ok);
        }
    }
    let format = if ctx.json { "json" } else { a.format.as_str() };
    if format == "parquet" {
        let out = a.out.as_ref().ok_or_else(|| {
            anyhow::anyhow!("--format parquet writes a file: give it with --out FILE.parquet")
        })?;
        res.write_parquet(out)?;
        eprintln!("wrote {} rows to {}", res.frame.height(), out.display());
        return Ok(Outcome::Ok);
    }
    let text = res.text(format)?;
    match &a.out {
        Some(out) => std::fs::write(out, text)
            .map_err(|e| anyhow::anyhow!("--out {}: {e}", out.display()))?,
        None => std::io::stdout().write_all(text.as_bytes())?,
    }
    Ok(Outcome::Ok)
}

pub(crate) fn snapshots(ctx: &Ctx) -> anyhow::Result<Outcome> {
    let all = snapshot::list(&ctx.warehouse);
    emit(ctx, &serde_json::to_value(&all)?, || {
        if all.is_empty() {
            return "no snapshots (make one with `sogm query SQL --save-as NAME`)".into();
        }
        all.iter()
            .map(|s| {
                format!(
                    "{:<20} {:>3} sessions {:>6} frames  {}",
                    s.name,
                    s.sessions.len(),
                    s.frames
                        .as_ref()
                        .map_or("all".to_string(), |f| f.len().to_string()),
                    s.query.as_deref().unwrap_or("")
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
    Ok(Outcome::Ok)
}

/// Example: `sogm maintain` (a week of time travel), `sogm maintain --retention 30d --dry-run`
#[derive(clap::Args, Debug)]
pub struct MaintainArgs {
    /// Versions committed this recently stay readable, and so do the versions every snapshot
    /// pins and that runs recorded this recently read or wrote (`sogm rerun` keeps working
    /// for them). Older versions lose their superseded files and, up to a checkpoint, their
    /// log entries. E.g. 7d, 12h, 0s.
    #[arg(long, default_value = "7d")]
    retention: String,
    /// Write a checkpoint when a table's latest is this many commits past its last one.
    #[arg(long, default_value_t = 10)]
    checkpoint_every: u64,
    /// Compact a small table (sessions, topics, lidar frames, odometry, transforms, actors,
    /// runs, annotation runs) that holds at least this many small files; the per-session stages
    /// compact at 32 by themselves.
    #[arg(long, default_value_t = 8)]
    compact_min_files: usize,
    /// Say what would be deleted without deleting anything (checkpoints are still written).
    #[arg(long)]
    dry_run: bool,
}

pub(crate) fn maintain(ctx: &Ctx, a: MaintainArgs) -> anyhow::Result<Outcome> {
    let retention = super::simulate::parse_duration(&a.retention)?;
    anyhow::ensure!(
        retention >= 0.0,
        "--retention {}: a duration is not negative",
        a.retention
    );
    let m = crate::pipeline::maintenance::maintain(
        &ctx.warehouse,
        retention,
        a.checkpoint_every,
        a.compact_min_files,
        a.dry_run,
    )?;
    emit(ctx, &serde_json::to_value(&m)?, || m.describe(&a.retention));
    Ok(Outcome::Ok)
}
