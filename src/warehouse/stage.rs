//! Writing a table: Parquet files staged under `data/<session>/<attempt>/` (written, checked
//! against the table's declared file schema, not yet referenced) and the Delta commits that
//! add them to a table version.

use super::{Result, Table, Warehouse, WarehouseError};
use arrow::array::RecordBatch;
use arrow::datatypes::DataType;
use deltalake::DeltaTable;
use deltalake::kernel::transaction::{CommitBuilder, CommitProperties};
use deltalake::kernel::{Action, Add, Remove};
use deltalake::protocol::{DeltaOperation, SaveMode};
use object_store::ObjectStoreExt;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use std::path::PathBuf;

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

impl Staged {
    /// The Delta action adding this file; `data_change` is false for a file that rewrites rows
    /// the table already holds (a compaction).
    pub(super) fn add_action(&self, data_change: bool) -> Action {
        Action::Add(Add {
            path: self.rel_path.clone(),
            partition_values: self
                .partition
                .iter()
                .map(|(k, v)| (k.clone(), Some(v.clone())))
                .collect(),
            size: self.size,
            modification_time: 0,
            data_change,
            stats: Some(format!(r#"{{"numRecords":{}}}"#, self.rows)),
            ..Default::default()
        })
    }
}

/// The Delta action removing the file at `path` (`size` when known).
pub(super) fn remove_action(path: &str, data_change: bool, size: Option<i64>) -> Action {
    Action::Remove(Remove {
        path: path.to_string(),
        data_change,
        deletion_timestamp: Some(0),
        size,
        ..Default::default()
    })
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

impl Warehouse {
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
        self.open_file(table, session, &rel)
    }

    /// Opens a Parquet file at `rel` under the table, for rows of `session` (a partitioned
    /// table's partition value; unused otherwise).
    pub(super) fn open_file(
        &self,
        table: Table,
        session: &str,
        rel: &str,
    ) -> Result<StageWriter<'_>> {
        let rel = rel.to_string();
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
        let actions: Vec<Action> = adds
            .iter()
            .map(|s| s.add_action(true))
            .chain(removes.iter().map(|p| remove_action(p, true, None)))
            .collect();
        let parts = table.partition_columns();
        let op = DeltaOperation::Write {
            mode: SaveMode::Append,
            partition_by: (!parts.is_empty()).then_some(parts),
            predicate: None,
        };
        let paths = adds
            .iter()
            .map(|s| s.rel_path.as_str())
            .chain(removes.iter().map(String::as_str));
        if let Some(session) = super::session_commit::sole_session(paths)
            && let Some(v) = self.commit_in_session(table, session, &actions, &op)?
        {
            return Ok(v);
        }
        let mut t = self.table(table)?;
        self.commit_actions(&mut t, table, actions, op)
    }

    /// Commits `actions` as one version on top of the snapshot `t` holds, so that a concurrent
    /// commit is checked against what was read from it.
    pub(super) fn commit_actions(
        &self,
        t: &mut DeltaTable,
        table: Table,
        actions: Vec<Action>,
        op: DeltaOperation,
    ) -> Result<u64> {
        let snapshot = t.snapshot().map_err(Self::delta_err(table))?;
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
        self.keep_committed(table, t);
        Ok(v as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `lidar_points` batch of one frame's `n` points.
    fn points(frame: i32, n: usize) -> RecordBatch {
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
    }

    /// A file written a row group at a time holds every row in its groups once finished, and
    /// nothing is left behind when the writer is dropped before that (a failed read).
    #[test]
    fn staged_files_are_whole_or_absent() {
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("open");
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

    /// A command keeps the snapshot it read, and still sees its own commits and those another
    /// process (here another `Warehouse`) made since, while a pinned table stays at its pin.
    #[test]
    fn kept_snapshots_see_every_later_commit_and_pins_stay() {
        let dir = tempfile::tempdir().expect("tmp");
        let a = Warehouse::open(dir.path()).expect("open");
        let b = Warehouse::open(dir.path()).expect("open");
        let stage = |wh: &Warehouse, session: &str| {
            let mut w = wh
                .open_stage(Table::LidarPoints, session, "a0", 0)
                .expect("stage");
            w.write_group(vec![points(0, 1)]).expect("group");
            w.finish().expect("finish")
        };
        let v0 = a.version(Table::LidarPoints).expect("v").expect("exists");
        assert!(a.files(Table::LidarPoints, None).expect("files").is_empty());
        let v1 = a
            .commit(Table::LidarPoints, &[stage(&a, "s1")], &[])
            .expect("commit");
        assert_eq!(v1, v0 + 1);
        let v2 = b
            .commit(Table::LidarPoints, &[stage(&b, "s2")], &[])
            .expect("commit");
        assert_eq!(v2, v1 + 1, "b commits on top of a's commit");
        assert_eq!(a.version(Table::LidarPoints).expect("v"), Some(v2));
        let files = a.files(Table::LidarPoints, None).expect("files");
        assert_eq!(files.len(), 2, "{files:?}");
        assert_eq!(
            a.files(Table::LidarPoints, Some(v1)).expect("files").len(),
            1
        );
        let pinned =
            Warehouse::open_pinned(dir.path(), [(Table::LidarPoints, v1)].into()).expect("pin");
        b.commit(Table::LidarPoints, &[stage(&b, "s3")], &[])
            .expect("commit");
        assert_eq!(pinned.version(Table::LidarPoints).expect("v"), Some(v1));
        assert_eq!(pinned.files(Table::LidarPoints, None).expect("f").len(), 1);
        assert_eq!(a.files(Table::LidarPoints, None).expect("f").len(), 3);
    }

    /// One session's files listed without a snapshot are the ones the snapshot lists for it
    /// (a rewritten session's new file only, a session without files none); a listing is
    /// reused until another commit lands, and after `LAZY_LISTINGS` listings a command loads
    /// the snapshot instead.
    #[test]
    fn a_sessions_files_listed_without_a_snapshot_match_the_snapshot() {
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("open");
        let t = Table::LidarPoints;
        let stage = |session: &str, attempt: &str| {
            let mut w = wh.open_stage(t, session, attempt, 0).expect("stage");
            w.write_group(vec![points(0, 1)]).expect("group");
            w.finish().expect("finish")
        };
        wh.commit(t, &[stage("s1", "a0"), stage("s2", "a0")], &[])
            .expect("commit");
        let old = wh.session_files(t, "s2", None).expect("files");
        wh.commit(t, &[stage("s2", "a1")], &old).expect("rewrite");
        let all = wh.files(t, None).expect("files");
        let fresh = Warehouse::open(dir.path()).expect("open");
        for s in ["s1", "s2", "s3"] {
            let prefix = format!("data/{s}/");
            let want: Vec<String> = all
                .iter()
                .filter(|p| p.starts_with(&prefix))
                .cloned()
                .collect();
            assert_eq!(fresh.partition_files(t, s, None).expect("list"), Some(want));
        }
        let file = |s: &str, a: &str| vec![format!("data/{s}/{a}/part-00000.parquet")];
        assert_eq!(
            fresh.session_files(t, "s2", None).expect("again"),
            file("s2", "a1")
        );
        // Another writer's commit: the earlier listing is stale.
        let old = wh.session_files(t, "s1", None).expect("files");
        wh.commit(t, &[stage("s1", "a1")], &old).expect("rewrite");
        assert_eq!(
            fresh.session_files(t, "s1", None).expect("new"),
            file("s1", "a1")
        );
        assert!(!fresh.is_kept(t), "no snapshot was loaded");
        // The fifth listing of this command: the snapshot instead.
        assert_eq!(fresh.partition_files(t, "s3", None).expect("list"), None);
        let rows: usize = fresh
            .read_session(t, "s2", None)
            .expect("read")
            .iter()
            .map(|b| b.num_rows())
            .sum();
        assert_eq!(rows, 1);
        assert!(fresh.is_kept(t), "the snapshot is loaded and kept");
    }
}
