//! Reading tables: the data files of a version, whole tables, one session's rows (optionally
//! only some frames and columns, skipping row groups by their session and frame statistics),
//! and typed access to the columns of what was read.

use super::{Result, Table, Warehouse, WarehouseError, session_of};
use arrow::array::RecordBatch;
use object_store::ObjectStoreExt;
use parquet::file::metadata::ParquetMetaData;
use parquet::file::statistics::Statistics;
use std::sync::Arc;

/// Which frames to read of a table with a `frame` column (None: every row).
pub type Frames<'a> = Option<&'a std::collections::BTreeSet<i32>>;

/// The row groups of a file whose statistics of column `name` may hold a wanted value
/// (`may`; a group without statistics is kept).
fn groups_where(
    meta: &ParquetMetaData,
    name: &str,
    rerr: &dyn Fn(String) -> WarehouseError,
    may: impl Fn(&Statistics) -> bool,
) -> Result<Vec<usize>> {
    let col = meta
        .file_metadata()
        .schema_descr()
        .columns()
        .iter()
        .position(|c| c.name() == name)
        .ok_or_else(|| rerr(format!("no {name} column to select rows by")))?;
    Ok((0..meta.num_row_groups())
        .filter(|&g| meta.row_group(g).column(col).statistics().is_none_or(&may))
        .collect())
}

fn read_parquet<R: parquet::file::reader::ChunkReader + 'static>(
    r: R,
    frames: Frames<'_>,
    columns: Option<&[&str]>,
    session: Option<&str>,
    row: Option<usize>,
    rerr: &dyn Fn(String) -> WarehouseError,
) -> Result<Vec<RecordBatch>> {
    use parquet::arrow::arrow_reader::{RowSelection, RowSelector};
    let mut b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(r)
        .map_err(|e| rerr(e.to_string()))?
        .with_batch_size(64 * 1024);
    if let Some(names) = columns {
        // A compacted file is filtered by its session column, so that column is read too.
        let with_session = session.filter(|_| !names.contains(&"session_id"));
        let mask = parquet::arrow::ProjectionMask::columns(
            b.parquet_schema(),
            names
                .iter()
                .copied()
                .chain(with_session.map(|_| "session_id")),
        );
        b = b.with_projection(mask);
    }
    // Row groups whose statistics show none of what is wanted are skipped without being
    // decoded: compacted files hold sessions sorted, lidar_points and labels whole frames in
    // order.
    let meta = b.metadata().clone();
    let mut groups: Option<Vec<usize>> = None;
    if let Some(session) = session {
        let want = session.as_bytes();
        groups = Some(groups_where(&meta, "session_id", &rerr, |st| match st {
            Statistics::ByteArray(st) => match (st.min_opt(), st.max_opt()) {
                (Some(lo), Some(hi)) => lo.data() <= want && want <= hi.data(),
                _ => true,
            },
            _ => true,
        })?);
    }
    if let Some(frames) = frames {
        let keep = groups_where(&meta, "frame", &rerr, |st| match st {
            Statistics::Int32(st) => match (st.min_opt(), st.max_opt()) {
                (Some(lo), Some(hi)) => frames.range(*lo..=*hi).next().is_some(),
                _ => true,
            },
            _ => true,
        })?;
        groups = Some(match groups {
            Some(g) => keep.into_iter().filter(|k| g.contains(k)).collect(),
            None => keep,
        });
    }
    if let Some(g) = groups {
        b = b.with_row_groups(g);
    }
    if let Some(k) = row {
        // Values before the row are skipped page by page, not decoded.
        b = b.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(k),
            RowSelector::select(1),
        ]));
    }
    let batches = b
        .build()
        .map_err(|e| rerr(e.to_string()))?
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| rerr(e.to_string()))?;
    let Some(session) = session else {
        return Ok(batches);
    };
    let drop_session = columns.is_some_and(|c| !c.contains(&"session_id"));
    batches
        .into_iter()
        .map(|b| {
            let i = b
                .schema()
                .index_of("session_id")
                .map_err(|e| rerr(e.to_string()))?;
            let ids = b
                .column(i)
                .as_any()
                .downcast_ref::<arrow::array::StringArray>()
                .ok_or_else(|| rerr("session_id is not a string column".into()))?;
            let keep: arrow::array::BooleanArray =
                ids.iter().map(|v| Some(v == Some(session))).collect();
            let mut out =
                arrow::compute::filter_record_batch(&b, &keep).map_err(|e| rerr(e.to_string()))?;
            if drop_session {
                out.remove_column(i);
            }
            Ok(out)
        })
        .filter(|b| b.as_ref().map_or(true, |b| b.num_rows() > 0))
        .collect()
}

impl Warehouse {
    /// Relative paths of the data files of a table at a version (latest when `None`).
    pub fn files(&self, table: Table, version: Option<u64>) -> Result<Vec<String>> {
        self.files_where(table, version, |_| true)
    }

    /// The data files of `table` (at a version) whose path `keep` accepts, sorted. The test
    /// runs on the snapshot's borrowed paths, so a command asking for one session's files of
    /// a loaded table copies and sorts that session's paths, not the whole table's.
    fn files_where(
        &self,
        table: Table,
        version: Option<u64>,
        keep: impl Fn(&str) -> bool,
    ) -> Result<Vec<String>> {
        let t = self.open_version(table, version)?;
        let snap = t.snapshot().map_err(Self::delta_err(table))?;
        let mut v: Vec<String> = snap
            .log_data()
            .iter()
            .filter_map(|f| {
                let p = f.path();
                keep(&p).then(|| p.into_owned())
            })
            .collect();
        v.sort();
        Ok(v)
    }

    /// Current version of a table, if it exists: its pin, or else its newest commit file. A
    /// listing of the log answers it without loading a snapshot, whose checkpoint holds a row
    /// per data file (the nightly job's skip checks ask every table's version).
    pub fn version(&self, table: Table) -> Result<Option<u64>> {
        if let Some(v) = self.pins.get(&table) {
            return Ok(Some(*v));
        }
        if !self.exists(table) {
            return Ok(None);
        }
        self.latest_commit(table)
    }

    /// The newest version whose commit file the table's log holds (a listing, no snapshot).
    pub(super) fn latest_commit(&self, table: Table) -> Result<Option<u64>> {
        Ok(self.versions_since(table, None)?.last().copied())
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
        if let Some(files) = self.partition_files(table, session, version)? {
            return Ok(files);
        }
        let prefix = format!("data/{session}/");
        self.files_where(table, version, |p| p.starts_with(&prefix))
    }

    /// The latest data files of one session of a table partitioned by session, listed without
    /// loading the table's snapshot: the log is replayed with the partition as predicate, so
    /// the other sessions' file actions are dropped unparsed (a snapshot holds and parses one
    /// per file, the cost that grows with the sessions). None, for the caller to list the
    /// snapshot, when the table is not partitioned, a version is asked or pinned, this
    /// command already keeps its snapshot (filtering that in memory costs nothing more), or it
    /// has listed `LAZY_LISTINGS` sessions of the table so: each listing replays the whole log,
    /// so a command that reads many sessions loads the snapshot once instead.
    pub(super) fn partition_files(
        &self,
        table: Table,
        session: &str,
        version: Option<u64>,
    ) -> Result<Option<Vec<String>>> {
        use deltalake::kernel::Snapshot;
        use deltalake::{FilterOp, FilterValue};
        use futures::TryStreamExt;
        if table.partition_columns() != ["session_id"]
            || version.is_some()
            || self.pins.contains_key(&table)
            || self.is_kept(table)
        {
            return Ok(None);
        }
        // A session listed before at the table's current version is not listed again (the
        // cache reads a session's points, then sums its files' sizes). The log's folder is
        // listed for that check only when there is a listing to reuse.
        let key = (table, session.to_string());
        if let Some((v, files)) = self.listed(&key)
            && Some(v) == self.latest_commit(table)?
        {
            return Ok(Some(files));
        }
        if !self.count_lazy(table) {
            return Ok(None);
        }
        let started = std::time::Instant::now();
        let store = self.log_store(table)?;
        let (at, mut files): (u64, Vec<String>) = self
            .rt
            .block_on(async {
                store.refresh().await?;
                let snap = Snapshot::try_new(store.as_ref(), None).await?;
                let pred = deltalake::conjunction_to_kernel_predicate(
                    &[("session_id", FilterOp::Eq, FilterValue::Scalar(session))],
                    snap.schema().as_ref(),
                )?;
                let files = snap
                    .file_views(store.as_ref(), Some(Arc::new(pred)))
                    .map_ok(|f| f.path().into_owned())
                    .try_collect()
                    .await?;
                Ok::<_, deltalake::DeltaTableError>((snap.version() as u64, files))
            })
            .map_err(Self::delta_err(table))?;
        self.loaded(table, started.elapsed().as_secs_f64());
        files.sort();
        self.remember(key, at, &files);
        Ok(Some(files))
    }

    /// The latest data files of `table` under `data/<session>/`, by session: one listing for a
    /// command that looks at every session (`session_files` lists the table per call).
    pub fn files_by_session(
        &self,
        table: Table,
    ) -> Result<std::collections::BTreeMap<String, Vec<String>>> {
        let mut by = std::collections::BTreeMap::<String, Vec<String>>::new();
        for rel in self.files(table, None)? {
            by.entry(session_of(&rel).to_string())
                .or_default()
                .push(rel);
        }
        Ok(by)
    }

    /// The smallest and largest values of the float `columns` over the data file `rel`, from
    /// its row groups' statistics (its footer alone is read). None when a group has none, and
    /// on an object store, where each footer would be a request of its own: callers then read
    /// the file.
    pub fn float_ranges(
        &self,
        table: Table,
        rel: &str,
        columns: &[&str],
    ) -> Result<Option<Vec<(f32, f32)>>> {
        use parquet::file::reader::FileReader;
        if self.remote.is_some() {
            return Ok(None);
        }
        let path = self.table_dir(table).join(rel);
        let rerr = |msg: String| WarehouseError::Read {
            path: path.display().to_string(),
            msg,
        };
        let file = std::fs::File::open(&path).map_err(|e| rerr(e.to_string()))?;
        let reader = parquet::file::reader::SerializedFileReader::new(file)
            .map_err(|e| rerr(e.to_string()))?;
        let meta = reader.metadata();
        let schema = meta.file_metadata().schema_descr();
        let mut out = Vec::with_capacity(columns.len());
        for name in columns {
            let Some(col) = schema.columns().iter().position(|c| c.name() == *name) else {
                return Ok(None);
            };
            let mut range = (f32::INFINITY, f32::NEG_INFINITY);
            for g in meta.row_groups() {
                match g.column(col).statistics() {
                    Some(Statistics::Float(st)) => match (st.min_opt(), st.max_opt()) {
                        (Some(lo), Some(hi)) => {
                            range = (range.0.min(*lo), range.1.max(*hi));
                        }
                        _ => return Ok(None),
                    },
                    _ => return Ok(None),
                }
            }
            out.push(range);
        }
        Ok(Some(out))
    }

    /// Reads the rows of one session, in the table's file schema (without the session id
    /// column of partitioned tables). A session's rows are in files under `data/<session>/`
    /// or, once compacted, in row groups of `compacted/` files whose session range holds it
    /// (sorted by session), so this decodes no other session's files and few of their rows.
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
        let prefix = format!("data/{session}/");
        let mut out = Vec::new();
        let files = match self.partition_files(table, session, version)? {
            Some(files) => files,
            None => self.files(table, version)?,
        };
        for rel in files {
            if rel.starts_with(&prefix) {
                out.extend(self.read_file_frames(table, &rel, frames, columns, false)?);
            } else if rel.starts_with(super::compact::COMPACTED) {
                out.extend(self.read_file_at(table, &rel, frames, columns, Some(session), None)?);
            }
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

    /// The `columns` of one data file as stored (no partition column), all rows or, with `row`,
    /// only that one: of a file holding many runs' rows, the newest run's alone is decoded.
    pub fn read_file_columns(
        &self,
        table: Table,
        rel: &str,
        columns: &[&str],
        row: Option<usize>,
    ) -> Result<Vec<RecordBatch>> {
        self.read_file_at(table, rel, None, Some(columns), None, row)
    }

    /// The rows of one data file, in the table's schema (the partition column put back).
    pub fn read_file(&self, table: Table, rel: &str) -> Result<Vec<RecordBatch>> {
        self.read_file_frames(table, rel, None, None, true)
    }

    /// The rows of one data file; with `partition` in the table's schema, else in its file
    /// schema (no session id column: per-session readers named the session, and a column of
    /// 18 million copies of it was most of what reading a long session's points cost).
    pub(super) fn read_file_frames(
        &self,
        table: Table,
        rel: &str,
        frames: Frames<'_>,
        columns: Option<&[&str]>,
        partition: bool,
    ) -> Result<Vec<RecordBatch>> {
        let batches = self.read_file_at(table, rel, frames, columns, None, None)?;
        if table.partition_columns().is_empty() || !partition {
            return Ok(batches);
        }
        let rerr = |msg: String| WarehouseError::Read {
            path: self.file_location(table, rel),
            msg,
        };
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

    /// The rows of one data file as stored, with `session` only that session's (a compacted
    /// file of an unpartitioned table).
    fn read_file_at(
        &self,
        table: Table,
        rel: &str,
        frames: Frames<'_>,
        columns: Option<&[&str]>,
        session: Option<&str>,
        row: Option<usize>,
    ) -> Result<Vec<RecordBatch>> {
        let rerr = |msg: String| WarehouseError::Read {
            path: self.file_location(table, rel),
            msg,
        };
        let batches = match &self.remote {
            None => {
                let file = std::fs::File::open(self.table_dir(table).join(rel))
                    .map_err(|e| rerr(e.to_string()))?;
                read_parquet(file, frames, columns, session, row, &rerr)?
            }
            Some(r) => {
                let bytes = self
                    .rt
                    .block_on(async {
                        r.store.get(&r.path(table.name(), rel)).await?.bytes().await
                    })
                    .map_err(|e| rerr(e.to_string()))?;
                read_parquet(bytes, frames, columns, session, row, &rerr)?
            }
        };
        Ok(batches)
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
}
