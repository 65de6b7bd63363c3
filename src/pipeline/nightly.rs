//! The nightly job's model stages (`sogm run pipelines/nightly.toml --inbox DIR`): once the
//! inbox is ingested, annotated incrementally and cached by `pipeline::run`, fine-tune the
//! champion on every training session, evaluate candidate and champion on the same fixed
//! validation sessions, promote the candidate only if its AP_tot is higher, and write a report
//! of what changed (sessions, frames relabelled per class, metrics before and after).
//!
//! The champion is whatever the `champion` alias names (`sogm models`); the first night, with
//! none, trains from scratch and promotes that model.

use super::runner::{Dataset, Observer, RunError, Runner};
use super::stages;
use crate::annotate::AnnotateReport;
use crate::eval::sogm::SogmEval;
use crate::ingest::{InputReport, InputStatus};
use crate::pipeline::{NightlyConfig, Pipeline};
use crate::warehouse::Warehouse;
use crate::warehouse::registry::{self, ModelCard};
use serde::Deserialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// What this run's ingest and annotate stages did (empty when they were skipped).
#[derive(Default)]
pub struct Arrivals {
    pub files: Vec<InputReport>,
    pub annotate: Option<AnnotateReport>,
}

/// Scores of the model predictor in an eval result.
fn scores(ev: &SogmEval) -> Value {
    let m = ev.model();
    json!({ "ap_tot": m.map(|m| m.ap_tot), "ap_1s": m.map(|m| m.ap_1s), "ap_2s": m.map(|m| m.ap_2s), "mse": m.map(|m| m.mse), "frames": ev.frames })
}

/// Runs the nightly model stages after `run`'s data stages; returns the nightly report (also
/// written under `<warehouse>/reports/nightly/`).
pub fn finish(
    st: &mut Runner<'_>,
    p: &Pipeline,
    cfg: &NightlyConfig,
    data: &BTreeMap<String, String>,
    sessions: &[String],
    arrivals: &Arrivals,
) -> Result<Value, RunError> {
    let wh = st.wh;
    let root = wh.root();
    wh.fetch(registry::ALIASES_FILE)?;
    let champion = registry::aliases(wh.files_dir())?
        .0
        .get("champion")
        .filter(|id| {
            wh.has_file(&format!("models/{id}/checkpoint.safetensors"))
                .unwrap_or(false)
        })
        .cloned();
    // Named under the root, which on an object store is the bucket: the train stage's key
    // records this name, and it reads a local copy (`Warehouse::local`).
    let champion_dir = champion.as_ref().map(|id| root.join("models").join(id));
    let card = match &champion {
        Some(id) => ModelCard::read(&wh.fetch(&format!("models/{id}"))?)?,
        None => None,
    };
    let mut train_cfg = p.train.clone();
    // Fixed validation sessions: the file's, else the champion's own, so that before and after
    // are measured on the same frames however many sessions arrive.
    train_cfg.val_session_ids = match (&card, &champion_dir) {
        (Some(c), Some(dir)) if cfg.val_session_ids.is_empty() => {
            stages::train::Params::deserialize(&c.params)
                .map_err(|e| {
                    RunError::io(
                        &dir.join(ModelCard::FILE),
                        format!(
                            "the champion's parameters do not read as a train stage's ({e}): set [nightly] val_session_ids"
                        ),
                    )
                })?
                .val_sessions
        }
        _ => cfg.val_session_ids.clone(),
    };
    train_cfg.init_from = champion_dir;
    let crate::train::Split {
        train: train_s,
        select: select_s,
        val: val_s,
    } = crate::train::split(sessions, &train_cfg)?;
    if val_s.is_empty() {
        return Err(RunError::Usage(format!(
            "nightly: no validation session (only {} annotated): set [nightly] val_session_ids or ingest more sessions",
            sessions.len()
        )));
    }

    let mut report = json!({
        "stage": "nightly",
        "sessions_added": arrivals.files.iter().filter(|f| matches!(f.status, InputStatus::Clean | InputStatus::Lossy)).filter_map(|f| f.session_id.clone()).collect::<Vec<_>>(),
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
    let unchanged = card.as_ref().is_some_and(|c| c.dataset == *data);
    if unchanged {
        st.obs
            .log("nightly: no new data since the champion was trained: nothing to fine-tune");
        report["decision"] = json!("unchanged");
        report["champion_after"] = json!(champion);
        return write(wh, st.obs, report);
    }

    let ds = Dataset {
        versions: data,
        train: &train_s,
        select: &select_s,
        val: &val_s,
    };
    let Some(candidate) = stages::train::run(st, p, &train_cfg, &ds)? else {
        report["decision"] = json!("no_samples");
        report["champion_after"] = json!(champion);
        return write(wh, st.obs, report);
    };
    let after = stages::eval::run(st, p, &candidate, &ds)?;
    let before = match &champion {
        Some(ch) => Some(stages::eval::run(st, p, ch, &ds)?),
        None => None,
    };
    let (a, b) = (
        after.ap_tot("model"),
        before.as_ref().and_then(|ev| ev.ap_tot("model")),
    );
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
    let params = promote_params(cfg.min_gain, &val_s, a, b);
    let promoted = stages::promote::run(st, &candidate, better, &reason, params, inputs)?;
    report["candidate"] = json!(candidate);
    report["before"] = before.as_ref().map(scores).unwrap_or(Value::Null);
    report["after"] = scores(&after);
    report["decision"] = json!(if promoted { "promoted" } else { "kept" });
    report["reason"] = json!(reason);
    report["champion_after"] = json!(registry::aliases(wh.files_dir())?.0.get("champion"));
    write(wh, st.obs, report)
}

/// Writes the report as `reports/nightly/<time>.json` and `.md` (and `latest.*`), prints the
/// Markdown to stderr, and returns the JSON with the paths added.
fn write(wh: &Warehouse, obs: &dyn Observer, mut report: Value) -> Result<Value, RunError> {
    let dir = wh.files_dir().join("reports").join("nightly");
    std::fs::create_dir_all(&dir).map_err(|e| RunError::io(&dir, e))?;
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
        super::runner::write_atomic(path, &text)?;
    }
    wh.publish("reports/nightly")?;
    obs.log(&md);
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
        if f["status"] != InputStatus::Clean.as_str() {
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

/// The promote stage's parameters. The two scores enter as text at 6 decimals: on a night with
/// nothing new, the evaluations are skipped and their results read back from their JSON records,
/// and serde_json's default float parsing can land one ulp off the value first computed (it does
/// for about one value in seven), which would give the promotion a new key and rerun it.
fn promote_params(min_gain: f64, val: &[String], a: Option<f64>, b: Option<f64>) -> Value {
    let fixed = |v: Option<f64>| v.map(|v| format!("{v:.6}"));
    json!({ "min_gain": min_gain, "val_sessions": val, "candidate_ap_tot": fixed(a), "champion_ap_tot": fixed(b) })
}

/// Two scores with as many decimals (2 to 6) as it takes to tell them apart, so that a decision
/// never reads "0.00 beats 0.00".
pub(crate) fn distinct(a: f64, b: f64) -> (String, String) {
    let mut d = 2;
    while d < 6 && format!("{a:.d$}") == format!("{b:.d$}") {
        d += 1;
    }
    (format!("{a:.d$}"), format!("{b:.d$}"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_score_read_back_from_json_keys_the_promotion_as_the_computed_one() {
        // Values whose JSON text serde_json parses back one ulp off: the key must not see it.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut off = 0;
        for _ in 0..2000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let v = (x % 1_000_000_000) as f64 / 3e7;
            let back: f64 =
                serde_json::from_str(&serde_json::to_string(&v).expect("text")).expect("a float");
            off += usize::from(back != v);
            let val = ["s".to_string()];
            assert_eq!(
                super::promote_params(0.0, &val, Some(v), Some(1.5)),
                super::promote_params(0.0, &val, Some(back), Some(1.5)),
            );
        }
        assert!(
            off > 0,
            "no value parsed back off: the test no longer tests the cause"
        );
    }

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
