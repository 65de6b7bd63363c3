//! `sogm rerun RUN`: a recorded stage run reproduced from its record alone. Its parameters are
//! read back into the stage's own `Params` and the stage's own `body` runs again, on every
//! table it read at the version it recorded:
//! - the data stages (simulate, ingest, annotate, cache) in a scratch warehouse under
//!   `<warehouse>/reruns/<run>/` that holds those tables at those versions (hard-linked files,
//!   `Warehouse::clone_at`); what they write is compared session by session, byte for byte,
//!   with what the original run wrote;
//! - train and eval on the warehouse opened pinned at those versions; the weights and the
//!   metrics are compared.

use super::lineage::{self, RunRecord};
use super::runner::{Observer, RunError, StageId};
use super::stages;
use crate::eval::sogm::SogmEval;
use crate::ingest::InputStatus;
use crate::model::checkpoint::CheckpointRecord;
use crate::warehouse::{Table, Warehouse};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::Path;

/// The tables annotate writes (but for its run log, which holds timings).
const ANNOTATED: [Table; 4] = [
    Table::Poses,
    Table::MapPoints,
    Table::Labels,
    Table::PermanentMap,
];

/// Reproduces the run `run_id` names (a run id or a unique prefix; a skipped run stands for
/// the run it reused): the id of the run reproduced, and the comparison.
pub fn rerun(
    wh: &Warehouse,
    run_id: &str,
    obs: &dyn Observer,
) -> Result<(String, Value), RunError> {
    let all = lineage::runs(wh)?;
    let hits: Vec<&RunRecord> = all
        .iter()
        .filter(|r| r.run_id.starts_with(run_id))
        .collect();
    // Runs that reused one another share their key (and so their id's prefix): any of them
    // names the same computation, the one that ran.
    let same_key = hits.windows(2).all(|w| w[0].key == w[1].key);
    let mut rec = match hits.as_slice() {
        [] => {
            return Err(RunError::Usage(format!(
                "no run {run_id:?} in the runs table (see `sogm runs`)"
            )));
        }
        [one] => *one,
        [..] if same_key => hits
            .iter()
            .rev()
            .find(|r| r.status == lineage::RunStatus::Ran)
            .copied()
            .unwrap_or(hits[hits.len() - 1]),
        _ => {
            return Err(RunError::Usage(format!(
                "run id {run_id:?} is ambiguous: give more of it"
            )));
        }
    };
    // A skipped run reused an earlier one: reproduce that.
    if let Some(same) = rec.detail["same_as"].as_str() {
        rec = all.iter().find(|r| r.run_id == same).ok_or_else(|| {
            RunError::Usage(format!("run {same}, which {} reused, is gone", rec.run_id))
        })?;
    }
    let stage = StageId::from_name(&rec.stage).ok_or_else(|| unreplayable(&rec.stage))?;
    // Local work either way: on an object store, in the command's scratch folder.
    let out = wh.files_dir().join("reruns").join(&rec.run_id);
    let _ = std::fs::remove_dir_all(&out);
    let result = match stage {
        StageId::Simulate => simulate(rec, &out, obs)?,
        StageId::Ingest => ingest(wh, rec, &out, obs)?,
        StageId::Annotate => annotate(wh, rec, &out, obs)?,
        StageId::Cache => {
            let params: stages::cache::Params = params(rec)?;
            let pins = recorded(rec, &stages::CACHE_IN, Side::Inputs)?;
            let scratch = wh.clone_at(&out.join("warehouse"), &pins)?;
            stages::cache::body(&scratch, &params, obs)?;
            compare(wh, rec, &scratch, &[Table::Frames2d], None)?
        }
        StageId::Train => train(wh, rec, &out, obs)?,
        StageId::Eval => eval(wh, rec)?,
        StageId::Promote => return Err(unreplayable(&rec.stage)),
    };
    Ok((rec.run_id.clone(), result))
}

fn unreplayable(stage: &str) -> RunError {
    RunError::Usage(format!(
        "rerun reproduces simulate, ingest, annotate, cache, train and eval runs, not {stage} runs"
    ))
}

/// The record's parameters as the stage's own type.
fn params<P: serde::de::DeserializeOwned>(rec: &RunRecord) -> Result<P, RunError> {
    serde_json::from_value(rec.params.clone()).map_err(|e| {
        RunError::Usage(format!(
            "run {}: its parameters do not read as a {} stage's ({e}; recorded by another sogm?)",
            rec.run_id, rec.stage
        ))
    })
}

/// The warehouse opened at every input table version the run recorded.
fn pinned(wh: &Warehouse, rec: &RunRecord) -> Result<Warehouse, RunError> {
    let pins = rec
        .inputs
        .iter()
        .filter_map(|(k, v)| Some((Table::from_name(k)?, v.parse::<u64>().ok()?)))
        .collect();
    Ok(Warehouse::open_pinned(wh.root(), pins)?)
}

fn simulate(rec: &RunRecord, out: &Path, obs: &dyn Observer) -> Result<Value, RunError> {
    let p: stages::simulate::Params = params(rec)?;
    let world = &p.simulate.world;
    let text = std::fs::read(world).map_err(|e| RunError::io(world, format!("world: {e}")))?;
    if p.world_blake3 != blake3::hash(&text).to_hex().as_str() {
        return Err(RunError::Usage(format!(
            "world {} changed since run {}: its simulation cannot be replayed",
            world.display(),
            rec.run_id
        )));
    }
    let (_, rerun) = stages::simulate::body(&p, &out.join("logs"), obs)?;
    let original = rec.outputs.get("logs").cloned().unwrap_or_default();
    Ok(json!({
        "stage": "simulate",
        "identical": rerun == original,
        "logs_original": original,
        "logs_rerun": rerun,
    }))
}

fn ingest(
    wh: &Warehouse,
    rec: &RunRecord,
    out: &Path,
    obs: &dyn Observer,
) -> Result<Value, RunError> {
    let p: stages::ingest::Params = params(rec)?;
    // The logs it ingested (not those it found stored or could not read), and their sessions.
    let (paths, sessions): (Vec<std::path::PathBuf>, Vec<String>) = rec
        .detail
        .as_array()
        .into_iter()
        .flatten()
        .filter(|r| {
            r["status"] != InputStatus::Skipped.as_str()
                && r["status"] != InputStatus::Failed.as_str()
        })
        .filter_map(|r| {
            Some((
                r["path"].as_str()?.into(),
                r["session_id"].as_str()?.to_string(),
            ))
        })
        .unzip();
    if let Some(gone) = paths.iter().find(|f| !f.exists()) {
        return Err(RunError::Usage(format!(
            "log {} that run {} ingested is gone: its ingest cannot be replayed",
            gone.display(),
            rec.run_id
        )));
    }
    let scratch = Warehouse::open(&out.join("warehouse"))?;
    stages::ingest::body(&scratch, &p, &paths, obs)?;
    compare(wh, rec, &scratch, &Table::INGEST, Some(&sessions))
}

fn annotate(
    wh: &Warehouse,
    rec: &RunRecord,
    out: &Path,
    obs: &dyn Observer,
) -> Result<Value, RunError> {
    let p: stages::annotate::Params = params(rec)?;
    let run = rec.detail["run"].as_i64().ok_or_else(|| {
        RunError::Usage(format!(
            "run {} records no annotation run number",
            rec.run_id
        ))
    })?;
    let mut pins = recorded(rec, &Table::INGEST, Side::Inputs)?;
    // The annotation state it started from: every table as before its own commit (the
    // permanent map and the run log are committed by every run, the others when the run
    // staged files for them).
    let written: Vec<Table> = ANNOTATED
        .into_iter()
        .chain([Table::AnnotationRuns])
        .collect();
    for (t, v) in recorded(rec, &written, Side::Outputs)? {
        let committed = matches!(t, Table::PermanentMap | Table::AnnotationRuns)
            || wh
                .files(t, Some(v))?
                .iter()
                .any(|rel| crate::annotate::written_by_run(rel, run));
        // Version 0 is the empty table every warehouse starts with.
        pins.insert(t, if committed { v.saturating_sub(1) } else { v });
    }
    let scratch = wh.clone_at(&out.join("warehouse"), &pins)?;
    let r = stages::annotate::body(&scratch, &p, obs)?;
    if r.run != run {
        return Err(RunError::Usage(format!(
            "the replay is annotation run {} where the original was {run}",
            r.run
        )));
    }
    compare(wh, rec, &scratch, &ANNOTATED, None)
}

fn train(
    wh: &Warehouse,
    rec: &RunRecord,
    out: &Path,
    obs: &dyn Observer,
) -> Result<Value, RunError> {
    let p: stages::train::Params = params(rec)?;
    let model = rec
        .outputs
        .get("model")
        .ok_or_else(|| RunError::Usage(format!("run {} made no model", rec.run_id)))?;
    let r = stages::train::body(&pinned(wh, rec)?, &p, out, obs)?;
    let original = wh.fetch(&format!("models/{model}"))?;
    let weights = crate::warehouse::registry::weights_id;
    let (w0, w1) = (weights(&original)?, weights(out)?);
    let ck = CheckpointRecord::read(&original).map_err(crate::train::TrainError::from)?;
    let rerun_last = r.epochs.last().map(|e| (e.loss, e.val_ap_tot));
    Ok(json!({
        "stage": "train",
        "weights_original": w0,
        "weights_rerun": w1,
        "identical_weights": w0 == w1,
        "last_loss_original": ck.last.loss,
        "last_loss_rerun": rerun_last.map(|l| l.0),
        "val_ap_tot_original": ck.last.val_ap_tot,
        "val_ap_tot_rerun": rerun_last.and_then(|l| l.1),
        "out": out,
    }))
}

fn eval(wh: &Warehouse, rec: &RunRecord) -> Result<Value, RunError> {
    let p: stages::eval::Params = params(rec)?;
    let model = rec
        .inputs
        .get("model")
        .ok_or_else(|| RunError::Usage(format!("run {} names no model", rec.run_id)))?;
    let dir = wh.fetch(&format!("models/{model}"))?;
    let ev = stages::eval::body(&pinned(wh, rec)?, &p, Some(&dir))?;
    let original = stages::eval::recorded(rec)?;
    // Through text as the recorded detail went: serde_json's parser may land one ulp off the
    // value it printed, which is not a difference of the rerun.
    let now: SogmEval = serde_json::from_str(&serde_json::to_string(&ev)?)?;
    let d = max_diff(
        &serde_json::to_value(&now.predictors)?,
        &serde_json::to_value(&original.predictors)?,
    );
    let ap_tot = |e: &SogmEval| e.model().map(|m| m.ap_tot);
    Ok(json!({
        "stage": "eval",
        "max_abs_difference": d,
        "identical": d == 0.0,
        "ap_tot_original": ap_tot(&original),
        "ap_tot_rerun": ap_tot(&now),
    }))
}

/// The largest absolute difference between the numbers of two JSON values of the same shape
/// (NaN on both sides counts as equal; a shape mismatch as infinite).
fn max_diff(a: &Value, b: &Value) -> f64 {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            (x.as_f64().unwrap_or(0.0) - y.as_f64().unwrap_or(0.0)).abs()
        }
        (Value::Null, Value::Null) => 0.0,
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .map(|(p, q)| max_diff(p, q))
            .fold(0.0, f64::max),
        (Value::Object(x), Value::Object(y)) if x.len() == y.len() => x
            .iter()
            .map(|(k, v)| y.get(k).map_or(f64::INFINITY, |w| max_diff(v, w)))
            .fold(0.0, f64::max),
        (x, y) if x == y => 0.0,
        _ => f64::INFINITY,
    }
}

/// Which versions of a run record to read.
#[derive(Clone, Copy)]
enum Side {
    Inputs,
    Outputs,
}

/// The versions `rec` recorded (in its `inputs` or `outputs`) for `tables`; an error naming the
/// first it lacks.
fn recorded(
    rec: &RunRecord,
    tables: &[Table],
    side: Side,
) -> Result<BTreeMap<Table, u64>, RunError> {
    let (map, name) = match side {
        Side::Inputs => (&rec.inputs, "inputs"),
        Side::Outputs => (&rec.outputs, "outputs"),
    };
    tables
        .iter()
        .map(|t| {
            map.get(t.name())
                .and_then(|v| v.parse::<u64>().ok())
                .map(|v| (*t, v))
                .ok_or_else(|| {
                    RunError::Usage(format!(
                        "run {} did not record the version of {} among its {name} (recorded by an older sogm): it cannot be replayed",
                        rec.run_id,
                        t.name()
                    ))
                })
        })
        .collect()
}

/// Session-by-session file digests of `tables` in the original (at the versions `rec` wrote)
/// and in the replay, restricted to `sessions` when given.
fn compare(
    wh: &Warehouse,
    rec: &RunRecord,
    scratch: &Warehouse,
    tables: &[Table],
    sessions: Option<&[String]>,
) -> Result<Value, RunError> {
    let outputs = recorded(rec, tables, Side::Outputs)?;
    let keep = |m: BTreeMap<String, String>| -> BTreeMap<String, String> {
        m.into_iter()
            .filter(|(s, _)| sessions.is_none_or(|ss| ss.contains(s)))
            .collect()
    };
    let mut per_table = serde_json::Map::new();
    let mut identical = true;
    for t in tables {
        // Both at the last version that changed rows: a replay's ingest may compact its
        // tables after committing, as the original's did, and a compacted file has no session.
        let (a, b) = (
            keep(wh.session_digests(*t, Some(outputs[t]))?),
            keep(scratch.session_digests(*t, scratch.data_version(*t)?)?),
        );
        let differ: Vec<&String> = a
            .keys()
            .chain(b.keys())
            .filter(|s| a.get(*s) != b.get(*s))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        identical &= differ.is_empty();
        per_table.insert(
            t.name().into(),
            json!({ "sessions": a.len(), "identical": differ.is_empty(), "differ": differ }),
        );
    }
    Ok(json!({ "stage": rec.stage, "identical": identical, "tables": per_table }))
}
