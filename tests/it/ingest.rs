//! `sogm ingest`: round trip of simulated logs, real logs against the Python readers, faults.

use crate::util::{python, real_data, short_config, write_session};
use arrow::array::{Array, Float32Array, Int32Array, StringArray};
use sogm::ingest::{self, IngestOptions, InputStatus};
use sogm::warehouse::{Table, Warehouse};
use std::path::PathBuf;

fn ingest_files(wh: &Warehouse, files: &[PathBuf]) -> Vec<ingest::InputReport> {
    ingest::ingest(wh, files, &IngestOptions::default(), &|| {}).expect("sessions readable")
}

#[test]
fn simulated_session_round_trips_and_a_second_ingest_adds_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let (s, path) = write_session(&short_config(21, 2.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let r = ingest_files(&wh, std::slice::from_ref(&path));
    assert_eq!(r[0].status, InputStatus::Clean, "{:?}", r[0]);
    let total: usize = s.frames.iter().map(|f| f.len()).sum();
    assert_eq!(r[0].lidar_points as usize, total);
    assert_eq!(r[0].lidar_frames as usize, s.frames.len());
    // Points, truth and frame indices come back in order.
    let batches = wh.read(Table::LidarPoints, None).expect("read");
    let (mut xs, mut classes, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    for b in &batches {
        let x = b
            .column_by_name("x")
            .and_then(|c| c.as_any().downcast_ref::<Float32Array>())
            .expect("x");
        let f = b
            .column_by_name("frame")
            .and_then(|c| c.as_any().downcast_ref::<Int32Array>())
            .expect("frame");
        let c = b.column_by_name("truth_class").expect("class");
        let c = c
            .as_any()
            .downcast_ref::<arrow::array::Int8Array>()
            .expect("i8");
        for i in 0..b.num_rows() {
            xs.push(x.value(i));
            frames.push(f.value(i));
            assert!(c.is_valid(i), "simulated points carry truth");
            classes.push(c.value(i) as u8);
        }
    }
    let want_x: Vec<f32> = s.frames.iter().flat_map(|f| f.x.iter().copied()).collect();
    let want_c: Vec<u8> = s
        .frames
        .iter()
        .flat_map(|f| f.class.iter().copied())
        .collect();
    assert_eq!(xs, want_x);
    assert_eq!(classes, want_c);
    assert!(frames.windows(2).all(|w| w[0] <= w[1]));
    let v_before = wh.version(Table::Sessions).expect("v");
    let again = ingest_files(&wh, std::slice::from_ref(&path));
    assert_eq!(again[0].status, InputStatus::Skipped);
    assert_eq!(
        wh.version(Table::Sessions).expect("v"),
        v_before,
        "nothing new is committed"
    );
    // Odometry and ground truth are both in the odometry table, and the actors table has truth.
    let odo: usize = wh
        .read(Table::Odometry, None)
        .expect("odo")
        .iter()
        .map(|b| b.num_rows())
        .sum();
    assert_eq!(odo, s.truth.len() + s.frames.len());
    let act: usize = wh
        .read(Table::Actors, None)
        .expect("act")
        .iter()
        .map(|b| b.num_rows())
        .sum();
    assert_eq!(act, s.frames.len() * s.actor_ids.len());
}

#[test]
fn external_engines_read_the_delta_tables_at_pinned_versions() {
    let dir = tempfile::tempdir().expect("tmp");
    let (a, pa) = write_session(&short_config(22, 1.0), dir.path());
    let (b, pb) = write_session(&short_config(24, 1.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    ingest_files(&wh, &[pa]);
    let v1 = wh.version(Table::LidarPoints).expect("v").expect("exists");
    ingest_files(&wh, &[pb]);
    let table = wh.table_dir(Table::LidarPoints).display().to_string();
    let n = |s: &sogm::sim::Session| s.frames.iter().map(|f| f.len()).sum::<usize>() as u64;
    let now = python("delta_read.py", &[&table]);
    assert_eq!(now["rows"].as_u64(), Some(n(&a) + n(&b)));
    assert_eq!(now["sessions"].as_u64(), Some(2));
    assert_eq!(
        now["frames"].as_u64(),
        Some((a.frames.len() + b.frames.len()) as u64)
    );
    // Time travel: the version after the first ingest holds only the first session.
    let then = python("delta_read.py", &[&table, &v1.to_string()]);
    assert_eq!(then["rows"].as_u64(), Some(n(&a)));
    assert_eq!(then["sessions"].as_u64(), Some(1));
}

/// Logs of shared/data/real and the message counts the Python readers report.
#[test]
fn every_real_log_ingests_with_the_counts_of_the_python_readers_or_fails_clearly() {
    let root = real_data();
    // The conformance suite is checked record by record against its own expected output below.
    let mut files = ingest::collect_inputs(std::slice::from_ref(&root));
    files.retain(|f| !f.starts_with(root.join("mcap-conformance")));
    assert!(
        files.len() >= 10,
        "expected the real data folder at {}",
        root.display()
    );
    let dir = tempfile::tempdir().expect("tmp");
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let reference = python(
        "count_messages.py",
        &files
            .iter()
            .map(|f| f.to_str().expect("utf8"))
            .collect::<Vec<_>>(),
    );
    let mut checked = 0;
    for f in &files {
        let key = f.display().to_string();
        let want = &reference[&key];
        let got = ingest::inspect(f, false);
        match (want.get("count"), got) {
            (Some(n), Ok(i)) => {
                assert_eq!(
                    Some(i.messages),
                    n.as_i64(),
                    "{key}: sogm {} vs python {n}",
                    i.messages
                );
                checked += 1;
            }
            (None, Err(e)) => {
                // Both refuse it: sogm must say why and name the file.
                assert!(e.to_string().contains(&key), "{e}");
            }
            (None, Ok(i)) => {
                assert!(
                    i.status != "clean" || i.messages == 0,
                    "{key}: python failed ({want}) but sogm says clean with {} messages",
                    i.messages
                );
            }
            (Some(n), Err(e)) => panic!("{key}: python reads {n} messages, sogm fails: {e}"),
        }
    }
    assert!(checked >= 10, "only {checked} logs compared");
    // And they ingest: every file either lands as a session or fails with a named error.
    for r in ingest_files(&wh, &files) {
        if r.status == InputStatus::Failed {
            assert!(r.error.as_deref().unwrap_or("").contains(&r.path), "{r:?}");
        }
    }
}

#[test]
fn embag_lidar_log_ingests_all_points() {
    let f = real_data().join("embag-test/test.bag");
    let dir = tempfile::tempdir().expect("tmp");
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let r = ingest_files(&wh, &[f]);
    assert_eq!(r[0].status, InputStatus::Clean, "{:?}", r[0]);
    assert_eq!(r[0].lidar_points, 180_822);
}

#[test]
fn truncated_and_bit_flipped_logs_never_panic_nor_leave_partial_sessions() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, sim_path) = write_session(&short_config(23, 1.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let real = real_data();
    let sources = [
        sim_path,
        real.join("evo-test-data/nav2_turtlebot.mcap"),
        real.join("mcap-rust-testdata/compressed.mcap"),
        real.join("rosbag-js-fixtures/example-lz4.bag"),
        real.join("rosbag-js-fixtures/example-bz2.bag"),
        real.join("embag-test/test.bag"),
        real.join("evo-test-data/tf_example/tf_example.db3"),
    ];
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    for (k, src) in (0..8).flat_map(|k| sources.iter().map(move |s| (k, s))) {
        let bytes = std::fs::read(src).expect("read");
        let ext = src.extension().and_then(|e| e.to_str()).unwrap_or("mcap");
        let mut b = bytes.clone();
        if k % 2 == 0 {
            b.truncate((next() as usize) % bytes.len());
        } else {
            for _ in 0..4 {
                let i = (next() as usize) % b.len();
                b[i] ^= 1 << (next() % 8);
            }
        }
        let p = dir.path().join(format!(
            "broken-{k}-{}.{ext}",
            src.file_stem().and_then(|s| s.to_str()).unwrap_or("x")
        ));
        std::fs::write(&p, &b).expect("write");
        let r = &ingest_files(&wh, &[p])[0];
        assert!(
            matches!(
                r.status,
                InputStatus::Clean | InputStatus::Lossy | InputStatus::Failed
            ),
            "{r:?}"
        );
        if r.status == InputStatus::Failed {
            assert!(r.error.is_some());
        }
    }
    // Every committed session has exactly its frames' points in lidar_points.
    let sessions = wh.read(Table::Sessions, None).expect("sessions");
    let mut want = std::collections::BTreeMap::new();
    for b in &sessions {
        let id = b
            .column_by_name("session_id")
            .and_then(|c| c.as_any().downcast_ref::<StringArray>())
            .expect("id");
        let n = b
            .column_by_name("lidar_points")
            .and_then(|c| c.as_any().downcast_ref::<arrow::array::Int64Array>())
            .expect("n");
        for i in 0..b.num_rows() {
            want.insert(id.value(i).to_string(), n.value(i));
        }
    }
    let mut got = std::collections::BTreeMap::new();
    for b in wh.read(Table::LidarPoints, None).unwrap_or_default() {
        let id = b
            .column_by_name("session_id")
            .and_then(|c| c.as_any().downcast_ref::<StringArray>())
            .expect("id");
        for i in 0..b.num_rows() {
            *got.entry(id.value(i).to_string()).or_insert(0i64) += 1;
        }
    }
    for (id, n) in &want {
        assert_eq!(got.get(id).copied().unwrap_or(0), *n, "session {id}");
    }
    assert!(
        got.keys().all(|k| want.contains_key(k)),
        "points of an uncommitted session are visible"
    );
}

#[test]
fn mcap_conformance_messages_match_the_expected_json() {
    let root = real_data().join("mcap-conformance");
    let mut files = ingest::collect_inputs(std::slice::from_ref(&root));
    files.retain(|f| f.extension().is_some_and(|e| e == "mcap"));
    assert!(files.len() >= 400, "{} conformance files", files.len());
    for f in &files {
        let expect: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(f.with_extension("json")).expect("json"))
                .expect("parse");
        let want: Vec<(u64, u64, u64, u64, usize)> = expect["records"]
            .as_array()
            .expect("records")
            .iter()
            .filter(|r| r["type"] == "Message")
            .map(|r| {
                let field = |n: &str| {
                    r["fields"]
                        .as_array()
                        .and_then(|fs| fs.iter().find(|x| x[0] == n))
                        .map(|x| x[1].clone())
                        .expect(n)
                };
                let num = |n: &str| field(n).as_str().and_then(|s| s.parse().ok()).expect(n);
                (
                    num("channel_id"),
                    num("sequence"),
                    num("log_time"),
                    num("publish_time"),
                    field("data").as_array().map(|a| a.len()).unwrap_or(0),
                )
            })
            .collect();
        let i = ingest::inspect(f, true).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert_eq!(i.status, "clean", "{}: {:?}", f.display(), i.errors);
        let got: Vec<(u64, u64, u64, u64, usize)> = i
            .message_list
            .iter()
            .map(|m| {
                (
                    m.channel_id as u64,
                    m.sequence as u64,
                    m.log_time as u64,
                    m.publish_time as u64,
                    m.data_len,
                )
            })
            .collect();
        assert_eq!(got, want, "{}", f.display());
    }
}

#[test]
fn embag_lidar_log_converted_to_ros2_mcap_gives_identical_points() {
    let dir = tempfile::tempdir().expect("tmp");
    let src = real_data().join("embag-test/test.bag");
    let dst = dir.path().join("conv");
    let st = std::process::Command::new("rosbags-convert")
        .args([
            "--src",
            src.to_str().expect("utf8"),
            "--dst",
            dst.to_str().expect("utf8"),
            "--dst-storage",
            "mcap",
        ])
        .status()
        .expect("rosbags-convert (pip rosbags) must be installed");
    assert!(st.success());
    let mcap_file = dst.join("conv.mcap");
    let read = |file: PathBuf, wh: &Warehouse| {
        let r = ingest_files(wh, &[file]);
        assert_eq!(r[0].status, InputStatus::Clean, "{:?}", r[0]);
        assert_eq!(r[0].lidar_points, 180_822);
        let mut pts = Vec::new();
        for b in wh.read(Table::LidarPoints, None).expect("read") {
            let col = |n: &str| {
                b.column_by_name(n)
                    .and_then(|c| c.as_any().downcast_ref::<Float32Array>().cloned())
                    .expect(n)
            };
            let (x, y, z, i) = (col("x"), col("y"), col("z"), col("intensity"));
            let f = b
                .column_by_name("frame")
                .and_then(|c| c.as_any().downcast_ref::<Int32Array>().cloned())
                .expect("f");
            for k in 0..b.num_rows() {
                pts.push((
                    f.value(k),
                    x.value(k).to_bits(),
                    y.value(k).to_bits(),
                    z.value(k).to_bits(),
                    i.value(k).to_bits(),
                ));
            }
        }
        pts
    };
    let ros1 = read(src, &Warehouse::open(&dir.path().join("wh1")).expect("wh"));
    let ros2 = read(
        mcap_file,
        &Warehouse::open(&dir.path().join("wh2")).expect("wh"),
    );
    assert_eq!(ros1.len(), 180_822);
    assert!(
        ros1 == ros2,
        "ROS 1 bag and its ROS 2 MCAP conversion must give identical points"
    );
}

/// A LaserScan-only log (written by the mcap-ros2-support writer) and the real `embag-test`
/// bag's /base_scan become planar lidar frames with the points the rosbags reader counts.
#[test]
fn laserscan_logs_become_planar_lidar_frames_as_the_python_readers_count_them() {
    let dir = tempfile::tempdir().expect("tmp");
    let log = dir.path().join("scan.mcap");
    let log_s = log.to_str().expect("utf8");
    let written = python("laserscan.py", &["write", log_s]);
    assert_eq!(python("laserscan.py", &["count", log_s, "/scan"]), written);
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let r = ingest::ingest(&wh, &[log.clone()], &IngestOptions::default(), &|| {})
        .expect("sessions readable");
    assert_eq!(r[0].status, InputStatus::Clean, "{r:?}");
    assert_eq!(Some(r[0].lidar_frames as u64), written["frames"].as_u64());
    assert_eq!(Some(r[0].lidar_points as u64), written["points"].as_u64());
    assert!(
        r[0].note
            .as_deref()
            .is_some_and(|n| n.contains("LaserScan")),
        "{r:?}"
    );
    let session = r[0].session_id.clone().expect("session");
    let frames = wh
        .read_session(Table::LidarFrames, &session, None)
        .expect("frames");
    let dropped: i64 = frames
        .iter()
        .map(|b| {
            let c = b
                .column_by_name("points_dropped")
                .and_then(|c| c.as_any().downcast_ref::<Int32Array>().cloned());
            c.map_or(0, |c| c.values().iter().map(|v| i64::from(*v)).sum())
        })
        .sum();
    assert_eq!(Some(dropped as u64), written["dropped"].as_u64());
    let pts = wh
        .read_session(Table::LidarPoints, &session, None)
        .expect("points");
    let col = |n: &str| {
        pts[0]
            .column_by_name(n)
            .and_then(|c| c.as_any().downcast_ref::<Float32Array>().cloned())
            .expect("float column")
    };
    let (x, y) = (col("x").value(0) as f64, col("y").value(0) as f64);
    let first = &written["first"];
    assert!(
        (x - first[0].as_f64().expect("x")).abs() < 1e-5
            && (y - first[1].as_f64().expect("y")).abs() < 1e-5,
        "({x}, {y}) against {first}"
    );

    // The real bag has a PointCloud2 too; --lidar-topic picks its LaserScan.
    let bag = real_data().join("embag-test/test.bag");
    let reference = python(
        "laserscan.py",
        &["count", bag.to_str().expect("utf8"), "/base_scan"],
    );
    let wh2 = Warehouse::open(&dir.path().join("wh2")).expect("wh");
    let opts = IngestOptions {
        lidar_topic: Some("/base_scan".into()),
    };
    let r = ingest::ingest(&wh2, &[bag], &opts, &|| {}).expect("sessions readable");
    assert_eq!(
        Some(r[0].lidar_frames as u64),
        reference["frames"].as_u64(),
        "{r:?}"
    );
    assert_eq!(Some(r[0].lidar_points as u64), reference["points"].as_u64());
}

#[test]
fn an_unreadable_sessions_table_stops_ingest_before_it_writes_a_duplicate() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, path) = write_session(&short_config(23, 1.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    assert_eq!(
        ingest_files(&wh, std::slice::from_ref(&path))[0].status,
        InputStatus::Clean
    );
    let points_v = wh.version(Table::LidarPoints).expect("v");
    // Damage every data file of `sessions`: the Delta log alone says which sessions are
    // stored (their files' paths), so the log is still recognised and nothing is added.
    let mut damaged = 0;
    for e in walk(&wh.table_dir(Table::Sessions)) {
        if e.extension().is_some_and(|x| x == "parquet") {
            std::fs::write(&e, b"not parquet").expect("damage");
            damaged += 1;
        }
    }
    assert!(damaged > 0);
    let r = ingest::ingest(
        &wh,
        std::slice::from_ref(&path),
        &IngestOptions::default(),
        &|| {},
    )
    .expect("the log still names the session");
    assert_eq!(r[0].status, InputStatus::Skipped, "{r:?}");
    assert_eq!(wh.version(Table::LidarPoints).expect("v"), points_v);
    // Damage the log itself: now nothing can say what is stored, and the next command's
    // ingest stops (a command keeps the snapshots it has read, so the next one opens anew).
    let log = wh.table_dir(Table::Sessions).join("_delta_log");
    for e in walk(&log) {
        if e.extension().is_some_and(|x| x == "json") {
            std::fs::write(&e, b"not json").expect("damage");
        }
    }
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    let err = ingest::ingest(&wh, &[path], &IngestOptions::default(), &|| {})
        .expect_err("the sessions table cannot be read");
    assert!(err.to_string().contains("sessions"), "{err}");
    assert_eq!(
        wh.version(Table::LidarPoints).expect("v"),
        points_v,
        "nothing is written"
    );
}

fn walk(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
