//! Pipeline stages, their keys and the `runs` table, through the `sogm` binary.

use crate::util::{self, sogm};
use serde_json::Value;

/// The keyed stages' statuses (reports, rewritten on every run, are checked apart).
fn statuses(run: &Value) -> Vec<(String, String)> {
    util::keyed_statuses(run["stages"].as_array().expect("stages"))
}

#[test]
fn an_unchanged_pipeline_is_skipped_and_a_new_session_reruns_what_depends_on_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = dir.path().join("p.toml");
    let world = util::repo().join("pipelines/worlds/office.toml");
    let text = format!(
        "name = \"t\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 10\nduration_s = 7.0\nseed = 3\nsessions = 2\n\
         [train]\nepochs = 2\nval_every = 2\nsteps_per_epoch = 1\nbatch = 1\nbatch_points = 0\nseed = 1\n",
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

    let report = stage(&first, "report");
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

    // Compacting the small tables commits versions with the same rows: nothing reruns.
    let m = sogm(
        &wh,
        &["maintain", "--retention", "7d", "--compact-min-files", "2"],
    );
    assert!(
        m["compacted"]
            .as_array()
            .is_some_and(|c| c.iter().any(|c| c["table"] == "sessions")),
        "{m}"
    );
    let compacted = sogm(&wh, &["run", p]);
    assert!(
        statuses(&compacted).iter().all(|(_, st)| st == "skipped"),
        "a compaction changes no stage key: {:?}",
        statuses(&compacted)
    );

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
    let train = stage(&third, "train").clone();
    let model = train["result"]["model"]
        .as_str()
        .expect("model folder")
        .to_string();
    let eval = stage(&third, "eval").clone();
    // `val_every = 2`: the first epoch is not validated, the last always is.
    let epochs = &train["result"]["train"]["epochs"];
    assert!(epochs[0]["val_ap_tot"].is_null(), "{epochs}");
    assert_eq!(
        epochs[1]["val_ap_tot"], eval["result"]["predictors"]["model"]["ap_tot"],
        "validation after the last epoch scores the model as eval does: {eval}"
    );
    assert!(
        wh.join("models").join(&model).join("lineage.json").exists(),
        "the model folder says where it came from"
    );
    let dot = dir.path().join("l.dot");
    let png = dir.path().join("l.png");
    let g = sogm(
        &wh,
        &[
            "lineage",
            &model,
            "--dot",
            dot.to_str().expect("utf8"),
            "--png",
            png.to_str().expect("utf8"),
        ],
    );
    let picture = image::open(&png).expect("a lineage PNG").to_rgb8();
    assert!(picture.width() > 400 && picture.pixels().any(|p| p.0 != [255, 255, 255]));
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
    let train_inputs = g["runs"]
        .as_array()
        .expect("runs")
        .iter()
        .find(|r| r["stage"] == "train")
        .expect("train")["inputs"]
        .clone();
    // Samples are the raw points deskewed with the recorded poses, with their labels, and the
    // tracker input masks the permanent map: `sogm rerun` must pin every one of them.
    for t in [
        "lidar_frames",
        "permanent_map",
        "lidar_points",
        "labels",
        "poses",
    ] {
        assert!(
            train_inputs[t].is_string(),
            "the train stage records the {t} version it read: {train_inputs}"
        );
    }
    // Odometry and transforms are SLAM's inputs: after annotation no stage reads them.
    for t in ["odometry", "transforms"] {
        assert!(
            train_inputs.get(t).is_none(),
            "the train stage does not read {t}: {train_inputs}"
        );
    }
    let labels_read = train_inputs["labels"].clone();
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

    // `sogm rerun` reproduces the eval and train runs at the table versions they read.
    let r = sogm(&wh, &["rerun", eval["run_id"].as_str().expect("run id")]);
    assert_eq!(r["result"]["identical"], true, "{r}");
    let r = sogm(&wh, &["rerun", train["run_id"].as_str().expect("run id")]);
    let (a, b) = (
        r["result"]["last_loss_original"].as_f64().expect("loss"),
        r["result"]["last_loss_rerun"].as_f64().expect("loss"),
    );
    assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{r}");
    // The data stages too: each replays in a scratch warehouse holding the tables it read at
    // their versions, and writes byte-identical files, session by session. The annotate and
    // cache runs of the third night start from the state the first left.
    for (run, what) in [
        (&first, "simulate"),
        (&third, "ingest"),
        (&third, "annotate"),
        (&third, "cache"),
    ] {
        let id = stage(run, what)["run_id"]
            .as_str()
            .expect("run id")
            .to_string();
        let r = sogm(&wh, &["rerun", &id]);
        assert_eq!(r["result"]["identical"], true, "{what}: {r}");
        if what != "simulate" {
            let tables = r["result"]["tables"].as_object().expect("tables");
            assert!(
                tables.values().all(|t| t["sessions"].as_u64() > Some(0)),
                "{what} compared something: {r}"
            );
        }
    }
    let (code, _, err) = util::sogm_status(&wh, &["rerun", "nope"]);
    assert_eq!(code, 1);
    assert!(err.contains("sogm runs"), "{err}");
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
         [[ablation]]\nname = \"No Mask\"\nmask = \"none\"\n[[ablation]]\nname = \"2D-only\"\nkpconv = false\n\
         [behaviours]\nscenarios = [\"bounce\", \"flow\"]\nsessions = 2\nduration_s = 6.0\nactors = 8\nseed = 9\n\
         [heldout]\nworld = {:?}\nsessions = 1\nduration_s = 8.0\nactors = 25\nseed = 21\n",
        dir.path().join("logs"),
        world,
        util::repo().join("pipelines/worlds/hall.toml")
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
    let table = stage(&first, "ablation_report").clone();
    assert_eq!(
        row_names(&table, "name"),
        ["base [train]", "No Mask", "2D-only"]
    );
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
    let again_table = stage(&again, "ablation_report").clone();
    assert_eq!(table["rows"], again_table["rows"]);

    // The behaviour comparison: one sub-pipeline (own warehouse, sessions, model) per behaviour.
    let behaviours = stage(&first, "behaviour_report");
    assert_eq!(row_names(behaviours, "behaviour"), ["bounce", "flow"]);
    let md = std::fs::read_to_string(behaviours["markdown"].as_str().expect("path")).expect("md");
    assert!(
        md.contains("| bounce | model |") && md.contains("ap_flow.png"),
        "{md}"
    );
    assert!(wh.join("reports/behaviours-abl/ap_bounce.png").exists());
    assert_eq!(
        sogm(&wh.join("behaviours/flow"), &["sessions"])
            .as_array()
            .map(Vec::len),
        Some(2)
    );
    let nested = |run: &Value| -> Vec<String> {
        run["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .filter(|s| s["stage"] == "behaviour")
            .flat_map(|b| b["stages"].as_array().cloned().unwrap_or_default())
            .filter(|s| s["status"] != "written")
            .filter_map(|s| s["status"].as_str().map(String::from))
            .collect()
    };
    assert_eq!(nested(&first).len(), 12, "simulate to eval, twice");
    assert!(
        nested(&again).iter().all(|s| s == "skipped"),
        "{:?}",
        nested(&again)
    );
    assert_eq!(
        stage(&again, "behaviour_report")["rows"],
        behaviours["rows"]
    );

    // The held-out world: its own sessions in its own warehouse, every model scored there.
    let held = stage(&first, "heldout_report");
    assert_eq!(
        row_names(held, "name"),
        ["base [train]", "No Mask", "2D-only"]
    );
    let md = std::fs::read_to_string(held["markdown"].as_str().expect("path")).expect("md");
    assert!(
        md.contains("# Held-out world: hall")
            && md.contains("| baseline: static |")
            && md.contains("## The paper's orderings on these rows")
            && md.contains("| constant velocity above static (AP_tot) |"),
        "{md}"
    );
    let trained_on: Vec<String> = sogm(&wh, &["sessions"])
        .as_array()
        .expect("sessions")
        .iter()
        .filter_map(|s| s["session_id"].as_str().map(String::from))
        .collect();
    let held_sessions = sogm(&wh.join("heldout/hall"), &["sessions"]);
    let held_sessions: Vec<&str> = held_sessions
        .as_array()
        .expect("sessions")
        .iter()
        .filter_map(|s| s["session_id"].as_str())
        .collect();
    assert_eq!(held_sessions.len(), 1);
    assert!(
        held_sessions
            .iter()
            .all(|s| !trained_on.iter().any(|t| t == s)),
        "{held_sessions:?} vs {trained_on:?}"
    );
    let held_stages = |run: &Value| -> Vec<(String, String)> {
        stage(run, "heldout")["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .filter_map(|s| {
                Some((
                    s["stage"].as_str()?.to_string(),
                    s["status"].as_str()?.to_string(),
                ))
            })
            .filter(|(_, st)| st != "written")
            .collect()
    };
    let ran: Vec<String> = held_stages(&first).into_iter().map(|(s, _)| s).collect();
    assert_eq!(
        ran,
        [
            "simulate", "ingest", "annotate", "cache", "eval", "eval", "eval"
        ],
        "data stages once, one eval per model, no training"
    );
    assert!(held_stages(&again).iter().all(|(_, st)| st == "skipped"));
    assert_eq!(stage(&again, "heldout_report")["rows"], held["rows"]);
}

/// The `key` of every row of a table entry (`ablation_report`, `heldout_report`, ...).
fn row_names(table: &Value, key: &str) -> Vec<String> {
    table["rows"]
        .as_array()
        .expect("rows")
        .iter()
        .filter_map(|r| r[key].as_str().map(String::from))
        .collect()
}

/// The stage entry of `name` in a run's JSON (the last one, for stages that run twice).
fn stage<'a>(run: &'a Value, name: &str) -> &'a Value {
    run["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .rev()
        .find(|s| s["stage"] == name)
        .unwrap_or_else(|| panic!("no {name} stage in {run}"))
}

#[test]
fn the_nightly_job_fine_tunes_the_champion_and_promotes_only_on_a_gain() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = util::tiny_nightly(dir.path());
    let p = pipeline.to_str().expect("utf8");
    let inbox = |name: &str, seeds: &[u64]| util::inbox(&dir.path().join(name), seeds);

    // Night 1, no champion yet: a model from scratch becomes it.
    let first = sogm(&wh, &["run", p, "--inbox", &inbox("in1", &[21, 22])]);
    let n1 = stage(&first, "nightly");
    assert_eq!(n1["decision"], "promoted", "{n1}");
    assert_eq!(n1["reason"], "first model");
    assert_eq!(n1["champion_after"], n1["candidate"]);
    assert_eq!(n1["sessions_added"].as_array().map(Vec::len), Some(2));
    let champion = n1["candidate"].as_str().expect("candidate").to_string();
    let val = n1["val_sessions"].clone();
    assert_eq!(val.as_array().map(Vec::len), Some(1), "{n1}");

    // Night 2, one new session: it is ingested and labelled, the champion is fine-tuned and
    // both are scored on the same validation session.
    let second = sogm(&wh, &["run", p, "--inbox", &inbox("in2", &[23])]);
    let ran: Vec<String> = statuses(&second)
        .into_iter()
        .filter(|(_, st)| st == "ran")
        .map(|(s, _)| s)
        .collect();
    assert_eq!(
        ran,
        [
            "ingest", "annotate", "cache", "train", "eval", "eval", "promote"
        ]
    );
    let n2 = stage(&second, "nightly");
    assert_eq!(n2["sessions_added"].as_array().map(Vec::len), Some(1));
    assert!(n2["labels"]["frames_labelled"].as_u64() > Some(0), "{n2}");
    assert_eq!(n2["val_sessions"], val, "validation stays fixed");
    assert_eq!(n2["champion_before"], champion.as_str());
    let train = stage(&second, "train");
    let models = sogm(&wh, &["models"]);
    let cand = n2["candidate"].as_str().expect("candidate");
    assert_eq!(train["result"]["model"], cand);
    let entry = models
        .as_array()
        .expect("models")
        .iter()
        .find(|m| m["id"] == cand)
        .expect("the candidate is registered");
    assert_eq!(
        entry["parent"],
        champion.as_str(),
        "fine-tuned from the champion"
    );
    let (a, b) = (
        n2["after"]["ap_tot"].as_f64().expect("after"),
        n2["before"]["ap_tot"].as_f64().expect("before"),
    );
    assert_eq!(
        n2["decision"] == "promoted",
        a > b,
        "promoted exactly when AP_tot improves: {n2}"
    );
    let expected = if a > b { cand } else { champion.as_str() };
    assert_eq!(n2["champion_after"], expected);
    let md = std::fs::read_to_string(wh.join("reports/nightly/latest.md")).expect("report");
    assert!(
        md.contains("champion (before)") && md.contains("frames labelled"),
        "{md}"
    );

    // Night 3, nothing new: nothing reruns and nothing is fine-tuned.
    let third = sogm(
        &wh,
        &[
            "run",
            p,
            "--inbox",
            dir.path().join("in2").to_str().expect("utf8"),
        ],
    );
    util::assert_skipped_but_nightly(&third);
    if n2["decision"] == "promoted" {
        assert_eq!(stage(&third, "nightly")["decision"], "unchanged");
    }
}

#[test]
fn queries_read_pinned_versions_as_an_external_engine_does_and_snapshots_train() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = util::annotated_warehouse(&util::short_config(31, 7.0), dir.path());
    let root = wh.root().to_path_buf();
    let labels_v1 = wh
        .version(sogm::warehouse::Table::Labels)
        .expect("version")
        .expect("labels");
    let one = sogm::sim::SimConfig {
        seed: 32,
        ..util::short_config(32, 7.0)
    };
    let (_, log) = util::write_session(&one, dir.path());
    let r =
        sogm::ingest::ingest(&wh, &[log], &Default::default(), &|| {}).expect("sessions readable");
    assert_eq!(r[0].status, sogm::ingest::InputStatus::Clean);
    sogm::annotate::annotate(&wh, &Default::default(), &Default::default(), &|_, _, _| {})
        .expect("annotate");
    sogm::sogm::build_cache(&wh, &Default::default(), &|_, _, _| {}).expect("cache");
    drop(wh);

    let sql = "SELECT count(*) AS n, count(DISTINCT session_id) AS s FROM labels";
    let table = root.join("labels").display().to_string();
    for pin in [Some(labels_v1), None] {
        let mut args = vec!["query", sql];
        let at = pin.map(|v| format!("labels@{v}"));
        if let Some(at) = &at {
            args.extend(["--at", at]);
        }
        let ours = sogm(&root, &args);
        let v = pin.map(|v| v.to_string());
        let theirs = util::python(
            "delta_read.py",
            &std::iter::once(table.as_str())
                .chain(v.as_deref())
                .collect::<Vec<_>>(),
        );
        assert_eq!(ours[0]["n"], theirs["rows"], "rows at {pin:?}");
        assert_eq!(ours[0]["s"], theirs["sessions"], "sessions at {pin:?}");
        // A bare count(*) over a partitioned table: polars counts a union of scans through a
        // UInt128 sum (Cargo.toml, the polars features).
        let mut bare = vec!["query", "SELECT count(*) AS n FROM labels"];
        if let Some(at) = &at {
            bare.extend(["--at", at]);
        }
        assert_eq!(
            sogm(&root, &bare)[0]["n"],
            theirs["rows"],
            "count(*) at {pin:?}"
        );
    }
    let then = sogm(
        &root,
        &["query", sql, "--at", &format!("labels@{labels_v1}")],
    );
    assert_eq!(
        then[0]["s"], 1,
        "the pinned version predates the second session"
    );

    // CSV and the registry are there too; a bad query names the tables.
    let (code, _, err) = util::sogm_status(&root, &["query", "SELECT * FROM nope"]);
    assert_eq!(code, 1);
    assert!(err.contains("labels") && err.contains("models"), "{err}");

    // A frame selection becomes a snapshot that train accepts.
    let frames = sogm(
        &root,
        &[
            "query",
            "SELECT DISTINCT session_id, frame FROM frames_2d WHERE frame % 2 = 0",
        ],
    );
    let selected = frames.as_array().expect("rows").len();
    let saved = sogm(
        &root,
        &[
            "query",
            "SELECT session_id, frame FROM frames_2d WHERE frame % 2 = 0",
            "--save-as",
            "even",
        ],
    );
    assert_eq!(saved["frames"].as_u64(), Some(selected as u64));
    let (code, _, err) = util::sogm_status(
        &root,
        &[
            "query",
            "SELECT session_id FROM sessions",
            "--save-as",
            "even",
        ],
    );
    assert_eq!(code, 1, "snapshots are immutable");
    assert!(err.contains("already exists"), "{err}");
    let train = |out: &str, snapshot: Option<&str>| {
        let mut args = vec!["train", "--epochs", "1", "--steps", "1", "--batch", "1"];
        args.extend(["--batch-points", "0", "--out", out]);
        args.extend(snapshot.iter().flat_map(|s| ["--snapshot", *s]));
        sogm(&root, &args)
    };
    let m1 = dir.path().join("m1");
    let m2 = dir.path().join("m2");
    let whole = train(m1.to_str().expect("utf8"), None);
    let even = train(m2.to_str().expect("utf8"), Some("even"));
    let (w, e) = (
        whole["samples"].as_u64().expect("samples"),
        even["samples"].as_u64().expect("samples"),
    );
    assert!(e > 0 && e * 2 <= w + 2, "half the frames: {e} of {w}");
    assert_eq!(even["snapshot"], "even");
}

/// An inbox of short simulated sessions under `dir` and a pipeline file that trains a few
/// steps on them: (pipeline path, inbox path).
fn inbox_pipeline(
    dir: &std::path::Path,
    seeds: &[u64],
    seconds: f64,
    epochs: usize,
    steps: usize,
) -> (String, String) {
    let inbox = dir.join("inbox");
    std::fs::create_dir_all(&inbox).expect("inbox");
    for s in seeds {
        util::write_session(&util::short_config(*s, seconds), &inbox);
    }
    let pipeline = dir.join("p.toml");
    std::fs::write(
        &pipeline,
        format!("name = \"p\"\n[train]\nepochs = {epochs}\nsteps_per_epoch = {steps}\nbatch = 1\nbatch_points = 0\nseed = 1\n"),
    )
    .expect("write pipeline");
    let s = |p: std::path::PathBuf| p.to_str().expect("utf8").to_string();
    (s(pipeline), s(inbox))
}

/// What a warehouse holds, as `sogm query` sees it: rows and label sums per session of every
/// data table, so that a lost, duplicated or half-written session shows.
fn contents(wh: &std::path::Path) -> Vec<Value> {
    [
        "SELECT count(*) AS n FROM sessions",
        "SELECT session_id, count(*) AS n FROM lidar_points GROUP BY session_id ORDER BY session_id",
        "SELECT session_id, count(*) AS n FROM lidar_frames GROUP BY session_id ORDER BY session_id",
        "SELECT session_id, count(*) AS n, sum(icp_iterations) AS it FROM poses GROUP BY session_id ORDER BY session_id",
        "SELECT session_id, count(*) AS n, sum(label) AS l FROM labels GROUP BY session_id ORDER BY session_id",
        "SELECT session_id, count(*) AS n, sum(label) AS l FROM frames_2d GROUP BY session_id ORDER BY session_id",
        "SELECT count(*) AS n FROM permanent_map",
    ]
    .iter()
    .map(|q| sogm(wh, &["query", q]))
    .collect()
}

#[test]
fn killing_the_pipeline_at_random_points_then_rerunning_loses_and_duplicates_nothing() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().expect("tmp");
    let (pipeline, inbox) = inbox_pipeline(dir.path(), &[41, 42], 7.0, 2, 3);
    let args = ["run", &pipeline, "--inbox", &inbox];

    let clean = dir.path().join("clean");
    let t0 = std::time::Instant::now();
    sogm(&clean, &args);
    let t_clean = t0.elapsed().as_secs_f64();
    let expected = contents(&clean);

    // Kill -9 at random moments of the whole run (ingest, annotate, cache, train, eval), each
    // time on the state the previous kill left, then let one run finish.
    let killed = dir.path().join("killed");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _ in 0..5 {
        let delay = rng.random_range(0.2..t_clean * 0.95);
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_sogm"))
            .arg("--warehouse")
            .arg(&killed)
            .args(args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn sogm");
        std::thread::sleep(std::time::Duration::from_secs_f64(delay));
        let _ = child.kill();
        let _ = child.wait();
    }
    let last = sogm(&killed, &args);
    assert!(
        statuses(&last)
            .iter()
            .all(|(_, st)| st == "ran" || st == "skipped"),
        "{last}"
    );
    assert_eq!(contents(&killed), expected, "same tables as one clean run");
    // Exactly one model came out of the finished train stage, with its evaluation.
    let models = sogm(&killed, &["models"]);
    assert_eq!(models.as_array().map(Vec::len), Some(1), "{models}");
    assert!(models[0]["eval_ap_tot"].is_number() || models[0]["eval_ap_tot"].is_null());
    assert!(
        killed
            .join("reports")
            .join(models[0]["id"].as_str().expect("id"))
            .join("eval.json")
            .exists()
    );
}

#[test]
fn two_runs_on_one_warehouse_take_turns_and_end_as_one_run_does() {
    let dir = tempfile::tempdir().expect("tmp");
    let (pipeline, inbox) = inbox_pipeline(dir.path(), &[51], 6.0, 1, 1);
    let args = ["run", &pipeline, "--inbox", &inbox];
    let clean = dir.path().join("clean");
    sogm(&clean, &args);
    let wh = dir.path().join("shared");
    let (a, b) = (util::spawn_sogm(&wh, &args), util::spawn_sogm(&wh, &args));
    let (a, b) = (
        a.wait_with_output().expect("a"),
        b.wait_with_output().expect("b"),
    );
    assert!(a.status.success() && b.status.success());
    let err = |o: &std::process::Output| String::from_utf8_lossy(&o.stderr).into_owned();
    let waited = [&a, &b]
        .iter()
        .filter(|o| err(o).contains("waiting for sogm run"))
        .count();
    assert_eq!(
        waited,
        1,
        "one run says it waits: {}\n---\n{}",
        err(&a),
        err(&b)
    );
    // The one that waited found everything done.
    let later = if err(&a).contains("waiting for") {
        &a
    } else {
        &b
    };
    let later: Value = serde_json::from_slice(&later.stdout).expect("json");
    assert!(
        statuses(&later).iter().all(|(_, st)| st == "skipped"),
        "{later}"
    );
    assert_eq!(contents(&wh), contents(&clean));
}

#[test]
fn two_shards_ingesting_side_by_side_write_the_tables_one_process_writes() {
    let dir = tempfile::tempdir().expect("tmp");
    let inbox = dir.path().join("inbox");
    std::fs::create_dir_all(&inbox).expect("inbox");
    for s in 61..65 {
        util::write_session(&util::short_config(s, 4.0), &inbox);
    }
    let pipeline = dir.path().join("s.toml");
    std::fs::write(&pipeline, "name = \"s\"\n").expect("write pipeline");
    let (p, i) = (
        pipeline.to_str().expect("utf8"),
        inbox.to_str().expect("utf8"),
    );
    let one = dir.path().join("one");
    sogm(&one, &["ingest", i]);
    let sharded = dir.path().join("sharded");
    let children: Vec<_> = ["0/2", "1/2"]
        .iter()
        .map(|sh| util::spawn_sogm(&sharded, &["run", p, "--inbox", i, "--shard", sh]))
        .collect();
    let mut ingested = 0;
    for c in children {
        let out = c.wait_with_output().expect("shard");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).expect("json");
        assert_eq!(statuses(&v), [("ingest".to_string(), "ran".to_string())]);
        ingested += stage(&v, "ingest")["result"]
            .as_array()
            .map_or(0, |r| r.iter().filter(|f| f["status"] == "clean").count());
    }
    assert_eq!(ingested, 4, "every log once between the shards");
    let tables = |wh: &std::path::Path| -> Vec<Value> {
        [
            "SELECT session_id, source_path, messages FROM sessions ORDER BY session_id",
            "SELECT session_id, count(*) AS n, sum(ring) AS r FROM lidar_points GROUP BY session_id ORDER BY session_id",
            "SELECT session_id, count(*) AS n FROM odometry GROUP BY session_id ORDER BY session_id",
            "SELECT session_id, count(*) AS n FROM topics GROUP BY session_id ORDER BY session_id",
        ]
        .iter()
        .map(|q| sogm(wh, &["query", q]))
        .collect()
    };
    assert_eq!(tables(&sharded), tables(&one));
    // A bad shard is a usage error.
    let (code, _, _) = util::sogm_status(&sharded, &["run", p, "--inbox", i, "--shard", "2/2"]);
    assert_eq!(code, 2);
}

#[test]
fn a_pretraining_run_ships_its_model_and_the_main_job_fine_tunes_from_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let world = util::repo().join("pipelines/worlds/office.toml");
    let shipped = dir.path().join("pretrained");
    let model = "[train.model]\nproject_classes = true\npropagation = \"flow\"\nhistory_frames = 3\ntracker_input = true\n";
    let pre = dir.path().join("pre.toml");
    std::fs::write(
        &pre,
        format!(
            "name = \"pre\"\nlogs = {:?}\n[pretrain]\nname = \"tiny\"\ndir = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 12\nduration_s = 7.0\nseed = 40\nsessions = 2\n\
             [train]\nepochs = 2\nval_every = 1\nsteps_per_epoch = 2\nbatch = 1\nbatch_points = 0\nseed = 1\npretrained = \"\"\n{model}",
            dir.path().join("logs-pre"),
            shipped,
            world
        ),
    )
    .expect("write");
    let ran = sogm(&wh, &["run", pre.to_str().expect("utf8")]);
    let folder = shipped.join("tiny");
    assert_eq!(
        stage(&ran, "ship")["folder"],
        folder.to_str().expect("utf8")
    );
    // Its own warehouse, apart from the main job's.
    assert!(wh.join("pretrain/tiny/models").is_dir());
    assert!(!wh.join("models").exists());
    for f in [
        "checkpoint.safetensors",
        "checkpoint.json",
        "lineage.json",
        "epochs.jsonl",
        "eval.json",
        "README.md",
        "learning_curve.png",
    ] {
        assert!(folder.join(f).exists(), "{f}");
    }
    let card = std::fs::read_to_string(folder.join("README.md")).expect("card");
    assert!(card.contains("samples seen: 4;"), "{card}");
    assert!(card.contains("| validation | model |"), "{card}");
    let curve = std::fs::read_to_string(folder.join("epochs.jsonl")).expect("curve");
    assert_eq!(curve.lines().count(), 2, "one line per epoch: {curve}");
    image::open(folder.join("learning_curve.png")).expect("a PNG");

    let main_toml = |pretrained: &std::path::Path| {
        format!(
            "name = \"main\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 12\nduration_s = 7.0\nseed = 41\nsessions = 2\n\
             [train]\nepochs = 1\nval_every = 1\nsteps_per_epoch = 1\nbatch = 1\nbatch_points = 0\nseed = 1\npretrained = {:?}\n",
            dir.path().join("logs-main"),
            world,
            pretrained
        )
    };
    let main = dir.path().join("main.toml");
    std::fs::write(&main, main_toml(&folder)).expect("write");
    let wh2 = dir.path().join("wh2");
    let run = sogm(&wh2, &["run", main.to_str().expect("utf8")]);
    let train = stage(&run, "train");
    let runs = sogm(&wh2, &["runs", "--stage", "train"]);
    let rec = runs
        .as_array()
        .and_then(|r| r.iter().find(|x| x["run_id"] == train["run_id"]))
        .expect("the train run")
        .clone();
    // The shipped weights are an input, the shipped architecture replaces [train.model].
    assert!(rec["inputs"]["pretrained"].is_string(), "{rec}");
    assert_eq!(
        rec["params"]["train"]["init_from"],
        folder.to_str().expect("utf8")
    );
    assert_eq!(rec["params"]["train"]["model"]["propagation"], "flow");
    assert_eq!(rec["params"]["train"]["model"]["history_frames"], 3);
    // `sogm eval sogm --model <shipped>` on another warehouse: the shipped network scores every
    // step of the horizon on that warehouse's own validation session.
    let ev = sogm(
        &wh2,
        &["eval", "sogm", "--model", folder.to_str().expect("utf8")],
    );
    assert!(ev["frames"].as_u64().is_some_and(|f| f > 0), "{ev}");
    assert_eq!(ev["ap_per_step"].as_array().map(Vec::len), Some(30), "{ev}");
    let ids = |w: &std::path::Path| -> Vec<String> {
        sogm(w, &["sessions"])
            .as_array()
            .expect("sessions")
            .iter()
            .filter_map(|s| s["session_id"].as_str().map(String::from))
            .collect()
    };
    let scored: Vec<String> = ev["sessions"]
        .as_array()
        .expect("sessions")
        .iter()
        .filter_map(|s| s.as_str().map(String::from))
        .collect();
    assert_eq!(scored.len(), 1, "{ev}");
    assert!(ids(&wh2).contains(&scored[0]), "{ev}");
    assert!(!ids(&wh.join("pretrain/tiny")).contains(&scored[0]), "{ev}");
    assert!(ev["baselines"]["constant_velocity"]["ap_tot"].is_number());
    // Without the folder the main job trains from scratch, and says so.
    std::fs::write(&main, main_toml(&dir.path().join("missing"))).expect("write");
    let (code, run, err) = util::sogm_status(
        &dir.path().join("wh3"),
        &["run", main.to_str().expect("utf8")],
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("training from scratch"), "{err}");
    let train = stage(&run, "train");
    assert!(train["result"]["train"]["resumed_from_epoch"].is_null());
}

#[test]
fn a_train_stage_that_cannot_run_fails_and_only_logs_too_short_for_a_sample_skip_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = dir.path().join("p.toml");
    let world = util::repo().join("pipelines/worlds/office.toml");
    let write = |train_extra: &str| {
        let text = format!(
            "name = \"t\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 4\nduration_s = 2.5\nseed = 5\nsessions = 2\n\
             [train]\nepochs = 1\nval_every = 1\nsteps_per_epoch = 1\nbatch = 1\nbatch_points = 0\nseed = 1\n{train_extra}",
            dir.path().join("logs"),
            world
        );
        std::fs::write(&pipeline, text).expect("write pipeline");
    };
    let p = pipeline.to_str().expect("utf8 path");

    // A snapshot the warehouse does not hold is the user's mistake: the run fails and names
    // it, instead of skipping training with exit code 0.
    write("snapshot = \"no-such-snapshot\"\n");
    let (code, _, err) = util::sogm_status(&wh, &["run", p]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no-such-snapshot"), "{err}");

    // Logs of 2.5 s hold no frame with 3 s of future: the data stages are kept (here reused
    // from the failed run) and training is skipped with the reason.
    write("");
    let (code, run, err) = util::sogm_status(&wh, &["run", p]);
    assert_eq!(code, 0, "{err}");
    let st = statuses(&run);
    assert!(
        st.iter().any(|(s, v)| s == "ingest" && v == "skipped"),
        "the failed run kept its data stages: {st:?}"
    );
    let train = stage(&run, "train");
    assert_eq!(train["status"], "skipped", "{train}");
    assert!(err.contains("of future"), "the reason is reported: {err}");
}
