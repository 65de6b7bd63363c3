//! Shared helpers: short simulated sessions and the Python reference readers.

use sogm::sim::{self, Scenario, SimConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn short_config(seed: u64, seconds: f64) -> SimConfig {
    SimConfig {
        world: repo().join("pipelines/worlds/office.toml"),
        scenario: Scenario::Mixed,
        actors: 12,
        duration_s: seconds,
        seed,
        sessions: 1,
        ..SimConfig::default()
    }
}

/// Simulates and writes one session; returns the session and its file.
pub fn write_session(cfg: &SimConfig, dir: &Path) -> (sim::Session, PathBuf) {
    let world = sim::world::World::load(&cfg.world).expect("world");
    let s = sim::simulate(cfg, &world, 0).expect("simulate");
    let path = dir.join(format!("{}.mcap", s.name));
    sim::record::write_mcap(&s, cfg, &path).expect("write");
    (s, path)
}

/// Runs the `sogm` binary with `--json` from the repository root: exit code, the JSON on
/// stdout (Null when there is none) and stderr.
pub fn sogm_status(wh: &Path, args: &[&str]) -> (i32, serde_json::Value, String) {
    let out = sogm_command(wh, args).output().expect("run sogm");
    (
        out.status.code().unwrap_or(-1),
        serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Starts the `sogm` binary with `--json` in the background, stdout and stderr captured.
pub fn spawn_sogm(wh: &Path, args: &[&str]) -> std::process::Child {
    sogm_command(wh, args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn sogm")
}

/// The `sogm` command line with `--json` and `--warehouse wh`, run from the repository root.
pub fn sogm_command(wh: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sogm"));
    c.current_dir(repo())
        .arg("--json")
        .arg("--warehouse")
        .arg(wh)
        .args(args);
    c
}

/// `sogm_status` for a command that must succeed: its JSON.
pub fn sogm(wh: &Path, args: &[&str]) -> serde_json::Value {
    let (code, v, err) = sogm_status(wh, args);
    assert_eq!(code, 0, "sogm {args:?}: {err}");
    v
}

/// Runs a script of tests/python and parses its JSON output.
pub fn python(script: &str, args: &[&str]) -> serde_json::Value {
    python_env(script, args, &[])
}

/// `python` with extra environment variables.
pub fn python_env(script: &str, args: &[&str], env: &[(&str, String)]) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(repo().join("tests/python").join(script))
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .output()
        .expect("python3 must be installed (.ci/run installs tests/python/requirements.txt)");
    assert!(
        out.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json from python")
}

pub fn real_data() -> PathBuf {
    repo().join("../shared/data/real")
}

/// Simulates one session, ingests it (checking it is clean) and annotates it into a warehouse
/// under `dir`.
pub fn annotated_warehouse(
    cfg: &SimConfig,
    dir: &Path,
) -> (sim::Session, sogm::warehouse::Warehouse) {
    let (s, log) = write_session(cfg, dir);
    let wh = sogm::warehouse::Warehouse::open(&dir.join("wh")).expect("warehouse");
    let r = sogm::ingest::ingest(&wh, &[log], &sogm::ingest::IngestOptions::default(), &|| {})
        .expect("sessions readable");
    assert_eq!(r[0].status, sogm::ingest::InputStatus::Clean, "{r:?}");
    sogm::annotate::annotate(
        &wh,
        &sogm::slam::SlamConfig::default(),
        &sogm::annotate::AnnotateConfig::default(),
        &|_, _, _| {},
    )
    .expect("annotate");
    (s, wh)
}

/// The (stage, status) pairs of a run's keyed stages; the reports, rewritten on every run
/// ("written"), are left out.
pub fn keyed_statuses(stages: &[serde_json::Value]) -> Vec<(String, String)> {
    stages
        .iter()
        .filter(|s| s["status"] != "written")
        .map(|s| {
            (
                s["stage"].as_str().unwrap_or("").to_string(),
                s["status"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect()
}

/// A nightly pipeline that trains two one-sample epochs, written into `dir`.
pub fn tiny_nightly(dir: &Path) -> PathBuf {
    let path = dir.join("nightly.toml");
    std::fs::write(
        &path,
        "name = \"n\"\n[slam]\nodometry_topic = \"/odom\"\n\
         [train]\nepochs = 2\nval_every = 2\nsteps_per_epoch = 1\nbatch = 1\nbatch_points = 0\nseed = 1\n[nightly]\n",
    )
    .expect("write pipeline");
    path
}

/// An inbox folder with one 7-second session per seed.
pub fn inbox(dir: &Path, seeds: &[u64]) -> String {
    std::fs::create_dir_all(dir).expect("inbox");
    for s in seeds {
        write_session(&short_config(*s, 7.0), dir);
    }
    dir.to_str().expect("utf8").to_string()
}

/// Every stage of a `sogm run` but the nightly report was skipped.
pub fn assert_skipped_but_nightly(run: &serde_json::Value) {
    let st = keyed_statuses(run["stages"].as_array().expect("stages"));
    assert!(
        st.iter()
            .filter(|(s, _)| s != "nightly")
            .all(|(_, status)| status == "skipped"),
        "{st:?}"
    );
}
