//! The eval stage: a model and the baselines scored on the dataset's validation sessions
//! (`eval::sogm::evaluate`), keyed by the model folder and the tables samples are built from,
//! then the model's report under `reports/<model>/` (derived from the result alone, so
//! rewritten on every run rather than keyed).

use crate::eval::sogm::SogmEval;
use crate::pipeline::Pipeline;
use crate::pipeline::lineage::{LineageError, RunRecord};
use crate::pipeline::runner::{Dataset, Done, RunError, Runner, StageId};
use crate::warehouse::Warehouse;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::Path;

/// What the stage is keyed and replayed by.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Params {
    pub sogm: crate::sogm::SogmConfig,
    /// Runs recorded before the tracker had settings used its defaults.
    #[serde(default)]
    pub tracker: crate::track::TrackerConfig,
    pub val_sessions: Vec<String>,
}

/// The stage's work on `wh` for the model in `model_dir` (None: the baselines only), with no
/// key or record: what `run_at` records and `sogm rerun` replays.
pub fn body(
    wh: &Warehouse,
    params: &Params,
    model_dir: Option<&Path>,
) -> Result<SogmEval, RunError> {
    let full = crate::eval::sogm::EvalOptions::full(&params.tracker);
    Ok(crate::eval::sogm::evaluate(
        wh,
        &params.sogm,
        model_dir,
        None,
        &params.val_sessions,
        &full,
    )?)
}

/// Evaluates the model trained in this warehouse as `model` (its folder under `models/`).
pub fn run(
    r: &mut Runner<'_>,
    p: &Pipeline,
    model: &str,
    ds: &Dataset<'_>,
) -> Result<SogmEval, RunError> {
    let dir = r.wh.root().join("models").join(model);
    run_at(r, p, model, &dir, ds)
}

/// Evaluates the model in `model_dir` (named `model`, its folder name where it was trained;
/// under an object-store root, copied down when it is scored), then writes its report under
/// `reports/<model>/` of this warehouse: the eval result as JSON.
pub fn run_at(
    r: &mut Runner<'_>,
    p: &Pipeline,
    model: &str,
    model_dir: &Path,
    ds: &Dataset<'_>,
) -> Result<SogmEval, RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let val_s = ds.val;
    let mut eval_in = ds.versions.clone();
    eval_in.insert("model".into(), model.to_string());
    let params = Params {
        sogm: p.sogm.clone(),
        tracker: p.tracker.clone(),
        val_sessions: val_s.to_vec(),
    };
    // The train stage of this run validated this very checkpoint with the same settings, on
    // the same tables (nothing is written between the two stages): the same result.
    let validated = r
        .validated
        .remove(model)
        .filter(|(sessions, _)| sessions.as_slice() == val_s)
        .map(|(_, ev)| ev);
    // (The record's detail stays the eval result itself: a later skip returns it.)
    let value = serde_json::to_value(&params)?;
    let done = r.stage(StageId::Eval, value, eval_in, |_| match validated {
        Some(mut ev) => {
            obs.log(&format!(
                "eval: {model}: the train stage's final validation, same checkpoint and sessions; \
                 scoring the baselines beside it"
            ));
            ev.add_baselines(body(wh, &params, None)?);
            Ok(ev)
        }
        // A model of an object-store warehouse is copied down only when it is scored.
        None => body(wh, &params, Some(&wh.local(model_dir)?)),
    })?;
    // eval.json is the recorded detail as it was stored, so a skip rewrites the same bytes.
    let (ev, detail) = match done {
        Done::Ran(ev) => {
            let detail = serde_json::to_value(&ev)?;
            (ev, detail)
        }
        Done::Skipped(prev) => (recorded(&prev)?, prev.detail),
    };
    for l in lines(&ev) {
        obs.log(&l);
    }
    let rel = format!("reports/{model}");
    let dir = wh.files_dir().join(&rel);
    std::fs::create_dir_all(&dir).map_err(|e| RunError::io(&dir, e))?;
    let ev_path = dir.join("eval.json");
    std::fs::write(&ev_path, detail.to_string()).map_err(|e| RunError::io(&ev_path, e))?;
    let w = crate::eval::report::write(&ev_path, None, None, &[], &dir)?;
    wh.publish(&rel)?;
    obs.log(&format!("report: {}", w.markdown.display()));
    r.report.push(
        json!({ "stage": "report", "status": "written", "markdown": w.markdown, "html": w.html }),
    );
    Ok(ev)
}

/// The evaluation an eval run recorded as its detail; a detail that does not read as one is a
/// corrupt record, named. (A build with changed results but the same commit keys its stages
/// alike, so it can meet a detail it cannot read.)
pub(crate) fn recorded(rec: &RunRecord) -> Result<SogmEval, RunError> {
    SogmEval::deserialize(&rec.detail).map_err(|e| {
        RunError::Lineage(LineageError::Corrupt(format!(
            "run {}: its detail does not read as an evaluation ({e}); it cannot be reused: commit the code change (a new code version evaluates again) or restore the runs table",
            rec.run_id
        )))
    })
}

/// One log line per predictor of an eval result.
pub fn lines(ev: &SogmEval) -> Vec<String> {
    ev.predictors
        .iter()
        .map(|(k, v)| {
            format!(
                "eval: {k:<12} AP 1 s {:5.1}  AP 2 s {:5.1}  AP_tot {:5.1}  MSE {:6.1}e-4 ({} frames)",
                v.ap_1s, v.ap_2s, v.ap_tot, v.mse, ev.frames
            )
        })
        .collect()
}
