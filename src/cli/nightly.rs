//! `sogm bench nightly`: the nightly job timed night after night on growing inboxes (the job
//! itself is `pipeline::nightly`).

use crate::warehouse::Warehouse;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// The nightly pipeline file.
    #[arg(long, default_value = "pipelines/nightly.toml")]
    pipeline: std::path::PathBuf,
    #[command(flatten)]
    s: super::simulate::BenchSessions,
}

/// Runs this binary with `args` against `wh`: its JSON and the wall time.
fn timed(wh: &Path, args: &[&str]) -> anyhow::Result<(Value, f64)> {
    let exe = std::env::current_exe()?;
    let t0 = std::time::Instant::now();
    let out = std::process::Command::new(exe)
        .arg("--json")
        .arg("--warehouse")
        .arg(wh)
        .args(args)
        .stderr(std::process::Stdio::inherit())
        .output()?;
    let secs = t0.elapsed().as_secs_f64();
    if !out.status.success() {
        anyhow::bail!("sogm {args:?} failed ({})", out.status);
    }
    Ok((serde_json::from_slice(&out.stdout)?, secs))
}

/// The nightly job on N old sessions plus one new one, against ingesting and annotating that
/// one session alone in an empty warehouse (issue goal: at most 1.5x).
pub(crate) fn bench(ctx: &super::Ctx, a: BenchArgs) -> anyhow::Result<super::Outcome> {
    let dir = std::env::temp_dir().join(format!("sogm-bench-nightly-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pipeline = a.pipeline;
    let a = a.s;
    let files = a.simulate(&dir)?;
    let (old, new) = (dir.join("old"), dir.join("new"));
    std::fs::create_dir_all(&old)?;
    std::fs::create_dir_all(&new)?;
    for (i, f) in files.iter().enumerate() {
        let to = if i + 1 == files.len() { &new } else { &old };
        let name = f
            .file_name()
            .ok_or_else(|| anyhow::anyhow!("{}: no file name", f.display()))?;
        std::fs::rename(f, to.join(name))?;
    }
    let pipe = pipeline.to_string_lossy().into_owned();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let wh = dir.join("wh");
    eprintln!(
        "bench nightly: the first night on {} sessions (not timed) ...",
        a.sessions
    );
    timed(&wh, &["run", &pipe, "--inbox", &s(&old)])?;
    eprintln!("bench nightly: one new session ...");
    let (night, t_night) = timed(&wh, &["run", &pipe, "--inbox", &s(&new)])?;
    let alone = dir.join("alone");
    eprintln!("bench nightly: that session alone ...");
    let (_, t_ingest) = timed(&alone, &["ingest", &s(&new)])?;
    let (_, t_annotate) = timed(&alone, &["annotate", "--pipeline", &pipe])?;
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
    let v = json!({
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
    super::emit(ctx, &v, || {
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
        t
    });
    Ok(super::Outcome::Ok)
}

fn stage_field(run: &Value, key: &str) -> Value {
    run["stages"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|s| s["stage"] == "nightly")
        .map(|s| s[key].clone())
        .unwrap_or(Value::Null)
}
