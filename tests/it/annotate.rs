//! SLAM and annotation end to end: simulated sessions against their truth, the lifelong
//! relabelling when furniture moves, a real lidar log, and sessions that cannot be localised.

use crate::util::{real_data, repo, short_config, write_session};
use arrow::array::{Array, Float32Array, Float64Array, Int8Array, Int32Array};
use sogm::annotate::{self, AnnotateConfig, AnnotateReport};
use sogm::ingest::{self, IngestOptions};
use sogm::sim::{Scenario, SimConfig};
use sogm::slam::SlamConfig;
use sogm::warehouse::{Table, Warehouse};
use std::path::PathBuf;

fn ingest_files(wh: &Warehouse, files: &[PathBuf]) {
    let r =
        ingest::ingest(wh, files, &IngestOptions::default(), &|| {}).expect("sessions readable");
    assert!(
        r.iter().all(|r| r.status == ingest::InputStatus::Clean),
        "{r:?}"
    );
}

fn run(wh: &Warehouse, slam: &SlamConfig) -> AnnotateReport {
    annotate::annotate(wh, slam, &AnnotateConfig::default(), &|_, _, _| {}).expect("annotate")
}

fn room(seed: u64, fill: f64, seconds: f64) -> SimConfig {
    SimConfig {
        world: repo().join("tests/data/room.toml"),
        scenario: Scenario::Bounce,
        actors: 0,
        duration_s: seconds,
        seed,
        sessions: 1,
        furniture_fill: fill,
        ..SimConfig::default()
    }
}

/// Per lidar point of a session: map-frame position, truth class and label.
fn labelled_points(wh: &Warehouse, session: &str) -> Vec<([f64; 3], i8, i8)> {
    let mut poses = std::collections::HashMap::new();
    for b in wh.read_session(Table::Poses, session, None).expect("poses") {
        let f = b
            .column_by_name("frame")
            .and_then(|c| c.as_any().downcast_ref::<Int32Array>())
            .expect("frame")
            .clone();
        let c: Vec<Float64Array> = ["x", "y", "z", "qx", "qy", "qz", "qw"]
            .iter()
            .map(|n| {
                b.column_by_name(n)
                    .and_then(|c| c.as_any().downcast_ref::<Float64Array>())
                    .expect("pose column")
                    .clone()
            })
            .collect();
        for i in 0..b.num_rows() {
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                c[6].value(i),
                c[3].value(i),
                c[4].value(i),
                c[5].value(i),
            ));
            poses.insert(
                f.value(i),
                nalgebra::Isometry3::from_parts(
                    nalgebra::Translation3::new(c[0].value(i), c[1].value(i), c[2].value(i)),
                    q,
                ),
            );
        }
    }
    let labels: Vec<i8> = wh
        .read_session(Table::Labels, session, None)
        .expect("labels")
        .iter()
        .flat_map(|b| {
            b.column_by_name("label")
                .and_then(|c| c.as_any().downcast_ref::<Int8Array>())
                .expect("label")
                .values()
                .to_vec()
        })
        .collect();
    let mut out = Vec::new();
    for b in wh
        .read_session(Table::LidarPoints, session, None)
        .expect("points")
    {
        let f = b
            .column_by_name("frame")
            .and_then(|c| c.as_any().downcast_ref::<Int32Array>())
            .expect("frame")
            .clone();
        let xyz: Vec<Float32Array> = ["x", "y", "z"]
            .iter()
            .map(|n| {
                b.column_by_name(n)
                    .and_then(|c| c.as_any().downcast_ref::<Float32Array>())
                    .expect("xyz")
                    .clone()
            })
            .collect();
        let tc = b
            .column_by_name("truth_class")
            .and_then(|c| c.as_any().downcast_ref::<Int8Array>())
            .expect("truth")
            .clone();
        for i in 0..b.num_rows() {
            let p = poses[&f.value(i)]
                * nalgebra::Point3::new(
                    xyz[0].value(i) as f64,
                    xyz[1].value(i) as f64,
                    xyz[2].value(i) as f64,
                );
            out.push((
                [p.x, p.y, p.z],
                if tc.is_null(i) { -1 } else { tc.value(i) },
                labels[out.len()],
            ));
        }
    }
    assert_eq!(
        out.len(),
        labels.len(),
        "labels are aligned with lidar_points"
    );
    out
}

#[test]
fn simulated_sessions_are_localised_and_labelled_close_to_truth() {
    let dir = tempfile::tempdir().expect("tmp");
    let files: Vec<PathBuf> = (0..2)
        .map(|k| write_session(&short_config(11 + k, 10.0), dir.path()).1)
        .collect();
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    ingest_files(&wh, &files);
    let r = run(&wh, &SlamConfig::default());
    assert_eq!(r.added.len(), 2, "{r:?}");
    assert!(r.failed.is_empty());
    let e = sogm::eval::labels(&wh, &SlamConfig::default(), "/ground_truth/state").expect("eval");
    eprintln!("{e:?}");
    assert!(e.ate_rmse_m < 0.05, "SLAM ATE {} m", e.ate_rmse_m);
    assert!(
        e.ate_rmse_m < e.odom_ate_rmse_m / 3.0,
        "SLAM {} is not better than odometry {}",
        e.ate_rmse_m,
        e.odom_ate_rmse_m
    );
    assert!(e.iou["ground"] > 0.93, "{:?}", e.iou);
    assert!(e.iou["permanent"] > 0.85, "{:?}", e.iou);
    assert!(e.iou["dynamic"] > 0.6, "{:?}", e.iou);
    // A second run has nothing to do and changes no table.
    let v = wh.version(Table::Labels).expect("v");
    let again = run(&wh, &SlamConfig::default());
    assert!(again.added.is_empty() && again.frames_relabelled == 0);
    assert_eq!(wh.version(Table::Labels).expect("v"), v);
}

#[test]
fn a_chair_that_moved_is_relabelled_in_the_earlier_session_and_nothing_far_from_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, with_chair) = write_session(&room(1, 1.0, 12.0), dir.path());
    let (_, without) = write_session(&room(2, 0.0, 12.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    ingest_files(&wh, &[with_chair]);
    let first = run(&wh, &SlamConfig::default());
    let s1 = first.added[0].clone();
    let before = labelled_points(&wh, &s1);
    // Truth class 4: furniture drawn per session; here the one chair.
    let chair: Vec<&([f64; 3], i8, i8)> = before.iter().filter(|p| p.1 == 4).collect();
    assert!(
        chair.len() > 1000,
        "the chair is seen ({} points)",
        chair.len()
    );
    let centre = chair
        .iter()
        .fold([0.0; 2], |a, p| [a[0] + p.0[0], a[1] + p.0[1]])
        .map(|v| v / chair.len() as f64);
    let permanent_before = chair.iter().filter(|p| p.2 == 2).count() as f64 / chair.len() as f64;
    assert!(
        permanent_before > 0.8,
        "with one session the chair is permanent ({permanent_before})"
    );

    ingest_files(&wh, &[without]);
    let second = run(&wh, &SlamConfig::default());
    assert_eq!(second.added.len(), 1);
    assert!(
        second.permanent_removed > 0 && second.frames_relabelled > 0,
        "{second:?}"
    );
    assert!(
        second.points_changed.get("movable").copied().unwrap_or(0) > 1000,
        "{:?}",
        second.points_changed
    );
    let after = labelled_points(&wh, &s1);
    assert_eq!(after.len(), before.len());
    let movable_after =
        after.iter().filter(|p| p.1 == 4 && p.2 == 3).count() as f64 / chair.len() as f64;
    assert!(
        movable_after > 0.8,
        "after the chair left, its points are movable ({movable_after})"
    );
    let mut far = 0;
    for (b, a) in before.iter().zip(&after) {
        if b.2 != a.2 {
            let d = ((a.0[0] - centre[0]).powi(2) + (a.0[1] - centre[1]).powi(2)).sqrt();
            if d > 1.0 {
                far += 1;
            }
        }
    }
    assert_eq!(far, 0, "labels changed more than 1 m from the chair");
}

#[test]
fn a_session_without_odometry_still_annotates_with_a_warning() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, f) = write_session(&room(3, 0.5, 6.0), dir.path());
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    ingest_files(&wh, &[f]);
    let slam = SlamConfig {
        odometry_topic: "/no_such_odometry".into(),
        ..SlamConfig::default()
    };
    let r = run(&wh, &slam);
    assert_eq!(r.added.len(), 1, "{r:?}");
    assert!(
        r.warnings.iter().any(|w| w.contains("no odometry")),
        "{:?}",
        r.warnings
    );
    let e = sogm::eval::labels(&wh, &SlamConfig::default(), "/ground_truth/state").expect("eval");
    assert!(
        e.ate_rmse_m < 0.05,
        "constant-velocity SLAM ATE {}",
        e.ate_rmse_m
    );
}

#[test]
fn a_session_in_another_building_fails_clearly_and_commits_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, office) = write_session(&room(4, 0.5, 5.0), dir.path());
    let hall = SimConfig {
        world: repo().join("pipelines/worlds/hall.toml"),
        ..short_config(5, 5.0)
    };
    let (_, hall_log) = write_session(&hall, dir.path());
    let root = dir.path().join("wh");
    let wh = Warehouse::open(&root).expect("wh");
    ingest_files(&wh, &[office]);
    run(&wh, &SlamConfig::default());
    ingest_files(&wh, &[hall_log]);
    let labels_before = wh.files(Table::Labels, None).expect("files");
    drop(wh);
    // Through the CLI: exit code 3 (finished with data loss) and the reason in the JSON.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sogm"))
        .args(["--json", "--warehouse"])
        .arg(&root)
        .arg("annotate")
        .output()
        .expect("run sogm");
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    let reason = v["failed"][0]["reason"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(
        reason.contains("permanent map") || reason.contains("cannot be localised"),
        "{reason}"
    );
    let wh = Warehouse::open(&root).expect("wh");
    assert_eq!(
        wh.files(Table::Labels, None).expect("files"),
        labels_before,
        "no labels committed for the failed session"
    );
    assert_eq!(annotate::annotated_sessions(&wh).expect("runs").len(), 1);
}

#[test]
fn the_real_embag_lidar_log_gives_a_plausible_motion() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = Warehouse::open(&dir.path().join("wh")).expect("wh");
    ingest_files(&wh, &[real_data().join("embag-test/test.bag")]);
    let p = sogm::pipeline::Pipeline::load(&repo().join("pipelines/outdoor.toml"))
        .expect("outdoor.toml");
    let r = annotate::annotate(&wh, &p.slam, &p.annotate, &|_, _, _| {}).expect("annotate");
    assert!(r.failed.is_empty(), "{:?}", r.failed);
    assert_eq!(r.slam[0].untrusted_frames, 0);
    let b = &wh
        .read_session(Table::Poses, &r.added[0], None)
        .expect("poses")[0];
    let col = |n: &str| {
        b.column_by_name(n)
            .and_then(|c| c.as_any().downcast_ref::<Float64Array>())
            .expect("col")
            .values()
            .to_vec()
    };
    let (x, y, z) = (col("x"), col("y"), col("z"));
    let steps: Vec<f64> = (1..x.len())
        .map(|i| {
            ((x[i] - x[i - 1]).powi(2) + (y[i] - y[i - 1]).powi(2) + (z[i] - z[i - 1]).powi(2))
                .sqrt()
        })
        .collect();
    let mean = steps.iter().sum::<f64>() / steps.len() as f64;
    // A road vehicle at 10 Hz: 0.5 to 4 m per sweep (18 to 144 km/h), steady within 15%.
    assert!((0.5..4.0).contains(&mean), "{steps:?}");
    assert!(
        steps.iter().all(|s| (s - mean).abs() < 0.15 * mean),
        "{steps:?}"
    );
    assert!(z.iter().all(|z| z.abs() < 0.5), "the road is flat: {z:?}");
}
