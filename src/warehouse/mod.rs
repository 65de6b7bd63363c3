//! The warehouse: one Delta Lake table per kind of record, Parquet files written by arrow-rs.
//!
//! Layout: `<root>/<table>/_delta_log/*.json` plus `<root>/<table>/data/<session>/<attempt>/
//! part-NNNNN.parquet`, and for the small tables that only grow
//! `<root>/<table>/compacted/<digest>/part-00000.parquet` files that merge many sessions
//! (`compact`). File names come from session ids (BLAKE3 hex), digests and counters only, never
//! from names found in a log. A session's files are staged (written, not yet referenced), then
//! committed table by table with the `sessions` table last: a session exists exactly when its
//! `sessions` row is committed, and rows that an interrupted ingest committed to other tables
//! are removed before that session is ingested again (see `ingest`).
//!
//! Schemas are declared in `schemas/<table>.json` and compiled in; every staged batch is checked
//! against them.

mod compact;
mod files;
mod layout;
mod lease;
mod lock;
mod maintain;
pub mod query;
mod read;
pub mod registry;
mod replace;
mod replica;
pub mod result;
mod session_commit;
pub mod snapshot;
mod stage;
mod store;
mod table;

use deltalake::kernel::StructType;
use deltalake::kernel::engine::arrow_conversion::TryIntoKernel;
use deltalake::operations::create::CreateBuilder;
use deltalake::protocol::SaveMode;
use deltalake::{DeltaTable, TableProperty};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use compact::{CompactOptions, TableCompaction};
pub use layout::{attempt_of, session_of};
pub use lock::StageLock;
pub use maintain::{MaintainOptions, TableMaintenance};
pub(crate) use read::runs;
pub use read::{Frames, column};
pub(crate) use replace::replace;
pub use stage::{StageWriter, Staged};
pub use table::Table;

/// Errors of the warehouse.
#[derive(Debug, thiserror::Error)]
pub enum WarehouseError {
    #[error("table {table}")]
    Delta {
        table: String,
        source: deltalake::DeltaTableError,
    },
    #[error("table {table}: batch schema {found} does not match schemas/{table}.json ({expected})")]
    SchemaMismatch {
        table: String,
        expected: String,
        found: String,
    },
    #[error("writing {path}: {msg}")]
    Write { path: String, msg: String },
    #[error("reading {path}: {msg}")]
    Read { path: String, msg: String },
    #[error(
        "table {0} does not exist yet in this warehouse; ingest a log first (sogm ingest FILE)"
    )]
    NoTable(String),
    #[error(
        "table {table}: column {column} is missing or not {expected}; the warehouse was written by another schema version"
    )]
    Column {
        table: String,
        column: String,
        expected: &'static str,
    },
    #[error(
        "table {table} is pinned at version {version} (a dataset snapshot): it is read-only here"
    )]
    Pinned { table: String, version: u64 },
    #[error("warehouse {location}: {msg}")]
    Location { location: String, msg: String },
    #[error(
        "warehouse {location} is on an object store, where {what} is not supported; run it on a local warehouse (copy the tables down, e.g. with `aws s3 sync` or `azcopy`), or use the object store for the per-session stage (`sogm ingest --shard I/N`, `sogm run --shard I/N`)"
    )]
    LocalOnly { location: String, what: String },
    #[error("object store {path}")]
    Store {
        path: String,
        source: object_store::Error,
    },
    #[error("io on {path}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error(
        "table {table}: version {version}, committed by another writer while this command wrote session {session}, holds {what}; nothing of this command's commit landed: rerun it"
    )]
    Conflict {
        table: String,
        session: String,
        version: u64,
        what: String,
    },
    #[error("table {table} version {version} can no longer be read: {detail}")]
    Vacuumed {
        table: String,
        version: u64,
        detail: String,
    },
}

pub type Result<T> = std::result::Result<T, WarehouseError>;

/// Commits between the checkpoints deltalake writes after a commit (tables created by sogm;
/// `session_commit` writes them at the same versions).
const CHECKPOINT_INTERVAL: u64 = 10;

pub struct Warehouse {
    /// The folder, or for an object-store warehouse its URL as given.
    root: PathBuf,
    /// Set when the warehouse is on an object store (`store`).
    remote: Option<store::Remote>,
    rt: tokio::runtime::Runtime,
    /// Tables read at a fixed version (a dataset snapshot) instead of their latest; they
    /// refuse writes.
    pins: BTreeMap<Table, u64>,
    /// Where this command keeps an object-store warehouse's files (`files_dir`).
    scratch: Option<files::Scratch>,
    /// The table snapshots this command has loaded: the latest of each table (used while no
    /// commit has landed since) and those of pinned tables. Loading a snapshot replays a
    /// checkpoint with a row per data file, which at thousands of sessions costs more than the
    /// work a command does with it (BENCHMARKS.md, "Scale").
    snapshots: std::sync::Mutex<BTreeMap<Table, Kept>>,
    /// Seconds this command spent loading each table's snapshot (`load_seconds`).
    loads: std::sync::Mutex<BTreeMap<Table, f64>>,
    /// Sessions listed per table without its snapshot (`read::partition_files`), and what
    /// each listing found at which version.
    lazy: std::sync::Mutex<BTreeMap<Table, u32>>,
    listed: std::sync::Mutex<Listed>,
}

type Listed = BTreeMap<(Table, String), (u64, Vec<String>)>;

/// Sessions of a partitioned table a command lists without loading its snapshot before it
/// loads it: a listing replays the whole log, so past a few the one load is cheaper.
const LAZY_LISTINGS: u32 = 4;

/// A snapshot a command keeps, and how many of its own commits deltalake has applied to it
/// since it was loaded.
#[derive(Clone)]
struct Kept {
    table: DeltaTable,
    updates: u32,
}

/// Own commits applied to a kept snapshot before it is loaded again: deltalake's in-place update
/// grows the snapshot's file batches with every commit it applies, so that a command committing
/// a thousand times (a night's ingest) spends more on each update than a load costs; a load
/// reads the newest checkpoint, written every `CHECKPOINT_INTERVAL` commits.
const MAX_UPDATES: u32 = 10;

fn runtime(root: &Path) -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| WarehouseError::Io {
            path: root.display().to_string(),
            source: e,
        })
}

impl Warehouse {
    /// Opens (creating its tables when missing) the warehouse in the folder `root`, or on the
    /// object store `root` names (`s3://`, `az://` or `gs://` URLs).
    pub fn open(root: &Path) -> Result<Warehouse> {
        let (root, remote) = match store::remote_url(root)? {
            Some(url) => (root.to_path_buf(), Some(store::Remote::open(url)?)),
            None => {
                std::fs::create_dir_all(root).map_err(|e| WarehouseError::Io {
                    path: root.display().to_string(),
                    source: e,
                })?;
                let root = root.canonicalize().map_err(|e| WarehouseError::Io {
                    path: root.display().to_string(),
                    source: e,
                })?;
                (root, None)
            }
        };
        let rt = runtime(&root)?;
        let scratch = remote
            .as_ref()
            .map(|r| files::Scratch::new(&r.url))
            .transpose()?;
        let wh = Warehouse {
            root,
            remote,
            rt,
            pins: BTreeMap::new(),
            scratch,
            snapshots: Default::default(),
            loads: Default::default(),
            lazy: Default::default(),
            listed: Default::default(),
        };
        // Creating tables up front keeps parallel ingests from racing to create version 0. A
        // table that exists is not loaded here: a command loads only the tables it uses.
        for t in Table::ALL {
            if !wh.exists(t) {
                wh.table(t)?;
            }
        }
        Ok(wh)
    }

    /// A warehouse on `remote` without its tables created (for unit tests of the store
    /// helpers, whose in-memory store deltalake cannot open).
    #[cfg(test)]
    fn with_remote_for_tests(remote: store::Remote) -> Result<Warehouse> {
        let root = PathBuf::from(remote.url.as_str());
        Ok(Warehouse {
            rt: runtime(&root)?,
            scratch: Some(files::Scratch::new(&remote.url)?),
            root,
            remote: Some(remote),
            pins: BTreeMap::new(),
            snapshots: Default::default(),
            loads: Default::default(),
            lazy: Default::default(),
            listed: Default::default(),
        })
    }

    /// Whether `root` names an object store (a URL) rather than a folder.
    pub fn names_object_store(root: &Path) -> bool {
        !matches!(store::remote_url(root), Ok(None))
    }

    /// Where an object-store warehouse's credentials come from; None for a local folder.
    pub fn credentials_hint(root: &Path) -> Option<&'static str> {
        store::credentials_hint(root)
    }

    /// Fails, naming `what`, on an object-store warehouse: for the work that needs the tables
    /// in local folders (a rerun's replay warehouse).
    pub fn require_local(&self, what: &str) -> Result<()> {
        match &self.remote {
            Some(r) => Err(WarehouseError::LocalOnly {
                location: r.url.to_string(),
                what: what.to_string(),
            }),
            None => Ok(()),
        }
    }

    /// The same warehouse with `pins` read at those versions: every read (`files`, `read`,
    /// `read_session`, `version`) of a pinned table sees that version, and writing it fails.
    pub fn open_pinned(root: &Path, pins: BTreeMap<Table, u64>) -> Result<Warehouse> {
        let mut wh = Warehouse::open(root)?;
        for (t, v) in &pins {
            // Fails now, naming the table, when the version is gone or never existed.
            wh.open_version(*t, Some(*v))?;
        }
        wh.pins = pins;
        Ok(wh)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn delta_err(table: Table) -> impl Fn(deltalake::DeltaTableError) -> WarehouseError {
        move |e| WarehouseError::Delta {
            table: table.name().to_string(),
            source: e,
        }
    }

    /// Opens the table at its latest version, creating it when missing.
    fn table(&self, table: Table) -> Result<DeltaTable> {
        // A table that is kept, or exists and loads, is not created over.
        if let Ok(t) = self.open_version(table, None) {
            return Ok(t);
        }
        let dir = self.table_dir(table);
        if self.remote.is_none() {
            std::fs::create_dir_all(&dir).map_err(|e| WarehouseError::Io {
                path: dir.display().to_string(),
                source: e,
            })?;
        }
        let loc = match &self.remote {
            Some(r) => r.table_url(table.name()).to_string(),
            None => dir.display().to_string(),
        };
        let schema: StructType = table
            .schema()
            .as_ref()
            .try_into_kernel()
            .map_err(|e: arrow::error::ArrowError| Self::delta_err(table)(e.into()))?;
        let create = || {
            self.rt.block_on(async {
                CreateBuilder::new()
                    .with_location(loc.clone())
                    .with_columns(schema.fields().cloned())
                    .with_partition_columns(table.partition_columns())
                    .with_configuration_property(
                        TableProperty::EnableExpiredLogCleanup,
                        Some("false"),
                    )
                    // A checkpoint every 10 commits (deltalake's default is 100): opening a
                    // table then replays at most ten JSON commits (BENCHMARKS.md, "Scale").
                    .with_configuration_property(
                        TableProperty::CheckpointInterval,
                        Some(CHECKPOINT_INTERVAL.to_string()),
                    )
                    .with_save_mode(SaveMode::Ignore)
                    .await
            })
        };
        // Another process may create the table between our check and our commit: the loser of
        // that race finds it created on the second try.
        let t = create()
            .or_else(|_| create())
            .map_err(Self::delta_err(table))?;
        self.keep(table, &t, 0);
        Ok(t)
    }

    /// Seconds spent so far loading snapshots, by table name: the part of a command's time
    /// that grows with the files a table holds (stage reports list it).
    pub fn load_seconds(&self) -> BTreeMap<&'static str, f64> {
        let loads = self.loads.lock().unwrap_or_else(|e| e.into_inner());
        loads.iter().map(|(t, s)| (t.name(), *s)).collect()
    }

    pub(super) fn loaded(&self, table: Table, seconds: f64) {
        let mut loads = self.loads.lock().unwrap_or_else(|e| e.into_inner());
        *loads.entry(table).or_default() += seconds;
    }

    /// Counts one listing of `table` without its snapshot; false once `LAZY_LISTINGS` were.
    pub(super) fn count_lazy(&self, table: Table) -> bool {
        let mut lazy = self.lazy.lock().unwrap_or_else(|e| e.into_inner());
        let n = lazy.entry(table).or_default();
        *n += 1;
        *n <= LAZY_LISTINGS
    }

    /// A session's files as an earlier listing found them, and at which version.
    pub(super) fn listed(&self, key: &(Table, String)) -> Option<(u64, Vec<String>)> {
        let listed = self.listed.lock().unwrap_or_else(|e| e.into_inner());
        listed.get(key).cloned()
    }

    pub(super) fn remember(&self, key: (Table, String), version: u64, files: &[String]) {
        let mut listed = self.listed.lock().unwrap_or_else(|e| e.into_inner());
        listed.insert(key, (version, files.to_vec()));
    }

    /// Whether this command keeps a loaded latest snapshot of `table`.
    pub(super) fn is_kept(&self, table: Table) -> bool {
        let kept = self.snapshots.lock().unwrap_or_else(|e| e.into_inner());
        kept.contains_key(&table)
    }

    fn open_version(&self, table: Table, version: Option<u64>) -> Result<DeltaTable> {
        let version = version.or_else(|| self.pins.get(&table).copied());
        // The latest snapshot and a pinned one are kept and reused; a snapshot at any other
        // version is loaded for the call (a command that walks the versions keeps none).
        let keep = match version {
            None => true,
            Some(v) => self.pins.get(&table) == Some(&v),
        };
        let kept = keep
            .then(|| {
                let kept = self.snapshots.lock().unwrap_or_else(|e| e.into_inner());
                kept.get(&table).map(|k| k.table.clone())
            })
            .flatten();
        // A kept latest snapshot serves while no other commit has landed since; otherwise the
        // table is loaded again from its checkpoint.
        if let Some(t) = kept {
            let current = version.is_some() || self.latest_commit(table)? == t.version();
            if current {
                return Ok(t);
            }
        }
        if !self.exists(table) {
            return Err(WarehouseError::NoTable(table.name().to_string()));
        }
        if let Some(v) = version {
            self.check_readable(table, v)?;
        }
        let url = self.table_url(table)?;
        let started = std::time::Instant::now();
        let t = self
            .rt
            .block_on(async {
                match version {
                    Some(v) => deltalake::open_table_with_version(url, v as _).await,
                    None => deltalake::open_table(url).await,
                }
            })
            .map_err(Self::delta_err(table))?;
        self.loaded(table, started.elapsed().as_secs_f64());
        if keep {
            self.keep(table, &t, 0);
        }
        Ok(t)
    }

    /// Keeps `t`, the snapshot a commit of this command left (deltalake updated the one it read
    /// in place), unless it has applied `MAX_UPDATES` commits since its load: then the next
    /// use loads the table again.
    pub(super) fn keep_committed(&self, table: Table, t: &DeltaTable) {
        let mut kept = self.snapshots.lock().unwrap_or_else(|e| e.into_inner());
        let updates = kept.get(&table).map_or(1, |k| k.updates + 1);
        if updates > MAX_UPDATES {
            if kept
                .get(&table)
                .is_some_and(|k| k.table.version() < t.version())
            {
                kept.remove(&table);
            }
        } else {
            self.keep_in(&mut kept, table, t, updates);
        }
    }

    /// Keeps `t`, the latest or the pinned snapshot of `table`, for the rest of the command,
    /// unless a newer one is kept already (another thread's commit).
    fn keep(&self, table: Table, t: &DeltaTable, updates: u32) {
        let mut kept = self.snapshots.lock().unwrap_or_else(|e| e.into_inner());
        self.keep_in(&mut kept, table, t, updates);
    }

    fn keep_in(
        &self,
        kept: &mut BTreeMap<Table, Kept>,
        table: Table,
        t: &DeltaTable,
        updates: u32,
    ) {
        if let Some(pin) = self.pins.get(&table)
            && t.version() != Some(*pin)
        {
            return;
        }
        let newer = kept
            .get(&table)
            .is_some_and(|k| k.table.version() > t.version());
        if !newer {
            kept.insert(
                table,
                Kept {
                    table: t.clone(),
                    updates,
                },
            );
        }
    }
}
