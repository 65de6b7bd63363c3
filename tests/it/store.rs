//! Warehouses on an object store: sharded ingest into an `s3://` warehouse on a local
//! S3-compatible server (moto, from PyPI) and into an `az://` warehouse on Azurite (Azure's blob
//! emulator, from npm), each started here on 127.0.0.1, read back by the Python `deltalake`
//! package, against the same logs ingested by one process into a local folder; then annotate,
//! cache and maintain on the bucket against the same in the folder, and the stage lease; then
//! the nightly job on a bucket against the same in a folder, and reruns of its stages.

use crate::util::{self, sogm};
use serde_json::Value;
use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Cloud {
    S3,
    Azure,
}

/// A local object store with one bucket (container), stopped when dropped.
struct Store {
    cloud: Cloud,
    child: Child,
    endpoint: String,
}

impl Store {
    fn start(cloud: Cloud, bucket: &str) -> Store {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let script = match cloud {
            Cloud::S3 => "s3_server.py",
            Cloud::Azure => "azure_server.py",
        };
        let mut child = Command::new("python3")
            .arg(util::repo().join("tests/python").join(script))
            .arg(port.to_string())
            .arg(bucket)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("python3 must be installed (.ci/run installs tests/python/requirements.txt)");
        let mut line = String::new();
        let stdout = child.stdout.take().expect("stdout");
        std::io::BufReader::new(stdout)
            .read_line(&mut line)
            .expect("server script output");
        let v: Value = serde_json::from_str(&line).unwrap_or_else(|_| {
            panic!(
                "{script} did not start (moto[server] and azure-storage-blob from tests/python/requirements.txt, Azurite from `npm ci --prefix tests/node`): {line:?}"
            )
        });
        Store {
            cloud,
            child,
            endpoint: v["endpoint"].as_str().expect("endpoint").to_string(),
        }
    }

    /// What sogm and deltalake read to reach the server.
    fn env(&self) -> Vec<(&'static str, String)> {
        match self.cloud {
            Cloud::S3 => vec![
                ("AWS_ENDPOINT_URL", self.endpoint.clone()),
                ("AWS_ALLOW_HTTP", "true".into()),
                ("AWS_ACCESS_KEY_ID", "test".into()),
                ("AWS_SECRET_ACCESS_KEY", "test".into()),
                ("AWS_REGION", "us-east-1".into()),
            ],
            Cloud::Azure => vec![
                ("AZURE_STORAGE_USE_EMULATOR", "true".into()),
                ("AZURITE_BLOB_STORAGE_URL", self.endpoint.clone()),
            ],
        }
    }

    fn sogm(&self, wh: &str, args: &[&str]) -> Command {
        let mut c = util::sogm_command(Path::new(wh), args);
        c.envs(self.env());
        c
    }
}

impl Drop for Store {
    fn drop(&mut self) {
        // Closing its stdin lets the script stop the server and remove its data folder; killing
        // the script outright would leave Azurite (a node process of its own) running.
        drop(self.child.stdin.take());
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn json_of(out: &std::process::Output, what: &str) -> Value {
    assert!(
        out.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

#[test]
fn sharded_ingest_into_an_s3_warehouse_writes_the_tables_one_local_process_writes() {
    sharded_ingest(Cloud::S3, "s3://sogm-test/fleet");
}

#[test]
fn sharded_ingest_into_an_azure_warehouse_writes_the_tables_one_local_process_writes() {
    sharded_ingest(Cloud::Azure, "az://sogm-test/fleet");
}

/// Two workers ingest their shares of four logs into `wh` (bucket `sogm-test`) at the same
/// time; the bucket then holds what one local process writes.
fn sharded_ingest(cloud: Cloud, wh: &str) {
    let s3 = Store::start(cloud, "sogm-test");
    let dir = tempfile::tempdir().expect("tmp");
    let inbox = dir.path().join("inbox");
    std::fs::create_dir_all(&inbox).expect("inbox");
    for s in 71..75 {
        util::write_session(&util::short_config(s, 3.0), &inbox);
    }
    let pipeline = dir.path().join("s.toml");
    std::fs::write(&pipeline, "name = \"fleet\"\n").expect("write pipeline");
    let (p, i) = (
        pipeline.to_str().expect("utf8"),
        inbox.to_str().expect("utf8"),
    );
    let one = dir.path().join("one");
    sogm(&one, &["ingest", i]);

    // Two workers, side by side, each committing its share into the bucket.
    let children: Vec<Child> = ["0/2", "1/2"]
        .iter()
        .map(|sh| {
            s3.sogm(wh, &["run", p, "--inbox", i, "--shard", sh])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("spawn sogm")
        })
        .collect();
    let mut ingested = 0;
    for c in children {
        let v = json_of(&c.wait_with_output().expect("shard"), "shard");
        let ingest = &v["stages"][0];
        assert_eq!(ingest["stage"], "ingest", "{v}");
        ingested += ingest["result"]
            .as_array()
            .map_or(0, |r| r.iter().filter(|f| f["status"] == "clean").count());
    }
    assert_eq!(ingested, 4, "every log once between the shards");

    // sogm lists the same sessions from the bucket as from the folder.
    let fields = |v: &Value| -> Vec<Value> {
        v.as_array()
            .expect("sessions")
            .iter()
            .map(|s| {
                serde_json::json!([
                    s["session_id"],
                    s["status"],
                    s["lidar_frames"],
                    s["lidar_points"],
                    s["source_path"]
                ])
            })
            .collect()
    };
    let remote = json_of(
        &s3.sogm(wh, &["sessions"]).output().expect("sessions"),
        "sessions",
    );
    assert_eq!(fields(&remote), fields(&sogm(&one, &["sessions"])));
    assert_eq!(fields(&remote).len(), 4);

    // An engine that never saw sogm reads the same rows from the bucket as from the folder.
    for t in [
        "lidar_points",
        "lidar_frames",
        "odometry",
        "transforms",
        "topics",
    ] {
        let there = util::python_env("delta_read.py", &[&format!("{wh}/{t}")], &s3.env());
        let here = util::python("delta_read.py", &[one.join(t).to_str().expect("utf8")]);
        for k in ["rows", "frames", "sessions", "digest"] {
            assert_eq!(there[k], here[k], "{t}.{k}");
        }
        assert_eq!(there["sessions"], 4, "{t}");
    }

    // A worker run again finds its logs stored and adds nothing.
    let again = json_of(
        &s3.sogm(wh, &["ingest", i, "--shard", "0/2"])
            .output()
            .expect("ingest"),
        "again",
    );
    let statuses: Vec<&str> = again["inputs"]
        .as_array()
        .map(|f| f.iter().filter_map(|f| f["status"].as_str()).collect())
        .unwrap_or_default();
    assert!(
        !statuses.is_empty() && statuses.iter().all(|s| *s == "skipped"),
        "{again}"
    );

    // Copied down (as `aws s3 sync` would), the bucket's warehouse is a local one that the
    // whole-warehouse stages and queries take as it is.
    if cloud == Cloud::S3 {
        copied_down(&s3, &one, dir.path());
    }

    // The whole-warehouse stages that keep nothing beside the tables run on the bucket, under
    // its stage lease, and write the rows they write in the folder: annotate, cache, and
    // maintain with its compaction and vacuum.
    let maintain = ["maintain", "--retention", "0s", "--compact-min-files", "2"];
    for args in [&["annotate"][..], &["cache"], &maintain] {
        json_of(&s3.sogm(wh, args).output().expect("stage"), args[0]);
        sogm(&one, args);
    }
    for t in [
        "sessions",
        "lidar_frames",
        "poses",
        "labels",
        "permanent_map",
        "frames_2d",
    ] {
        let there = util::python_env("delta_read.py", &[&format!("{wh}/{t}")], &s3.env());
        let here = util::python("delta_read.py", &[one.join(t).to_str().expect("utf8")]);
        for k in ["rows", "frames", "sessions", "digest"] {
            assert_eq!(
                there[k], here[k],
                "{t}.{k} after annotate, cache and maintain"
            );
        }
    }
    let m = json_of(
        &s3.sogm(wh, &maintain).output().expect("maintain"),
        "maintain",
    );
    assert!(
        m["tables"]
            .as_array()
            .is_some_and(|t| t.iter().all(|t| t["files_deleted"] == 0)),
        "the first maintenance vacuumed everything: {m}"
    );

    if cloud == Cloud::S3 {
        lease_of_a_dead_worker_expires(&s3, wh);
    }

    // What reads or writes folders beside the tables is refused with the reason: queries
    // (polars scans local files) and the studies that keep warehouses of their own.
    let out = s3.sogm(wh, &["query", "SELECT 1"]).output().expect("query");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("local warehouse"));
    let study = dir.path().join("study.toml");
    std::fs::write(&study, "name = \"fleet\"\n[heldout]\nsessions = 1\n").expect("write");
    let out = s3
        .sogm(wh, &["run", study.to_str().expect("utf8"), "--inbox", i])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("[heldout] section runs on a local"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_nightly_job_on_an_s3_warehouse_does_what_it_does_in_a_folder_and_reruns_identically() {
    nightly_on_a_bucket(Cloud::S3, "s3://sogm-test/nightly");
}

#[test]
fn the_nightly_job_on_an_azure_warehouse_does_what_it_does_in_a_folder() {
    nightly_on_a_bucket(Cloud::Azure, "az://sogm-test/nightly");
}

/// The entries of a `sogm run`'s stages: (stage, status).
fn statuses(run: &Value) -> Vec<(String, String)> {
    util::keyed_statuses(run["stages"].as_array().expect("stages"))
}

fn stage<'a>(run: &'a Value, name: &str) -> &'a Value {
    run["stages"]
        .as_array()
        .and_then(|s| s.iter().rev().find(|s| s["stage"] == name))
        .unwrap_or_else(|| panic!("no {name} stage in {run}"))
}

/// Two nights of the nightly job (`sogm run nightly.toml --inbox DIR`) on the bucket warehouse
/// `wh` and in a folder, from the same logs: the same stages run, the same models come out
/// (weights ids), the same decisions are taken, and the Python reader finds the same rows in
/// the tables. A third night with nothing new skips every stage on the bucket, the champion
/// scores alike from both, and on S3 `sogm rerun` reproduces the train and cache runs.
fn nightly_on_a_bucket(cloud: Cloud, wh: &str) {
    let st = Store::start(cloud, "sogm-test");
    let dir = tempfile::tempdir().expect("tmp");
    let scratch = dir.path().join("scratch");
    std::fs::create_dir_all(&scratch).expect("scratch");
    let pipeline = util::tiny_nightly(dir.path());
    let p = pipeline.to_str().expect("utf8");
    let inbox = |name: &str, seeds: &[u64]| util::inbox(&dir.path().join(name), seeds);
    let nights = [inbox("in1", &[21, 22]), inbox("in2", &[23])];
    let local = dir.path().join("local");
    let on_bucket = |args: &[&str]| {
        let mut c = st.sogm(wh, args);
        c.env("SOGM_SCRATCH", &scratch);
        json_of(&c.output().expect("sogm"), args[0])
    };
    let model_id = |run: &Value| stage(run, "train")["result"]["model_id"].clone();
    for (n, i) in nights.iter().enumerate() {
        let here = sogm(&local, &["run", p, "--inbox", i]);
        let there = on_bucket(&["run", p, "--inbox", i]);
        assert_eq!(statuses(&there), statuses(&here), "night {n}");
        let (a, b) = (stage(&there, "nightly"), stage(&here, "nightly"));
        for k in [
            "decision",
            "sessions_added",
            "val_sessions",
            "train_sessions",
        ] {
            assert_eq!(a[k], b[k], "night {n}: {k}");
        }
        assert_eq!(a["after"]["ap_tot"], b["after"]["ap_tot"], "night {n}");
        assert!(model_id(&there).is_string(), "{there}");
        assert_eq!(
            model_id(&there),
            model_id(&here),
            "night {n}: the same weights"
        );
        // What the command copied down is gone with it.
        assert_eq!(
            std::fs::read_dir(&scratch).expect("scratch").count(),
            0,
            "scratch left behind"
        );
    }
    for t in ["sessions", "poses", "labels", "permanent_map", "frames_2d"] {
        let there = util::python_env("delta_read.py", &[&format!("{wh}/{t}")], &st.env());
        let here = util::python("delta_read.py", &[local.join(t).to_str().expect("utf8")]);
        for k in ["rows", "frames", "sessions", "digest"] {
            assert_eq!(there[k], here[k], "{t}.{k} after two nights");
        }
        if t != "permanent_map" {
            assert_eq!(there["sessions"], 3, "{t}");
        }
    }

    // The registry is in the bucket: the champion scores as the folder's does.
    let ev = |v: &Value| v["ap_tot"].clone();
    let eval = ["eval", "sogm", "--model", "champion"];
    assert_eq!(ev(&on_bucket(&eval)), ev(&sogm(&local, &eval)));

    // Night three brings nothing: every stage is found done, from the bucket alone.
    let third = on_bucket(&["run", p, "--inbox", &nights[1]]);
    util::assert_skipped_but_nightly(&third);

    if cloud == Cloud::S3 {
        let runs = on_bucket(&["runs"]);
        let id = |name: &str| {
            runs.as_array()
                .expect("runs")
                .iter()
                .rev()
                .find(|r| r["stage"] == name && r["status"] == "ran")
                .and_then(|r| r["run_id"].as_str())
                .unwrap_or_else(|| panic!("no {name} run in {runs}"))
                .to_string()
        };
        let train = on_bucket(&["rerun", &id("train")]);
        assert_eq!(train["result"]["identical_weights"], true, "{train}");
        let cache = on_bucket(&["rerun", &id("cache")]);
        assert_eq!(cache["result"]["identical"], true, "{cache}");
    }
}

/// A stage lease left by a worker that died (its generation newer than any, expiring 15 s
/// after it is written: long enough that a loaded machine's start-up does not outlast it): the next stage waits for it, says whom it waits for, then takes the lock; two
/// stages started together take turns.
fn lease_of_a_dead_worker_expires(s3: &Store, wh: &str) {
    let prefix = wh.trim_start_matches("s3://sogm-test/");
    let expires = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_millis()
        + 15_000;
    util::python_env(
        "s3_put.py",
        &[
            "sogm-test",
            &format!("{prefix}/_sogm/stage-lock/{:020}.json", 1_000_000),
            &format!(
                r#"{{"holder":"sogm annotate (pid 1, on a machine that died)","expires_unix_ms":{expires}}}"#
            ),
        ],
        &s3.env(),
    );
    let t0 = std::time::Instant::now();
    let out = s3.sogm(wh, &["maintain"]).output().expect("maintain");
    let waited = t0.elapsed().as_secs_f64();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("waiting for sogm annotate (pid 1"), "{err}");
    assert!(
        (2.0..60.0).contains(&waited),
        "waited {waited} s for a lease that expires 15 s after it was written"
    );
    // Two at once: both finish, one after the other.
    let both: Vec<Child> = (0..2)
        .map(|_| {
            s3.sogm(wh, &["maintain"])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("spawn")
        })
        .collect();
    for c in both {
        json_of(
            &c.wait_with_output().expect("maintain"),
            "a concurrent maintain",
        );
    }
}

/// The bucket `sogm-test/fleet` copied to a folder answers queries as the local warehouse `one`.
fn copied_down(s3: &Store, one: &Path, dir: &Path) {
    let copy = dir.join("copy");
    let got = util::python_env(
        "s3_download.py",
        &["sogm-test", "fleet", copy.to_str().expect("utf8")],
        &s3.env(),
    );
    assert!(got["objects"].as_u64().unwrap_or(0) > 20, "{got}");
    let q = "SELECT session_id, count(*) AS n, sum(ring) AS r FROM lidar_points GROUP BY session_id ORDER BY session_id";
    assert_eq!(sogm(&copy, &["query", q]), sogm(one, &["query", q]));
}
