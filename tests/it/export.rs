//! `sogm export --raw`: time and topic slices of logs, checked by the PyPI readers and by
//! ingesting the slice.

use crate::util::{self, python, real_data, short_config, sogm, write_session};
use sogm::ingest::{self, IngestOptions};
use sogm::warehouse::{Table, Warehouse};
use std::path::Path;

/// Rows of `table` in the warehouse at `wh`.
fn rows(wh: &Path, table: Table) -> usize {
    let wh = Warehouse::open(wh).expect("wh");
    wh.read(table, None)
        .expect("read")
        .iter()
        .map(|b| b.num_rows())
        .sum()
}

/// Slices `log`, checks the slice against the original with the reference readers, ingests it
/// and returns (the reference's per-topic counts, the slice's lidar_frames rows).
fn slice_and_ingest(
    dir: &Path,
    log: &Path,
    from: f64,
    to: f64,
    topics: &[&str],
) -> (serde_json::Value, usize) {
    let out = dir.join("slice.mcap");
    let (from_s, to_s) = (format!("{from}s"), format!("{to}s"));
    let mut args = vec![
        "export",
        "--raw",
        log.to_str().expect("utf8"),
        "--from",
        &from_s,
        "--to",
        &to_s,
        "--out",
        out.to_str().expect("utf8"),
    ];
    let joined = topics.join(",");
    if !topics.is_empty() {
        args.extend(["--topics", &joined]);
    }
    let r = sogm(&dir.join("unused-wh"), &args);
    let mut check_args = vec![
        log.to_str().expect("utf8").to_string(),
        out.to_str().expect("utf8").to_string(),
        from.to_string(),
        to.to_string(),
    ];
    check_args.extend(topics.iter().map(|t| t.to_string()));
    let refs: Vec<&str> = check_args.iter().map(String::as_str).collect();
    let v = python("slice_reference.py", &refs);
    assert_eq!(v["same_messages"], true, "{v}");
    assert_eq!(v["same_schemas"], true, "{v}");
    assert_eq!(v["expected"], v["slice"], "{v}");
    assert_eq!(r["per_topic"], v["expected"], "sogm's report: {r}");
    let wh = dir.join("wh");
    let got = ingest::ingest(
        &Warehouse::open(&wh).expect("wh"),
        &[out],
        &IngestOptions::default(),
        &|| {},
    )
    .expect("sessions readable");
    assert_eq!(got[0].status, ingest::InputStatus::Clean, "{:?}", got[0]);
    (v["expected"].clone(), rows(&wh, Table::LidarFrames))
}

#[test]
fn a_raw_slice_of_a_simulated_log_holds_its_time_range_and_ingests_to_those_frames() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, log) = write_session(&short_config(31, 3.0), dir.path());
    let (expected, frames) = slice_and_ingest(dir.path(), &log, 1.0, 2.0, &[]);
    let clouds = expected["/velodyne_points"]
        .as_u64()
        .expect("clouds in range");
    assert!(clouds > 0 && clouds < 30, "a part of the 3 s: {expected}");
    assert_eq!(
        frames as u64, clouds,
        "one lidar frame per cloud of the range"
    );
    assert_eq!(expected["/tf_static"], 1, "the latched transforms are kept");
}

#[test]
fn a_raw_slice_of_a_real_ros1_bag_keeps_its_schemas_and_ingests() {
    let dir = tempfile::tempdir().expect("tmp");
    let bag = real_data().join("embag-test/test.bag");
    let (expected, frames) = slice_and_ingest(dir.path(), &bag, 0.0, 4.0, &["/luminar_pointcloud"]);
    let clouds = expected["/luminar_pointcloud"].as_u64().expect("clouds");
    assert!(clouds > 0, "{expected}");
    assert_eq!(frames as u64, clouds);
}

#[test]
fn a_slice_with_an_unknown_topic_or_an_empty_range_is_refused_and_writes_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, log) = write_session(&short_config(32, 1.0), dir.path());
    let out = dir.path().join("s.mcap");
    let wh = dir.path().join("wh");
    let (log, out_s) = (log.to_str().expect("utf8"), out.to_str().expect("utf8"));
    let (code, _, err) = util::sogm_status(
        &wh,
        &["export", "--raw", log, "--topics", "/nope", "--out", out_s],
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("no topic /nope") && err.contains("/velodyne_points"),
        "{err}"
    );
    let (code, _, err) = util::sogm_status(
        &wh,
        &[
            "export", "--raw", log, "--from", "3s", "--to", "1s", "--out", out_s,
        ],
    );
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--to"), "{err}");
    assert!(!out.exists() && !out.with_extension("mcap.partial").exists());
    // Without --raw the argument is a session of the warehouse, and this one has none.
    let (code, _, err) = util::sogm_status(&wh, &["export", "nosuch", "--out", out_s]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("nosuch"), "{err}");
}

#[test]
fn a_session_export_holds_the_labelled_frames_poses_permanent_map_and_cache_the_tables_hold() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = util::annotated_warehouse(&short_config(33, 3.0), dir.path());
    let session = sogm::annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let frames = sogm::session::labelled_frames(&wh, &session).expect("labelled frames");
    sogm(wh.root(), &["cache"]);
    let out = dir.path().join("session.mcap");
    let r = sogm(
        wh.root(),
        &[
            "export",
            &session[..8],
            "--out",
            out.to_str().expect("utf8"),
        ],
    );
    assert_eq!(r["frames"], frames.len(), "{r}");
    let v = python(
        "read_export.py",
        &[
            out.to_str().expect("utf8"),
            wh.root().to_str().expect("utf8"),
            &session,
        ],
    );
    assert_eq!(v["profile"], "ros2");
    let topics = &v["topics"];
    assert_eq!(
        topics["/sogm/labelled_points"]["count"],
        frames.len(),
        "{v}"
    );
    assert_eq!(topics["/sogm/labelled_points"]["frame_ids"][0], "map");
    assert_eq!(topics["/tf"]["count"], frames.len());
    assert_eq!(v["tf_children"][0], "lidar");
    assert_eq!(topics["/sogm/permanent_map"]["count"], 1);
    // The layout beside it names only topics the file holds, and colours the points by label.
    let layout: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(r["layout"].as_str().expect("layout path")).expect("layout"),
    )
    .expect("layout json");
    let shown = layout["configById"]["3D!sogm"]["topics"]
        .as_object()
        .expect("3D topics");
    assert!(shown.len() >= 5, "{layout}");
    for t in shown.keys() {
        assert!(
            topics.get(t).is_some(),
            "the layout's {t} is in the export: {v}"
        );
    }
    assert_eq!(shown["/sogm/labelled_points"]["colorField"], "label");
    assert_eq!(layout["layout"]["first"], "3D!sogm");
    let qos = topics["/sogm/permanent_map"]["metadata"]["offered_qos_profiles"]
        .as_str()
        .expect("a latched channel says so");
    assert!(qos.contains("durability: 1"), "{qos}");
    // The movable points: one latched cloud, one point per 10 cm voxel of the frames' movable
    // points (the reader voxelises the labelled clouds itself); the log's static transforms.
    let latched = &v["latched"];
    assert_eq!(topics["/sogm/movable_points"]["count"], 1, "{latched}");
    assert!(
        topics["/sogm/movable_points"]["metadata"]["offered_qos_profiles"]
            .as_str()
            .is_some_and(|q| q.contains("durability: 1"))
    );
    assert_eq!(
        latched["movable"]["points"], latched["movable_voxels"],
        "{latched}"
    );
    if latched["movable_voxels"].as_u64() > Some(0) {
        assert_eq!(
            latched["movable"]["labels"],
            serde_json::json!([3]),
            "{latched}"
        );
    }
    assert_eq!(latched["static_messages"], 1, "{latched}");
    assert_eq!(
        latched["static_pairs"].as_array().map(Vec::len),
        latched["table_static_pairs"].as_u64().map(|n| n as usize),
        "{latched}"
    );
    assert!(
        latched["table_static_pairs"].as_u64() > Some(0),
        "the simulated log has a /tf_static"
    );
    // The label field is the labels table, point for point: the same histogram as DuckDB's
    // over the table's rows of the session.
    assert_eq!(v["labels"], v["table_labels"], "{v}");
    // Each cache grid holds exactly the cells of the frames_2d rows of its class, rasterised
    // by the reader with the message's origin and resolution.
    assert_eq!(r["grids"], frames.len(), "{r}");
    for t in [
        "/sogm/cache/permanent",
        "/sogm/cache/movable",
        "/sogm/cache/dynamic",
    ] {
        let g = &v["grids"][t];
        assert_eq!(g["messages"], frames.len(), "{t}: {g}");
        assert_eq!(g["match"], true, "{t}: {g}");
    }
    assert!(
        v["grids"]["/sogm/cache/permanent"]["cells"].as_u64() > Some(0),
        "{v}"
    );
    // The points are the deskewed frames in the map frame.
    let want_x: f64 = frames
        .iter()
        .flat_map(|f| f.pts.iter().map(|p| f64::from(p[0])))
        .sum();
    let got_x = v["sums"][0].as_f64().expect("sum");
    assert!(
        (got_x - want_x).abs() <= 1e-6 * want_x.abs().max(1.0),
        "{got_x} {want_x}"
    );
}

#[test]
fn a_raw_export_of_a_real_db3_carries_definitions_every_message_decodes_with() {
    let dir = tempfile::tempdir().expect("tmp");
    let db3 = real_data()
        .join("rosbag2-test-resources/rosbag2_py/test/resources/sqlite3/talker/talker.db3");
    let out = dir.path().join("talker.mcap");
    let r = sogm(
        &dir.path().join("wh"),
        &[
            "export",
            "--raw",
            db3.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
        ],
    );
    let v = python(
        "slice_reference.py",
        &[
            db3.to_str().expect("utf8"),
            out.to_str().expect("utf8"),
            "0",
            "1e6",
        ],
    );
    assert_eq!(v["same_messages"], true, "{v}");
    assert_eq!(v["same_schemas"], true, "{v}");
    assert_eq!(v["profile"], "ros2");
    let all = r["messages_in"].as_u64().expect("count");
    assert!(all > 0 && r["messages_out"] == all, "{r}");
    assert_eq!(
        v["decoded"], all,
        "mcap-ros2-support decodes every message: {v}"
    );
}

#[test]
fn a_session_export_with_the_shipped_model_puts_its_predictions_where_the_people_go() {
    let dir = tempfile::tempdir().expect("tmp");
    // A crowd dense enough that people pass near the robot in 6 s.
    let cfg = sogm::sim::SimConfig {
        actors: 30,
        ..short_config(34, 6.0)
    };
    let (_, wh) = util::annotated_warehouse(&cfg, dir.path());
    sogm(wh.root(), &["cache"]);
    let session = sogm::annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let out = dir.path().join("predicted.mcap");
    // The model the repository ships (`sogm run pipelines/pretrain.toml`).
    let r = sogm(
        wh.root(),
        &[
            "export",
            &session[..8],
            "--model",
            "pretrained/office-flow",
            "--out",
            out.to_str().expect("utf8"),
        ],
    );
    let n = r["predictions"].as_u64().expect("count");
    assert!(n > 0, "frames with a full horizon get a prediction: {r}");
    let v = python(
        "read_export.py",
        &[
            out.to_str().expect("utf8"),
            wh.root().to_str().expect("utf8"),
            &session,
            "/sogm/prediction/1s",
        ],
    );
    // Cell for cell: the 1 s grid of each of a few frames is what the model predicts for that
    // frame (calibrated, as exports show it), read back by the independent reader.
    let base = sogm::sogm::SogmConfig::default();
    let net =
        sogm::eval::sogm::Predictor::load(&util::repo().join("pretrained/office-flow"), &base)
            .expect("shipped model");
    let sc = net.samples(&base);
    let src = sogm::sogm::sample::SampleSource::load_for(&wh, &session, &sc).expect("source");
    let limits = sogm::sogm::neighbour_limits(&wh, &src, &sc).expect("limits");
    let ticks = sogm::sogm::sample::ticks(&sc);
    let (g, layers) = (ticks.len(), sc.n_2d_layers);
    let one_s = (1.0 / (sc.horizon_s / layers as f32)).round() as usize - 1;
    let grids = v["grids_of"].as_object().expect("grids of the 1 s topic");
    assert_eq!(grids.len() as u64, n, "one 1 s grid per prediction");
    let valid = src.valid(&sc);
    let (mut cells, mut equal) = (0usize, 0usize);
    for &k in valid.iter().step_by((valid.len() / 3).max(1)) {
        let stamp = src.frames[k].stamp_ns.to_string();
        let got = &grids[&stamp];
        let s = src.sample(k, &sc, 0, &limits, false);
        let probs = net.calibrated(net.predict(&s, layers), layers);
        let dynamic = &probs[(one_s * 3 + 2) * g * g..(one_s * 3 + 3) * g * g];
        let half = f64::from(sc.dl_2d_m) / 2.0;
        for (a, corner) in [s.origin[0], s.origin[1]].into_iter().enumerate() {
            let want = corner + f64::from(ticks[0]) - half;
            let o = got["origin"][a].as_f64().expect("origin");
            assert!(
                (o - want).abs() < 1e-4,
                "frame {stamp}: origin {a} {o} vs {want}"
            );
        }
        assert_eq!(got["width"].as_u64(), Some(g as u64));
        let data = got["data"].as_array().expect("data");
        assert_eq!(data.len(), g * g);
        // ROS grids are row-major in y; the SOGM's cell (i, j) is (x, y).
        for i in 0..g {
            for j in 0..g {
                let want = (dynamic[i * g + j].clamp(0.0, 1.0) * 100.0).round() as i64;
                let have = data[j * g + i].as_i64().expect("cell");
                assert!(
                    (have - want).abs() <= 1,
                    "frame {stamp} cell ({i}, {j}): exported {have}, predicted {want}"
                );
                cells += 1;
                equal += usize::from(have == want);
            }
        }
    }
    // Two runs of the network (the binary's and this test's) agree to float rounding: a
    // percent off only where a probability sits on a rounding edge.
    assert!(
        cells > 0 && equal * 1000 >= cells * 999,
        "{equal} of {cells} cells equal"
    );
    let p = &v["predictions"];
    for t in [
        "/sogm/prediction/merged",
        "/sogm/prediction/1s",
        "/sogm/prediction/2s",
        "/sogm/prediction/3s",
    ] {
        assert_eq!(p[t]["messages"].as_u64(), Some(n), "{t}: {p}");
        assert!(p[t]["min"].as_f64() >= Some(0.0) && p[t]["max"].as_f64() <= Some(100.0));
    }
    assert_eq!(p["merged_at_least_1s"], true, "{p}");
    // Where the annotation finds people 1 s later, the 1 s grid is well above its mean, and
    // above what the same cells read with x and y swapped: the grid is laid on the map right.
    let later = &p["people_1s_later"];
    assert!(later["frames"].as_u64() > Some(0), "{p}");
    let at = later["mean_at_people"].as_f64().expect("mean");
    let everywhere = later["mean_everywhere"].as_f64().expect("mean");
    let swapped = later["mean_at_people_transposed"].as_f64().expect("mean");
    assert!(at > 3.0 * everywhere && at > 2.0 * swapped, "{later}");
    // The risk map of each prediction rides along, highest where the people go.
    assert_eq!(p["/sogm/risk"]["messages"].as_u64(), Some(n), "{p}");
    assert!(p["/sogm/risk"]["max"].as_f64() <= Some(100.0));
    let risk = &p["risk_at_people_1s_later"];
    let at = risk["mean_at_people"].as_f64().expect("mean");
    let everywhere = risk["mean_everywhere"].as_f64().expect("mean");
    let swapped = risk["mean_at_people_transposed"].as_f64().expect("mean");
    // The static part (walls) lifts the mean: 75 against 35 and 23 on the main job's session.
    assert!(at > 1.5 * everywhere && at > 1.5 * swapped, "{risk}");
}

/// The online tracker's people, as markers: on a session after a first one (whose permanent
/// map the tracker masks, as on the robot), most cylinders stand on the annotation's people:
/// 57% here after one 6 s session, 91% on the main job's evaluation session after three
/// 30 s ones. On a warehouse's very first session it has no map and finds walls too (18% on
/// the shipped-model test's session).
#[test]
fn a_session_export_marks_the_people_the_online_tracker_follows() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    for seed in [35, 36] {
        let cfg = sogm::sim::SimConfig {
            actors: 30,
            ..short_config(seed, 6.0)
        };
        let (_, log) = util::write_session(&cfg, dir.path());
        sogm(&wh, &["ingest", log.to_str().expect("utf8")]);
    }
    sogm(&wh, &["annotate"]);
    // The second session annotation processed, the one after the mapping session: the
    // warehouse's file order is not the processing order.
    let opened = sogm::warehouse::Warehouse::open(&wh).expect("wh");
    let annotated = sogm::annotate::annotated_sessions(&opened).expect("sessions");
    assert_eq!(annotated.len(), 2, "{annotated:?}");
    let second = annotated[1].clone();
    let out = dir.path().join("people.mcap");
    sogm(
        &wh,
        &["export", &second, "--out", out.to_str().expect("utf8")],
    );
    let v = python(
        "read_export.py",
        &[
            out.to_str().expect("utf8"),
            wh.to_str().expect("utf8"),
            &second,
        ],
    );
    let people = &v["people"];
    assert_eq!(
        people["messages"], v["topics"]["/sogm/labelled_points"]["count"],
        "{people}"
    );
    assert_eq!(people["arrow_per_person"], true, "{people}");
    assert_eq!(people["delete_all_first"], true, "{people}");
    assert_eq!(people["frame_ids"], serde_json::json!(["map"]));
    let (near, all) = (
        people["near_dynamic"].as_f64().unwrap_or(0.0),
        people["people"].as_f64().unwrap_or(0.0),
    );
    assert!(all > 0.0 && near >= 0.5 * all, "{people}");
}

/// `--topics` on a session export keeps only those topics (and the layout names only them); an
/// unknown topic is refused with the export's topic list, before any file is written.
#[test]
fn a_session_export_keeps_only_the_topics_asked_for() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = util::annotated_warehouse(&short_config(37, 3.0), dir.path());
    let session = sogm::annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let out = dir.path().join("two.mcap");
    let out_s = out.to_str().expect("utf8");
    let r = sogm(
        wh.root(),
        &[
            "export",
            &session[..8],
            "--topics",
            "/sogm/labelled_points,/tf",
            "--out",
            out_s,
        ],
    );
    assert_eq!(
        r["topics"],
        serde_json::json!(["/sogm/labelled_points", "/tf"]),
        "{r}"
    );
    let v = python(
        "read_export.py",
        &[out_s, wh.root().to_str().expect("utf8"), &session],
    );
    let mut got: Vec<&String> = v["topics"].as_object().expect("topics").keys().collect();
    got.sort();
    assert_eq!(got, ["/sogm/labelled_points", "/tf"], "{v}");
    assert_eq!(v["labels"], v["table_labels"], "the clouds are whole: {v}");
    let bad = dir.path().join("bad.mcap");
    let (code, _, err) = util::sogm_status(
        wh.root(),
        &[
            "export",
            &session[..8],
            "--topics",
            "/nope",
            "--out",
            bad.to_str().expect("utf8"),
        ],
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("/nope") && err.contains("/sogm/labelled_points"),
        "{err}"
    );
    assert!(!bad.exists());
}
