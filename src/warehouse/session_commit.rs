//! Commits confined to one session's folder (`data/<session>/`) of a table, written without
//! loading the table's snapshot: ingest's rows of a new log, annotate's poses, map points and
//! labels, the cache's frames.
//!
//! deltalake's commit loads the table's snapshot to check what landed since against what it
//! read. That snapshot holds a row per data file, one per session in the tables that are not
//! compacted, so at thousands of sessions its load is most of committing one tiny session
//! (BENCHMARKS.md, "Scale"). Here the version is the log's newest plus one, written with the log store's
//! put-if-absent. When another writer took that version first, its commit is read: one that
//! touches the same session's folder, or changes the table's schema or protocol, stops this
//! commit with an error that names it (nothing of this commit lands); any other is stepped
//! over, as deltalake's own conflict check would let an append to another partition pass.
//! Every `CHECKPOINT_INTERVAL`-th version writes the checkpoint the table's property asks for,
//! as deltalake's post-commit hook does, so readers replay as few JSON commits as before.

use super::{CHECKPOINT_INTERVAL, Result, Table, Warehouse, WarehouseError};
use deltalake::kernel::Action;
use deltalake::kernel::transaction::{CommitData, TransactionError};
use deltalake::logstore::CommitOrBytes;
use deltalake::protocol::DeltaOperation;

/// Versions other writers may take in a row before this commit gives up.
const MAX_STEPS: usize = 1000;

/// Commits `Warehouse::unlisted_in_newest` reads back before it lists the snapshot instead.
const MAX_WALK: usize = 100;

/// The session whose folder (`data/<session>/`) holds every path, if one does.
pub(super) fn sole_session<'a>(mut paths: impl Iterator<Item = &'a str>) -> Option<&'a str> {
    let first = super::session_of(paths.next()?);
    (!first.is_empty() && paths.all(|p| super::session_of(p) == first)).then_some(first)
}

/// What a commit (a version's JSON lines) does to a table's files.
struct CommitPaths {
    adds: Vec<String>,
    removes: Vec<String>,
    /// It changes the table's schema or protocol (`metaData`, `protocol`).
    changes_table: bool,
}

/// The commit's paths and whether it changes the table; None when a line is not JSON, so that
/// nothing is decided from a commit this cannot read.
fn commit_paths(commit: &[u8]) -> Option<CommitPaths> {
    let mut c = CommitPaths {
        adds: Vec::new(),
        removes: Vec::new(),
        changes_table: false,
    };
    for line in String::from_utf8_lossy(commit).lines() {
        if line.trim().is_empty() {
            continue;
        }
        let v = serde_json::from_str::<serde_json::Value>(line).ok()?;
        c.changes_table |= v.get("metaData").is_some() || v.get("protocol").is_some();
        let path = |kind: &str| {
            v.get(kind)
                .and_then(|a| a.get("path"))
                .and_then(|p| p.as_str())
                .map(str::to_string)
        };
        c.adds.extend(path("add"));
        c.removes.extend(path("remove"));
    }
    Some(c)
}

/// Why the commit `theirs` (a version's JSON lines) cannot be stepped over by a commit into
/// `data/<session>/`: None when it can.
fn clash(theirs: &[u8], session: &str) -> Option<String> {
    let Some(c) = commit_paths(theirs) else {
        return Some("a commit line that is not JSON".into());
    };
    if c.changes_table {
        return Some("a schema or protocol change".into());
    }
    let ours = |p: &&String| super::session_of(p) == session;
    if let Some(p) = c.adds.iter().find(ours) {
        return Some(format!("an add of {p}"));
    }
    c.removes
        .iter()
        .find(ours)
        .map(|p| format!("a remove of {p}"))
}

impl Warehouse {
    /// The files under `data/<session>/` that the newest commits of `table` added for
    /// sessions `listed` rejects and no later commit removed, read from the log back from its
    /// newest version to the first commit that adds files, all of listed sessions (or to
    /// version 0). A stage that commits its sessions' files before the row that lists them
    /// leaves unlisted files only in the commits after its last finished run, so the walk
    /// reads one commit in the usual case, where listing the snapshot costs a row per session.
    /// None, for the caller to list the snapshot, when the walk would reach a version whose
    /// commit the log no longer keeps or take more than `MAX_WALK` commits.
    pub fn unlisted_in_newest(
        &self,
        table: Table,
        listed: impl Fn(&str) -> bool,
    ) -> Result<Option<Vec<String>>> {
        if !self.exists(table) {
            return Ok(Some(Vec::new()));
        }
        let Some(newest) = self.latest_commit(table)? else {
            return Ok(Some(Vec::new()));
        };
        let store = self.log_store(table)?;
        let started = std::time::Instant::now();
        let walked = self.rt.block_on(async {
            let mut removed = std::collections::HashSet::new();
            let mut out = Vec::new();
            for v in (0..=newest).rev().take(MAX_WALK) {
                let Some(bytes) = store.read_commit_entry(v as _).await? else {
                    return Ok(None);
                };
                let Some(CommitPaths { adds, removes, .. }) = commit_paths(&bytes) else {
                    return Ok(None);
                };
                let adds_empty = adds.is_empty();
                let unlisted: Vec<String> = adds
                    .into_iter()
                    .filter(|p| p.starts_with("data/") && !listed(super::session_of(p)))
                    .collect();
                // A commit that only removes (a clean-up) decides nothing about the ones before it.
                let clean = !adds_empty && unlisted.is_empty();
                out.extend(unlisted.into_iter().filter(|p| !removed.contains(p)));
                removed.extend(removes);
                if clean || v == 0 {
                    out.sort();
                    out.dedup();
                    return Ok(Some(out));
                }
            }
            Ok::<_, deltalake::DeltaTableError>(None)
        });
        self.loaded(table, started.elapsed().as_secs_f64());
        walked.map_err(Self::delta_err(table))
    }

    /// Commits `actions`, every path inside `data/<session>/`, as the table's next version
    /// without loading its snapshot. None, for the caller to commit through deltalake, when
    /// this path does not apply: a table not created yet, one this command keeps a loaded
    /// snapshot of (committing on it costs no load), or a log store whose commits are not a
    /// put-if-absent of the bytes (deltalake's rename-based stores).
    pub(super) fn commit_in_session(
        &self,
        table: Table,
        session: &str,
        actions: &[Action],
        op: &DeltaOperation,
    ) -> Result<Option<u64>> {
        if self.is_kept(table) || !self.exists(table) {
            return Ok(None);
        }
        let Some(base) = self.latest_commit(table)? else {
            return Ok(None);
        };
        let store = self.log_store(table)?;
        if store.name() != "DefaultLogStore" {
            return Ok(None);
        }
        let bytes = CommitData::new(actions.to_vec(), op.clone(), Default::default(), Vec::new())
            .get_bytes()
            .map_err(|e| Self::delta_err(table)(e.into()))?;
        let landed =
            self.put_commit(table, session, &store, CommitOrBytes::LogBytes(bytes), base)?;
        if landed % CHECKPOINT_INTERVAL == 0 {
            // The commit has landed: a checkpoint that fails only makes reads replay more
            // commits until `sogm maintain` writes one, so it is reported, not returned.
            if let Err(e) = self.checkpoint_at(table, landed) {
                eprintln!(
                    "warning: table {}: checkpoint at version {landed} not written ({e}); \
                     `sogm maintain` writes it",
                    table.name()
                );
            }
        }
        Ok(Some(landed))
    }

    /// Writes `bytes` as the first free version after `base`, stepping over versions other
    /// writers took when they leave `session` alone.
    fn put_commit(
        &self,
        table: Table,
        session: &str,
        store: &deltalake::logstore::LogStoreRef,
        entry: CommitOrBytes,
        base: u64,
    ) -> Result<u64> {
        let id = uuid::Uuid::new_v4();
        self.rt.block_on(async {
            let mut v = base + 1;
            for _ in 0..MAX_STEPS {
                match store.write_commit_entry(v as _, entry.clone(), id).await {
                    Ok(()) => return Ok(v),
                    Err(TransactionError::VersionAlreadyExists(_)) => {
                        let theirs = store
                            .read_commit_entry(v as _)
                            .await
                            .map_err(Self::delta_err(table))?
                            .unwrap_or_default();
                        if let Some(what) = clash(&theirs, session) {
                            return Err(WarehouseError::Conflict {
                                table: table.name().to_string(),
                                session: session.to_string(),
                                version: v,
                                what,
                            });
                        }
                        v += 1;
                    }
                    Err(e) => return Err(Self::delta_err(table)(e.into())),
                }
            }
            Err(Self::delta_err(table)(
                TransactionError::MaxCommitAttempts(MAX_STEPS as i32).into(),
            ))
        })
    }

    /// The table's log store, for reading and writing its commits directly.
    pub(super) fn log_store(&self, table: Table) -> Result<deltalake::logstore::LogStoreRef> {
        deltalake::DeltaTableBuilder::from_url(self.table_url(table)?)
            .and_then(|b| b.build_storage())
            .map_err(Self::delta_err(table))
    }

    fn checkpoint_at(&self, table: Table, version: u64) -> Result<()> {
        let url = self.table_url(table)?;
        let started = std::time::Instant::now();
        let out = self.rt.block_on(async {
            let t = deltalake::open_table_with_version(url, version as _).await?;
            deltalake::checkpoints::create_checkpoint(&t, None).await
        });
        self.loaded(table, started.elapsed().as_secs_f64());
        out.map_err(Self::delta_err(table))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sole_session_holds_every_path() {
        let one = ["data/a/x0/part-0.parquet", "data/a/x1/part-0.parquet"];
        assert_eq!(sole_session(one.into_iter()), Some("a"));
        let two = ["data/a/x0/part-0.parquet", "data/b/x0/part-0.parquet"];
        assert_eq!(sole_session(two.into_iter()), None);
        assert_eq!(
            sole_session(["compacted/d/part-0.parquet"].into_iter()),
            None
        );
        assert_eq!(sole_session(std::iter::empty()), None);
    }

    #[test]
    fn only_another_sessions_files_are_stepped_over() {
        let add = |p: &str| format!(r#"{{"add":{{"path":"{p}","size":1}}}}"#);
        let info = r#"{"commitInfo":{"operation":"WRITE"}}"#;
        let other = format!("{info}\n{}", add("data/b/x/part-0.parquet"));
        assert_eq!(clash(other.as_bytes(), "a"), None);
        let same = format!("{info}\n{}", add("data/a/y/part-0.parquet"));
        assert!(clash(same.as_bytes(), "a").is_some_and(|w| w.contains("data/a/y")));
        let removed = r#"{"remove":{"path":"data/a/x/part-0.parquet","dataChange":true}}"#;
        assert!(clash(removed.as_bytes(), "a").is_some());
        let schema = r#"{"metaData":{"id":"t"}}"#;
        assert!(clash(schema.as_bytes(), "a").is_some());
        assert!(clash(b"not json", "a").is_some());
    }

    /// One `lidar_points` file of session `session`, staged by `wh`.
    fn staged(wh: &Warehouse, session: &str, attempt: &str) -> crate::warehouse::Staged {
        let mut w = wh
            .open_stage(Table::LidarPoints, session, attempt, 0)
            .expect("stage");
        let points = crate::ingest::tables::FramePoints {
            frame: 0,
            cloud: crate::ingest::pointcloud::Cloud {
                x: vec![1.0; 3],
                y: vec![2.0; 3],
                z: vec![3.0; 3],
                ring: Some(vec![4; 3]),
                ..Default::default()
            },
            truth: None,
        }
        .batch();
        w.write_group(vec![points]).expect("group");
        w.finish().expect("finish")
    }

    /// A command that has not loaded the table commits one session's files as the next
    /// version without loading its snapshot; a commit that lost its version to another
    /// session's steps over it, one that lost it to the same session's stops with a conflict
    /// and lands nothing; every tenth version gets its checkpoint, and a fresh reader (through
    /// the checkpoint) sees exactly the committed files.
    #[test]
    fn session_commits_land_without_the_snapshot_and_step_over_other_sessions() {
        let dir = tempfile::tempdir().expect("tmp");
        let first = Warehouse::open(dir.path()).expect("open");
        let v1 = first
            .commit(Table::LidarPoints, &[staged(&first, "s1", "a")], &[])
            .expect("commit");
        let b = Warehouse::open(dir.path()).expect("open");
        let v2 = b
            .commit(Table::LidarPoints, &[staged(&b, "s2", "a")], &[])
            .expect("commit");
        assert_eq!(v2, v1 + 1);
        assert!(!b.is_kept(Table::LidarPoints), "no snapshot was loaded");
        assert!(b.load_seconds().is_empty(), "{:?}", b.load_seconds());

        // Commits built as if the log still ended at v1.
        let c = Warehouse::open(dir.path()).expect("open");
        let store = c.log_store(Table::LidarPoints).expect("store");
        let op = DeltaOperation::Write {
            mode: deltalake::protocol::SaveMode::Append,
            partition_by: Some(Table::LidarPoints.partition_columns()),
            predicate: None,
        };
        let entry = |st: &crate::warehouse::Staged| {
            let data = CommitData::new(
                vec![st.add_action(true)],
                op.clone(),
                Default::default(),
                Vec::new(),
            );
            CommitOrBytes::LogBytes(data.get_bytes().expect("bytes"))
        };
        let s3 = staged(&c, "s3", "a");
        let v3 = c
            .put_commit(Table::LidarPoints, "s3", &store, entry(&s3), v1)
            .expect("another session's version is stepped over");
        assert_eq!(v3, v2 + 1);
        let again = staged(&c, "s2", "b");
        let err = c
            .put_commit(Table::LidarPoints, "s2", &store, entry(&again), v1)
            .expect_err("the same session's version is a conflict");
        assert!(
            matches!(&err, WarehouseError::Conflict { version, .. } if *version == v2),
            "{err}"
        );
        assert_eq!(c.latest_commit(Table::LidarPoints).expect("v"), Some(v3));

        let mut n = 4;
        while c.latest_commit(Table::LidarPoints).expect("v") < Some(CHECKPOINT_INTERVAL) {
            let w = Warehouse::open(dir.path()).expect("open");
            let s = format!("s{n}");
            w.commit(Table::LidarPoints, &[staged(&w, &s, "a")], &[])
                .expect("commit");
            n += 1;
        }
        let log = dir.path().join("lidar_points").join("_delta_log");
        let checkpoint = log.join(format!("{CHECKPOINT_INTERVAL:020}.checkpoint.parquet"));
        assert!(
            checkpoint.exists(),
            "no checkpoint at {CHECKPOINT_INTERVAL}"
        );
        let last = std::fs::read_to_string(log.join("_last_checkpoint")).expect("last");
        assert!(
            last.contains(&format!("\"version\":{CHECKPOINT_INTERVAL}")),
            "{last}"
        );

        let fresh = Warehouse::open(dir.path()).expect("open");
        let files = fresh.files(Table::LidarPoints, None).expect("files");
        let sessions: std::collections::BTreeSet<&str> =
            files.iter().map(|f| super::super::session_of(f)).collect();
        assert_eq!(files.len(), n - 1, "{files:?}");
        assert!(
            !files.iter().any(|f| f.starts_with("data/s2/b/")),
            "{files:?}"
        );
        assert_eq!(sessions.len(), n - 1);
    }

    /// The files of sessions no run lists are found from the log's newest commits, as the
    /// snapshot lists them: a clean-up that only removes is read through, the first commit
    /// that adds only listed sessions' files ends the walk.
    #[test]
    fn unlisted_files_are_read_back_from_the_newest_commits() {
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("open");
        let t = Table::LidarPoints;
        assert_eq!(
            wh.unlisted_in_newest(t, |_| true).expect("walk"),
            Some(vec![])
        );
        for s in ["s1", "s2", "s3"] {
            wh.commit(t, &[staged(&wh, s, "a")], &[]).expect("commit");
        }
        let by_snapshot = |listed: &[&str]| -> Vec<String> {
            let fresh = Warehouse::open(dir.path()).expect("open");
            fresh
                .files(t, None)
                .expect("files")
                .into_iter()
                .filter(|p| !listed.contains(&super::super::session_of(p)))
                .collect()
        };
        let walk = |listed: &[&str]| {
            let fresh = Warehouse::open(dir.path()).expect("open");
            fresh
                .unlisted_in_newest(t, |s| listed.contains(&s))
                .expect("walk")
                .expect("the log holds every commit")
        };
        assert_eq!(walk(&["s1"]), by_snapshot(&["s1"]));
        assert_eq!(walk(&["s1"]).len(), 2);
        let s3 = wh.files(t, None).expect("files");
        let s3: Vec<String> = s3
            .into_iter()
            .filter(|p| p.starts_with("data/s3/"))
            .collect();
        wh.commit(t, &[], &s3).expect("remove");
        assert_eq!(walk(&["s1"]), by_snapshot(&["s1"]));
        assert_eq!(walk(&["s1"]).len(), 1);
        assert!(walk(&["s1", "s2", "s3"]).is_empty());
        // The walk trusts the first commit that adds only listed files: s3's removal is read
        // through, s3's add was removed, s2's is listed and ends it, so s1's add, before it,
        // is not read (a stage commits its rows after its files, so none is unlisted there).
        assert!(walk(&["s2"]).is_empty());
    }
}
