//! The pipeline engine as a library: a program (a notebook, an orchestrator's task, this test)
//! runs a pipeline without the `sogm` binary, sees its progress and log through an observer,
//! and finds every stage recorded in the `runs` table.

use sogm::pipeline::run::{RunOptions, run};
use sogm::pipeline::runner::{Observer, RunError, StageId};
use std::sync::Mutex;

/// Keeps what the run tells.
#[derive(Default)]
struct Recorder {
    lines: Mutex<Vec<String>>,
    steps: Mutex<Vec<String>>,
}

impl Observer for Recorder {
    fn progress(&self, what: &str, _: u64, _: u64) {
        if let Ok(mut s) = self.steps.lock()
            && s.last().is_none_or(|l| l != what)
        {
            s.push(what.to_string());
        }
    }
    fn log(&self, line: &str) {
        if let Ok(mut l) = self.lines.lock() {
            l.push(line.to_string());
        }
    }
}

fn options(file: &std::path::Path) -> RunOptions {
    RunOptions {
        pipeline_file: file.to_path_buf(),
        inbox: None,
        quick: false,
        shard: None,
    }
}

#[test]
fn a_program_runs_a_pipeline_through_the_library_and_a_second_run_reuses_every_stage() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let file = dir.path().join("p.toml");
    std::fs::write(
        &file,
        format!(
            "name = \"lib\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 10\nduration_s = 7.0\nseed = 5\nsessions = 2\n\
             [train]\nepochs = 1\nval_every = 1\nsteps_per_epoch = 1\nbatch = 1\nbatch_points = 0\nseed = 1\npretrained = \"\"\n",
            dir.path().join("logs"),
            crate::util::repo().join("pipelines/worlds/office.toml")
        ),
    )
    .expect("pipeline file");
    let p = sogm::pipeline::Pipeline::load(&file).expect("load");
    let opts = options(&file);
    let seen = Recorder::default();
    let first = run(&p, &opts, &wh, &seen).expect("run");
    let every: Vec<(String, String)> = [
        StageId::Simulate,
        StageId::Ingest,
        StageId::Annotate,
        StageId::Cache,
        StageId::Train,
        StageId::Eval,
    ]
    .iter()
    .map(|s| (s.name().to_string(), "ran".to_string()))
    .collect();
    assert_eq!(crate::util::keyed_statuses(&first.stages), every);
    assert!(!first.lossy);
    let lines = seen.lines.lock().expect("lines").clone();
    assert!(
        lines.iter().any(|l| l.starts_with("annotate: run 1:")),
        "{lines:?}"
    );
    assert!(
        lines.iter().any(|l| l.starts_with("eval: model")),
        "{lines:?}"
    );
    let steps = seen.steps.lock().expect("steps").clone();
    assert!(steps.iter().any(|s| s == "ingest"), "{steps:?}");

    // The runs table holds each stage once, under its stage name.
    let store = sogm::warehouse::Warehouse::open(&wh).expect("wh");
    let runs = sogm::pipeline::lineage::runs(&store).expect("runs");
    let names: Vec<Option<StageId>> = runs.iter().map(|r| StageId::from_name(&r.stage)).collect();
    assert_eq!(names.len(), 6);
    assert!(names.iter().all(Option::is_some), "{names:?}");

    let again = run(&p, &opts, &wh, &sogm::pipeline::runner::Silent).expect("again");
    assert!(
        crate::util::keyed_statuses(&again.stages)
            .iter()
            .all(|(_, st)| st == "skipped"),
        "{:?}",
        crate::util::keyed_statuses(&again.stages)
    );
}

/// A pipeline that cannot run says why as a typed error, before anything is written.
#[test]
fn a_pipeline_with_nothing_to_ingest_is_a_usage_error_of_the_library() {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("p.toml");
    std::fs::write(&file, "name = \"empty\"\n").expect("file");
    let p = sogm::pipeline::Pipeline::load(&file).expect("load");
    let opts = options(&file);
    let wh = dir.path().join("wh");
    match run(&p, &opts, &wh, &sogm::pipeline::runner::Silent) {
        Err(RunError::Usage(msg)) => assert!(msg.contains("no [simulate] section"), "{msg}"),
        Err(e) => panic!("another error: {e}"),
        Ok(_) => panic!("ran with nothing to ingest"),
    }
    let store = sogm::warehouse::Warehouse::open(&wh).expect("wh");
    assert!(
        sogm::pipeline::lineage::runs(&store)
            .expect("runs")
            .is_empty()
    );
}
