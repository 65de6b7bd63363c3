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
