//! Upkeep of a warehouse that lives for years (`sogm maintain`): Delta checkpoints, so that
//! opening a table replays at most a few commits; the removal of data files that no version
//! anyone may still read refers to (files superseded by relabelling, cache rebuilds and
//! re-ingests); and the removal of transaction-log files older than both the retention window
//! and the oldest such version.
//!
//! What "may still read" means is the retention policy: the latest version, every version
//! committed inside the retention window, and the versions the caller protects (the pins of
//! every dataset snapshot and the versions that recorded runs inside the window read or wrote,
//! so that `sogm rerun` keeps working for them). Nothing here commits: a checkpoint and a file
//! deletion leave every table version number as it was, so no pipeline stage key changes.
//! Each vacuum is recorded in `<root>/maintenance.json` (an object of the bucket on an object
//! store), and a read of a version whose files are gone fails with that record instead of a
//! missing-file error.

use super::{Result, Table, Warehouse, WarehouseError};
use object_store::ObjectStoreExt;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// What `maintain` does.
#[derive(Debug, Clone)]
pub struct MaintainOptions {
    /// Versions committed this recently stay readable (time travel, `--at`).
    pub retention: Duration,
    /// Write a checkpoint when the latest is this many commits behind (0: always).
    pub checkpoint_every: u64,
    /// Say what would be deleted without deleting it (checkpoints are still written).
    pub dry_run: bool,
}

/// What `maintain` did to one table.
#[derive(Debug, Clone, Serialize)]
pub struct TableMaintenance {
    pub table: String,
    pub version: u64,
    /// The checkpoint written now, if one was.
    pub checkpoint_written: Option<u64>,
    /// The newest checkpoint after this run.
    pub last_checkpoint: Option<u64>,
    /// Versions kept readable: the latest, those inside the window and the protected ones.
    pub kept_versions: Vec<u64>,
    pub files_deleted: usize,
    pub bytes_deleted: u64,
    pub log_files_deleted: usize,
}

/// One table's vacuum record: versions up to `latest` other than `kept` lost their files.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Vacuumed {
    at_unix_ms: i64,
    latest: u64,
    kept: BTreeSet<u64>,
    retention_s: u64,
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Warehouse {
    /// Reads `rel` under the warehouse root (None when it does not exist).
    pub(super) fn read_root_file(&self, rel: &str) -> Result<Option<Vec<u8>>> {
        match &self.remote {
            None => match std::fs::read(self.root.join(rel)) {
                Ok(b) => Ok(Some(b)),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                Err(e) => Err(WarehouseError::Io {
                    path: self.root.join(rel).display().to_string(),
                    source: e,
                }),
            },
            Some(r) => {
                let path = r.root_path(rel);
                match self
                    .rt
                    .block_on(async { r.store.get(&path).await?.bytes().await })
                {
                    Ok(b) => Ok(Some(b.to_vec())),
                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                    Err(e) => Err(WarehouseError::Store {
                        path: format!("{}{rel}", r.url),
                        source: e,
                    }),
                }
            }
        }
    }

    fn vacuum_records(&self) -> BTreeMap<String, Vacuumed> {
        self.read_root_file("maintenance.json")
            .ok()
            .flatten()
            .and_then(|t| serde_json::from_slice(&t).ok())
            .unwrap_or_default()
    }

    /// Fails clearly when `version` of `table` lost its files to a vacuum.
    pub(super) fn check_readable(&self, table: Table, version: u64) -> Result<()> {
        let Some(r) = self.vacuum_records().remove(table.name()) else {
            return Ok(());
        };
        if version > r.latest || r.kept.contains(&version) {
            return Ok(());
        }
        Err(WarehouseError::Vacuumed {
            table: table.name().to_string(),
            version,
            detail: format!(
                "its files were deleted by `sogm maintain` (retention {} s); the readable \
                 versions up to {} are {:?}, and every later one",
                r.retention_s, r.latest, r.kept
            ),
        })
    }

    /// The newest checkpoint version of a table (from `_last_checkpoint`).
    fn last_checkpoint(&self, table: Table) -> Option<u64> {
        let text = self
            .read_root_file(&format!("{}/_delta_log/_last_checkpoint", table.name()))
            .ok()??;
        serde_json::from_slice::<serde_json::Value>(&text).ok()?["version"].as_u64()
    }

    /// Versions of a table whose commit file is newer than `cutoff` (its modification time in
    /// the folder, or the object's last-modified time in the store); every version whose
    /// commit file is still in the log when `cutoff` is None (no file is looked at then).
    pub(super) fn versions_since(
        &self,
        table: Table,
        cutoff: Option<SystemTime>,
    ) -> Result<BTreeSet<u64>> {
        let version_of = |name: &str| {
            name.strip_suffix(".json")
                .filter(|s| s.len() == 20)
                .and_then(|s| s.parse::<u64>().ok())
        };
        let mut out = BTreeSet::new();
        if let Some(r) = &self.remote {
            use futures::TryStreamExt;
            let log = r.path(table.name(), "_delta_log");
            let metas: Vec<_> = self
                .rt
                .block_on(r.store.list(Some(&log)).try_collect())
                .map_err(|e| WarehouseError::Store {
                    path: self.file_location(table, "_delta_log/"),
                    source: e,
                })?;
            let cutoff: Option<chrono::DateTime<chrono::Utc>> = cutoff.map(Into::into);
            for m in metas {
                if let Some(v) = m.location.filename().and_then(version_of)
                    && cutoff.is_none_or(|c| m.last_modified >= c)
                {
                    out.insert(v);
                }
            }
            return Ok(out);
        }
        let dir = self.table_dir(table).join("_delta_log");
        let io = |e: std::io::Error| WarehouseError::Io {
            path: dir.display().to_string(),
            source: e,
        };
        for e in std::fs::read_dir(&dir).map_err(io)?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(v) = version_of(&name) else {
                continue;
            };
            let Some(cutoff) = cutoff else {
                out.insert(v);
                continue;
            };
            let m = e.metadata().and_then(|m| m.modified()).map_err(io)?;
            if m >= cutoff {
                out.insert(v);
            }
        }
        Ok(out)
    }

    /// Checkpoints, vacuums and trims the log of every table (see the module doc); `protect`
    /// holds, per table, versions that must stay readable whatever their age. The caller
    /// holds the stage lock, so no stage commits meanwhile.
    pub fn maintain(
        &self,
        opts: &MaintainOptions,
        protect: &BTreeMap<Table, BTreeSet<u64>>,
    ) -> Result<Vec<TableMaintenance>> {
        let cutoff = SystemTime::now()
            .checked_sub(opts.retention)
            .unwrap_or(UNIX_EPOCH);
        let cutoff_ms = cutoff
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        let mut records = self.vacuum_records();
        let mut out = Vec::new();
        for t in Table::ALL {
            if !self.exists(t) {
                continue;
            }
            let delta = Self::delta_err(t);
            // One open per table: its snapshot gives the version and feeds the vacuum plan.
            let table = self.open_version(t, None)?;
            let Some(latest) = table.version().map(|v| v as u64) else {
                continue;
            };
            let behind = self
                .last_checkpoint(t)
                .map_or(latest + 1, |c| latest.saturating_sub(c));
            let due = opts.checkpoint_every == 0 || behind >= opts.checkpoint_every;
            let checkpoint_written = if due {
                self.rt
                    .block_on(deltalake::checkpoints::create_checkpoint(&table, None))
                    .map_err(&delta)?;
                Some(latest)
            } else {
                None
            };
            let mut kept = self.versions_since(t, Some(cutoff))?;
            kept.insert(latest);
            if let Some(p) = protect.get(&t) {
                kept.extend(p.iter().copied().filter(|v| *v <= latest));
            }
            // A version read before an earlier vacuum stays in the kept set only if its files
            // are still there: a version lost then is not brought back.
            if let Some(r) = records.get(t.name()) {
                kept.retain(|v| *v > r.latest || r.kept.contains(v));
            }
            let keep: Vec<u64> = kept.iter().copied().collect();
            let log_store = table.log_store();
            let (_, plan) = self
                .rt
                .block_on(
                    table
                        .vacuum()
                        .with_keep_versions(&keep)
                        .with_retention_period(chrono::Duration::zero())
                        .with_enforce_retention_duration(false)
                        .with_dry_run(true)
                        .into_future(),
                )
                .map_err(&delta)?;
            // The plan comes from the log's tombstones, which name files an earlier vacuum
            // (or one killed midway) already deleted until the log is trimmed past them.
            let present: Vec<(&String, u64)> = plan
                .files_deleted
                .iter()
                .filter_map(|f| self.existing_size(t, f).map(|s| (f, s)))
                .collect();
            let bytes: u64 = present.iter().map(|p| p.1).sum();
            let (mut files_deleted, mut log_files_deleted) = (0, 0);
            if !opts.dry_run {
                // The record goes first: from now on a read of a dropped version says why.
                if !present.is_empty() {
                    records.insert(
                        t.name().to_string(),
                        Vacuumed {
                            at_unix_ms: now_ms(),
                            latest,
                            kept: kept.clone(),
                            retention_s: opts.retention.as_secs(),
                        },
                    );
                    self.write_records(&records)?;
                }
                let store = log_store.object_store(None);
                for (f, _) in &present {
                    let path = object_store::path::Path::from(f.as_str());
                    match self.rt.block_on(store.delete(&path)) {
                        // Gone since it was looked at: another maintenance deleted it.
                        Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                        Err(e) => {
                            return Err(WarehouseError::Io {
                                path: self.file_location(t, f),
                                source: std::io::Error::other(e.to_string()),
                            });
                        }
                    }
                    files_deleted += 1;
                }
                let oldest = kept.first().copied().unwrap_or(latest);
                log_files_deleted = self
                    .rt
                    .block_on(deltalake::checkpoints::cleanup_expired_logs_for(
                        oldest,
                        log_store.as_ref(),
                        cutoff_ms,
                        None,
                    ))
                    .map_err(&delta)?;
            }
            out.push(TableMaintenance {
                table: t.name().to_string(),
                version: latest,
                checkpoint_written,
                last_checkpoint: self.last_checkpoint(t),
                kept_versions: kept.into_iter().collect(),
                files_deleted: if opts.dry_run {
                    present.len()
                } else {
                    files_deleted
                },
                bytes_deleted: bytes,
                log_files_deleted,
            });
        }
        Ok(out)
    }

    fn write_records(&self, records: &BTreeMap<String, Vacuumed>) -> Result<()> {
        let text = serde_json::to_string_pretty(records).unwrap_or_default();
        if let Some(r) = &self.remote {
            // One put replaces an object whole: a reader sees the old record or the new one.
            let path = r.root_path("maintenance.json");
            return self
                .rt
                .block_on(r.store.put(&path, text.into_bytes().into()))
                .map(|_| ())
                .map_err(|e| WarehouseError::Store {
                    path: format!("{}maintenance.json", r.url),
                    source: e,
                });
        }
        let path = self.root.join("maintenance.json");
        super::replace(&path, text).map_err(|(_, e)| WarehouseError::Io {
            path: path.display().to_string(),
            source: e,
        })
    }
}
