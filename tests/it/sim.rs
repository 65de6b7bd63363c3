//! `sogm simulate`: independent readers, ground truth, determinism, bad input.

use crate::util::{python, short_config, write_session};
use sogm::sim::{self, world::World};

#[test]
fn python_readers_decode_every_message_and_agree_with_what_was_written() {
    let dir = tempfile::tempdir().expect("tmp");
    let (s, path) = write_session(&short_config(3, 2.0), dir.path());
    let v = python("read_mcap.py", &[path.to_str().expect("utf8")]);
    assert_eq!(v["profile"], "ros2");
    let counts = &v["counts"];
    let steps = s.truth.len() as u64;
    assert_eq!(counts["/odom"], steps);
    assert_eq!(counts["/tf"], steps);
    assert_eq!(counts["/tf_static"], 1);
    assert_eq!(counts["/velodyne_points"], s.frames.len() as u64);
    assert_eq!(counts["/sogm/point_truth"], s.frames.len() as u64);
    let clouds = v["clouds"].as_array().expect("clouds");
    assert_eq!(clouds.len(), s.frames.len());
    let dt = (s.step_s * 1e9).round() as i64;
    for (f, (c, scan)) in clouds.iter().zip(&s.frames).enumerate() {
        assert_eq!(c["width"], scan.len() as u64);
        assert_eq!(c["height"], 1);
        assert_eq!(
            c["stamp_ns"].as_i64(),
            Some(s.t0_ns + (f * s.frame_step) as i64 * dt)
        );
        let names: Vec<&str> = c["fields"]
            .as_array()
            .expect("f")
            .iter()
            .map(|x| x[0].as_str().expect("n"))
            .collect();
        assert_eq!(names, ["x", "y", "z", "intensity", "ring", "time"]);
        let sum: f64 = scan.x.iter().map(|v| *v as f64).sum();
        let py = c["sum"][0].as_f64().expect("sum");
        assert!(
            (sum - py).abs() <= 1e-6 * sum.abs().max(1.0),
            "frame {f}: {sum} vs {py}"
        );
    }
    let truth: Vec<u64> = v["truth"]
        .as_array()
        .expect("t")
        .iter()
        .map(|x| x.as_u64().expect("n"))
        .collect();
    assert_eq!(
        truth,
        s.frames.iter().map(|f| f.len() as u64).collect::<Vec<_>>()
    );
}

/// Pose of the lidar in the world at physics-step position `u` (fractional).
fn lidar_at(s: &sim::Session, u: f64) -> ([f64; 2], f64) {
    let i0 = (u.floor() as usize).min(s.truth.len() - 1);
    let i1 = (i0 + 1).min(s.truth.len() - 1);
    let w = u - i0 as f64;
    let (a, b) = (s.truth[i0], s.truth[i1]);
    let yaw = a[2] + sim::robot::wrap(b[2] - a[2]) * w;
    let p = [a[0] + (b[0] - a[0]) * w, a[1] + (b[1] - a[1]) * w];
    let m = s.lidar.mount_m;
    (
        [
            p[0] + yaw.cos() * m[0] - yaw.sin() * m[1],
            p[1] + yaw.sin() * m[0] + yaw.cos() * m[1],
        ],
        yaw,
    )
}

#[test]
fn truth_actor_points_lie_in_their_cylinder_and_ground_points_on_the_ground() {
    let cfg = short_config(5, 3.0);
    let world = World::load(&cfg.world).expect("world");
    let s = sim::simulate(&cfg, &world, 0).expect("sim");
    let (mut actor_pts, mut ground_pts) = (0, 0);
    let h = s.lidar.mount_m[2];
    for (f, scan) in s.frames.iter().enumerate() {
        for i in 0..scan.len() {
            let u = (f * s.frame_step) as f64
                + scan.time[i] as f64 * s.lidar.rate_hz * s.frame_step as f64;
            let (o, yaw) = lidar_at(&s, u);
            let (x, y) = (scan.x[i] as f64, scan.y[i] as f64);
            let w = [
                o[0] + yaw.cos() * x - yaw.sin() * y,
                o[1] + yaw.sin() * x + yaw.cos() * y,
            ];
            let z = scan.z[i] as f64 + h;
            match scan.class[i] {
                0 => {
                    ground_pts += 1;
                    assert!(z.abs() < 0.05, "ground point at z = {z}");
                }
                3 => {
                    actor_pts += 1;
                    let k = s
                        .actor_ids
                        .iter()
                        .position(|id| *id == scan.object[i])
                        .expect("actor id");
                    let (i0, w1) = (u.floor() as usize, u - u.floor());
                    let (a, b) = (
                        s.actors[i0][k].0,
                        s.actors[(i0 + 1).min(s.actors.len() - 1)][k].0,
                    );
                    let c = [a[0] + (b[0] - a[0]) * w1, a[1] + (b[1] - a[1]) * w1];
                    let d = ((w[0] - c[0]).powi(2) + (w[1] - c[1]).powi(2)).sqrt();
                    assert!(
                        d < sim::crowd::ACTOR_RADIUS + 0.04,
                        "actor point {d} m from the centre"
                    );
                    assert!(z > -0.05 && z < sim::crowd::ACTOR_HEIGHT + 0.05);
                }
                _ => {}
            }
        }
    }
    assert!(
        actor_pts > 100,
        "the crowd must be seen ({actor_pts} points)"
    );
    assert!(ground_pts > 10_000);
}

#[test]
fn same_seed_same_bytes_and_different_seeds_differ() {
    let dir = tempfile::tempdir().expect("tmp");
    for d in ["a", "b"] {
        std::fs::create_dir_all(dir.path().join(d)).expect("mkdir");
    }
    let (a, pa) = write_session(&short_config(11, 1.0), &dir.path().join("a"));
    let (_, pb) = write_session(&short_config(11, 1.0), &dir.path().join("b"));
    assert_eq!(
        std::fs::read(&pa).expect("a"),
        std::fs::read(&pb).expect("b"),
        "same seed must give the same bytes"
    );
    let cfg = short_config(12, 1.0);
    let world = World::load(&cfg.world).expect("world");
    let c = sim::simulate(&cfg, &world, 0).expect("sim");
    let ids = |s: &sim::Session| {
        s.layout
            .solids
            .iter()
            .filter(|x| x.id >= 1000)
            .map(|x| (x.id, x.foot.bound().0[0].to_bits()))
            .collect::<Vec<_>>()
    };
    assert_ne!(ids(&a), ids(&c), "furniture must differ between seeds");
    assert_ne!(
        a.actors[0][0].0, c.actors[0][0].0,
        "crowds must differ between seeds"
    );
}

#[test]
fn bad_input_is_a_clear_error_and_writes_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("out");
    assert!(
        "walkers"
            .parse::<sim::Scenario>()
            .expect_err("unknown")
            .to_string()
            .contains("walkers")
    );
    let base = std::fs::read_to_string(crate::util::repo().join("pipelines/worlds/office.toml"))
        .expect("world");
    let cases = [
        (
            base.replace("start = [-17.0, 0.0]", "start = [-20.0, 0.0]"),
            "robot.start",
        ),
        (
            base.replace("[-14.0, 8.0], [-1.0, 11.0]", "[-14.0, 8.0], [30.5, 11.0]"),
            "cannot be reached",
        ),
        (
            base.replace(
                "bounds = [-20.0, -20.0, 20.0, 20.0]",
                "bounds = [-20.0, -20.0, 20.0]",
            ),
            "line",
        ),
    ];
    for (text, expect) in cases {
        let w = dir.path().join("w.toml");
        std::fs::write(&w, text).expect("write");
        let cfg = sim::SimConfig {
            world: w.clone(),
            duration_s: 1.0,
            ..Default::default()
        };
        let err = sim::run(&cfg, &out, &|_, _| {})
            .err()
            .expect("must fail")
            .to_string();
        assert!(err.contains(expect) && err.contains("w.toml"), "{err}");
        assert_eq!(
            std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0),
            0,
            "nothing may be written"
        );
    }
}

#[test]
fn the_default_world_is_built_in_so_simulate_works_from_any_folder() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = |cwd: &std::path::Path, args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_sogm"))
            .current_dir(cwd)
            .arg("--json")
            .args(args)
            .output()
            .expect("run sogm")
    };
    let simulate = |cwd: &std::path::Path, out: &std::path::Path| {
        let out = out.to_str().expect("utf8");
        let done = run(
            cwd,
            &[
                "simulate",
                "--duration",
                "1s",
                "--actors",
                "3",
                "--out",
                out,
            ],
        );
        assert!(
            done.status.success(),
            "{}",
            String::from_utf8_lossy(&done.stderr)
        );
    };
    simulate(dir.path(), std::path::Path::new("logs"));
    let logs: Vec<_> = std::fs::read_dir(dir.path().join("logs"))
        .expect("logs")
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(logs.len(), 1);
    // The same session as from the checkout, where the file is read: the built-in copy is it.
    let here = tempfile::tempdir().expect("tmp");
    simulate(&crate::util::repo(), here.path());
    let from_file = std::fs::read(here.path().join(logs[0].file_name())).expect("same name");
    assert_eq!(std::fs::read(logs[0].path()).expect("log"), from_file);
    // A world that is neither a file nor a shipped one names the path and the built-in ones.
    let out = run(
        dir.path(),
        &[
            "simulate",
            "--world",
            "my/world.toml",
            "--duration",
            "1s",
            "--out",
            "logs",
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("my/world.toml") && err.contains("office.toml"),
        "{err}"
    );
}

/// `sim::run` simulates sessions side by side: the files and their order are the same on every
/// run, whatever thread finished first.
#[test]
fn sessions_simulated_in_parallel_give_the_same_files_in_session_order() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = sim::SimConfig {
        sessions: 5,
        ..short_config(13, 0.5)
    };
    let runs: Vec<Vec<(String, Vec<u8>)>> = ["a", "b"]
        .iter()
        .map(|d| {
            let out = dir.path().join(d);
            let r = sim::run(&cfg, &out, &|_, _| {}).expect("simulate");
            r.files
                .iter()
                .map(|f| {
                    let p = std::path::Path::new(f);
                    let name = p.file_name().expect("name").to_string_lossy().into_owned();
                    (name, std::fs::read(p).expect("log"))
                })
                .collect()
        })
        .collect();
    assert_eq!(runs[0].len(), 5);
    let names: Vec<&String> = runs[0].iter().map(|f| &f.0).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted, "files listed in session order");
    assert!(runs[0] == runs[1], "the same bytes on both runs");
}
