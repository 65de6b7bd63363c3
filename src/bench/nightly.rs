//! `sogm bench nightly`: the nightly job (`pipeline::nightly`) on N old sessions plus one new
//! one, against ingesting and annotating that one session alone in an empty warehouse (issue
//! goal: at most 1.5x). Every step runs the binary, so the times are of the whole process,
//! start-up included.

use super::sim::Sessions;
use super::{BenchError, Measured, Progress};
use crate::warehouse::Warehouse;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub struct NightlyOptions {
    /// The `sogm` binary the steps run.
    pub exe: PathBuf,
    /// The nightly pipeline file.
    pub pipeline: PathBuf,
    pub sessions: Sessions,
}

/// Runs `exe` with `args` against `wh`: its JSON and the wall time.
fn timed(exe: &Path, wh: &Path, args: &[&str]) -> Result<(Value, f64), BenchError> {
    let t0 = std::time::Instant::now();
    let out = std::process::Command::new(exe)
        .arg("--json")
        .arg("--warehouse")
        .arg(wh)
        .args(args)
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(super::io(exe))?;
    let secs = t0.elapsed().as_secs_f64();
    if !out.status.success() {
        return Err(BenchError::Failed(format!(
            "sogm {args:?} failed ({})",
            out.status
        )));
    }
    Ok((serde_json::from_slice(&out.stdout)?, secs))
}

pub fn run(o: &NightlyOptions, progress: Progress) -> Result<Measured, BenchError> {
    let dir = super::scratch("nightly");
    let _ = std::fs::remove_dir_all(&dir);
    let a = &o.sessions;
    let files = a.simulate(&dir, progress)?;
    let (old, new) = (dir.join("old"), dir.join("new"));
    std::fs::create_dir_all(&old).map_err(super::io(&old))?;
    std::fs::create_dir_all(&new).map_err(super::io(&new))?;
    for (i, f) in files.iter().enumerate() {
        let to = if i + 1 == files.len() { &new } else { &old };
        let name = f
            .file_name()
            .ok_or_else(|| BenchError::Failed(format!("{}: no file name", f.display())))?;
        std::fs::rename(f, to.join(name)).map_err(super::io(f))?;
    }
    let pipe = o.pipeline.to_string_lossy().into_owned();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let (exe, wh) = (&o.exe, dir.join("wh"));
    eprintln!(
        "bench nightly: the first night on {} sessions (not timed) ...",
        a.sessions
    );
    timed(exe, &wh, &["run", &pipe, "--inbox", &s(&old)])?;
    eprintln!("bench nightly: one new session ...");
    let (night, t_night) = timed(exe, &wh, &["run", &pipe, "--inbox", &s(&new)])?;
    let alone = dir.join("alone");
    eprintln!("bench nightly: that session alone ...");
    let (_, t_ingest) = timed(exe, &alone, &["ingest", &s(&new)])?;
    let (_, t_annotate) = timed(exe, &alone, &["annotate", "--pipeline", &pipe])?;
    // Seconds per stage of the timed night, from the runs table.
    let ids: Vec<&str> = night["stages"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|st| st["run_id"].as_str())
        .collect();
    let runs = crate::pipeline::lineage::runs(&Warehouse::open(&wh)?)?;
    let mut per_stage: BTreeMap<String, f64> = BTreeMap::new();
    for r in runs.iter().filter(|r| ids.contains(&r.run_id.as_str())) {
        *per_stage.entry(r.stage.clone()).or_default() += r.seconds;
    }
    let _ = std::fs::remove_dir_all(&dir);
    let t_alone = t_ingest + t_annotate;
    let data: f64 = ["ingest", "annotate", "cache"]
        .iter()
        .filter_map(|k| per_stage.get(*k))
        .sum();
    let json = json!({
        "sessions": a.sessions,
        "duration": a.duration,
        "nightly_s": t_night,
        "per_stage_s": per_stage,
        "alone_ingest_s": t_ingest,
        "alone_annotate_s": t_annotate,
        "alone_s": t_alone,
        "nightly_over_alone": t_night / t_alone.max(1e-9),
        "data_stages_over_alone": data / t_alone.max(1e-9),
        "decision": stage_field(&night, "decision"),
    });
    let mut t = String::from("| what | seconds |\n|---|---|\n");
    let _ = writeln!(
        t,
        "| nightly run, {} old sessions + 1 new ({} each), whole process | {t_night:.1} |",
        a.sessions, a.duration
    );
    for (k, secs) in &per_stage {
        let _ = writeln!(t, "| - stage {k} | {secs:.1} |");
    }
    let _ = writeln!(
        t,
        "| ingest + annotate the new session alone, empty warehouse | {t_alone:.1} |"
    );
    let _ = writeln!(
        t,
        "| nightly / alone | {:.2} |",
        t_night / t_alone.max(1e-9)
    );
    let _ = writeln!(
        t,
        "| data stages (ingest, annotate, cache) / alone | {:.2} |",
        data / t_alone.max(1e-9)
    );
    Ok(Measured { json, table: t })
}

/// `key` of the night's `nightly` stage (its promotion decision), or null.
fn stage_field(run: &Value, key: &str) -> Value {
    run["stages"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|s| s["stage"] == "nightly")
        .map(|s| s[key].clone())
        .unwrap_or(Value::Null)
}
