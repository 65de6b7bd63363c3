//! `sogm rerun` of the data stages (simulate, ingest, annotate, cache): the stage runs again in
//! a scratch warehouse under `<warehouse>/reruns/<run>/` that holds the tables it read, at the
//! versions it read them (hard-linked files, `Warehouse::clone_at`), and what it writes is
//! compared session by session, byte for byte, with what the original run wrote.

use crate::pipeline::lineage::RunRecord;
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

/// Replays `rec` (a data stage) in `out`; None when it is not one.
pub(super) fn data_stage(
    wh: &Warehouse,
    rec: &RunRecord,
    out: &Path,
) -> anyhow::Result<Option<Value>> {
    let p = &rec.params;
    Ok(Some(match rec.stage.as_str() {
        "simulate" => simulate(rec, out)?,
        "ingest" => {
            // The logs it ingested (not those it found stored or could not read), and their sessions.
            let (paths, sessions): (Vec<std::path::PathBuf>, Vec<String>) = rec
                .detail
                .as_array()
                .into_iter()
                .flatten()
                .filter(|r| r["status"] != "skipped" && r["status"] != "failed")
                .filter_map(|r| {
                    Some((
                        r["path"].as_str()?.into(),
                        r["session_id"].as_str()?.to_string(),
                    ))
                })
                .unzip();
            for f in &paths {
                anyhow::ensure!(
                    f.exists(),
                    "log {} that run {} ingested is gone: its ingest cannot be replayed",
                    f.display(),
                    rec.run_id
                );
            }
            let scratch = Warehouse::open(&out.join("warehouse"))?;
            let opts = crate::ingest::IngestOptions {
                lidar_topic: p["lidar_topic"].as_str().map(String::from),
            };
            crate::ingest::ingest(&scratch, &paths, &opts, &|| {})?;
            compare(wh, rec, &scratch, &Table::INGEST, Some(&sessions))?
        }
        "annotate" => {
            let run = rec.detail["run"].as_i64().ok_or_else(|| {
                anyhow::anyhow!("run {} records no annotation run number", rec.run_id)
            })?;
            let mut pins = recorded(rec, &Table::INGEST, Inputs)?;
            // The annotation state it started from: every table as before its own commit (the
            // permanent map and the run log are committed by every run, the others when the
            // run staged files for them).
            let written = ANNOTATED.into_iter().chain([Table::AnnotationRuns]);
            for (t, v) in recorded(rec, &written.collect::<Vec<_>>(), Outputs)? {
                let committed = matches!(t, Table::PermanentMap | Table::AnnotationRuns)
                    || wh
                        .files(t, Some(v))?
                        .iter()
                        .any(|rel| crate::annotate::written_by_run(rel, run));
                // Version 0 is the empty table every warehouse starts with.
                pins.insert(t, if committed { v.saturating_sub(1) } else { v });
            }
            let scratch = wh.clone_at(&out.join("warehouse"), &pins)?;
            let slam: crate::slam::SlamConfig = serde_json::from_value(p["slam"].clone())?;
            let cfg: crate::annotate::AnnotateConfig =
                serde_json::from_value(p["annotate"].clone())?;
            let r = crate::annotate::annotate(&scratch, &slam, &cfg, &super::annotate::progress())?;
            anyhow::ensure!(
                r.run == run,
                "the replay is annotation run {} where the original was {run}",
                r.run
            );
            compare(wh, rec, &scratch, &ANNOTATED, None)?
        }
        "cache" => {
            let pins = recorded(rec, &crate::pipeline::stages::CACHE_IN, Inputs)?;
            let scratch = wh.clone_at(&out.join("warehouse"), &pins)?;
            let slam: crate::slam::SlamConfig = serde_json::from_value(p["slam"].clone())?;
            let cfg: crate::sogm::SogmConfig = serde_json::from_value(p["sogm"].clone())?;
            crate::sogm::build_cache(&scratch, &slam, &cfg, &super::annotate::progress())?;
            compare(wh, rec, &scratch, &[Table::Frames2d], None)?
        }
        _ => return Ok(None),
    }))
}

/// Which versions of a run record to read.
#[derive(Clone, Copy)]
enum Side {
    Inputs,
    Outputs,
}
use Side::{Inputs, Outputs};

/// The versions `rec` recorded (in its `inputs` or `outputs`) for `tables`; an error naming the
/// first it lacks.
fn recorded(rec: &RunRecord, tables: &[Table], side: Side) -> anyhow::Result<BTreeMap<Table, u64>> {
    let (map, name) = match side {
        Inputs => (&rec.inputs, "inputs"),
        Outputs => (&rec.outputs, "outputs"),
    };
    tables
        .iter()
        .map(|t| {
            map.get(t.name())
                .and_then(|v| v.parse::<u64>().ok())
                .map(|v| (*t, v))
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "run {} did not record the version of {} among its {name} (recorded by an older sogm): it cannot be replayed",
                        rec.run_id,
                        t.name()
                    )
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
) -> anyhow::Result<Value> {
    let outputs = recorded(rec, tables, Outputs)?;
    let keep = |m: BTreeMap<String, String>| -> BTreeMap<String, String> {
        m.into_iter()
            .filter(|(s, _)| sessions.is_none_or(|ss| ss.contains(s)))
            .collect()
    };
    let mut per_table = serde_json::Map::new();
    let mut identical = true;
    for t in tables {
        let (a, b) = (
            keep(wh.session_digests(*t, Some(outputs[t]))?),
            keep(scratch.session_digests(*t, None)?),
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

fn simulate(rec: &RunRecord, out: &Path) -> anyhow::Result<Value> {
    let p = &rec.params;
    let sim: crate::sim::SimConfig = serde_json::from_value(p["simulate"].clone())?;
    let world = std::fs::read(&sim.world)
        .map_err(|e| anyhow::anyhow!("world {}: {e}", sim.world.display()))?;
    anyhow::ensure!(
        p["world_blake3"].as_str() == Some(blake3::hash(&world).to_hex().as_str()),
        "world {} changed since run {}: its simulation cannot be replayed",
        sim.world.display(),
        rec.run_id
    );
    let logs = out.join("logs");
    crate::sim::run(&sim, &logs, &|_, _| {})?;
    let rerun = crate::pipeline::runner::logs_digest(&crate::ingest::collect_inputs(&[logs]))?;
    let original = rec.outputs.get("logs").cloned().unwrap_or_default();
    Ok(json!({
        "stage": "simulate",
        "identical": rerun == original,
        "logs_original": original,
        "logs_rerun": rerun,
    }))
}
