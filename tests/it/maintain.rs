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
            "--dir",
            dir.path().to_str().expect("utf8"),
        ],
    );
    let rows = rows.as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["sessions"], 24);
    // 25 sessions, one commit each in the sessions table: checkpoints at 10 and 20.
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
    assert_eq!(read["rows"], 25, "{read}");
}
