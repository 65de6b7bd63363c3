//! `sogm bench scale` (issue 24): what one per-session operation costs as a warehouse grows.
//! Tiny simulated sessions (a sparse lidar, a few frames) are ingested until the warehouse
//! holds N of them; at each N three more logs are ingested one by one and timed, then the
//! reads every command starts with, each three times: the sessions table, a SQL query on one
//! session (the tables it names registered, as `sogm query` does), and opening the warehouse
//! with the version of every table (what the nightly job's skip checks read). Each figure is
//! the median of its three. Beside: the Delta log files, the data files the latest versions read (compaction
//! merges the small tables' files as ingest goes), and the process's peak RSS.
//!
//! Each timed operation opens the warehouse afresh, as a command does, so no snapshot that the
//! growth loaded is reused. A warehouse that lives for years is maintained nightly: with
//! `maintain_every` the growth runs `maintain` (no retention window, so only checkpoints and
//! the commits since the last one stay in the log) every that many sessions and before each
//! size's timings. Without it the log keeps every commit, as a warehouse nobody maintains.

use super::BenchError;
use crate::warehouse::{Table, Warehouse};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One warehouse size: seconds per operation, file counts, peak RSS so far.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleRow {
    pub sessions: usize,
    pub ingest_one_s: f64,
    pub read_sessions_s: f64,
    pub query_one_session_s: f64,
    pub open_and_versions_s: f64,
    /// Annotating one new session (with the refinement of the earlier sessions that saw the
    /// places it changed), then updating the cache; None above `annotate_up_to`.
    pub annotate_one_s: Option<f64>,
    /// Frames of earlier sessions that annotate relabelled (median over the repeats): the
    /// work that truly grows with the sessions that saw the changed places.
    pub frames_relabelled: Option<u64>,
    pub cache_one_s: Option<f64>,
    /// Listing one session's `lidar_points` files in a fresh command: from the table's
    /// snapshot, and without it (`Warehouse::session_files`), alternated so that both see the
    /// same moment of a shared machine.
    pub list_one_session_snapshot_s: f64,
    pub list_one_session_s: f64,
    /// The timed annotations' parts (the report's `timings`, median of each): where the
    /// time of `annotate_one_s` goes, snapshot loads included.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub annotate_parts: std::collections::BTreeMap<String, f64>,
    /// The same for the timed cache updates (their snapshot loads).
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub cache_parts: std::collections::BTreeMap<String, f64>,
    pub log_files: usize,
    pub checkpoints: usize,
    pub data_files: usize,
    pub peak_rss_mb: f64,
    /// Whether the growth ran `maintain` (`maintain_every`).
    pub maintained: bool,
}

/// (commit files, checkpoint files) under every table of a local warehouse.
fn counts(root: &Path) -> (usize, usize) {
    let (mut logs, mut cps) = (0, 0);
    let mut todo = vec![root.to_path_buf()];
    while let Some(d) = todo.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if p.is_dir() {
                todo.push(p);
            } else if name.ends_with(".checkpoint.parquet") {
                cps += 1;
            } else if name.ends_with(".json") && d.ends_with("_delta_log") {
                logs += 1;
            }
        }
    }
    (logs, cps)
}

fn timed<T>(f: impl FnOnce() -> Result<T, BenchError>) -> Result<(T, f64), BenchError> {
    let t = Instant::now();
    let v = f()?;
    Ok((v, t.elapsed().as_secs_f64()))
}

/// Timings per operation and size: the median of this many, so that one slow moment of a
/// shared machine does not make a size's figure.
const REPEATS: usize = 3;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `f` run `REPEATS` times: its last value and the median seconds.
fn timed_median<T>(
    mut f: impl FnMut(usize) -> Result<T, BenchError>,
) -> Result<(T, f64), BenchError> {
    let mut secs = Vec::with_capacity(REPEATS);
    let mut last = None;
    for k in 0..REPEATS {
        let (v, s) = timed(|| f(k))?;
        secs.push(s);
        last = Some(v);
    }
    let v = last.ok_or_else(|| BenchError::Usage("no repeat ran".into()))?;
    Ok((v, median(secs)))
}

/// Grows a warehouse in `dir` through `sizes` (ascending) sessions of `duration_s` seconds.
pub fn run(
    dir: &Path,
    sizes: &[usize],
    duration_s: f64,
    annotate_up_to: usize,
    maintain_every: usize,
    progress: &dyn Fn(&str, usize, usize),
) -> Result<Vec<ScaleRow>, BenchError> {
    if sizes.is_empty() || sizes.windows(2).any(|w| w[0] >= w[1]) || sizes[0] == 0 {
        return Err(BenchError::Usage(format!(
            "--sessions {sizes:?}: give ascending sizes, e.g. 10,100,1000"
        )));
    }
    // The sessions each size's timings add count in the next size: it must be larger by more.
    for w in sizes.windows(2) {
        let added = REPEATS * if w[0] <= annotate_up_to { 2 } else { 1 };
        if w[1] < w[0] + added {
            return Err(BenchError::Usage(format!(
                "--sessions {sizes:?}: the timings at {} add {added} sessions, so the next size must be at least {}",
                w[0],
                w[0] + added
            )));
        }
    }
    let max = sizes[sizes.len() - 1];
    // `2 * REPEATS` logs per size beyond the N: for the timed ingests, then for the timed
    // annotations. A sparse lidar (8 beams of 128
    // columns): what is measured is the warehouse's cost per session, not per point, and
    // 10,000 full sweeps' logs would take hours to simulate.
    let cfg = crate::sim::SimConfig {
        duration_s,
        actors: 2,
        seed: 24,
        sessions: max + 2 * REPEATS * sizes.len(),
        lidar: crate::sim::lidar::LidarSpec {
            beams: 8,
            columns: 128,
            ..Default::default()
        },
        ..crate::sim::SimConfig::default()
    };
    // The logs of an earlier run with the same settings are reused (simulating is most of the
    // time at 1,000 sessions); the warehouse is always grown afresh.
    let logs = dir.join("logs");
    let stamp = logs.join("bench-scale.json");
    let want = serde_json::json!({ "sessions": cfg.sessions, "duration_s": duration_s, "seed": cfg.seed, "beams": cfg.lidar.beams, "columns": cfg.lidar.columns });
    // A run that simulated more logs with the same settings serves too (its first ones).
    let reuse = std::fs::read_to_string(&stamp)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|mut v| {
            let enough = v["sessions"]
                .as_u64()
                .is_some_and(|n| n as usize >= cfg.sessions);
            v["sessions"] = want["sessions"].clone();
            enough && v == want
        });
    let mut files: Vec<PathBuf> = if reuse {
        std::fs::read_dir(&logs)
            .map_err(|e| BenchError::Usage(format!("{}: {e}", logs.display())))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect()
    } else {
        let sim = crate::sim::run(&cfg, &logs, &|d, n| progress("simulate", d, n))?;
        let _ = std::fs::write(&stamp, want.to_string());
        sim.files.iter().map(PathBuf::from).collect()
    };
    files.sort();
    if reuse {
        files.truncate(cfg.sessions);
    }
    if files.len() != cfg.sessions {
        return Err(BenchError::Usage(format!(
            "{} holds {} logs, {} expected: remove it to simulate them again",
            logs.display(),
            files.len(),
            cfg.sessions
        )));
    }
    // The simulator's topics; the annotation and the cache at their documented defaults.
    let slam = crate::slam::SlamConfig {
        odometry_topic: "/odom".into(),
        ..Default::default()
    };
    let ann = crate::annotate::AnnotateConfig::default();
    let sogm = crate::sogm::SogmConfig::default();
    let quiet = |_: &str, _: u64, _: u64| {};
    // The frames of earlier sessions it relabelled, and its parts' seconds.
    type Parts = std::collections::BTreeMap<String, f64>;
    let annotate = |wh: &Warehouse| -> Result<(u64, Parts), BenchError> {
        let r = crate::annotate::annotate(wh, &slam, &ann, &quiet)?;
        if let Some(f) = r.failed.first() {
            return Err(BenchError::Usage(format!("annotate failed: {f:?}")));
        }
        Ok((r.frames_relabelled, r.timings))
    };
    let cache = |wh: &Warehouse| -> Result<Parts, BenchError> {
        Ok(crate::sogm::build_cache(wh, &sogm, &quiet)?.timings)
    };
    let (grow, extra) = files.split_at(max);
    let root = dir.join("wh");
    if root.exists() {
        std::fs::remove_dir_all(&root)
            .map_err(|e| BenchError::Usage(format!("{}: {e}", root.display())))?;
    }
    let wh = Warehouse::open(&root)?;
    let opts = crate::ingest::IngestOptions::default();
    let upkeep = crate::warehouse::MaintainOptions {
        retention: std::time::Duration::ZERO,
        checkpoint_every: 10,
        dry_run: false,
    };
    let maintain = |wh: &Warehouse| -> Result<(), BenchError> {
        if maintain_every > 0 {
            wh.maintain(&upkeep, &Default::default())?;
        }
        Ok(())
    };
    // Each size's row as it is measured: a run stopped at a large size keeps the smaller ones.
    let rows_file = dir.join("rows.jsonl");
    let _ = std::fs::remove_file(&rows_file);
    let (mut done, mut rows) = (0usize, Vec::new());
    // Extra logs ingested at earlier sizes: they count in the next size's N.
    let mut extras_used = 0;
    for (i, &n) in sizes.iter().enumerate() {
        // Growth, 50 logs per call; the extra logs ingested at earlier sizes count in `n`.
        let target = n.saturating_sub(extras_used);
        while done < target {
            let to = (done + 50).min(target);
            crate::ingest::ingest(&wh, &grow[done..to], &opts, &|| {})?;
            if maintain_every > 0 && to / maintain_every > done / maintain_every {
                maintain(&wh)?;
            }
            done = to;
            progress("ingest", done + extras_used, n);
        }
        let annotated = n <= annotate_up_to;
        if annotated {
            progress("annotate", 0, n);
            annotate(&wh)?;
            cache(&wh)?;
        }
        maintain(&wh)?;
        let fresh = || Ok::<_, BenchError>(Warehouse::open(&root)?);
        let (rep, ingest_one_s) = timed_median(|k| {
            let log = &extra[REPEATS * i + k];
            Ok(crate::ingest::ingest(
                &fresh()?,
                std::slice::from_ref(log),
                &opts,
                &|| {},
            )?)
        })?;
        if rep
            .first()
            .is_none_or(|r| r.status != crate::ingest::InputStatus::Clean)
        {
            return Err(BenchError::Usage(format!(
                "the timed ingest was not clean: {rep:?}"
            )));
        }
        let id = rep[0].session_id.clone().unwrap_or_default();
        let (count, read_sessions_s) = timed_median(|_| {
            Ok(fresh()?
                .read(Table::Sessions, None)?
                .iter()
                .map(|b| b.num_rows())
                .sum::<usize>())
        })?;
        if count != n + REPEATS {
            return Err(BenchError::Usage(format!(
                "the sessions table holds {count} rows, {} expected",
                n + REPEATS
            )));
        }
        let sql = format!("SELECT count(*) AS frames FROM lidar_frames WHERE session_id = '{id}'");
        let (_, query_one_session_s) = timed_median(|_| {
            Ok(crate::warehouse::query::query(
                &fresh()?,
                &sql,
                &Default::default(),
                None,
            )?)
        })?;
        let (_, open_and_versions_s) = timed_median(|_| {
            let w = fresh()?;
            for t in Table::ALL {
                w.version(t)?;
            }
            Ok(())
        })?;
        let (mut snap_s, mut lazy_s) = (vec![], vec![]);
        for _ in 0..REPEATS {
            let (whole, s) = timed(|| {
                let prefix = format!("data/{id}/");
                let all = fresh()?.files(Table::LidarPoints, None)?;
                Ok(all.into_iter().filter(|p| p.starts_with(&prefix)).count())
            })?;
            snap_s.push(s);
            let (one, s) = timed(|| Ok(fresh()?.session_files(Table::LidarPoints, &id, None)?))?;
            lazy_s.push(s);
            if one.len() != whole || whole == 0 {
                return Err(BenchError::Usage(format!(
                    "session {id}: {} files listed without the snapshot, {whole} with it",
                    one.len()
                )));
            }
        }
        // One new session at a time: ingested (above), annotated with its refinement, cached.
        let (mut ann_s, mut relabelled, mut cache_s) = (vec![], vec![], vec![]);
        let mut parts = std::collections::BTreeMap::<String, Vec<f64>>::new();
        let mut cparts = std::collections::BTreeMap::<String, Vec<f64>>::new();
        extras_used += REPEATS;
        if annotated {
            // The sessions of the timed ingests first, so that each timed run has one new.
            annotate(&wh)?;
            cache(&wh)?;
            for k in 0..REPEATS {
                let log = &extra[REPEATS * sizes.len() + REPEATS * i + k];
                crate::ingest::ingest(&wh, std::slice::from_ref(log), &opts, &|| {})?;
                let ((r, p), s) = timed(|| annotate(&fresh()?))?;
                extras_used += 1;
                ann_s.push(s);
                relabelled.push(r as f64);
                for (k, v) in p {
                    parts.entry(k).or_default().push(v);
                }
                let (p, s) = timed(|| cache(&fresh()?))?;
                cache_s.push(s);
                for (k, v) in p {
                    cparts.entry(k).or_default().push(v);
                }
            }
        }
        let some = |v: Vec<f64>| (!v.is_empty()).then(|| median(v));
        let (log_files, checkpoints) = counts(&root);
        // Files the latest versions read (superseded ones stay on disk until a vacuum).
        let mut data_files = 0;
        for t in Table::ALL {
            data_files += wh.files(t, None)?.len();
        }
        rows.push(ScaleRow {
            sessions: n,
            ingest_one_s,
            read_sessions_s,
            query_one_session_s,
            open_and_versions_s,
            annotate_one_s: some(ann_s),
            frames_relabelled: some(relabelled).map(|f| f as u64),
            cache_one_s: some(cache_s),
            list_one_session_snapshot_s: median(snap_s),
            list_one_session_s: median(lazy_s),
            annotate_parts: parts.into_iter().map(|(k, v)| (k, median(v))).collect(),
            cache_parts: cparts.into_iter().map(|(k, v)| (k, median(v))).collect(),
            log_files,
            checkpoints,
            data_files,
            peak_rss_mb: super::peak_rss_kb() as f64 / 1024.0,
            maintained: maintain_every > 0,
        });
        if let Some(r) = rows.last().and_then(|r| serde_json::to_string(r).ok()) {
            use std::io::Write;
            let _ = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&rows_file)
                .and_then(|mut f| writeln!(f, "{r}"));
        }
    }
    Ok(rows)
}

/// The rows as the command prints them, each time beside its ratio to the first size's.
pub fn table(rows: &[ScaleRow]) -> String {
    let mut s = String::from(
        "sessions  ingest one     read sessions  query one      open+versions  log files  checkpoints  data files  peak RSS\n",
    );
    for r in rows {
        let ratio = |v: f64, b: f64| format!("{v:>7.3} s {:>4.1}x", v / b.max(1e-9));
        let b = rows.first().unwrap_or(r);
        s += &format!(
            "{:>8}  {}  {}  {}  {}  {:>9}  {:>11}  {:>10}  {:>6.0} MB\n",
            r.sessions,
            ratio(r.ingest_one_s, b.ingest_one_s),
            ratio(r.read_sessions_s, b.read_sessions_s),
            ratio(r.query_one_session_s, b.query_one_session_s),
            ratio(r.open_and_versions_s, b.open_and_versions_s),
            r.log_files,
            r.checkpoints,
            r.data_files,
            r.peak_rss_mb
        );
    }
    s += "\nsessions  list one session: from the snapshot  without it\n";
    for r in rows {
        s += &format!(
            "{:>8}  {:>31.4} s  {:>8.4} s\n",
            r.sessions, r.list_one_session_snapshot_s, r.list_one_session_s
        );
    }
    if rows.iter().any(|r| r.annotate_one_s.is_some()) {
        s += "\nsessions  annotate one   frames relabelled  cache one\n";
        let b = rows.first();
        for r in rows {
            let (Some(a), Some(c)) = (r.annotate_one_s, r.cache_one_s) else {
                continue;
            };
            let base = |f: fn(&ScaleRow) -> Option<f64>, v: f64| {
                b.and_then(f)
                    .map_or(String::new(), |x| format!("{:>4.1}x", v / x.max(1e-9)))
            };
            s += &format!(
                "{:>8}  {a:>7.3} s {}  {:>17}  {c:>7.3} s {}\n",
                r.sessions,
                base(|r| r.annotate_one_s, a),
                r.frames_relabelled.unwrap_or(0),
                base(|r| r.cache_one_s, c),
            );
        }
    }
    let upkeep = if rows.iter().all(|r| r.maintained) {
        "maintained as it grew"
    } else {
        "never maintained"
    };
    s + &format!("(ratios against the first size; the warehouse {upkeep})\n")
}

#[cfg(test)]
mod tests {
    /// Sizes too close for the sessions the timings add are refused before anything is
    /// simulated, naming the smallest next size that works.
    #[test]
    fn sizes_closer_than_the_timed_sessions_are_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let quiet = |_: &str, _: usize, _: usize| {};
        let err = super::run(dir.path(), &[3, 6], 0.5, 6, 0, &quiet).expect_err("too close");
        assert!(err.to_string().contains("at least 9"), "{err}");
        let err = super::run(dir.path(), &[3, 5], 0.5, 0, 0, &quiet).expect_err("too close");
        assert!(err.to_string().contains("at least 6"), "{err}");
        assert!(!dir.path().join("logs").exists(), "nothing simulated");
    }
}
