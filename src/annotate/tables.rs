//! Reading and writing the annotation tables (poses, map_points, labels, permanent_map,
//! annotation_runs).

use super::{AnnotateError, AnnotateReport, DayState, Permanent};
use crate::warehouse::{Staged, Table, Warehouse, column};
use arrow::array::{
    ArrayRef, Float32Array, Float64Array, Int8Array, Int16Array, Int32Array, Int64Array,
    RecordBatch, StringArray,
};
use std::collections::HashMap;
use std::sync::Arc;

pub(crate) struct LastRun {
    pub run: i64,
    pub sessions: Vec<String>,
    pub mapping_session: String,
    pub permanent_version: u64,
}

/// The newest committed annotation run. Each row holds its run's whole session list, so the
/// table grows as runs times sessions: only the `run` column of every file is decoded to find
/// the newest, then that one row (a compacted file holds many runs' rows, sorted by session).
pub(crate) fn last_run(wh: &Warehouse) -> Result<Option<LastRun>, AnnotateError> {
    let t = Table::AnnotationRuns;
    if wh.version(t)?.is_none() {
        return Ok(None);
    }
    let mut newest: Option<(i64, String, usize)> = None;
    for rel in wh.files(t, None)? {
        let mut at = 0usize;
        for b in wh.read_file_columns(t, &rel, &["run"], None)? {
            let run = column::<Int64Array>(t, &b, "run")?;
            for i in 0..b.num_rows() {
                if newest.as_ref().is_none_or(|n| run.value(i) > n.0) {
                    newest = Some((run.value(i), rel.clone(), at + i));
                }
            }
            at += b.num_rows();
        }
    }
    let Some((run, rel, row)) = newest else {
        return Ok(None);
    };
    let cols = ["sessions", "mapping_session", "permanent_version"];
    let batches = wh.read_file_columns(t, &rel, &cols, Some(row))?;
    let Some(b) = batches.iter().find(|b| b.num_rows() > 0) else {
        return Err(AnnotateError::Corrupt {
            table: t.name().into(),
            msg: format!("file {rel} has no row {row}, which its run column listed (run {run})"),
        });
    };
    let (sess, map, pv) = (
        column::<StringArray>(t, b, "sessions")?,
        column::<StringArray>(t, b, "mapping_session")?,
        column::<Int64Array>(t, b, "permanent_version")?,
    );
    Ok(Some(LastRun {
        run,
        sessions: sess
            .value(0)
            .split(',')
            .filter(|s| !s.is_empty())
            .map(str::to_string)
            .collect(),
        mapping_session: map.value(0).to_string(),
        permanent_version: pv.value(0).max(0) as u64,
    }))
}

/// Removes files that an interrupted run committed for sessions no committed run lists.
pub(crate) fn remove_unlisted(wh: &Warehouse, done: &[String]) -> Result<(), AnnotateError> {
    // A set: at 10,000 sessions a scan of the list per file is 10^8 comparisons per table.
    let done: std::collections::HashSet<&str> = done.iter().map(String::as_str).collect();
    let listed = |s: &str| done.contains(s);
    for t in [Table::Poses, Table::MapPoints, Table::Labels] {
        // The newest commits hold them (a run commits its files before its row): read back
        // from the log's end, so a warehouse of 10,000 sessions does not load three snapshots
        // of a file per session to find none (BENCHMARKS.md, "Scale").
        let stale = match wh.unlisted_in_newest(t, listed)? {
            Some(stale) => stale,
            None => wh
                .files(t, None)?
                .into_iter()
                .filter(|p| p.split('/').nth(1).is_some_and(|s| !listed(s)))
                .collect(),
        };
        if !stale.is_empty() {
            wh.commit(t, &[], &stale)?;
        }
    }
    Ok(())
}

/// The sessions of `done` whose day map may hold a point within `reach` of one of `pts` (the
/// permanent points a refinement removed), in order: only those can change label
/// (`labels::relabel_after_removal` looks no further than twice its margin). Decided from the
/// `map_points` files' statistics, so an incremental run reads the day maps of the sessions
/// that saw the changed places, not of every session; a file without statistics counts as
/// within reach.
pub(crate) fn sessions_within(
    wh: &Warehouse,
    done: &[String],
    pts: &[[f32; 3]],
    reach: f32,
) -> Result<Vec<String>, AnnotateError> {
    if pts.is_empty() {
        return Ok(vec![]);
    }
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in pts {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k] - reach);
            hi[k] = hi[k].max(p[k] + reach);
        }
    }
    let t = Table::MapPoints;
    let by = wh.files_by_session(t)?;
    let mut out = Vec::new();
    for s in done {
        let files = by.get(s.as_str()).map(Vec::as_slice).unwrap_or_default();
        let mut near = files.is_empty();
        // One file within reach decides it: the other footers are not read.
        for rel in files {
            if near {
                break;
            }
            near = match wh.float_ranges(t, rel, &["x", "y"])? {
                Some(r) => (0..2).all(|k| r[k].0 <= hi[k] && r[k].1 >= lo[k]),
                None => true,
            };
        }
        if near {
            out.push(s.clone());
        }
    }
    Ok(out)
}

pub(crate) fn read_permanent(wh: &Warehouse, version: u64) -> Result<Permanent, AnnotateError> {
    let t = Table::PermanentMap;
    let mut p = Permanent::default();
    for b in wh.read(t, Some(version))? {
        let sess = column::<StringArray>(t, &b, "session_id")?;
        let id = column::<Int64Array>(t, &b, "perm_id")?;
        let f: Vec<&Float32Array> = ["x", "y", "z", "nx", "ny", "nz", "score", "max_pass_ratio"]
            .iter()
            .map(|n| column::<Float32Array>(t, &b, n))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            p.id.push(id.value(i));
            p.session.push(sess.value(i).to_string());
            p.pts.push([f[0].value(i), f[1].value(i), f[2].value(i)]);
            p.normals
                .push([f[3].value(i), f[4].value(i), f[5].value(i)]);
            p.scores.push(f[6].value(i));
            p.max_ratio.push(f[7].value(i));
        }
    }
    Ok(p)
}

/// A session's stored day map (`map_points`), without its lidar points' index.
pub(crate) fn read_day_map(wh: &Warehouse, session: &str) -> Result<DayState, AnnotateError> {
    let mut st = DayState {
        session: session.to_string(),
        pts: vec![],
        normals: vec![],
        scores: vec![],
        first_frame: vec![],
        perm_id: vec![],
        seen: vec![],
        passes: vec![],
        map_labels: Some(vec![]),
        point_frame: vec![],
        point_map: vec![],
        point_labels: Some(vec![]),
        poses: None,
    };
    let t = Table::MapPoints;
    let mut labels = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let f: Vec<&Float32Array> = ["x", "y", "z", "nx", "ny", "nz", "score"]
            .iter()
            .map(|n| column::<Float32Array>(t, &b, n))
            .collect::<Result<_, _>>()?;
        let (ff, pid, seen, passes, lab) = (
            column::<Int32Array>(t, &b, "first_frame")?,
            column::<Int64Array>(t, &b, "perm_id")?,
            column::<Int32Array>(t, &b, "seen")?,
            column::<Int32Array>(t, &b, "passes")?,
            column::<Int8Array>(t, &b, "label")?,
        );
        for i in 0..b.num_rows() {
            st.pts.push([f[0].value(i), f[1].value(i), f[2].value(i)]);
            st.normals
                .push([f[3].value(i), f[4].value(i), f[5].value(i)]);
            st.scores.push(f[6].value(i));
            st.first_frame.push(ff.value(i));
            st.perm_id.push(pid.value(i));
            st.seen.push(seen.value(i).max(0) as u32);
            st.passes.push(passes.value(i).max(0) as u32);
            labels.push(lab.value(i));
        }
    }
    st.map_labels = Some(labels);
    Ok(st)
}

/// Adds to a day map read by `read_day_map` its lidar points' frames, labels and day-map points
/// (`labels`).
pub(crate) fn read_point_index(wh: &Warehouse, st: &mut DayState) -> Result<(), AnnotateError> {
    let session = st.session.clone();
    let t = Table::Labels;
    let mut pl = Vec::new();
    for b in wh.read_session(t, &session, None)? {
        let (fr, lab, mp) = (
            column::<Int32Array>(t, &b, "frame")?,
            column::<Int8Array>(t, &b, "label")?,
            column::<Int32Array>(t, &b, "map_point")?,
        );
        if let Some(&j) = mp.values().iter().find(|&&j| j >= st.pts.len() as i32) {
            return Err(AnnotateError::Corrupt {
                table: "labels".into(),
                msg: format!("session {session}: map point {j} beyond its day map"),
            });
        }
        st.point_frame.extend_from_slice(fr.values());
        pl.extend_from_slice(lab.values());
        st.point_map.extend_from_slice(mp.values());
    }
    st.point_labels = Some(pl);
    Ok(())
}

/// Whether the data file at `rel` was staged by annotation run `run`: its attempt folder is one
/// `Writes::attempt` names for that run.
pub(crate) fn written_by_run(rel: &str, run: i64) -> bool {
    let a = crate::warehouse::attempt_of(rel);
    let tag = format!("r{run}");
    a == tag || a.strip_prefix(&tag).is_some_and(|k| k.starts_with('.'))
}

/// Files staged by a run, committed together at the end. Sessions stage side by side.
pub(crate) struct Writes<'a> {
    wh: &'a Warehouse,
    run: i64,
    /// The sessions a committed run lists: only they can have files to replace.
    listed: std::collections::HashSet<String>,
    staged: std::sync::Mutex<Staging>,
}

#[derive(Default)]
struct Staging {
    adds: HashMap<Table, Vec<Staged>>,
    removes: HashMap<Table, Vec<String>>,
}

fn f32a(v: impl Iterator<Item = f32>) -> ArrayRef {
    Arc::new(Float32Array::from_iter_values(v))
}
fn f64a(v: impl Iterator<Item = f64>) -> ArrayRef {
    Arc::new(Float64Array::from_iter_values(v))
}
fn batch(t: Table, cols: Vec<ArrayRef>) -> Result<RecordBatch, AnnotateError> {
    RecordBatch::try_new(t.file_schema(), cols).map_err(|e| AnnotateError::Corrupt {
        table: t.name().into(),
        msg: e.to_string(),
    })
}

impl<'a> Writes<'a> {
    pub fn new(wh: &'a Warehouse, run: i64, listed: &[String]) -> Writes<'a> {
        Writes {
            wh,
            run,
            listed: listed.iter().cloned().collect(),
            staged: Default::default(),
        }
    }

    /// A folder name under `data/<session>/` no earlier attempt used: `r<run>`, else
    /// `r<run>.<k>` (`written_by_run` reads them back).
    fn attempt(&self, t: Table, session: &str) -> String {
        let taken = self.wh.attempts(t, session).unwrap_or_default();
        let mut k = 0;
        loop {
            let a = if k == 0 {
                format!("r{}", self.run)
            } else {
                format!("r{}.{k}", self.run)
            };
            if !taken.contains(&a) {
                return a;
            }
            k += 1;
        }
    }

    fn stage(
        &self,
        t: Table,
        session: &str,
        batches: Vec<RecordBatch>,
    ) -> Result<(), AnnotateError> {
        let attempt = self.attempt(t, session);
        let s = self
            .wh
            .stage(t, session, &attempt, 0, &mut batches.into_iter())?;
        // A session no run lists has no files here (`remove_unlisted` ran first), and asking
        // costs a snapshot load of `poses`, which is not partitioned (BENCHMARKS.md, "Scale").
        let old = match self.listed.contains(session) {
            true => self.wh.session_files(t, session, None)?,
            false => Vec::new(),
        };
        let mut st = self.staged.lock().unwrap_or_else(|e| e.into_inner());
        st.removes.entry(t).or_default().extend(old);
        st.adds.entry(t).or_default().push(s);
        Ok(())
    }

    /// Stages a session's day map, labels and (new sessions) poses, replacing its old files.
    pub fn day(&self, st: &DayState) -> Result<(), AnnotateError> {
        let n = st.pts.len();
        let lab = st.map_labels.clone().unwrap_or_else(|| vec![0; n]);
        let mut mb = Vec::new();
        for lo in (0..n.max(1)).step_by(1 << 20) {
            let hi = (lo + (1 << 20)).min(n);
            let r = lo..hi;
            mb.push(batch(
                Table::MapPoints,
                vec![
                    Arc::new(Int32Array::from_iter_values(r.clone().map(|i| i as i32))),
                    f32a(r.clone().map(|i| st.pts[i][0])),
                    f32a(r.clone().map(|i| st.pts[i][1])),
                    f32a(r.clone().map(|i| st.pts[i][2])),
                    f32a(r.clone().map(|i| st.normals[i][0])),
                    f32a(r.clone().map(|i| st.normals[i][1])),
                    f32a(r.clone().map(|i| st.normals[i][2])),
                    f32a(r.clone().map(|i| st.scores[i])),
                    Arc::new(Int32Array::from_iter_values(
                        r.clone().map(|i| st.first_frame[i]),
                    )),
                    Arc::new(Int64Array::from_iter_values(
                        r.clone().map(|i| st.perm_id[i]),
                    )),
                    Arc::new(Int32Array::from_iter_values(
                        r.clone().map(|i| st.seen[i] as i32),
                    )),
                    Arc::new(Int32Array::from_iter_values(
                        r.clone().map(|i| st.passes[i] as i32),
                    )),
                    Arc::new(Int8Array::from_iter_values(r.clone().map(|i| lab[i]))),
                ],
            )?);
        }
        self.stage(Table::MapPoints, &st.session, mb)?;
        // Labels in row groups of 10 frames, like lidar_points.
        let pl = st.point_labels.clone().unwrap_or_default();
        let mut lb = Vec::new();
        let mut lo = 0;
        while lo < pl.len() {
            let f0 = st.point_frame[lo];
            let mut hi = lo;
            while hi < pl.len() && st.point_frame[hi] < f0 + 10 {
                hi += 1;
            }
            lb.push(batch(
                Table::Labels,
                vec![
                    Arc::new(Int32Array::from(st.point_frame[lo..hi].to_vec())),
                    Arc::new(Int8Array::from(pl[lo..hi].to_vec())),
                    Arc::new(Int32Array::from(st.point_map[lo..hi].to_vec())),
                ],
            )?);
            lo = hi;
        }
        self.stage(Table::Labels, &st.session, lb)?;
        if let Some((frames, stamps, poses, fits)) = &st.poses {
            let n = poses.len();
            let q = |k: usize| poses[k].rotation.quaternion().coords;
            let b = batch(
                Table::Poses,
                vec![
                    Arc::new(StringArray::from_iter_values(std::iter::repeat_n(
                        st.session.as_str(),
                        n,
                    ))),
                    Arc::new(Int32Array::from(frames[..n].to_vec())),
                    Arc::new(Int64Array::from(stamps[..n].to_vec())),
                    f64a((0..n).map(|k| poses[k].translation.x)),
                    f64a((0..n).map(|k| poses[k].translation.y)),
                    f64a((0..n).map(|k| poses[k].translation.z)),
                    f64a((0..n).map(|k| q(k)[0])),
                    f64a((0..n).map(|k| q(k)[1])),
                    f64a((0..n).map(|k| q(k)[2])),
                    f64a((0..n).map(|k| q(k)[3])),
                    Arc::new(Int16Array::from_iter_values(
                        fits.iter().map(|f| f.iterations as i16),
                    )),
                    f32a(fits.iter().map(|f| f.inlier_ratio)),
                    f32a(
                        fits.iter()
                            .map(|f| if f.rmse_m.is_finite() { f.rmse_m } else { -1.0 }),
                    ),
                ],
            )?;
            self.stage(Table::Poses, &st.session, vec![b])?;
        }
        Ok(())
    }

    /// Commits everything: data tables, then the permanent map, then the run row.
    pub fn commit(self, perm: &Permanent, rep: &AnnotateReport) -> Result<(), AnnotateError> {
        let mut staged =
            std::mem::take(&mut *self.staged.lock().unwrap_or_else(|e| e.into_inner()));
        for t in [Table::Poses, Table::MapPoints, Table::Labels] {
            // Sessions staged in any order; the log lists them in one.
            let mut adds = staged.adds.remove(&t).unwrap_or_default();
            adds.sort_by(|a, b| a.rel_path.cmp(&b.rel_path));
            let mut removes = staged.removes.remove(&t).unwrap_or_default();
            removes.sort();
            if !adds.is_empty() || !removes.is_empty() {
                self.wh.commit(t, &adds, &removes)?;
            }
        }
        let t = Table::PermanentMap;
        let n = perm.id.len();
        let mut pb = Vec::new();
        for lo in (0..n.max(1)).step_by(1 << 20) {
            let r = lo..(lo + (1 << 20)).min(n);
            pb.push(batch(
                t,
                vec![
                    Arc::new(StringArray::from_iter_values(
                        r.clone().map(|i| perm.session[i].as_str()),
                    )),
                    Arc::new(Int64Array::from_iter_values(r.clone().map(|i| perm.id[i]))),
                    f32a(r.clone().map(|i| perm.pts[i][0])),
                    f32a(r.clone().map(|i| perm.pts[i][1])),
                    f32a(r.clone().map(|i| perm.pts[i][2])),
                    f32a(r.clone().map(|i| perm.normals[i][0])),
                    f32a(r.clone().map(|i| perm.normals[i][1])),
                    f32a(r.clone().map(|i| perm.normals[i][2])),
                    f32a(r.clone().map(|i| perm.scores[i])),
                    f32a(r.clone().map(|i| perm.max_ratio[i])),
                ],
            )?);
        }
        let attempt = self.attempt(t, "permanent");
        let staged = self
            .wh
            .stage(t, "permanent", &attempt, 0, &mut pb.into_iter())?;
        let old = self.wh.files(t, None)?;
        let pv = self.wh.commit(t, &[staged], &old)?;
        let changed: String = serde_json::to_string(&rep.points_changed).unwrap_or_default();
        let t = Table::AnnotationRuns;
        let last = rep
            .added
            .last()
            .or(rep.sessions.last())
            .cloned()
            .unwrap_or_default();
        let b = batch(
            t,
            vec![
                Arc::new(StringArray::from(vec![last.clone()])),
                Arc::new(Int64Array::from(vec![rep.run])),
                Arc::new(StringArray::from(vec![rep.sessions.join(",")])),
                Arc::new(StringArray::from(vec![
                    rep.mapping_session.clone().unwrap_or_default(),
                ])),
                Arc::new(Int32Array::from(vec![rep.added.len() as i32])),
                Arc::new(Int64Array::from(vec![rep.frames_labelled as i64])),
                Arc::new(Int64Array::from(vec![rep.frames_relabelled as i64])),
                Arc::new(StringArray::from(vec![changed])),
                Arc::new(Int64Array::from(vec![rep.permanent_points as i64])),
                Arc::new(Int64Array::from(vec![pv as i64])),
                Arc::new(Int64Array::from(vec![rep.permanent_removed as i64])),
                Arc::new(Float64Array::from(vec![rep.seconds])),
                Arc::new(StringArray::from(vec![env!("CARGO_PKG_VERSION")])),
            ],
        )?;
        let attempt = self.attempt(t, "runs");
        let staged = self
            .wh
            .stage(t, "runs", &attempt, 0, &mut std::iter::once(b))?;
        self.wh.commit(t, &[staged], &[])?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_runs_files_are_told_by_their_attempt_folder() {
        use super::written_by_run;
        assert!(written_by_run("data/s1/r3/part-00000.parquet", 3));
        assert!(written_by_run("data/s1/r3.2/part-00000.parquet", 3));
        assert!(!written_by_run("data/s1/r31/part-00000.parquet", 3));
        assert!(!written_by_run("data/s1/r2/part-00000.parquet", 3));
        assert!(!written_by_run("data/s1/a0/part-00000.parquet", 3));
    }

    /// The newest run is found by its number wherever its row sits (compaction sorts rows by
    /// session, not by run), and only its row's session list is returned.
    #[test]
    fn the_last_run_is_the_highest_numbered_row_of_any_file() {
        use super::*;
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("warehouse");
        let t = Table::AnnotationRuns;
        let put = |runs: &[i64], tag: &str| {
            let n = runs.len();
            let s = |f: &dyn Fn(i64) -> String| -> ArrayRef {
                Arc::new(StringArray::from_iter_values(runs.iter().map(|r| f(*r))))
            };
            let i64s = |v: i64| -> ArrayRef { Arc::new(Int64Array::from(vec![v; n])) };
            let b = batch(
                t,
                vec![
                    s(&|r| format!("s{r}")),
                    Arc::new(Int64Array::from(runs.to_vec())),
                    s(&|r| {
                        (1..=r)
                            .map(|k| format!("s{k}"))
                            .collect::<Vec<_>>()
                            .join(",")
                    }),
                    s(&|_| "s1".into()),
                    Arc::new(Int32Array::from(vec![1; n])),
                    i64s(0),
                    i64s(0),
                    s(&|_| "{}".into()),
                    i64s(0),
                    Arc::new(Int64Array::from_iter_values(runs.iter().map(|r| 10 + r))),
                    i64s(0),
                    Arc::new(Float64Array::from(vec![0.0; n])),
                    s(&|_| "test".into()),
                ],
            )
            .expect("batch");
            let staged = wh
                .stage(t, "runs", tag, 0, &mut std::iter::once(b))
                .expect("stage");
            wh.commit(t, &[staged], &[]).expect("commit");
        };
        assert!(last_run(&wh).expect("empty").is_none());
        put(&[2, 3, 1], "a0");
        let r = last_run(&wh).expect("read").expect("a run");
        assert_eq!(r.run, 3);
        assert_eq!(r.sessions, ["s1", "s2", "s3"]);
        assert_eq!(r.mapping_session, "s1");
        assert_eq!(r.permanent_version, 13);
        put(&[4], "a1");
        let r = last_run(&wh).expect("read").expect("a run");
        assert_eq!((r.run, r.sessions.len(), r.permanent_version), (4, 4, 14));
    }

    /// The sessions a refinement may relabel are those whose stored day map comes within reach
    /// of a removed point, told from the files' statistics.
    #[test]
    fn only_day_maps_within_reach_of_a_removed_point_are_read_again() {
        use super::*;
        let dir = tempfile::tempdir().expect("tmp");
        let wh = Warehouse::open(dir.path()).expect("warehouse");
        let day = |session: &str, at: f32| {
            let pts: Vec<[f32; 3]> = (0..20).map(|i| [at + i as f32 * 0.05, at, 0.5]).collect();
            let n = pts.len();
            DayState {
                session: session.into(),
                normals: vec![[0.0, 0.0, 1.0]; n],
                scores: vec![1.0; n],
                first_frame: vec![0; n],
                perm_id: vec![-1; n],
                seen: vec![1; n],
                passes: vec![0; n],
                map_labels: Some(vec![2; n]),
                point_frame: vec![],
                point_map: vec![],
                point_labels: Some(vec![]),
                poses: None,
                pts,
            }
        };
        let writes = Writes::new(&wh, 1, &[]);
        writes.day(&day("a", 0.0)).expect("stage a");
        writes.day(&day("b", 10.0)).expect("stage b");
        writes
            .commit(&Permanent::default(), &AnnotateReport::default())
            .expect("commit");
        let done = vec!["a".to_string(), "b".to_string()];
        let within = |p: [f32; 3], r: f32| sessions_within(&wh, &done, &[p], r).expect("reach");
        assert_eq!(within([1.1, 0.0, 0.0], 0.2), ["a"]);
        assert_eq!(within([1.5, 0.0, 0.0], 0.2), Vec::<String>::new());
        assert_eq!(within([10.5, 9.9, 3.0], 0.2), ["b"]);
        assert!(
            sessions_within(&wh, &done, &[], 1.0)
                .expect("none")
                .is_empty()
        );
    }
}
