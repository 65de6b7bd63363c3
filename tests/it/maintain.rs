//! `sogm maintain`: checkpoints written and used, superseded files vacuumed unless a snapshot
//! pins them, log entries trimmed up to a checkpoint, and reads of what is gone failing with a
//! clear error. The Python `deltalake` package with DuckDB reads the tables before and after.

use crate::util::{self, python, sogm, sogm_status};
use serde_json::Value;

fn table<'a>(m: &'a Value, name: &str) -> &'a Value {
    m["tables"]
        .as_array()
        .and_then(|t| t.iter().find(|t| t["table"] == name))
        .unwrap_or_else(|| panic!("{name} in {m}"))
}

#[test]
fn maintenance_checkpoints_vacuums_what_nothing_pins_and_keeps_snapshots_readable() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let logs: Vec<String> = (0..3)
        .map(|k| {
            let (_, p) = util::write_session(&util::short_config(40 + k, 4.0), dir.path());
            p.display().to_string()
        })
        .collect();
    let perm = wh.join("permanent_map").display().to_string();
    // Two annotation runs: the second replaces the permanent map's file.
    for log in &logs[..2] {
        sogm(&wh, &["ingest", log]);
        sogm(&wh, &["annotate"]);
    }
    let latest = python("delta_read.py", &[&perm]);
    let labels = python("delta_read.py", &[&wh.join("labels").display().to_string()]);
    assert_eq!(latest["version"], 2);

    let m = sogm(
        &wh,
        &["maintain", "--retention", "0s", "--checkpoint-every", "1"],
    );
    let p = table(&m, "permanent_map");
    assert_eq!(p["checkpoint_written"], 2, "{p}");
    assert!(
        p["files_deleted"].as_u64().unwrap_or(0) >= 1,
        "the superseded map: {p}"
    );
    assert!(p["log_files_deleted"].as_u64().unwrap_or(0) >= 1, "{p}");
    assert!(
        std::fs::read_dir(wh.join("permanent_map/_delta_log"))
            .expect("log")
            .flatten()
            .any(|e| e
                .file_name()
                .to_string_lossy()
                .ends_with(".checkpoint.parquet")),
        "a checkpoint file"
    );
    // Readers that never saw sogm get the same rows from the checkpoint.
    assert_eq!(
        python("delta_read.py", &[&perm])["digest"],
        latest["digest"]
    );
    assert_eq!(
        python("delta_read.py", &[&wh.join("labels").display().to_string()])["digest"],
        labels["digest"]
    );
    // A version outside the window fails with what happened, not a missing file.
    let (code, _, err) = sogm_status(
        &wh,
        &[
            "query",
            "SELECT count(*) AS n FROM permanent_map",
            "--at",
            "permanent_map@1",
        ],
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("can no longer be read") && err.contains("sogm maintain"),
        "{err}"
    );

    // A snapshot pins version 2; a third run supersedes it: its file stays.
    sogm(
        &wh,
        &[
            "query",
            "SELECT DISTINCT session_id FROM sessions",
            "--save-as",
            "before-c",
        ],
    );
    let pinned = python("delta_read.py", &[&perm, "2"]);
    sogm(&wh, &["ingest", &logs[2]]);
    sogm(&wh, &["annotate"]);
    let m = sogm(&wh, &["maintain", "--retention", "0s"]);
    let p = table(&m, "permanent_map");
    assert!(
        p["kept_versions"]
            .as_array()
            .is_some_and(|k| k.contains(&Value::from(2))),
        "the snapshot's version is kept: {p}"
    );
    assert_eq!(
        python("delta_read.py", &[&perm, "2"])["digest"],
        pinned["digest"]
    );
    let n = sogm(
        &wh,
        &[
            "query",
            "SELECT count(*) AS n FROM permanent_map",
            "--snapshot",
            "before-c",
        ],
    );
    assert!(
        n.to_string().contains(&pinned["rows"].to_string()),
        "{n} {pinned}"
    );
    // Nothing is left to do the second time.
    let again = sogm(&wh, &["maintain", "--retention", "0s"]);
    for t in again["tables"].as_array().expect("tables") {
        assert_eq!(t["files_deleted"], 0, "{t}");
    }
}

/// The scale benchmark's warehouse: deltalake checkpoints every 10 commits (the interval sogm
/// sets on its tables), and a reader that never saw sogm reads every session from them.
#[test]
fn tables_checkpoint_every_ten_commits_and_external_readers_use_the_checkpoints() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("unused");
    let rows = sogm(
        &wh,
        &[
            "bench",
            "scale",
            "--sessions",
            "5,24",
            "--duration",
            "0.5s",
            "--maintain-every",
            "0",
            "--dir",
            dir.path().to_str().expect("utf8"),
        ],
    );
    let rows = rows.as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["sessions"], 24);
    // 24 sessions and the bench's three timed ingests, one commit each in the sessions table:
    // checkpoints at 10 and 20.
    let sessions = dir.path().join("wh/sessions");
    let cps: Vec<String> = std::fs::read_dir(sessions.join("_delta_log"))
        .expect("log")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".checkpoint.parquet"))
        .collect();
    assert!(cps.len() >= 2, "{cps:?}");
    // Without the commits before the last checkpoint the table still reads whole.
    let last = std::fs::read_to_string(sessions.join("_delta_log/_last_checkpoint")).expect("last");
    let v: Value = serde_json::from_str(&last).expect("json");
    let cp = v["version"].as_u64().expect("version");
    for k in 0..cp {
        let _ = std::fs::remove_file(sessions.join(format!("_delta_log/{k:020}.json")));
    }
    let read = python("delta_read.py", &[&sessions.display().to_string()]);
    assert_eq!(read["rows"], 27, "{read}");
}

/// Rows of `tables` as the Python `deltalake` reader and DuckDB see them (table name, digest),
/// at a version when given (`version[table]`), all read by one Python process.
fn digests(wh: &std::path::Path, tables: &[&str], version: Option<&Value>) -> Vec<(String, Value)> {
    let args: Vec<String> = tables
        .iter()
        .map(|t| {
            let path = wh.join(t).display().to_string();
            match version {
                Some(v) => format!("{path}@{}", v[*t]),
                None => path,
            }
        })
        .collect();
    let read = python(
        "delta_read.py",
        &std::iter::once("--many")
            .chain(args.iter().map(String::as_str))
            .collect::<Vec<_>>(),
    );
    tables
        .iter()
        .zip(&args)
        .map(|(t, a)| (t.to_string(), read[a]["digest"].clone()))
        .collect()
}

const SMALL: [&str; 6] = [
    "sessions",
    "topics",
    "lidar_frames",
    "odometry",
    "transforms",
    "actors",
];

/// Compaction merges the small tables' per-session files into one each: the rows are the same
/// for readers that never saw sogm, at the new version and the one before; a session inside a
/// compacted file is still read alone, still known to ingest (a second copy is skipped), and a
/// session ingested afterwards joins the table as before.
#[test]
fn compaction_merges_per_session_files_and_every_reader_sees_the_same_rows() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let logs: Vec<String> = (0..4)
        .map(|k| {
            let (_, p) = util::write_session(&util::short_config(60 + k, 2.0), dir.path());
            p.display().to_string()
        })
        .collect();
    for log in &logs[..3] {
        sogm(&wh, &["ingest", log]);
    }
    let before = digests(&wh, &SMALL, None);
    let paths: Vec<String> = SMALL
        .iter()
        .map(|t| wh.join(t).display().to_string())
        .collect();
    let read = python(
        "delta_read.py",
        &std::iter::once("--many")
            .chain(paths.iter().map(String::as_str))
            .collect::<Vec<_>>(),
    );
    let at: Value = SMALL
        .iter()
        .zip(&paths)
        .map(|(t, p)| (t.to_string(), read[p]["version"].clone()))
        .collect::<serde_json::Map<_, _>>()
        .into();
    let listed = sogm(&wh, &["sessions"]);
    let one = |wh: &std::path::Path| {
        sogm(
            wh,
            &[
                "query",
                "SELECT session_id, count(*) AS n, sum(point_count) AS p FROM lidar_frames GROUP BY session_id ORDER BY session_id",
            ],
        )
    };
    let frames = one(&wh);

    let m = sogm(
        &wh,
        &["maintain", "--retention", "7d", "--compact-min-files", "2"],
    );
    let compacted = m["compacted"].as_array().expect("compacted");
    for t in SMALL {
        let c = compacted
            .iter()
            .find(|c| c["table"] == t)
            .unwrap_or_else(|| panic!("{t} was not compacted: {m}"));
        assert_eq!(
            (c["files_merged"].as_u64(), c["files_after"].as_u64()),
            (Some(3), Some(1)),
            "{c}"
        );
        let files: Vec<_> = std::fs::read_dir(wh.join(t).join("compacted"))
            .expect("compacted folder")
            .flatten()
            .collect();
        assert_eq!(files.len(), 1, "{t}");
    }
    assert_eq!(digests(&wh, &SMALL, None), before, "the same rows after");
    assert_eq!(
        digests(&wh, &SMALL, Some(&at)),
        before,
        "and at the version before"
    );
    assert_eq!(sogm(&wh, &["sessions"]), listed);
    assert_eq!(one(&wh), frames);
    // A session's own rows, read out of the compacted file by the library.
    let w = sogm::warehouse::Warehouse::open(&wh).expect("open");
    let ids: Vec<String> = listed
        .as_array()
        .expect("sessions")
        .iter()
        .map(|s| s["session_id"].as_str().expect("id").to_string())
        .collect();
    assert_eq!(ids.len(), 3);
    for id in &ids {
        let n: usize = w
            .read_session(sogm::warehouse::Table::LidarFrames, id, None)
            .expect("read")
            .iter()
            .map(|b| b.num_rows())
            .sum();
        let want = frames
            .as_array()
            .expect("rows")
            .iter()
            .find(|r| r["session_id"] == id.as_str())
            .and_then(|r| r["n"].as_u64());
        assert_eq!(Some(n as u64), want, "{id}");
    }
    drop(w);
    // Ingest still knows the compacted sessions, and a new one lands beside them.
    let again = sogm(&wh, &["ingest", &logs[0]]);
    assert_eq!(again["inputs"][0]["status"], "skipped", "{again}");
    sogm(&wh, &["ingest", &logs[3]]);
    assert_eq!(sogm(&wh, &["sessions"]).as_array().map(Vec::len), Some(4));
}

/// `sogm maintain` killed with SIGKILL at points through its work, then run again to the end:
/// every table reads back with the rows it had, for readers that never saw sogm, and a last
/// run finds nothing left to do.
#[test]
fn maintenance_killed_at_any_point_then_rerun_loses_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    for k in 0..3 {
        let (_, p) = util::write_session(&util::short_config(70 + k, 2.0), dir.path());
        sogm(&wh, &["ingest", &p.display().to_string()]);
        // Each annotation replaces the permanent map and adds sessions: files to vacuum.
        sogm(&wh, &["annotate"]);
    }
    let all: Vec<&str> = SMALL
        .iter()
        .copied()
        // Not the point tables: their millions of rows cost the Python reader a minute, and
        // maintenance only checkpoints them.
        .chain(["poses", "permanent_map", "annotation_runs", "runs"])
        .collect();
    let before = digests(&wh, &all, None);
    let args = [
        "maintain",
        "--retention",
        "0s",
        "--checkpoint-every",
        "1",
        "--compact-min-files",
        "2",
    ];
    let mut killed = 0;
    for delay_ms in [40u64, 120, 250, 400, 600, 900] {
        let mut child = util::spawn_sogm(&wh, &args);
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        if child.try_wait().expect("wait").is_none() {
            child.kill().expect("SIGKILL");
            killed += 1;
        }
        let _ = child.wait();
        assert_eq!(
            digests(&wh, &all, None),
            before,
            "after a kill at {delay_ms} ms"
        );
    }
    assert!(
        killed >= 2,
        "maintenance finished before most kills ({killed} of 6)"
    );
    let done = sogm(&wh, &args);
    assert_eq!(digests(&wh, &all, None), before);
    // Nothing is left: no compaction, no file to delete.
    let last = sogm(&wh, &args);
    assert_eq!(
        last["compacted"].as_array().map(Vec::len),
        Some(0),
        "{last}"
    );
    for t in last["tables"].as_array().expect("tables") {
        assert_eq!(t["files_deleted"], 0, "{t} (after {done})");
    }
    // And the pipeline commands still read the warehouse.
    assert_eq!(sogm(&wh, &["sessions"]).as_array().map(Vec::len), Some(3));
}
