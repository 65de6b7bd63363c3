//! Warehouse maintenance (`sogm maintain`): compaction of the small tables that only grow
//! (`Warehouse::compactions`), then checkpoints, vacuum and log retention
//! (`Warehouse::maintain`), keeping readable every version a dataset snapshot pins and every
//! version a recent run read or wrote, so that `sogm rerun` keeps working for those runs.

use crate::warehouse::snapshot;
use crate::warehouse::{
    CompactOptions, MaintainOptions, Table, TableCompaction, TableMaintenance, Warehouse,
    WarehouseError,
};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum MaintenanceError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Lineage(#[from] super::lineage::LineageError),
}

/// What maintenance kept and deleted.
#[derive(Debug, Clone, Serialize)]
pub struct Maintenance {
    pub dry_run: bool,
    pub retention_s: f64,
    pub snapshots_protected: usize,
    /// Runs started inside the retention window, whose versions stay readable.
    pub runs_protected: usize,
    /// Older runs: their versions may be vacuumed.
    pub runs_older: usize,
    /// Compactions committed (none in a dry run).
    pub compacted: Vec<TableCompaction>,
    pub tables: Vec<TableMaintenance>,
}

/// Maintains the warehouse at `warehouse` under the stage lock, with a retention window of
/// `retention_s` seconds; tables with `compact_min_files` small files or more are compacted
/// first, so that the vacuum can later drop the files they merged.
pub fn maintain(
    warehouse: &Path,
    retention_s: f64,
    checkpoint_every: u64,
    compact_min_files: usize,
    dry_run: bool,
) -> Result<Maintenance, MaintenanceError> {
    let wh = Warehouse::open(warehouse)?;
    let _lock = wh.lock_stages("maintain")?;
    let mut protect: BTreeMap<Table, BTreeSet<u64>> = BTreeMap::new();
    let mut pins = |name: &str, v: u64| {
        if let Some(t) = Table::from_name(name) {
            protect.entry(t).or_default().insert(v);
        }
    };
    let snaps = snapshot::list(warehouse);
    for s in &snaps {
        for (t, v) in s.pins() {
            pins(t.name(), v);
        }
    }
    let since_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
        - (retention_s * 1e3) as i64;
    let runs = super::lineage::runs(&wh)?;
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
    let mut compacted = Vec::new();
    if !dry_run {
        let copts = CompactOptions {
            min_files: compact_min_files,
            ..CompactOptions::default()
        };
        for c in wh.compactions(&Table::ALL, &copts) {
            if let Some(c) = c?.filter(|c| c.version.is_some()) {
                compacted.push(c);
            }
        }
    }
    let opts = MaintainOptions {
        retention: std::time::Duration::from_secs_f64(retention_s),
        checkpoint_every,
        dry_run,
    };
    let tables = wh.maintain(&opts, &protect)?;
    Ok(Maintenance {
        dry_run,
        retention_s,
        snapshots_protected: snaps.len(),
        runs_protected: recent.len(),
        runs_older: runs.len() - recent.len(),
        compacted,
        tables,
    })
}

impl Maintenance {
    /// What was deleted (or would be), table by table; `retention` as the user wrote it.
    pub fn describe(&self, retention: &str) -> String {
        let mut s = format!(
            "{} (retention {retention}, {} snapshots and {} recent runs protected; {} older runs can no longer be rerun where their versions were vacuumed)\n",
            if self.dry_run {
                "would delete"
            } else {
                "deleted"
            },
            self.snapshots_protected,
            self.runs_protected,
            self.runs_older
        );
        for c in &self.compacted {
            s += &format!(
                "{:<16} compacted {} small files into {} ({} rows, {:.1} MB): {} files now\n",
                c.table,
                c.files_merged,
                c.files_written,
                c.rows,
                c.bytes_written as f64 / 1e6,
                c.files_after
            );
        }
        for t in &self.tables {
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
    }
}
