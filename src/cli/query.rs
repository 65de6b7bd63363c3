//! `sogm query SQL` and `sogm snapshots`: curation over the warehouse (`warehouse::query`)
//! and dataset snapshots (`warehouse::snapshot`); `sogm maintain`: checkpoints, vacuum and log
//! retention (`warehouse::maintain`).

use super::{Ctx, Outcome, emit};
use crate::warehouse::Warehouse;
use crate::warehouse::query::{self, QueryError};
use crate::warehouse::snapshot::{self, Snapshot};
use polars::prelude::*;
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

fn csv_field(v: &serde_json::Value) -> String {
    let s = match v {
        serde_json::Value::Null => return String::new(),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

fn text_table(names: &[String], rows: &[serde_json::Value]) -> String {
    let cell = |v: &serde_json::Value| match v {
        serde_json::Value::Null => "null".to_string(),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| names.iter().map(|n| cell(&r[n])).collect())
        .collect();
    let width: Vec<usize> = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            cells
                .iter()
                .map(|r| r[i].chars().count())
                .chain([n.len()])
                .max()
                .unwrap_or(0)
                .min(100)
        })
        .collect();
    let line = |vals: &[String]| {
        vals.iter()
            .zip(&width)
            .map(|(v, w)| {
                let v: String = v.chars().take(*w).collect();
                format!("{v:<w$}")
            })
            .collect::<Vec<_>>()
            .join("  ")
            .trim_end()
            .to_string()
    };
    let mut s = line(names) + "\n";
    s += &line(&width.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>());
    s += "\n";
    for r in &cells {
        s += &line(r);
        s += "\n";
    }
    s
}

/// The selection of a result for a snapshot: its sessions, and its frames when it has them.
fn selection(df: &DataFrame) -> Result<(Vec<String>, Option<Vec<(String, i64)>>), QueryError> {
    let sessions = df.column("session_id").map_err(|_| {
        QueryError::Usage(
            "--save-as needs a session_id column in the result (and a frame column to select frames)"
                .into(),
        )
    })?;
    let sessions = sessions.cast(&DataType::String)?;
    let sessions = sessions.str()?;
    let frames = match df.column("frame") {
        Ok(f) => Some(f.cast(&DataType::Int64)?),
        Err(_) => None,
    };
    let mut out_s = Vec::new();
    let mut out_f = frames.as_ref().map(|_| Vec::new());
    for i in 0..df.height() {
        let Some(s) = sessions.get(i) else { continue };
        out_s.push(s.to_string());
        if let (Some(f), Some(out)) = (&frames, out_f.as_mut())
            && let Some(fr) = f.i64()?.get(i)
        {
            out.push((s.to_string(), fr));
        }
    }
    Ok((out_s, out_f))
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let mut pins = match &a.snapshot {
        Some(n) => Snapshot::load(wh.root(), n)?.pins(),
        None => Default::default(),
    };
    pins.extend(query::parse_pins(&a.at)?);
    let res = query::query(&wh, &a.sql, &pins)?;
    let mut df = res.frame;
    eprintln!(
        "query: {} rows × {} columns (read at {})",
        df.height(),
        df.width(),
        res.versions
            .iter()
            .map(|(t, v)| format!("{t}@{v}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    if let Some(name) = &a.save_as {
        let (sessions, frames) = selection(&df)?;
        let snap = Snapshot::new(name, Some(a.sql.clone()), res.versions, sessions, frames);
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
        let f = std::fs::File::create(out)
            .map_err(|e| anyhow::anyhow!("--out {}: {e}", out.display()))?;
        ParquetWriter::new(f)
            .finish(&mut df)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))?;
        eprintln!("wrote {} rows to {}", df.height(), out.display());
        return Ok(Outcome::Ok);
    }
    let rows = query::rows_json(&df)?;
    let names: Vec<String> = df
        .get_column_names()
        .iter()
        .map(|n| n.to_string())
        .collect();
    let text = match format {
        "json" => serde_json::Value::Array(rows).to_string() + "\n",
        "csv" => {
            let mut s = names.join(",") + "\n";
            for r in &rows {
                s += &names
                    .iter()
                    .map(|n| csv_field(&r[n]))
                    .collect::<Vec<_>>()
                    .join(",");
                s += "\n";
            }
            s
        }
        _ => text_table(&names, &rows),
    };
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
    /// Say what would be deleted without deleting anything (checkpoints are still written).
    #[arg(long)]
    dry_run: bool,
}

pub(crate) fn maintain(ctx: &Ctx, a: MaintainArgs) -> anyhow::Result<Outcome> {
    use crate::warehouse::Table;
    use std::collections::{BTreeMap, BTreeSet};
    let retention = super::simulate::parse_duration(&a.retention)?;
    anyhow::ensure!(
        retention >= 0.0,
        "--retention {}: a duration is not negative",
        a.retention
    );
    let wh = Warehouse::open(&ctx.warehouse)?;
    let _lock = wh.lock_stages("maintain")?;
    let mut protect: BTreeMap<Table, BTreeSet<u64>> = BTreeMap::new();
    let mut pins = |name: &str, v: u64| {
        if let Some(t) = Table::from_name(name) {
            protect.entry(t).or_default().insert(v);
        }
    };
    let snaps = snapshot::list(&ctx.warehouse);
    for s in &snaps {
        for (t, v) in s.pins() {
            pins(t.name(), v);
        }
    }
    let since_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
        - (retention * 1e3) as i64;
    let runs = crate::pipeline::lineage::runs(&wh)?;
    let recent: Vec<_> = runs
        .iter()
        .filter(|r| r.started_unix_ms >= since_ms)
        .collect();
    for r in &recent {
        for (k, v) in r.inputs.iter().chain(&r.outputs) {
            if let Ok(v) = v.parse::<u64>() {
                pins(k, v);
            }
        }
    }
    let opts = crate::warehouse::MaintainOptions {
        retention: std::time::Duration::from_secs_f64(retention),
        checkpoint_every: a.checkpoint_every,
        dry_run: a.dry_run,
    };
    let tables = wh.maintain(&opts, &protect)?;
    let v = json!({
        "dry_run": a.dry_run,
        "retention_s": retention,
        "snapshots_protected": snaps.len(),
        "runs_protected": recent.len(),
        "runs_older": runs.len() - recent.len(),
        "tables": tables,
    });
    emit(ctx, &v, || {
        let mut s = format!(
            "{} (retention {}, {} snapshots and {} recent runs protected; {} older runs can no longer be rerun where their versions were vacuumed)\n",
            if a.dry_run { "would delete" } else { "deleted" },
            a.retention,
            snaps.len(),
            recent.len(),
            runs.len() - recent.len()
        );
        for t in &tables {
            s += &format!(
                "{:<16} v{:<5} checkpoint {:<8} files {:>5} ({:.1} MB)  log files {:>4}  kept versions {}\n",
                t.table,
                t.version,
                t.last_checkpoint.map_or("-".into(), |c| format!("v{c}")),
                t.files_deleted,
                t.bytes_deleted as f64 / 1e6,
                t.log_files_deleted,
                t.kept_versions.len()
            );
        }
        s
    });
    Ok(Outcome::Ok)
}
