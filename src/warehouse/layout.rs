//! Where things are in a warehouse: table folders (or URLs on an object store), the
//! `data/<session>/<attempt>/part-N.parquet` layout of data files, and the listing, sizing and
//! discarding of the files under them.

use super::{Result, Table, Warehouse, WarehouseError};
use object_store::ObjectStoreExt;
use std::path::PathBuf;

/// The session folder of a data file's path (`data/<session>/<attempt>/part-N.parquet`); empty
/// for a compacted file, which holds many sessions.
pub fn session_of(rel: &str) -> &str {
    rel.strip_prefix("data/")
        .and_then(|r| r.split('/').next())
        .unwrap_or("")
}

/// The attempt folder of a data file's path (`data/<session>/<attempt>/part-N.parquet`).
pub fn attempt_of(rel: &str) -> &str {
    rel.strip_prefix("data/")
        .and_then(|r| r.split('/').nth(1))
        .unwrap_or("")
}

impl Warehouse {
    pub fn table_dir(&self, table: Table) -> PathBuf {
        self.root.join(table.name())
    }

    /// Whether the table's log holds anything: a creation cut short leaves an empty
    /// `_delta_log`, and the table is then created again.
    pub(super) fn exists(&self, table: Table) -> bool {
        match &self.remote {
            None => std::fs::read_dir(self.table_dir(table).join("_delta_log"))
                .is_ok_and(|mut d| d.next().is_some()),
            Some(r) => {
                let log = r.path(table.name(), "_delta_log");
                self.rt.block_on(async {
                    use futures::StreamExt;
                    matches!(r.store.list(Some(&log)).next().await, Some(Ok(_)))
                })
            }
        }
    }

    /// Where deltalake finds a table: its folder or its URL.
    pub(super) fn table_url(&self, table: Table) -> Result<url::Url> {
        match &self.remote {
            Some(r) => Ok(r.table_url(table.name())),
            None => url::Url::from_directory_path(self.table_dir(table))
                .map_err(|_| WarehouseError::NoTable(table.name().to_string())),
        }
    }

    /// Where a file of a table is, for messages.
    pub(super) fn file_location(&self, table: Table, rel: &str) -> String {
        match &self.remote {
            Some(r) => format!("{}{rel}", r.table_url(table.name())),
            None => self.table_dir(table).join(rel).display().to_string(),
        }
    }

    /// The attempt folders (`data/<session>/<attempt>/`) a table holds for a session, committed
    /// or not.
    pub fn attempts(&self, table: Table, session: &str) -> Result<Vec<String>> {
        let rel = format!("data/{session}");
        match &self.remote {
            None => Ok(std::fs::read_dir(self.table_dir(table).join(&rel))
                .map(|r| {
                    r.filter_map(|e| e.ok())
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .collect()
                })
                .unwrap_or_default()),
            Some(r) => {
                let p = r.path(table.name(), &rel);
                let l = self
                    .rt
                    .block_on(r.store.list_with_delimiter(Some(&p)))
                    .map_err(|e| WarehouseError::Store {
                        path: self.file_location(table, &rel),
                        source: e,
                    })?;
                Ok(l.common_prefixes
                    .iter()
                    .filter_map(|p| p.filename().map(String::from))
                    .collect())
            }
        }
    }

    /// Deletes staged files that will never be committed: the file or the whole folder at
    /// `rel` under a table. Best effort: what is left is unreferenced and harmless.
    pub fn discard(&self, table: Table, rel: &str) {
        match &self.remote {
            None => {
                let p = self.table_dir(table).join(rel);
                let _ = std::fs::remove_file(&p).or_else(|_| std::fs::remove_dir_all(&p));
            }
            Some(r) => {
                let p = r.path(table.name(), rel);
                self.rt.block_on(async {
                    use futures::StreamExt;
                    let _ = r.store.delete(&p).await;
                    let under: Vec<_> = r
                        .store
                        .list(Some(&p))
                        .filter_map(|m| async move { m.ok().map(|m| m.location) })
                        .collect()
                        .await;
                    for f in under {
                        let _ = r.store.delete(&f).await;
                    }
                });
            }
        }
    }

    /// Size in bytes of a table's file if it exists (when asking fails, it is taken to exist).
    pub(super) fn existing_size(&self, table: Table, rel: &str) -> Option<u64> {
        match &self.remote {
            None => match std::fs::metadata(self.table_dir(table).join(rel)) {
                Ok(m) => Some(m.len()),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
                Err(_) => Some(0),
            },
            Some(r) => match self.rt.block_on(r.store.head(&r.path(table.name(), rel))) {
                Ok(m) => Some(m.size),
                Err(object_store::Error::NotFound { .. }) => None,
                Err(_) => Some(0),
            },
        }
    }

    /// Size in bytes of a table's file (0 when it cannot be read).
    pub fn file_size(&self, table: Table, rel: &str) -> u64 {
        match &self.remote {
            None => std::fs::metadata(self.table_dir(table).join(rel))
                .map(|m| m.len())
                .unwrap_or(0),
            Some(r) => self
                .rt
                .block_on(r.store.head(&r.path(table.name(), rel)))
                .map(|m| m.size)
                .unwrap_or(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table whose creation was cut short (an empty `_delta_log`) is created again by the next
    /// open, and a table that exists is opened, not created over.
    #[test]
    fn an_empty_log_folder_is_created_again_on_open() {
        let dir = tempfile::tempdir().expect("tmp");
        drop(Warehouse::open(dir.path()).expect("open"));
        let log = dir.path().join(Table::Sessions.name()).join("_delta_log");
        std::fs::remove_dir_all(&log).expect("rm");
        std::fs::create_dir_all(&log).expect("mkdir");
        let wh = Warehouse::open(dir.path()).expect("reopen");
        assert_eq!(wh.version(Table::Sessions).expect("v"), Some(0));
        assert_eq!(wh.version(Table::Topics).expect("v"), Some(0));
        assert!(wh.files(Table::Sessions, None).expect("files").is_empty());
    }
}
