//! Compaction of the small tables that only ever grow: each ingest adds one file per session to
//! `sessions`, `topics`, `lidar_frames`, `odometry`, `transforms` and `actors`, and each stage
//! run one to `runs` and each annotation run one to `annotation_runs`. Left alone, a warehouse
//! of 10,000 sessions holds 10,000 files per table: reading the sessions table opens all of
//! them, and every checkpoint carries a row per file (BENCHMARKS.md, "Scale").
//!
//! A compaction rewrites small files of one table into `compacted/<digest>/part-00000.parquet`,
//! rows sorted by session (stable: a session's rows keep their order), and commits it as an
//! `OPTIMIZE` version whose actions all say `dataChange = false`: the rows of the table are the
//! same, so stage keys, which name a table by its last version that changed data
//! (`data_version`), do not change, and no stage reruns. Earlier versions keep their files until
//! `sogm maintain` vacuums them outside the retention window, so time travel and `sogm rerun`
//! read them as before.
//!
//! Tables whose session files are replaced on relabelling (poses, labels, the cache) are never
//! compacted: rewriting a compacted file to drop one session's rows would cost what the
//! compaction saved. Files of sessions whose `sessions` row is not committed (an ingest in
//! flight, or one interrupted before its last commit) are left out, so that ingest can still
//! remove them by their folder.

use super::stage::remove_action;
use super::{Result, Staged, Table, Warehouse, WarehouseError, session_of};
use arrow::array::{Array, ArrayRef, RecordBatch, StringArray};
use deltalake::protocol::DeltaOperation;
use serde::Serialize;
use std::collections::BTreeSet;

/// Where compacted files live, beside `data/`.
pub(super) const COMPACTED: &str = "compacted/";

/// When and how far to compact.
#[derive(Debug, Clone, Copy)]
pub struct CompactOptions {
    /// Compact a table once it holds at least this many small files.
    pub min_files: usize,
    /// Files under half of this are small; merged files are cut at about this size.
    pub target_bytes: u64,
}

impl Default for CompactOptions {
    /// 32 files, 64 MiB: the small tables of a one-minute session are a few kB to a few
    /// hundred kB, so one compacted file holds thousands of sessions, and a compaction never
    /// rewrites more than a few tens of MB however large the warehouse grows.
    fn default() -> Self {
        CompactOptions {
            min_files: 32,
            target_bytes: 64 << 20,
        }
    }
}

/// What a compaction did to one table.
#[derive(Debug, Clone, Serialize)]
pub struct TableCompaction {
    pub table: String,
    /// The version committed, if one was.
    pub version: Option<u64>,
    pub files_before: usize,
    pub files_merged: usize,
    pub files_written: usize,
    pub files_after: usize,
    pub rows: usize,
    pub bytes_before: u64,
    pub bytes_written: u64,
}

impl Table {
    /// Tables whose files are only ever added (see the module doc).
    pub fn compactable(self) -> bool {
        matches!(
            self,
            Table::Sessions
                | Table::Topics
                | Table::LidarFrames
                | Table::Odometry
                | Table::Transforms
                | Table::Actors
                | Table::AnnotationRuns
                | Table::Runs
        )
    }
}

/// The rows of `batches` sorted by their `session_id` column, stably; in file order for a
/// table without one (`runs`).
fn sorted_by_session(table: Table, batches: &[RecordBatch]) -> Result<RecordBatch> {
    let schema = table.file_schema();
    let bad = |msg: String| WarehouseError::Write {
        path: format!("{}/{COMPACTED}", table.name()),
        msg,
    };
    if schema.index_of("session_id").is_err() {
        return arrow::compute::concat_batches(&schema, batches).map_err(|e| bad(e.to_string()));
    }
    let mut keys: Vec<(&str, usize, usize)> = Vec::new();
    let mut ids = Vec::with_capacity(batches.len());
    for b in batches {
        let i = b
            .schema()
            .index_of("session_id")
            .map_err(|e| bad(e.to_string()))?;
        ids.push(
            b.column(i)
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| bad("session_id is not a string column".into()))?
                .clone(),
        );
    }
    for (bi, col) in ids.iter().enumerate() {
        for r in 0..col.len() {
            keys.push((col.value(r), bi, r));
        }
    }
    // A stable sort: within a session, rows stay in file order.
    keys.sort_by(|a, b| a.0.cmp(b.0));
    let idx: Vec<(usize, usize)> = keys.iter().map(|k| (k.1, k.2)).collect();
    let cols: Vec<ArrayRef> = (0..schema.fields().len())
        .map(|c| {
            let arrays: Vec<&dyn Array> = batches.iter().map(|b| b.column(c).as_ref()).collect();
            arrow::compute::interleave(&arrays, &idx).map_err(|e| bad(e.to_string()))
        })
        .collect::<Result<_>>()?;
    RecordBatch::try_new(schema, cols).map_err(|e| bad(e.to_string()))
}

impl Warehouse {
    /// The latest version of `table` whose commit changed its rows (a compaction's does not),
    /// or None for a table never written. Stage keys and lineage name tables by it.
    pub fn data_version(&self, table: Table) -> Result<Option<u64>> {
        let Some(mut v) = self.version(table)? else {
            return Ok(None);
        };
        while v > 0 && self.commit_operation(table, v).as_deref() == Some("OPTIMIZE") {
            v -= 1;
        }
        Ok(Some(v))
    }

    /// The `operation` of a version's commit info, if its commit file can still be read.
    fn commit_operation(&self, table: Table, version: u64) -> Option<String> {
        let rel = format!("{}/_delta_log/{version:020}.json", table.name());
        let bytes = self.read_root_file(&rel).ok()??;
        String::from_utf8(bytes).ok()?.lines().find_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).ok()?;
            v.get("commitInfo")?
                .get("operation")?
                .as_str()
                .map(String::from)
        })
    }

    /// Session ids whose `sessions` row is committed: from the paths of the files not yet
    /// compacted, and the `session_id` column of the compacted ones.
    pub fn committed_sessions(&self) -> Result<BTreeSet<String>> {
        let t = Table::Sessions;
        let mut out = BTreeSet::new();
        if self.version(t)?.is_none() {
            return Ok(out);
        }
        for rel in self.files(t, None)? {
            if rel.starts_with(COMPACTED) {
                for b in self.read_file_frames(t, &rel, None, Some(&["session_id"]), false)? {
                    let ids = super::column::<StringArray>(t, &b, "session_id")?;
                    out.extend(ids.iter().flatten().map(String::from));
                }
            } else {
                let s = session_of(&rel);
                if !s.is_empty() {
                    out.insert(s.to_string());
                }
            }
        }
        Ok(out)
    }

    /// Compacts each of `tables` in turn, as the iterator is advanced, when it holds
    /// `opts.min_files` small files or more (see the module doc); None for a table that is not
    /// compactable or absent, a report without a version for one not due. The committed
    /// sessions are read once at most, for all of them. On a conflict with another writer a
    /// table's commit fails and nothing changes but an unreferenced file under `compacted/`,
    /// which a later vacuum removes.
    pub fn compactions<'a>(
        &'a self,
        tables: &'a [Table],
        opts: &'a CompactOptions,
    ) -> impl Iterator<Item = Result<Option<TableCompaction>>> + 'a {
        let committed = std::cell::OnceCell::new();
        tables
            .iter()
            .map(move |t| self.compact(*t, opts, &committed))
    }

    fn compact(
        &self,
        table: Table,
        opts: &CompactOptions,
        committed: &std::cell::OnceCell<BTreeSet<String>>,
    ) -> Result<Option<TableCompaction>> {
        if !table.compactable() || !self.exists(table) {
            return Ok(None);
        }
        if let Some(v) = self.pins.get(&table) {
            return Err(WarehouseError::Pinned {
                table: table.name().to_string(),
                version: *v,
            });
        }
        let mut t = self.open_version(table, None)?;
        let mut files: Vec<(String, u64)> = t
            .snapshot()
            .map_err(Self::delta_err(table))?
            .log_data()
            .iter()
            .map(|f| (f.path().into_owned(), f.size().max(0) as u64))
            .collect();
        files.sort();
        let small = opts.target_bytes / 2;
        let mut candidates: Vec<&(String, u64)> =
            files.iter().filter(|(_, size)| *size < small).collect();
        // Ingest tables: only sessions that are committed (see the module doc). The sessions
        // table is read only when there may be enough to compact.
        if candidates.len() >= opts.min_files.max(2)
            && Table::INGEST.contains(&table)
            && table != Table::Sessions
        {
            let known = match committed.get() {
                Some(k) => k,
                None => {
                    let k = self.committed_sessions()?;
                    committed.get_or_init(|| k)
                }
            };
            candidates
                .retain(|(rel, _)| rel.starts_with(COMPACTED) || known.contains(session_of(rel)));
        }
        let report = |version, merged, written, rows, bytes_written| TableCompaction {
            table: table.name().to_string(),
            version,
            files_before: files.len(),
            files_merged: merged,
            files_written: written,
            files_after: files.len() - merged + written,
            rows,
            bytes_before: files.iter().map(|f| f.1).sum(),
            bytes_written,
        };
        if candidates.len() < opts.min_files.max(2) {
            return Ok(Some(report(None, 0, 0, 0, 0)));
        }
        // Bins of about the target size, in path order (deterministic).
        let mut bins: Vec<Vec<&(String, u64)>> = vec![vec![]];
        let mut filled = 0u64;
        for f in candidates {
            if filled + f.1 > opts.target_bytes && bins.last().is_some_and(|b| !b.is_empty()) {
                bins.push(vec![]);
                filled = 0;
            }
            filled += f.1;
            if let Some(b) = bins.last_mut() {
                b.push(f);
            }
        }
        bins.retain(|b| b.len() > 1);
        let mut actions = Vec::new();
        let (mut merged, mut rows, mut bytes) = (0, 0, 0u64);
        let mut written = Vec::new();
        for bin in &bins {
            let mut batches = Vec::new();
            let mut h = blake3::Hasher::new();
            for (rel, _) in bin {
                h.update(rel.as_bytes());
                h.update(b"\n");
                batches.extend(self.read_file_frames(table, rel, None, None, false)?);
            }
            let all = sorted_by_session(table, &batches)?;
            let rel = format!(
                "{COMPACTED}{}/part-00000.parquet",
                &h.finalize().to_hex()[..16]
            );
            let mut w = self.open_file(table, "", &rel)?;
            // Row groups of the table's size; their session_id statistics let a one-session
            // read skip the others.
            let step = table.row_group_rows();
            for lo in (0..all.num_rows()).step_by(step) {
                w.write_group(vec![all.slice(lo, step.min(all.num_rows() - lo))])?;
            }
            let staged: Staged = w.finish()?;
            rows += staged.rows as usize;
            bytes += staged.size as u64;
            merged += bin.len();
            actions.push(staged.add_action(false));
            for (old, size) in bin {
                actions.push(remove_action(old, false, Some(*size as i64)));
            }
            written.push(staged.rel_path);
        }
        let op = DeltaOperation::Optimize {
            predicate: None,
            target_size: opts.target_bytes as i64,
        };
        match self.commit_actions(&mut t, table, actions, op) {
            Ok(v) => Ok(Some(report(Some(v), merged, written.len(), rows, bytes))),
            Err(e) => {
                for rel in &written {
                    self.discard(table, rel);
                }
                Err(e)
            }
        }
    }

    /// `compactions` of `tables` at the default options, skipping failures (another writer's
    /// concurrent commit): what the per-session stages call after committing, so that no
    /// warehouse needs `sogm maintain` for its reads to stay flat.
    pub fn compact_due(&self, tables: &[Table]) -> Vec<TableCompaction> {
        let opts = CompactOptions::default();
        self.compactions(tables, &opts)
            .filter_map(|c| c.ok().flatten())
            .filter(|c| c.version.is_some())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs_row(wh: &Warehouse, i: usize) {
        use arrow::array::{Float64Array, Int64Array};
        use std::sync::Arc;
        let t = Table::Runs;
        let s = |v: String| -> ArrayRef { Arc::new(StringArray::from(vec![v])) };
        let cols: Vec<ArrayRef> = t
            .file_schema()
            .fields()
            .iter()
            .map(|f| match f.data_type() {
                arrow::datatypes::DataType::Int64 => {
                    Arc::new(Int64Array::from(vec![i as i64])) as ArrayRef
                }
                arrow::datatypes::DataType::Float64 => {
                    Arc::new(Float64Array::from(vec![i as f64])) as ArrayRef
                }
                _ => s(format!("{}-{i}", f.name())),
            })
            .collect();
        let b = RecordBatch::try_new(t.file_schema(), cols).expect("row");
        let st = wh
            .stage(t, "runs", &format!("r{i:03}"), 0, &mut std::iter::once(b))
            .expect("stage");
        wh.commit(t, &[st], &[]).expect("commit");
    }

    /// A compaction merges the small files into one, keeps every row, commits a version that
    /// `data_version` does not count, and leaves the earlier version readable.
    #[test]
    fn compaction_keeps_the_rows_and_the_data_version() {
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("open");
        for i in 0..12 {
            runs_row(&wh, i);
        }
        let t = Table::Runs;
        let before = wh.version(t).expect("v").expect("v");
        let rows = |v: Option<u64>| -> Vec<String> {
            let mut out: Vec<String> = wh
                .read(t, v)
                .expect("read")
                .iter()
                .flat_map(|b| {
                    let c = super::super::column::<StringArray>(t, b, "run_id").expect("col");
                    c.iter().flatten().map(String::from).collect::<Vec<_>>()
                })
                .collect();
            out.sort();
            out
        };
        let want = rows(None);
        let opts = CompactOptions {
            min_files: 4,
            ..Default::default()
        };
        let compact = || {
            wh.compactions(&[t], &opts)
                .next()
                .and_then(|c| c.expect("compact"))
                .expect("report")
        };
        let c = compact();
        assert_eq!((c.files_before, c.files_merged, c.files_after), (12, 12, 1));
        assert_eq!(c.version, Some(before + 1));
        assert_eq!(wh.files(t, None).expect("files").len(), 1);
        assert_eq!(rows(None), want);
        assert_eq!(rows(Some(before)), want, "the version before still reads");
        assert_eq!(wh.data_version(t).expect("dv"), Some(before));
        // Not due again until enough new small files come.
        let again = compact();
        assert_eq!(again.version, None);
        runs_row(&wh, 99);
        assert_eq!(wh.data_version(t).expect("dv"), Some(before + 2));
    }
}
