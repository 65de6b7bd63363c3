//! The nightly job's model stages (`sogm run pipelines/nightly.toml --inbox DIR`): once the
//! inbox is ingested, annotated incrementally and cached by `run`, fine-tune the champion on
//! every training session, evaluate candidate and champion on the same fixed validation
//! sessions, promote the candidate only if its AP_tot is higher, and write a report of what
//! changed (sessions, frames relabelled per class, metrics before and after).
//!
//! The champion is whatever the `champion` alias names (`sogm models`); the first night, with
//! none, trains from scratch and promotes that model.

use super::run::{Dataset, Done, Stages, eval_model, train_model};
use crate::annotate::AnnotateReport;
use crate::ingest::InputReport;
use crate::pipeline::{NightlyConfig, Pipeline};
use crate::warehouse::Warehouse;
use crate::warehouse::registry;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// What this run's ingest and annotate stages did (empty when they were skipped).
#[derive(Default)]
pub(super) struct Arrivals {
    pub files: Vec<InputReport>,
    pub annotate: Option<AnnotateReport>,
}

/// Scores of the model predictor in an eval result.
fn scores(ev: &Value) -> Value {
    let m = &ev["predictors"]["model"];
    json!({ "ap_tot": m["ap_tot"], "ap_1s": m["ap_1s"], "ap_2s": m["ap_2s"], "mse": m["mse"], "frames": ev["frames"] })
}

/// Runs the nightly model stages after `run`'s data stages; returns the nightly report (also
/// written under `<warehouse>/reports/nightly/`).
pub(super) fn finish(
    st: &mut Stages<'_>,
    p: &Pipeline,
    cfg: &NightlyConfig,
    data: &BTreeMap<String, String>,
    sessions: &[String],
    arrivals: &Arrivals,
) -> anyhow::Result<Value> {
    let wh = st.wh;
    let root = wh.root();
    let champion = registry::aliases(root)?
        .0
        .get("champion")
        .filter(|id| {
            root.join("models")
                .join(id)
                .join("checkpoint.safetensors")
                .exists()
        })
        .cloned();
    let card = champion
        .as_ref()
        .and_then(|id| registry::read_json(&root.join("models").join(id).join("lineage.json")));
    // Fixed validation sessions: the file's, else the champion's own, so that before and after
    // are measured on the same frames however many sessions arrive.
    let champion_val: Vec<String> = card
        .as_ref()
        .and_then(|c| c["params"]["val_sessions"].as_array().cloned())
        .unwrap_or_default()
        .iter()
        .filter_map(|v| v.as_str().map(String::from))
        .collect();
    let mut train_cfg = p.train.clone();
    train_cfg.val_session_ids = if cfg.val_session_ids.is_empty() {
        champion_val
    } else {
        cfg.val_session_ids.clone()
    };
    train_cfg.init_from = champion.as_ref().map(|id| root.join("models").join(id));
    let crate::train::Split {
        train: train_s,
        select: select_s,
        val: val_s,
    } = crate::train::split(sessions, &train_cfg)?;
    if val_s.is_empty() {
        anyhow::bail!(
            "nightly: no validation session (only {} annotated): set [nightly] val_session_ids or ingest more sessions",
            sessions.len()
        );
    }

    let mut report = json!({
        "stage": "nightly",
        "sessions_added": arrivals.files.iter().filter(|f| f.status == "clean" || f.status == "lossy").filter_map(|f| f.session_id.clone()).collect::<Vec<_>>(),
        "files": arrivals.files.iter().map(|f| json!({ "path": f.path, "status": f.status, "session": f.session_id, "error": f.error })).collect::<Vec<_>>(),
        "labels": arrivals.annotate.as_ref().map(|a| json!({
            "sessions_annotated": a.added,
            "frames_labelled": a.frames_labelled,
            "frames_relabelled": a.frames_relabelled,
            "points_changed": a.points_changed,
            "permanent_points": a.permanent_points,
            "permanent_removed": a.permanent_removed,
        })),
        "train_sessions": train_s,
        "val_sessions": val_s,
        "champion_before": champion,
    });

    // Nothing new since the champion was trained: its data are these very table versions.
    let unchanged = card
        .as_ref()
        .is_some_and(|c| c["dataset"] == serde_json::to_value(data).unwrap_or_default());
    if unchanged {
        eprintln!("nightly: no new data since the champion was trained: nothing to fine-tune");
        report["decision"] = json!("unchanged");
        report["champion_after"] = json!(champion);
        return write(root, report);
    }

    let ds = Dataset {
        versions: data,
        train: &train_s,
        select: &select_s,
        val: &val_s,
    };
    let Some(candidate) = train_model(st, p, &train_cfg, &ds)? else {
        report["decision"] = json!("no_samples");
        report["champion_after"] = json!(champion);
        return write(root, report);
    };
    let after = eval_model(st, p, &candidate, &ds)?;
    let before = match &champion {
        Some(ch) => Some(eval_model(st, p, ch, &ds)?),
        None => None,
    };
    let ap = |ev: &Value| ev["predictors"]["model"]["ap_tot"].as_f64();
    let (a, b) = (ap(&after), before.as_ref().and_then(ap));
    // The first model becomes the champion whatever it scores (AP is undefined on validation
    // frames without people); after that, only a measured gain promotes.
    let better = match (a, b) {
        _ if champion.is_none() => true,
        (Some(a), Some(b)) => a > b + cfg.min_gain,
        _ => false,
    };
    let reason = match (a, b) {
        _ if champion.is_none() => "first model".to_string(),
        (Some(a), Some(b)) if better => {
            let (a, b) = distinct(a, b);
            format!("AP_tot {a} beats the champion's {b}")
        }
        (Some(a), Some(b)) => {
            let (a, b) = distinct(a, b);
            format!(
                "AP_tot {a} does not beat the champion's {b} by more than {}",
                cfg.min_gain
            )
        }
        _ => "no AP_tot to compare (no person in the validation frames?)".to_string(),
    };
    let mut inputs = data.clone();
    inputs.insert("candidate".into(), candidate.clone());
    inputs.insert("champion".into(), champion.clone().unwrap_or("-".into()));
    let params = json!({ "min_gain": cfg.min_gain, "val_sessions": val_s, "candidate_ap_tot": a, "champion_ap_tot": b });
    let cand = candidate.clone();
    let done = st.stage("promote", params, inputs, |rec| {
        registry::promote(root, &cand, "challenger", &reason)?;
        if better {
            registry::promote(root, &cand, "champion", &reason)?;
        }
        if let Some(id) = registry::aliases(root)?.0.get("champion") {
            rec.outputs.insert("alias.champion".into(), id.clone());
        }
        eprintln!(
            "promote: {} ({reason})",
            if better {
                format!("{cand} is the champion")
            } else {
                format!("{cand} is the challenger; the champion stays")
            }
        );
        Ok(json!({ "promoted": better, "reason": reason }))
    })?;
    let promoted = match done {
        Done::Ran(v) => v["promoted"].as_bool().unwrap_or(false),
        Done::Skipped(prev) => prev.detail["promoted"].as_bool().unwrap_or(false),
    };
    report["candidate"] = json!(candidate);
    report["before"] = before.as_ref().map(scores).unwrap_or(Value::Null);
    report["after"] = scores(&after);
    report["decision"] = json!(if promoted { "promoted" } else { "kept" });
    report["reason"] = json!(reason);
    report["champion_after"] = json!(registry::aliases(root)?.0.get("champion"));
    write(root, report)
}

/// Writes the report as `reports/nightly/<time>.json` and `.md` (and `latest.*`), prints the
/// Markdown to stderr, and returns the JSON with the paths added.
fn write(root: &Path, mut report: Value) -> anyhow::Result<Value> {
    let dir = root.join("reports").join("nightly");
    std::fs::create_dir_all(&dir)?;
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0);
    let md = markdown(&report);
    let json_path = dir.join(format!("{stamp}.json"));
    let md_path = dir.join(format!("{stamp}.md"));
    report["markdown"] = json!(md_path);
    report["json"] = json!(json_path);
    for (path, text) in [
        (&json_path, serde_json::to_string_pretty(&report)?),
        (&md_path, md.clone()),
        (
            &dir.join("latest.json"),
            serde_json::to_string_pretty(&report)?,
        ),
        (&dir.join("latest.md"), md.clone()),
    ] {
        let tmp = path.with_extension("partial");
        std::fs::write(&tmp, text)?;
        std::fs::rename(&tmp, path)?;
    }
    eprintln!("{md}");
    Ok(report)
}

/// Session ids of a JSON array, cut to their first 8 hex digits for reading.
fn short_ids(v: &Value) -> Vec<&str> {
    v.as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .map(|s| s.get(..8).unwrap_or(s))
        .collect()
}

fn markdown(r: &Value) -> String {
    let mut s = String::from("# Nightly report\n\n## What arrived\n\n");
    let added = short_ids(&r["sessions_added"]);
    let _ = writeln!(
        s,
        "- sessions ingested: {}",
        if added.is_empty() {
            "none".to_string()
        } else {
            added.join(", ")
        }
    );
    for f in r["files"].as_array().into_iter().flatten() {
        if f["status"] != "clean" {
            let _ = writeln!(
                s,
                "- {}: {} {}",
                f["path"].as_str().unwrap_or("?"),
                f["status"].as_str().unwrap_or("?"),
                f["error"].as_str().unwrap_or("")
            );
        }
    }
    s += "\n## Labels\n\n";
    match r["labels"].as_object() {
        None => s += "Annotation unchanged (skipped: no new input).\n",
        Some(l) => {
            let _ = writeln!(
                s,
                "- frames labelled for the first time: {}\n- frames relabelled: {}\n- permanent map: {} points, {} removed",
                l["frames_labelled"],
                l["frames_relabelled"],
                l["permanent_points"],
                l["permanent_removed"]
            );
            if let Some(pc) = l["points_changed"].as_object().filter(|m| !m.is_empty()) {
                s += "\n| class (new label) | points relabelled |\n|---|---|\n";
                for (k, v) in pc {
                    let _ = writeln!(s, "| {k} | {v} |");
                }
            }
        }
    }
    s += "\n## Model\n\n";
    let _ = writeln!(
        s,
        "Validation sessions (fixed): {}\n",
        short_ids(&r["val_sessions"]).join(", ")
    );
    let row = |name: &str, id: &Value, m: &Value| {
        let f = |k: &str| m[k].as_f64().map_or("-".into(), |v| format!("{v:.2}"));
        format!(
            "| {name} | {} | {} | {} | {} | {} |\n",
            id.as_str().unwrap_or("-"),
            f("ap_1s"),
            f("ap_2s"),
            f("ap_tot"),
            f("mse")
        )
    };
    if r["after"].is_object() {
        s += "| | model | AP 1 s | AP 2 s | AP_tot | MSE |\n|---|---|---|---|---|---|\n";
        if r["before"].is_object() {
            s += &row("champion (before)", &r["champion_before"], &r["before"]);
        }
        let what = if r["champion_before"].is_null() {
            "candidate (from scratch)"
        } else {
            "candidate (fine-tuned)"
        };
        s += &row(what, &r["candidate"], &r["after"]);
        s += "\n";
    }
    let _ = writeln!(
        s,
        "Decision: **{}**{}; champion now {}.",
        r["decision"].as_str().unwrap_or("?"),
        r["reason"]
            .as_str()
            .map_or(String::new(), |x| format!(" ({x})")),
        r["champion_after"].as_str().unwrap_or("none")
    );
    s
}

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

/// Two scores with as many decimals (2 to 6) as it takes to tell them apart, so that a decision
/// never reads "0.00 beats 0.00".
fn distinct(a: f64, b: f64) -> (String, String) {
    let mut d = 2;
    while d < 6 && format!("{a:.d$}") == format!("{b:.d$}") {
        d += 1;
    }
    (format!("{a:.d$}"), format!("{b:.d$}"))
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

#[cfg(test)]
mod tests {
    #[test]
    fn scores_that_round_alike_get_more_decimals() {
        assert_eq!(super::distinct(2.861, 1.42), ("2.86".into(), "1.42".into()));
        assert_eq!(
            super::distinct(0.0041, 0.0012),
            ("0.004".into(), "0.001".into())
        );
        assert_eq!(
            super::distinct(0.5, 0.5),
            ("0.500000".into(), "0.500000".into())
        );
    }
}
