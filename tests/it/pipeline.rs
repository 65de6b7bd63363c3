//! Pipeline stages, their keys and the `runs` table, through the `sogm` binary.

use crate::util;
use serde_json::Value;
use std::path::Path;

fn sogm(wh: &Path, args: &[&str]) -> Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sogm"))
        .arg("--json")
        .arg("--warehouse")
        .arg(wh)
        .args(args)
        .output()
        .expect("run sogm");
    assert!(
        out.status.success(),
        "sogm {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON value on stdout")
}

/// The keyed stages' statuses (reports, rewritten on every run, are checked apart).
fn statuses(run: &Value) -> Vec<(String, String)> {
    run["stages"]
        .as_array()
        .expect("stages")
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

#[test]
fn an_unchanged_pipeline_is_skipped_and_a_new_session_reruns_what_depends_on_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = dir.path().join("p.toml");
    let world = util::repo().join("pipelines/worlds/office.toml");
    let text = format!(
        "name = \"t\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 10\nduration_s = 7.0\nseed = 3\nsessions = 2\n\
         [train]\nepochs = 1\nsteps_per_epoch = 2\nbatch = 1\nbatch_points = 0\nseed = 1\n",
        dir.path().join("logs"),
        world
    );
    std::fs::write(&pipeline, text).expect("write pipeline");
    let p = pipeline.to_str().expect("utf8 path");

    let first = sogm(&wh, &["run", p]);
    let all_ran: Vec<(String, String)> =
        ["simulate", "ingest", "annotate", "cache", "train", "eval"]
            .iter()
            .map(|s| (s.to_string(), "ran".to_string()))
            .collect();
    assert_eq!(
        statuses(&first),
        all_ran,
        "a fresh warehouse runs every stage"
    );

    let report = first["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .find(|s| s["stage"] == "report")
        .expect("a report stage");
    let md =
        std::fs::read_to_string(report["markdown"].as_str().expect("path")).expect("report.md");
    assert!(md.contains("| model |"), "{md}");

    let again = sogm(&wh, &["run", p]);
    assert!(
        statuses(&again).iter().all(|(_, st)| st == "skipped"),
        "nothing changed, nothing reruns: {:?}",
        statuses(&again)
    );
    // A skipped stage names the run it reuses, which has the same key.
    let runs = sogm(&wh, &["runs"]);
    let runs = runs.as_array().expect("runs");
    for s in again["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .filter(|s| s["stage"] != "report")
    {
        let same = runs
            .iter()
            .find(|r| r["run_id"] == s["same_as"])
            .expect("the reused run is recorded");
        assert_eq!(same["key"], s["key"]);
    }

    // One new session through an inbox: every stage after ingest depends on it.
    let inbox = dir.path().join("inbox");
    std::fs::create_dir_all(&inbox).expect("inbox");
    util::write_session(&util::short_config(11, 7.0), &inbox);
    let third = sogm(&wh, &["run", p, "--inbox", inbox.to_str().expect("utf8")]);
    let ran: Vec<String> = statuses(&third)
        .into_iter()
        .filter(|(_, st)| st == "ran")
        .map(|(s, _)| s)
        .collect();
    assert_eq!(ran, ["ingest", "annotate", "cache", "train", "eval"]);
    let sessions = sogm(&wh, &["sessions"]);
    assert_eq!(sessions.as_array().map(Vec::len), Some(3));

    // The new model's lineage reaches back through the stages that made its data.
    let train = third["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .find(|s| s["stage"] == "train")
        .expect("train")
        .clone();
    let model = train["result"]["model"]
        .as_str()
        .expect("model folder")
        .to_string();
    let eval = third["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .find(|s| s["stage"] == "eval")
        .expect("eval")
        .clone();
    assert_eq!(
        train["result"]["train"]["epochs"][0]["val_ap_tot"],
        eval["result"]["predictors"]["model"]["ap_tot"],
        "validation after the epoch scores the model as eval does: {eval}"
    );
    assert!(
        wh.join("models").join(&model).join("lineage.json").exists(),
        "the model folder says where it came from"
    );
    let dot = dir.path().join("l.dot");
    let g = sogm(
        &wh,
        &["lineage", &model, "--dot", dot.to_str().expect("utf8")],
    );
    let stages: Vec<&str> = g["runs"]
        .as_array()
        .expect("runs")
        .iter()
        .filter_map(|r| r["stage"].as_str())
        .collect();
    for s in ["train", "cache", "annotate", "ingest"] {
        assert!(
            stages.contains(&s),
            "lineage of the model includes {s}: {stages:?}"
        );
    }
    let labels_read = g["runs"]
        .as_array()
        .expect("runs")
        .iter()
        .find(|r| r["stage"] == "train")
        .expect("train")["inputs"]["labels"]
        .clone();
    let annotate = g["runs"]
        .as_array()
        .expect("runs")
        .iter()
        .find(|r| r["stage"] == "annotate")
        .expect("annotate");
    assert_eq!(
        annotate["outputs"]["labels"], labels_read,
        "the annotate run in the lineage wrote the labels version training read"
    );
    assert!(
        std::fs::read_to_string(&dot)
            .expect("dot")
            .starts_with("digraph lineage")
    );

    // The registry lists both models with their scores; promoting one makes it the champion
    // every --model argument accepts.
    let models = sogm(&wh, &["models"]);
    let models = models.as_array().expect("models");
    assert_eq!(models.len(), 2, "{models:?}");
    // (AP_tot itself is undefined here: 7 s sessions leave the validation frames without a
    // dynamic cell at every step.)
    assert!(
        models.iter().all(|m| m["dataset"].is_object()
            && wh
                .join("reports")
                .join(m["id"].as_str().unwrap_or(""))
                .join("eval.json")
                .exists()),
        "{models:?}"
    );
    let promoted = sogm(
        &wh,
        &[
            "models",
            "promote",
            &model[..6],
            "--alias",
            "champion",
            "--reason",
            "test",
        ],
    );
    assert_eq!(promoted["model"], model.as_str());
    let listed = sogm(&wh, &["models"]);
    let champion: Vec<&Value> = listed
        .as_array()
        .expect("models")
        .iter()
        .filter(|m| {
            m["aliases"]
                .as_array()
                .is_some_and(|a| a.iter().any(|x| x == "champion"))
        })
        .collect();
    assert_eq!(champion.len(), 1);
    assert_eq!(champion[0]["id"], model.as_str());
    let ev = sogm(&wh, &["eval", "sogm", "--model", "champion"]);
    assert_eq!(
        ev["ap_tot"], eval["result"]["predictors"]["model"]["ap_tot"],
        "the champion is the model the pipeline evaluated"
    );
}

#[test]
fn ablation_rows_train_and_evaluate_once_each_and_rerun_from_their_keys() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = dir.path().join("a.toml");
    let world = util::repo().join("pipelines/worlds/office.toml");
    let text = format!(
        "name = \"abl\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 10\nduration_s = 7.0\nseed = 5\nsessions = 2\n\
         [train]\nepochs = 3\nsteps_per_epoch = 2\nbatch = 1\nbatch_points = 0\nseed = 1\n[quick]\nepochs = 1\nsteps_per_epoch = 1\n\
         [[ablation]]\nname = \"No Mask\"\nmask = \"none\"\n[[ablation]]\nname = \"2D-only\"\nkpconv = false\n",
        dir.path().join("logs"),
        world
    );
    std::fs::write(&pipeline, text).expect("write pipeline");
    let p = pipeline.to_str().expect("utf8 path");
    let first = sogm(&wh, &["run", p, "--quick"]);
    let trains: Vec<(String, String)> = statuses(&first)
        .into_iter()
        .filter(|(s, _)| s == "train")
        .collect();
    assert_eq!(
        trains.len(),
        3,
        "the base and two rows: {:?}",
        statuses(&first)
    );
    let table = first["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .find(|s| s["stage"] == "ablation_report")
        .expect("ablation report")
        .clone();
    let names: Vec<&str> = table["rows"]
        .as_array()
        .expect("rows")
        .iter()
        .filter_map(|r| r["name"].as_str())
        .collect();
    assert_eq!(names, ["base [train]", "No Mask", "2D-only"]);
    let md = std::fs::read_to_string(table["markdown"].as_str().expect("path")).expect("report");
    assert!(
        md.contains("| No Mask |") && md.contains("| baseline: static |"),
        "{md}"
    );
    // Row models are stored with their settings: the 2D-only one has no back-end.
    let models = sogm(&wh, &["models"]);
    assert_eq!(
        models
            .as_array()
            .map(|m| m.iter().filter(|m| m["kpconv"] == false).count()),
        Some(1)
    );
    // Again: every row's training and evaluation comes from its key, with the same metrics.
    let again = sogm(&wh, &["run", p, "--quick"]);
    assert!(
        statuses(&again).iter().all(|(_, st)| st == "skipped"),
        "{:?}",
        statuses(&again)
    );
    let again_table = again["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .find(|s| s["stage"] == "ablation_report")
        .expect("ablation report")
        .clone();
    assert_eq!(table["rows"], again_table["rows"]);
}
