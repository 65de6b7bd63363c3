//! A pipeline file run end to end (`sogm run PIPELINE`): the data stages (simulate or an
//! inbox of logs, ingest, annotate, cache), then the model stages the file asks for: the
//! `[train]` model and its evaluation, one model per `[[ablation]]` row, the nightly job
//! (`pipeline::nightly`), one sub-pipeline per crowd behaviour, every model scored on a
//! held-out world, and the shipped model of a pretraining run (`pipeline::ship`).
//!
//! Every stage goes through `Runner::stage`, so a second run with the same inputs, settings
//! and code reuses every stage and says which run it reuses.

use super::Pipeline;
use super::nightly::Arrivals;
use super::runner::{Dataset, Observer, RunError, Runner};
use super::stages;
use crate::eval::sogm::SogmEval;
use crate::warehouse::Warehouse;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// How to run a pipeline file.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The file, for messages and the model card.
    pub pipeline_file: PathBuf,
    /// A folder of new logs to ingest instead of simulating.
    pub inbox: Option<PathBuf>,
    /// Train with the pipeline's `[quick]` profile.
    pub quick: bool,
    /// Run only the per-session stage (ingest) on this worker's part of the inbox.
    pub shard: Option<super::Shard>,
}

/// What a run did: one entry per stage (and per report written), and whether input was lost.
#[derive(Debug, Default)]
pub struct RunOutcome {
    pub stages: Vec<Value>,
    pub lossy: bool,
}

/// Runs `p` against the warehouse at `warehouse` (a pretraining run: `<warehouse>/pretrain/<name>/`).
pub fn run(
    p: &Pipeline,
    opts: &RunOptions,
    warehouse: &Path,
    obs: &dyn Observer,
) -> Result<RunOutcome, RunError> {
    // The studies keep warehouses of their own beside the main one and write into the
    // repository (`pretrained/`): they are local work, the nightly job is the bucket's.
    let study = [
        (p.behaviours.is_some(), "[behaviours]"),
        (p.heldout.is_some(), "[heldout]"),
        (p.pretrain.is_some(), "[pretrain]"),
    ];
    if let Some((_, what)) = study.iter().find(|(on, _)| *on)
        && opts.shard.is_none()
        && Warehouse::names_object_store(warehouse)
    {
        return Err(RunError::Usage(format!(
            "--warehouse {} is an object store: a pipeline with a {what} section runs on a local warehouse (the data, train, eval and nightly stages run on a bucket)",
            warehouse.display()
        )));
    }
    // A pretraining run keeps its own sessions and models apart from the main job's.
    let root = match &p.pretrain {
        Some(pre) => warehouse.join("pretrain").join(&pre.name),
        None => warehouse.to_path_buf(),
    };
    let mut done = execute(p, opts, &root, obs)?;
    // The behaviour comparison: one sub-pipeline per crowd behaviour, each in its own
    // warehouse under <warehouse>/behaviours/<behaviour>/ (its own sessions, map and model).
    if let (Some(b), None) = (&p.behaviours, opts.shard) {
        let mut rows = Vec::new();
        for sc in &b.scenarios {
            let sub = b.pipeline(p, *sc);
            let dir = root.join("behaviours").join(sc.name());
            obs.log(&format!(
                "behaviours: {} (warehouse {})",
                sc.name(),
                dir.display()
            ));
            let sub_opts = RunOptions {
                inbox: None,
                shard: None,
                ..opts.clone()
            };
            let d = execute(&sub, &sub_opts, &dir, obs)?;
            done.lossy |= d.lossy;
            done.report.push(json!({ "stage": "behaviour", "status": "written", "behaviour": sc.name(), "warehouse": dir, "stages": d.report }));
            if let Some((_, ev)) = d.main {
                rows.push((sc.name().to_string(), ev));
            }
        }
        let dir = root.join("reports").join(format!("behaviours-{}", p.name));
        let w = crate::eval::report::write_behaviours(&rows, &dir)?;
        obs.log(&format!("behaviour report: {}", w.display()));
        let ap = |e: &SogmEval, p: &str| e.score(p).map(|s| s.ap_tot);
        done.report.push(json!({ "stage": "behaviour_report", "status": "written", "markdown": w, "rows": rows.iter().map(|(n, e)| json!({ "behaviour": n, "model": ap(e, "model"), "constant_velocity": ap(e, "constant_velocity"), "static": ap(e, "static") })).collect::<Vec<_>>() }));
    }
    let mut heldout_rows = Vec::new();
    if let (Some(h), None) = (&p.heldout, opts.shard) {
        let (d, table) = heldout(h, p, opts, &root, &done.models, obs)?;
        done.lossy |= d.lossy;
        done.report.push(json!({ "stage": "heldout", "status": "written", "world": h.name(), "warehouse": root.join("heldout").join(h.name()), "stages": d.report }));
        heldout_rows = d.rows;
        done.report.push(table);
    }
    if let (Some(pre), None, Some((model, ev))) = (&p.pretrain, opts.shard, &done.main) {
        let shipped = super::ship::ship(
            &opts.pipeline_file,
            p,
            pre,
            &root.join("models").join(model),
            ev,
            &heldout_rows,
        )?;
        obs.log(&format!("pretrain: shipped {}", shipped.display()));
        done.report
            .push(json!({ "stage": "ship", "status": "written", "folder": shipped }));
    }
    Ok(RunOutcome {
        stages: done.report,
        lossy: done.lossy,
    })
}

/// What one pipeline execution did: its stage entries, whether input was lost, and the main
/// model's folder and evaluation.
struct Executed {
    report: Vec<Value>,
    lossy: bool,
    main: Option<(String, SogmEval)>,
    /// Every model trained: (row name, model folder under `models/`).
    models: Vec<(String, String)>,
    /// The held-out world's evaluations: (row name, eval result).
    rows: Vec<(String, SogmEval)>,
}

impl Executed {
    fn data_only(report: Vec<Value>, lossy: bool) -> Executed {
        Executed {
            report,
            lossy,
            main: None,
            models: vec![],
            rows: vec![],
        }
    }
}

/// What the data stages leave for the model stages: what arrived, the table versions a sample
/// is built from, and the annotated sessions.
struct Prepared {
    arrivals: Arrivals,
    data: BTreeMap<String, String>,
    sessions: Vec<String>,
}

/// The data stages of `p` (simulate or the inbox, ingest, annotate, cache): whether input was
/// lost, and what the model stages need (None for a shard, which only ingests).
fn prepare(
    r: &mut Runner<'_>,
    p: &Pipeline,
    opts: &RunOptions,
) -> Result<(bool, Option<Prepared>), RunError> {
    let wh = r.wh;
    let inputs = match (&opts.inbox, &p.simulate) {
        (Some(inbox), _) => vec![inbox.clone()],
        (None, Some(sim)) => {
            stages::simulate::run(r, sim, &p.logs)?;
            vec![p.logs.clone()]
        }
        (None, None) => {
            return Err(RunError::Usage(format!(
                "{}: no [simulate] section and no --inbox: nothing to ingest",
                opts.pipeline_file.display()
            )));
        }
    };
    let mut files = crate::ingest::collect_inputs(&inputs);
    if let Some(sh) = opts.shard {
        files.retain(|f| sh.owns(f));
    }
    let mut lossy = false;
    let mut arrivals = Arrivals::default();
    if let Some(reports) = stages::ingest::run(r, &files)? {
        lossy |= reports.iter().any(stages::ingest::lost);
        arrivals.files = reports;
    }
    if let Some(sh) = opts.shard {
        r.obs.log(&format!(
            "shard {}/{}: {} logs ingested; run `sogm run {}` once without --shard when every shard is done",
            sh.index,
            sh.count,
            files.len(),
            opts.pipeline_file.display()
        ));
        return Ok((lossy, None));
    }
    if let Some(ann) = stages::annotate::run(r, p)? {
        lossy |= !ann.failed.is_empty();
        arrivals.annotate = Some(ann);
    }
    stages::cache::run(r, p)?;
    // The training data: the annotated sessions at these table versions.
    let sessions = crate::annotate::annotated_sessions(wh)?;
    let data = super::lineage::versions(wh, &stages::SAMPLES_IN)?;
    Ok((
        lossy,
        Some(Prepared {
            arrivals,
            data,
            sessions,
        }),
    ))
}

/// Runs the stages of `p` against the warehouse at `root`.
fn execute(
    p: &Pipeline,
    opts: &RunOptions,
    root: &Path,
    obs: &dyn Observer,
) -> Result<Executed, RunError> {
    let wh = Warehouse::open(root)?;
    // One pipeline run per warehouse at a time; the stage history is read under the lock.
    // Shards only ingest, which is safe side by side (one commit per session), so they share.
    let _lock = match opts.shard {
        None => Some(wh.lock_stages(&format!("run {}", opts.pipeline_file.display()))?),
        Some(_) => None,
    };
    let mut r = Runner::new(&wh, &p.name, obs)?;
    let (lossy, prepared) = prepare(&mut r, p, opts)?;
    let Some(Prepared {
        arrivals,
        data,
        sessions,
    }) = prepared
    else {
        return Ok(Executed::data_only(r.report, lossy));
    };
    if let Some(n) = &p.nightly {
        let night = super::nightly::finish(&mut r, p, n, &data, &sessions, &arrivals)?;
        r.report.push(night);
        return Ok(Executed::data_only(r.report, lossy));
    }
    // Split as `train::train` does; with no session held out, the last (at least one) training
    // sessions are also the ones evaluated (the report names them).
    let crate::train::Split {
        train: train_s,
        select: select_s,
        val: mut val_s,
    } = crate::train::split(&sessions, &p.train)?;
    if val_s.is_empty() {
        let n = p.train.val_sessions.max(1).min(sessions.len());
        val_s = sessions[sessions.len() - n..].to_vec();
    }
    let main_cfg = if opts.quick {
        p.quick.apply(&p.train)
    } else {
        p.train.clone()
    };
    let ds = Dataset {
        versions: &data,
        train: &train_s,
        select: &select_s,
        val: &val_s,
    };
    let main = train_eval(&mut r, p, &main_cfg, &ds)?;
    let mut models: Vec<(String, String)> = main
        .iter()
        .map(|(m, _)| ("base [train]".to_string(), m.clone()))
        .collect();
    // Ablation rows (pipelines/ablation.toml): the same data, one training and evaluation per
    // row of settings, each keyed like the main one, then one table of them all.
    if !p.ablation.is_empty() {
        let mut rows = Vec::new();
        if let Some((_, ev)) = &main {
            rows.push(("base [train]".to_string(), ev.clone()));
        }
        for row in &p.ablation {
            let cfg = row
                .apply(&p.train, opts.quick.then_some(&p.quick))
                .map_err(RunError::Usage)?;
            obs.log(&format!("ablation: {}", row.name));
            if let Some((m, ev)) = train_eval(&mut r, p, &cfg, &ds)? {
                rows.push((row.name.clone(), ev));
                models.push((row.name.clone(), m));
            }
        }
        let rel = format!("reports/ablation-{}", p.name);
        let dir = wh.files_dir().join(&rel);
        let w = crate::eval::report::write_ablation(&rows, &dir, &ABLATION_HEADING)?;
        wh.publish(&rel)?;
        obs.log(&format!("ablation report: {}", w.display()));
        r.report.push(table_entry("ablation_report", &w, &rows));
    }
    Ok(Executed {
        report: r.report,
        lossy,
        main,
        models,
        rows: vec![],
    })
}

const ABLATION_HEADING: crate::eval::report::Heading = crate::eval::report::Heading {
    title: "Ablation",
    intro: "One model per row, trained on the same sessions and scored on the same validation frames (dynamic channel, AP in %, MSE in 1e-4). The baselines are those frames' static and constant-velocity predictions.",
};

/// The `--json` entry of a written table of rows (ablation, held-out world).
fn table_entry(stage: &str, markdown: &Path, rows: &[(String, SogmEval)]) -> Value {
    let rows: Vec<_> = rows
        .iter()
        .map(|(n, e)| {
            let m = e.model();
            json!({ "name": n, "ap_tot": m.map(|m| m.ap_tot), "ap_1s": m.map(|m| m.ap_1s), "ap_2s": m.map(|m| m.ap_2s) })
        })
        .collect();
    json!({ "stage": stage, "status": "written", "markdown": markdown, "rows": rows })
}

/// Scores every model of the run (`models`: row name, folder under `<root>/models/`) on the
/// held-out world's sessions, in their own warehouse (`<root>/heldout/<world>/`): its data
/// stages, one keyed eval stage per model, and the table in
/// `<root>/reports/heldout-<pipeline>/report.md`.
fn heldout(
    h: &super::HeldOutWorld,
    base: &Pipeline,
    opts: &RunOptions,
    root: &Path,
    models: &[(String, String)],
    obs: &dyn Observer,
) -> Result<(Executed, Value), RunError> {
    let sub = h.pipeline(base);
    let dir = root.join("heldout").join(h.name());
    obs.log(&format!(
        "held-out world: {} (warehouse {})",
        h.name(),
        dir.display()
    ));
    let wh = Warehouse::open(&dir)?;
    let _lock = wh.lock_stages(&format!(
        "run {} (held-out world)",
        opts.pipeline_file.display()
    ))?;
    let mut r = Runner::new(&wh, &sub.name, obs)?;
    let (lossy, prepared) = prepare(&mut r, &sub, opts)?;
    let mut rows = Vec::new();
    if let Some(prep) = prepared {
        // Nothing here is trained on: every session is evaluated.
        let ds = Dataset {
            versions: &prep.data,
            train: &[],
            select: &[],
            val: &prep.sessions,
        };
        for (name, model) in models {
            obs.log(&format!("held-out world: {name}"));
            let ev =
                stages::eval::run_at(&mut r, &sub, model, &root.join("models").join(model), &ds)?;
            rows.push((name.clone(), ev));
        }
    }
    let out = root.join("reports").join(format!("heldout-{}", base.name));
    let title = format!("Held-out world: {}", h.name());
    let intro = format!(
        "Every model of the ablation, trained in the `{}` world, scored on {} sessions of the `{}` world, which none of them saw ({} people, seed {}), beside the baselines on the same frames (dynamic channel, AP in %, MSE in 1e-4).",
        base.simulate
            .as_ref()
            .map_or_else(|| "training".into(), |s| super::world_name(&s.world)),
        h.sessions,
        h.name(),
        h.actors,
        h.seed
    );
    let w = crate::eval::report::write_ablation(
        &rows,
        &out,
        &crate::eval::report::Heading {
            title: &title,
            intro: &intro,
        },
    )?;
    obs.log(&format!("held-out world report: {}", w.display()));
    let entry = table_entry("heldout_report", &w, &rows);
    let mut done = Executed::data_only(r.report, lossy);
    done.rows = rows;
    Ok((done, entry))
}

/// The train stage on `train`'s settings, then eval and the report of its model; the model
/// folder and the eval result when a model came out.
fn train_eval(
    r: &mut Runner<'_>,
    p: &Pipeline,
    train: &crate::train::TrainConfig,
    ds: &Dataset<'_>,
) -> Result<Option<(String, SogmEval)>, RunError> {
    let Some(model) = stages::train::run(r, p, train, ds)? else {
        return Ok(None);
    };
    let ev = stages::eval::run(r, p, &model, ds)?;
    Ok(Some((model, ev)))
}
