//! The warehouse: one Delta Lake table per kind of record, Parquet files written by arrow-rs.
//!
//! Layout: `<root>/<table>/_delta_log/*.json` plus `<root>/<table>/data/<session>/<attempt>/
//! part-NNNNN.parquet`. File names come from session ids (BLAKE3 hex) and counters only, never
//! from names found in a log. A session's files are staged (written, not yet referenced), then
//! committed table by table with the `sessions` table last: a session exists exactly when its
//! `sessions` row is committed, and rows that an interrupted ingest committed to other tables
//! are removed before that session is ingested again (see `ingest`).
//!
//! Schemas are declared in `schemas/<table>.json` and compiled in; every staged batch is checked
//! against them.

mod maintain;
pub mod query;
pub mod registry;
pub mod snapshot;
mod store;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use deltalake::kernel::engine::arrow_conversion::TryIntoKernel;
use deltalake::kernel::transaction::{CommitBuilder, CommitProperties};
use deltalake::kernel::{Action, Add, Remove, StructType};
use deltalake::operations::create::CreateBuilder;
use deltalake::protocol::{DeltaOperation, SaveMode};
use deltalake::{DeltaTable, TableProperty};
use object_store::ObjectStoreExt;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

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
    #[error("table {table} version {version} can no longer be read: {detail}")]
    Vacuumed {
        table: String,
        version: u64,
        detail: String,
    },
}

pub type Result<T> = std::result::Result<T, WarehouseError>;

/// Commits between the checkpoints deltalake writes after a commit (tables created by sogm).
const CHECKPOINT_INTERVAL: &str = "10";

pub use maintain::{MaintainOptions, TableMaintenance};

/// The tables of the warehouse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Table {
    Sessions,
    Topics,
    LidarFrames,
    LidarPoints,
    Odometry,
    Transforms,
    Actors,
    Poses,
    MapPoints,
    PermanentMap,
    Labels,
    AnnotationRuns,
    Frames2d,
    Runs,
    RiskMaps,
}

#[derive(Debug, Deserialize)]
struct SchemaFile {
    table: String,
    schema_version: u32,
    fields: Vec<FieldSpec>,
    #[serde(default)]
    partition_by: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct FieldSpec {
    name: String,
    #[serde(rename = "type")]
    ty: String,
    nullable: bool,
}

impl Table {
    pub const ALL: [Table; 15] = [
        Table::Sessions,
        Table::Topics,
        Table::LidarFrames,
        Table::LidarPoints,
        Table::Odometry,
        Table::Transforms,
        Table::Actors,
        Table::Poses,
        Table::MapPoints,
        Table::PermanentMap,
        Table::Labels,
        Table::AnnotationRuns,
        Table::Frames2d,
        Table::Runs,
        Table::RiskMaps,
    ];
    /// Tables written by `ingest`, one session per commit.
    pub const INGEST: [Table; 7] = [
        Table::Sessions,
        Table::Topics,
        Table::LidarFrames,
        Table::LidarPoints,
        Table::Odometry,
        Table::Transforms,
        Table::Actors,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Table::Sessions => "sessions",
            Table::Topics => "topics",
            Table::LidarFrames => "lidar_frames",
            Table::LidarPoints => "lidar_points",
            Table::Odometry => "odometry",
            Table::Transforms => "transforms",
            Table::Actors => "actors",
            Table::Poses => "poses",
            Table::MapPoints => "map_points",
            Table::PermanentMap => "permanent_map",
            Table::Labels => "labels",
            Table::AnnotationRuns => "annotation_runs",
            Table::Frames2d => "frames_2d",
            Table::Runs => "runs",
            Table::RiskMaps => "risk_maps",
        }
    }

    /// The table of a name as `name()` spells it.
    pub fn from_name(name: &str) -> Option<Table> {
        Table::ALL.into_iter().find(|t| t.name() == name)
    }

    fn declaration(self) -> &'static str {
        match self {
            Table::Sessions => include_str!("../../schemas/sessions.json"),
            Table::Topics => include_str!("../../schemas/topics.json"),
            Table::LidarFrames => include_str!("../../schemas/lidar_frames.json"),
            Table::LidarPoints => include_str!("../../schemas/lidar_points.json"),
            Table::Odometry => include_str!("../../schemas/odometry.json"),
            Table::Transforms => include_str!("../../schemas/transforms.json"),
            Table::Actors => include_str!("../../schemas/actors.json"),
            Table::Poses => include_str!("../../schemas/poses.json"),
            Table::MapPoints => include_str!("../../schemas/map_points.json"),
            Table::PermanentMap => include_str!("../../schemas/permanent_map.json"),
            Table::Labels => include_str!("../../schemas/labels.json"),
            Table::AnnotationRuns => include_str!("../../schemas/annotation_runs.json"),
            Table::Frames2d => include_str!("../../schemas/frames_2d.json"),
            Table::Runs => include_str!("../../schemas/runs.json"),
            Table::RiskMaps => include_str!("../../schemas/risk_maps.json"),
        }
    }

    /// The table's declaration in `schemas/`, parsed once per process.
    fn declared(self) -> &'static Declared {
        static CACHE: OnceLock<Vec<Declared>> = OnceLock::new();
        let all = CACHE.get_or_init(|| {
            Table::ALL
                .iter()
                .map(|t| parse_declaration(t.declaration()))
                .collect()
        });
        let i = Table::ALL.iter().position(|t| *t == self).unwrap_or(0);
        &all[i]
    }

    /// Arrow schema of the table, from its declaration in `schemas/`.
    pub fn schema(self) -> SchemaRef {
        self.declared().schema.clone()
    }

    /// Delta partition columns: their values live in the log, not in the Parquet files.
    pub fn partition_columns(self) -> Vec<String> {
        self.declared().partition_by.clone()
    }

    /// Schema of the Parquet files: the table schema without its partition columns.
    pub fn file_schema(self) -> SchemaRef {
        self.declared().file_schema.clone()
    }

    pub fn schema_version(self) -> u32 {
        self.declared().version
    }

    /// Rows per row group: lidar points are grouped by frames (see `ingest::session::SessionBuilder::flush_lidar`), the small
    /// tables by a row count that keeps one session in a handful of groups.
    fn row_group_rows(self) -> usize {
        match self {
            Table::LidarPoints
            | Table::Labels
            | Table::MapPoints
            | Table::PermanentMap
            | Table::Frames2d
            | Table::RiskMaps => 1 << 20,
            _ => 64 * 1024,
        }
    }
}

/// A parsed table declaration.
struct Declared {
    schema: SchemaRef,
    file_schema: SchemaRef,
    partition_by: Vec<String>,
    version: u32,
}

fn parse_declaration(text: &str) -> Declared {
    // The declarations are compiled in and covered by a test; a broken one is a build defect.
    let f: SchemaFile = serde_json::from_str(text).unwrap_or(SchemaFile {
        table: String::new(),
        schema_version: 0,
        fields: vec![],
        partition_by: vec![],
    });
    let fields: Vec<Field> = f
        .fields
        .iter()
        .map(|s| {
            let ty = match s.ty.as_str() {
                "utf8" => DataType::Utf8,
                "bool" => DataType::Boolean,
                "int8" => DataType::Int8,
                "int16" => DataType::Int16,
                "int32" => DataType::Int32,
                "int64" => DataType::Int64,
                "float32" => DataType::Float32,
                "float64" => DataType::Float64,
                _ => DataType::Null,
            };
            Field::new(&s.name, ty, s.nullable)
        })
        .collect();
    let mut meta = HashMap::new();
    meta.insert("sogm.table".to_string(), f.table.clone());
    meta.insert(
        "sogm.schema_version".to_string(),
        f.schema_version.to_string(),
    );
    let file_fields: Vec<Field> = fields
        .iter()
        .filter(|x| !f.partition_by.contains(x.name()))
        .cloned()
        .collect();
    Declared {
        file_schema: Arc::new(Schema::new(file_fields).with_metadata(meta.clone())),
        schema: Arc::new(Schema::new(fields).with_metadata(meta)),
        partition_by: f.partition_by,
        version: f.schema_version,
    }
}

/// A Parquet file written into a table folder but not yet committed.
#[derive(Debug, Clone)]
pub struct Staged {
    pub table: Table,
    /// Relative to the table root, `/`-separated.
    pub rel_path: String,
    pub size: i64,
    pub rows: i64,
    /// Partition column values (the session id for partitioned tables).
    pub partition: Vec<(String, String)>,
}

/// The stage lock of a warehouse, held while this lives (`Warehouse::lock_stages`).
pub struct StageLock {
    _file: std::fs::File,
}

pub struct Warehouse {
    /// The folder, or for an object-store warehouse its URL as given.
    root: PathBuf,
    /// Set when the warehouse is on an object store (`store`).
    remote: Option<store::Remote>,
    rt: tokio::runtime::Runtime,
    /// Tables read at a fixed version (a dataset snapshot) instead of their latest; they
    /// refuse writes.
    pins: BTreeMap<Table, u64>,
}

fn writer_props(table: Table) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).unwrap_or_default()))
        .set_max_row_group_row_count(Some(table.row_group_rows()))
        .set_statistics_enabled(EnabledStatistics::Page)
        .set_created_by(format!("sogm {}", env!("CARGO_PKG_VERSION")));
    // Floats: no dictionary, byte-stream-split (1.4x smaller and faster to write than the
    // defaults on lidar data; performance-anchors.md section 4c).
    for f in table.file_schema().fields() {
        // Point indices are nearly all distinct: a dictionary only costs time before Parquet
        // falls back to plain pages.
        // The labels table (frame, label, map point per lidar point) is rewritten whenever a
        // session is relabelled: without dictionaries its frame and label columns (long runs,
        // five values) write in two thirds of the time for a file 2% larger (18.8 M rows: 0.55
        // against 0.84 s, 47.1 against 46.2 MB), zstd taking up the runs.
        if matches!(f.name().as_str(), "map_point" | "point" | "perm_id") || table == Table::Labels
        {
            let col = parquet::schema::types::ColumnPath::from(f.name().as_str());
            b = b.set_column_dictionary_enabled(col, false);
        }
        // The per-point integer columns of lidar_points (frame, ring, truth) come in long runs
        // or short cycles. Dictionary interning of them was an eighth of an ingest's time, delta
        // packing a tenth, zstd of plain pages a tenth; LZ4 of plain pages costs little, for a
        // table 4% larger (435 against 419 MB on the two-minute benchmark session, 16 MB of it
        // the simulator-truth columns). Only `frame` keeps statistics: reads select by frame.
        if table == Table::LidarPoints
            && matches!(
                f.data_type(),
                DataType::Int8 | DataType::Int16 | DataType::Int32 | DataType::Int64
            )
        {
            let col = parquet::schema::types::ColumnPath::from(f.name().as_str());
            b = b
                .set_column_dictionary_enabled(col.clone(), false)
                .set_column_encoding(col.clone(), Encoding::PLAIN)
                .set_column_compression(col.clone(), Compression::LZ4_RAW);
            if f.name() != "frame" {
                b = b.set_column_statistics_enabled(col, EnabledStatistics::None);
            }
        }
        if matches!(f.data_type(), DataType::Float32 | DataType::Float64) {
            let col = parquet::schema::types::ColumnPath::from(f.name().as_str());
            b = b
                .set_column_dictionary_enabled(col.clone(), false)
                .set_column_encoding(col.clone(), Encoding::BYTE_STREAM_SPLIT);
            // Reads select points by session and frame, never by coordinate: min/max of every
            // coordinate page was a twentieth of an ingest's time for statistics nobody reads.
            // LZ4 of the split byte streams instead of zstd: zstd was two fifths of the Parquet
            // writer's time, the bottleneck of an ingest; LZ4 made the two-minute benchmark
            // ingest 15% faster and its reads no slower, for a table 5% larger (456 against 435
            // MB; plain pages with LZ4 were 603 MB). BENCHMARKS.md, "Ingest".
            if table == Table::LidarPoints {
                b = b
                    .set_column_compression(col.clone(), Compression::LZ4_RAW)
                    .set_column_statistics_enabled(col, EnabledStatistics::None);
            }
        }
    }
    b.build()
}

enum StageOut {
    File(PathBuf, ArrowWriter<std::io::BufWriter<std::fs::File>>),
    Memory(ArrowWriter<Vec<u8>>),
}

/// A Parquet file being staged (`Warehouse::open_stage`): batches are checked against the
/// table's declared file schema and encoded as they arrive, one row group per `write_group`.
pub struct StageWriter<'w> {
    wh: &'w Warehouse,
    table: Table,
    session: String,
    rel: String,
    location: String,
    /// `None` once finished.
    out: Option<StageOut>,
    rows: i64,
}

impl StageWriter<'_> {
    fn werr(&self, msg: String) -> WarehouseError {
        WarehouseError::Write {
            path: self.location.clone(),
            msg,
        }
    }

    /// Writes one row group made of `group`'s batches.
    pub fn write_group(&mut self, group: Vec<RecordBatch>) -> Result<()> {
        let schema = self.table.file_schema();
        for b in &group {
            if b.schema().fields() != schema.fields() {
                return Err(WarehouseError::SchemaMismatch {
                    table: self.table.name().into(),
                    expected: format!("{:?}", schema.fields()),
                    found: format!("{:?}", b.schema().fields()),
                });
            }
        }
        let res = match self.out.as_mut() {
            Some(StageOut::File(_, w)) => group
                .iter()
                .try_for_each(|b| w.write(b))
                .and_then(|()| w.flush()),
            Some(StageOut::Memory(w)) => group
                .iter()
                .try_for_each(|b| w.write(b))
                .and_then(|()| w.flush()),
            None => return Err(self.werr("written after it was finished".into())),
        };
        res.map_err(|e| self.werr(e.to_string()))?;
        self.rows += group.iter().map(|b| b.num_rows() as i64).sum::<i64>();
        Ok(())
    }

    /// Closes the file (and uploads it, on an object store): the staged file to commit.
    pub fn finish(mut self) -> Result<Staged> {
        let size = match self.out.take() {
            Some(StageOut::File(path, w)) => {
                let closed = w
                    .into_inner()
                    .map_err(|e| e.to_string())
                    .and_then(|bw| bw.into_inner().map_err(|e| e.to_string()))
                    .and_then(|_| std::fs::metadata(&path).map_err(|e| e.to_string()));
                match closed {
                    Ok(m) => m.len() as i64,
                    Err(e) => {
                        let _ = std::fs::remove_file(&path);
                        return Err(self.werr(e));
                    }
                }
            }
            Some(StageOut::Memory(w)) => {
                let buf = w.into_inner().map_err(|e| self.werr(e.to_string()))?;
                let size = buf.len() as i64;
                if let Some(r) = &self.wh.remote {
                    self.wh
                        .rt
                        .block_on(
                            r.store
                                .put(&r.path(self.table.name(), &self.rel), buf.into()),
                        )
                        .map_err(|e| self.werr(e.to_string()))?;
                }
                size
            }
            None => return Err(self.werr("finished twice".into())),
        };
        let partition = self
            .table
            .partition_columns()
            .into_iter()
            .map(|c| (c, self.session.clone()))
            .collect();
        Ok(Staged {
            table: self.table,
            rel_path: self.rel.clone(),
            size,
            rows: self.rows,
            partition,
        })
    }
}

impl Drop for StageWriter<'_> {
    fn drop(&mut self) {
        if let Some(StageOut::File(path, _)) = self.out.take() {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// The session folder of a data file's path (`data/<session>/<attempt>/part-N.parquet`).
pub fn session_of(rel: &str) -> &str {
    rel.split('/').nth(1).unwrap_or("")
}

/// The attempt folder of a data file's path (`data/<session>/<attempt>/part-N.parquet`).
pub fn attempt_of(rel: &str) -> &str {
    rel.split('/').nth(2).unwrap_or("")
}

/// Which frames to read of a table with a `frame` column (None: every row).
pub type Frames<'a> = Option<&'a std::collections::BTreeSet<i32>>;

fn read_parquet<R: parquet::file::reader::ChunkReader + 'static>(
    r: R,
    frames: Frames<'_>,
    columns: Option<&[&str]>,
    rerr: &dyn Fn(String) -> WarehouseError,
) -> Result<Vec<RecordBatch>> {
    let mut b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(r)
        .map_err(|e| rerr(e.to_string()))?
        .with_batch_size(64 * 1024);
    if let Some(names) = columns {
        let mask =
            parquet::arrow::ProjectionMask::columns(b.parquet_schema(), names.iter().copied());
        b = b.with_projection(mask);
    }
    if let Some(frames) = frames {
        // Row groups hold whole frames in order (lidar_points, labels): those whose frame
        // range holds none of the wanted frames are skipped without being decoded.
        let meta = b.metadata().clone();
        let col = b
            .parquet_schema()
            .columns()
            .iter()
            .position(|c| c.name() == "frame")
            .ok_or_else(|| rerr("no frame column to select frames by".into()))?;
        let keep: Vec<usize> = (0..meta.num_row_groups())
            .filter(|&g| match meta.row_group(g).column(col).statistics() {
                Some(parquet::file::statistics::Statistics::Int32(st)) => {
                    match (st.min_opt(), st.max_opt()) {
                        (Some(lo), Some(hi)) => frames.range(*lo..=*hi).next().is_some(),
                        _ => true,
                    }
                }
                _ => true,
            })
            .collect();
        b = b.with_row_groups(keep);
    }
    b.build()
        .map_err(|e| rerr(e.to_string()))?
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| rerr(e.to_string()))
}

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
        let wh = Warehouse {
            root,
            remote,
            rt,
            pins: BTreeMap::new(),
        };
        // Creating tables up front keeps parallel ingests from racing to create version 0.
        for t in Table::ALL {
            wh.table(t)?;
        }
        Ok(wh)
    }

    /// Whether `root` names an object store (a URL) rather than a folder.
    pub fn names_object_store(root: &Path) -> bool {
        !matches!(store::remote_url(root), Ok(None))
    }

    /// Where an object-store warehouse's credentials come from; None for a local folder.
    pub fn credentials_hint(root: &Path) -> Option<&'static str> {
        store::credentials_hint(root)
    }

    /// Fails, naming `what`, on an object-store warehouse: for the work that needs local
    /// folders beside the tables (the stage lock, models, reports, snapshots).
    pub fn require_local(&self, what: &str) -> Result<()> {
        match &self.remote {
            Some(r) => Err(WarehouseError::LocalOnly {
                location: r.url.to_string(),
                what: what.to_string(),
            }),
            None => Ok(()),
        }
    }

    /// A new local warehouse at `dest` whose tables `pins` hold exactly the files of this
    /// one's at those versions (hard links where the file system allows, else copies), each as
    /// one commit; the other tables start empty. What a stage replays on (`sogm rerun`).
    pub fn clone_at(&self, dest: &Path, pins: &BTreeMap<Table, u64>) -> Result<Warehouse> {
        self.require_local("cloning tables for a rerun")?;
        let out = Warehouse::open(dest)?;
        for (&t, &v) in pins {
            let mut adds = Vec::new();
            for rel in self.files(t, Some(v))? {
                let (from, to) = (self.table_dir(t).join(&rel), out.table_dir(t).join(&rel));
                let io = |e: std::io::Error| WarehouseError::Io {
                    path: to.display().to_string(),
                    source: e,
                };
                if let Some(parent) = to.parent() {
                    std::fs::create_dir_all(parent).map_err(io)?;
                }
                if std::fs::hard_link(&from, &to).is_err() {
                    std::fs::copy(&from, &to).map_err(io)?;
                }
                let size = std::fs::metadata(&to).map_err(io)?.len() as i64;
                let rows = {
                    use parquet::file::reader::FileReader;
                    let f = std::fs::File::open(&to).map_err(io)?;
                    parquet::file::reader::SerializedFileReader::new(f)
                        .map(|r| r.metadata().file_metadata().num_rows())
                        .map_err(|e| WarehouseError::Read {
                            path: to.display().to_string(),
                            msg: e.to_string(),
                        })?
                };
                let session = session_of(&rel).to_string();
                adds.push(Staged {
                    table: t,
                    rel_path: rel,
                    size,
                    rows,
                    partition: t
                        .partition_columns()
                        .into_iter()
                        .map(|c| (c, session.clone()))
                        .collect(),
                });
            }
            if !adds.is_empty() {
                out.commit(t, &adds, &[])?;
            }
        }
        Ok(out)
    }

    /// Per session, a BLAKE3 digest of the bytes of its data files in a table at a version
    /// (latest when None), in part order: equal digests mean byte-identical files, whatever
    /// attempt folders they sit in.
    pub fn session_digests(
        &self,
        table: Table,
        version: Option<u64>,
    ) -> Result<BTreeMap<String, String>> {
        self.require_local("digesting files")?;
        let mut by: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
        for rel in self.files(table, version)? {
            let name = rel.rsplit('/').next().unwrap_or("").to_string();
            by.entry(session_of(&rel).to_string())
                .or_default()
                .push((name, rel));
        }
        let mut out = BTreeMap::new();
        for (session, mut files) in by {
            files.sort();
            let mut h = blake3::Hasher::new();
            for (name, rel) in files {
                let path = self.table_dir(table).join(&rel);
                let bytes = std::fs::read(&path).map_err(|e| WarehouseError::Io {
                    path: path.display().to_string(),
                    source: e,
                })?;
                h.update(&(name.len() as u64).to_le_bytes());
                h.update(name.as_bytes());
                h.update(&(bytes.len() as u64).to_le_bytes());
                h.update(&bytes);
            }
            out.insert(session, h.finalize().to_hex()[..16].to_string());
        }
        Ok(out)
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

    /// Holds the warehouse's stage lock (`<root>/.sogm.lock`) until the guard drops or the
    /// process dies (an OS file lock, so a killed run never leaves it held). Runs that rewrite
    /// whole tables (`sogm run`, `annotate`, `cache`) take it; when another process holds it,
    /// this says which and waits.
    pub fn lock_stages(&self, who: &str) -> Result<StageLock> {
        use std::io::{Read, Seek, Write};
        self.require_local("a whole-warehouse stage (it takes the stage lock)")?;
        let path = self.root.join(".sogm.lock");
        let io = |e: std::io::Error| WarehouseError::Io {
            path: path.display().to_string(),
            source: e,
        };
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io)?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                // The holder writes its name just after it takes the lock: a read in between
                // finds the file empty, so look again for a moment before naming no one.
                let mut holder = String::new();
                for _ in 0..20 {
                    holder.clear();
                    let _ = f.rewind().and_then(|()| f.read_to_string(&mut holder));
                    if !holder.trim().is_empty() {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                eprintln!(
                    "waiting for {} to finish: it holds {}",
                    if holder.trim().is_empty() {
                        "another sogm process"
                    } else {
                        holder.trim()
                    },
                    path.display()
                );
                f.lock().map_err(io)?;
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        f.set_len(0).map_err(io)?;
        f.rewind().map_err(io)?;
        write!(
            f,
            "sogm {who} (pid {}, since unix time {since})",
            std::process::id()
        )
        .map_err(io)?;
        Ok(StageLock { _file: f })
    }

    pub fn table_dir(&self, table: Table) -> PathBuf {
        self.root.join(table.name())
    }

    fn delta_err(table: Table) -> impl Fn(deltalake::DeltaTableError) -> WarehouseError {
        move |e| WarehouseError::Delta {
            table: table.name().to_string(),
            source: e,
        }
    }

    fn exists(&self, table: Table) -> bool {
        match &self.remote {
            None => self.table_dir(table).join("_delta_log").is_dir(),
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
    fn table_url(&self, table: Table) -> Result<url::Url> {
        match &self.remote {
            Some(r) => Ok(r.table_url(table.name())),
            None => url::Url::from_directory_path(self.table_dir(table))
                .map_err(|_| WarehouseError::NoTable(table.name().to_string())),
        }
    }

    /// Where a file of a table is, for messages.
    fn file_location(&self, table: Table, rel: &str) -> String {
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

    /// Opens the table, creating it when missing.
    fn table(&self, table: Table) -> Result<DeltaTable> {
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
                        Some(CHECKPOINT_INTERVAL),
                    )
                    .with_save_mode(SaveMode::Ignore)
                    .await
            })
        };
        // Another process may create the table between our check and our commit: the loser of
        // that race finds it created on the second try.
        create()
            .or_else(|_| create())
            .map_err(Self::delta_err(table))
    }

    fn open_version(&self, table: Table, version: Option<u64>) -> Result<DeltaTable> {
        if !self.exists(table) {
            return Err(WarehouseError::NoTable(table.name().to_string()));
        }
        let version = version.or_else(|| self.pins.get(&table).copied());
        if let Some(v) = version {
            self.check_readable(table, v)?;
        }
        let url = self.table_url(table)?;
        self.rt
            .block_on(async {
                match version {
                    Some(v) => deltalake::open_table_with_version(url, v as _).await,
                    None => deltalake::open_table(url).await,
                }
            })
            .map_err(Self::delta_err(table))
    }

    /// Writes `batches` as one Parquet file, one row group per batch, under `data/<session>/<attempt>/`.
    pub fn stage(
        &self,
        table: Table,
        session: &str,
        attempt: &str,
        part: usize,
        batches: &mut dyn Iterator<Item = RecordBatch>,
    ) -> Result<Staged> {
        self.stage_groups(table, session, attempt, part, &mut batches.map(|b| vec![b]))
    }

    /// `stage` with each row group given as several batches (written one after another).
    pub fn stage_groups(
        &self,
        table: Table,
        session: &str,
        attempt: &str,
        part: usize,
        groups: &mut dyn Iterator<Item = Vec<RecordBatch>>,
    ) -> Result<Staged> {
        let mut w = self.open_stage(table, session, attempt, part)?;
        for g in groups {
            w.write_group(g)?;
        }
        w.finish()
    }

    /// Opens one Parquet file under `data/<session>/<attempt>/` to be written a row group at a
    /// time; dropped unfinished, it leaves nothing behind.
    pub fn open_stage(
        &self,
        table: Table,
        session: &str,
        attempt: &str,
        part: usize,
    ) -> Result<StageWriter<'_>> {
        let rel = format!("data/{session}/{attempt}/part-{part:05}.parquet");
        let location = self.file_location(table, &rel);
        let werr = |msg: String| WarehouseError::Write {
            path: location.clone(),
            msg,
        };
        let props = Some(writer_props(table));
        let schema = table.file_schema();
        let out = match &self.remote {
            None => {
                let path = self.table_dir(table).join(&rel);
                if let Some(parent) = path.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| werr(e.to_string()))?;
                }
                let file = std::fs::File::create(&path).map_err(|e| werr(e.to_string()))?;
                let w = ArrowWriter::try_new(std::io::BufWriter::new(file), schema, props)
                    .map_err(|e| werr(e.to_string()));
                match w {
                    Ok(w) => StageOut::File(path, w),
                    Err(e) => {
                        let _ = std::fs::remove_file(&path);
                        return Err(e);
                    }
                }
            }
            // One put per file at the end: parts are a session's points of one topic, tens of MB.
            Some(_) => StageOut::Memory(
                ArrowWriter::try_new(Vec::new(), schema, props).map_err(|e| werr(e.to_string()))?,
            ),
        };
        Ok(StageWriter {
            wh: self,
            table,
            session: session.to_string(),
            rel,
            location,
            out: Some(out),
            rows: 0,
        })
    }

    /// Commits added files and removed paths of one table as one Delta version.
    pub fn commit(&self, table: Table, adds: &[Staged], removes: &[String]) -> Result<u64> {
        if let Some(v) = self.pins.get(&table) {
            return Err(WarehouseError::Pinned {
                table: table.name().to_string(),
                version: *v,
            });
        }
        let mut t = self.table(table)?;
        let actions: Vec<Action> = adds
            .iter()
            .map(|s| {
                Action::Add(Add {
                    path: s.rel_path.clone(),
                    partition_values: s
                        .partition
                        .iter()
                        .map(|(k, v)| (k.clone(), Some(v.clone())))
                        .collect(),
                    size: s.size,
                    modification_time: 0,
                    data_change: true,
                    stats: Some(format!(r#"{{"numRecords":{}}}"#, s.rows)),
                    ..Default::default()
                })
            })
            .chain(removes.iter().map(|p| {
                Action::Remove(Remove {
                    path: p.clone(),
                    data_change: true,
                    deletion_timestamp: Some(0),
                    ..Default::default()
                })
            }))
            .collect();
        let snapshot = t.snapshot().map_err(Self::delta_err(table))?;
        let parts = table.partition_columns();
        let op = DeltaOperation::Write {
            mode: SaveMode::Append,
            partition_by: (!parts.is_empty()).then_some(parts),
            predicate: None,
        };
        let log_store = t.log_store();
        let fin = self
            .rt
            .block_on(async {
                CommitBuilder::from(CommitProperties::default())
                    .with_actions(actions)
                    .build(Some(snapshot), log_store, op)
                    .await
            })
            .map_err(Self::delta_err(table))?;
        let v = fin.version();
        t.state = Some(fin.snapshot);
        Ok(v as u64)
    }

    /// Relative paths of the data files of a table at a version (latest when `None`).
    pub fn files(&self, table: Table, version: Option<u64>) -> Result<Vec<String>> {
        let t = self.open_version(table, version)?;
        let snap = t.snapshot().map_err(Self::delta_err(table))?;
        let mut v: Vec<String> = snap
            .log_data()
            .iter()
            .map(|f| f.path().into_owned())
            .collect();
        v.sort();
        Ok(v)
    }

    /// Current version of a table, if it exists.
    pub fn version(&self, table: Table) -> Result<Option<u64>> {
        if !self.exists(table) {
            return Ok(None);
        }
        Ok(self.open_version(table, None)?.version().map(|v| v as u64))
    }

    /// Reads the whole table (at a version) as record batches.
    pub fn read(&self, table: Table, version: Option<u64>) -> Result<Vec<RecordBatch>> {
        let mut out = Vec::new();
        for rel in self.files(table, version)? {
            out.extend(self.read_file(table, &rel)?);
        }
        Ok(out)
    }

    /// Data files of one session (partitioned tables: its partition folder).
    pub fn session_files(
        &self,
        table: Table,
        session: &str,
        version: Option<u64>,
    ) -> Result<Vec<String>> {
        let prefix = format!("data/{session}/");
        Ok(self
            .files(table, version)?
            .into_iter()
            .filter(|p| p.starts_with(&prefix))
            .collect())
    }

    /// Reads the rows of one session, in the table's file schema (without the session id
    /// column of partitioned tables). Every table keeps a session's rows in files under
    /// `data/<session>/`, so this never scans other sessions.
    pub fn read_session(
        &self,
        table: Table,
        session: &str,
        version: Option<u64>,
    ) -> Result<Vec<RecordBatch>> {
        self.read_session_at(table, session, version, None, None)
    }

    fn read_session_at(
        &self,
        table: Table,
        session: &str,
        version: Option<u64>,
        frames: Frames<'_>,
        columns: Option<&[&str]>,
    ) -> Result<Vec<RecordBatch>> {
        let mut out = Vec::new();
        for rel in self.session_files(table, session, version)? {
            out.extend(self.read_file_frames(table, &rel, frames, columns, false)?);
        }
        Ok(out)
    }

    /// The `columns` of one session's rows, and with `frames` only of those frames (a table
    /// with a `frame` column, in row groups of whole frames), reading only the row groups that
    /// hold them; rows of other frames that share those groups come too. Decoding a column
    /// costs: the readers of lidar points want half of them.
    pub fn read_session_columns(
        &self,
        table: Table,
        session: &str,
        frames: Frames<'_>,
        columns: &[&str],
    ) -> Result<Vec<RecordBatch>> {
        self.read_session_at(table, session, None, frames, Some(columns))
    }

    /// The rows of one data file, in the table's schema (the partition column put back).
    pub fn read_file(&self, table: Table, rel: &str) -> Result<Vec<RecordBatch>> {
        self.read_file_frames(table, rel, None, None, true)
    }

    /// The rows of one data file; with `partition` in the table's schema, else in its file
    /// schema (no session id column: per-session readers named the session, and a column of
    /// 18 million copies of it was most of what reading a long session's points cost).
    fn read_file_frames(
        &self,
        table: Table,
        rel: &str,
        frames: Frames<'_>,
        columns: Option<&[&str]>,
        partition: bool,
    ) -> Result<Vec<RecordBatch>> {
        let rerr = |msg: String| WarehouseError::Read {
            path: self.file_location(table, rel),
            msg,
        };
        let batches = match &self.remote {
            None => {
                let file = std::fs::File::open(self.table_dir(table).join(rel))
                    .map_err(|e| rerr(e.to_string()))?;
                read_parquet(file, frames, columns, &rerr)?
            }
            Some(r) => {
                let bytes = self
                    .rt
                    .block_on(async {
                        r.store.get(&r.path(table.name(), rel)).await?.bytes().await
                    })
                    .map_err(|e| rerr(e.to_string()))?;
                read_parquet(bytes, frames, columns, &rerr)?
            }
        };
        if table.partition_columns().is_empty() || !partition {
            return Ok(batches);
        }
        // Put the partition column (the session id, from the path) back in front.
        let session = session_of(rel).to_string();
        batches
            .into_iter()
            .map(|b| {
                let mut cols: Vec<arrow::array::ArrayRef> =
                    vec![Arc::new(arrow::array::StringArray::from_iter_values(
                        std::iter::repeat_n(session.as_str(), b.num_rows()),
                    ))];
                cols.extend(b.columns().iter().cloned());
                RecordBatch::try_new(table.schema(), cols).map_err(|e| rerr(e.to_string()))
            })
            .collect()
    }
}

/// The runs of equal values of `v`, in order, as (value, rows). Point tables hold each frame's
/// rows together, so per-frame lookups are made once per run rather than once per point.
pub(crate) fn runs(v: &[i32]) -> impl Iterator<Item = (i32, std::ops::Range<usize>)> + '_ {
    let mut lo = 0;
    std::iter::from_fn(move || {
        let first = *v.get(lo)?;
        let len = v[lo..]
            .iter()
            .position(|&x| x != first)
            .unwrap_or(v.len() - lo);
        let r = lo..lo + len;
        lo += len;
        Some((first, r))
    })
}

/// A typed column of a batch read from `table`.
pub fn column<'a, T: arrow::array::Array + 'static>(
    table: Table,
    b: &'a RecordBatch,
    name: &str,
) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| WarehouseError::Column {
            table: table.name().to_string(),
            column: name.to_string(),
            expected: std::any::type_name::<T>()
                .rsplit("::")
                .next()
                .unwrap_or("?"),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_split_at_every_change_of_value() {
        let got: Vec<(i32, std::ops::Range<usize>)> = runs(&[3, 3, 1, 1, 1, 3, 7]).collect();
        assert_eq!(got, vec![(3, 0..2), (1, 2..5), (3, 5..6), (7, 6..7)]);
        assert_eq!(runs(&[]).count(), 0);
    }

    #[test]
    fn every_declared_schema_parses_with_known_types() {
        for t in Table::ALL {
            let s = t.schema();
            assert!(!s.fields().is_empty(), "{}", t.name());
            assert!(
                s.fields().iter().all(|f| f.data_type() != &DataType::Null),
                "{}: unknown type",
                t.name()
            );
            assert_eq!(
                s.metadata().get("sogm.table").map(String::as_str),
                Some(t.name())
            );
            // Every table is per session but the stage runs, which span sessions.
            if t != Table::Runs {
                assert_eq!(s.field(0).name(), "session_id");
            }
            assert!(t.schema_version() >= 1);
        }
    }

    /// A file written a row group at a time holds every row in its groups once finished, and
    /// nothing is left behind when the writer is dropped before that (a failed read).
    #[test]
    fn staged_files_are_whole_or_absent() {
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("open");
        let points = |frame: i32, n: usize| {
            crate::ingest::tables::FramePoints {
                frame,
                cloud: crate::ingest::pointcloud::Cloud {
                    x: vec![1.0; n],
                    y: vec![2.0; n],
                    z: vec![3.0; n],
                    ring: Some(vec![4; n]),
                    ..Default::default()
                },
                truth: None,
            }
            .batch()
        };
        let mut w = wh
            .open_stage(Table::LidarPoints, "s", "a0", 0)
            .expect("open stage");
        w.write_group(vec![points(0, 3), points(1, 2)])
            .expect("group");
        w.write_group(vec![points(2, 4)]).expect("group");
        let staged = w.finish().expect("finish");
        assert_eq!(staged.rows, 9);
        let path = dir.path().join("lidar_points").join(&staged.rel_path);
        let file = std::fs::File::open(&path).expect("staged file");
        let meta = parquet::file::reader::FileReader::metadata(
            &parquet::file::reader::SerializedFileReader::new(file).expect("parquet"),
        )
        .clone();
        let groups: Vec<i64> = meta.row_groups().iter().map(|g| g.num_rows()).collect();
        assert_eq!(groups, [5, 4]);

        let mut w = wh
            .open_stage(Table::LidarPoints, "s", "a0", 1)
            .expect("open stage");
        w.write_group(vec![points(0, 3)]).expect("group");
        drop(w);
        let left: Vec<_> = std::fs::read_dir(path.parent().expect("dir"))
            .expect("dir")
            .filter_map(|e| e.ok().map(|e| e.file_name()))
            .collect();
        assert_eq!(left.len(), 1, "{left:?}");
    }
}
