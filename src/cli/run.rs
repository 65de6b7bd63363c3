//! `sogm run PIPELINE`: runs the stages a pipeline file declares: simulate (or an inbox of
//! logs), ingest, annotate (SLAM, ray tracing, labels), cache (2D frames), train (KPConv
//! back-end and 2D front-end, checkpoint under `<warehouse>/models/<stage key>/`), eval
//! (per-step AP on the held-out session), and writes the report of that evaluation under
//! `<warehouse>/reports/<model>/`.
//!
//! Every stage is keyed (`pipeline::lineage`) and recorded in the `runs` table; a stage whose
//! key and outputs are unchanged since an earlier run is skipped and says which run it reuses.

use super::{Ctx, Outcome, emit};
use crate::ingest::{self, IngestOptions};
use crate::pipeline::Pipeline;
use crate::pipeline::lineage::{self, RunRecord};
use crate::warehouse::{Table, Warehouse};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pipeline file, e.g. pipelines/default.toml.
    pipeline: PathBuf,
    /// Folder of new logs to ingest instead of simulating.
    #[arg(long)]
    inbox: Option<PathBuf>,
    /// Train (the [train] model and every ablation row) with the pipeline's [quick] profile.
    #[arg(long)]
    quick: bool,
    /// Run only the per-session stage (ingest) on this worker's part of the inbox (I/N), then
    /// stop; a last `sogm run` without --shard does the rest once every shard is in.
    #[arg(long, requires = "inbox")]
    shard: Option<crate::pipeline::Shard>,
}

const ANNOTATE_OUT: [Table; 5] = [
    Table::Poses,
    Table::MapPoints,
    Table::PermanentMap,
    Table::Labels,
    Table::AnnotationRuns,
];

/// Every table the cache reads, recorded so that `sogm rerun` can replay it at these versions.
pub(super) const CACHE_IN: [Table; 8] = [
    Table::LidarFrames,
    Table::LidarPoints,
    Table::Odometry,
    Table::Transforms,
    Table::Poses,
    Table::MapPoints,
    Table::Labels,
    Table::AnnotationRuns,
];

/// Digest of a set of log files: names, sizes and contents (length-prefixed).
pub(super) fn logs_digest(files: &[PathBuf]) -> anyhow::Result<String> {
    let mut h = blake3::Hasher::new();
    for f in files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        h.update(&(name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        let mut fh = blake3::Hasher::new();
        fh.update_reader(
            std::fs::File::open(f).map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?,
        )?;
        h.update(fh.finalize().as_bytes());
    }
    Ok(h.finalize().to_hex()[..16].to_string())
}

/// Runs stages against one warehouse and records each in `runs`.
pub(super) struct Stages<'a> {
    pub(super) wh: &'a Warehouse,
    pipeline: String,
    pub(super) history: Vec<RunRecord>,
    /// What this invocation did, stage by stage, for `--json`.
    pub(super) report: Vec<serde_json::Value>,
    /// The log files whose digest is the simulate stage's output and the ingest stage's input,
    /// and that digest once computed (hashing the logs is most of a run that skips everything).
    logs: Vec<PathBuf>,
    digest: std::cell::OnceCell<String>,
    /// Models trained by this invocation, with their final validation (the sessions and the
    /// result): the eval stage that follows on the same sessions takes it instead of
    /// evaluating the same checkpoint on the same tables again.
    validated: BTreeMap<String, (Vec<String>, crate::eval::sogm::SogmEval)>,
}

pub(super) enum Done<T> {
    Ran(T),
    /// Reused an earlier run (its record).
    Skipped(Box<RunRecord>),
}

impl Stages<'_> {
    /// The current value of a recorded output: a table's version, the logs' digest or the
    /// model an alias names (`alias.champion`); model folders are checked by `rec_model`.
    fn current(&self, name: &str) -> Option<String> {
        if let Some(alias) = name.strip_prefix("alias.") {
            // An unreadable registry reads as changed: the stage reruns and fails on it.
            return crate::warehouse::registry::aliases(self.wh.root())
                .ok()?
                .0
                .get(alias)
                .cloned();
        }
        if let Some(t) = Table::from_name(name) {
            return self
                .wh
                .version(t)
                .ok()
                .map(|v| v.map_or("-".into(), |v| v.to_string()));
        }
        (name == "logs").then(|| self.logs_digest().ok()).flatten()
    }

    /// The logs from here on; a different list is hashed again.
    fn set_logs(&mut self, files: Vec<PathBuf>) {
        if files != self.logs {
            self.logs = files;
            self.digest = Default::default();
        }
    }

    fn logs_digest(&self) -> anyhow::Result<String> {
        if let Some(d) = self.digest.get() {
            return Ok(d.clone());
        }
        let d = logs_digest(&self.logs)?;
        Ok(self.digest.get_or_init(|| d).clone())
    }

    /// Runs `body` unless an earlier run with the same key still holds; records the run.
    pub(super) fn stage<T: serde::Serialize>(
        &mut self,
        stage: &str,
        params: serde_json::Value,
        inputs: BTreeMap<String, String>,
        body: impl FnOnce(&mut RunRecord) -> anyhow::Result<T>,
    ) -> anyhow::Result<Done<T>> {
        let mut rec = RunRecord::start(&self.pipeline, stage, params, inputs);
        let wh = self.wh;
        let reuse = lineage::reusable(&self.history, stage, &rec.key, |k| match k {
            "model" => rec_model(wh, &rec),
            k => self.current(k),
        })
        .cloned();
        if let Some(prev) = reuse {
            eprintln!(
                "{stage}: skipped: inputs, parameters and code unchanged since run {}",
                prev.run_id
            );
            rec.status = "skipped".into();
            rec.outputs = prev.outputs.clone();
            rec.detail = json!({ "same_as": prev.run_id });
            lineage::record(self.wh, &rec)?;
            self.report.push(json!({ "stage": stage, "status": "skipped", "run_id": rec.run_id, "same_as": prev.run_id, "key": rec.key }));
            self.history.push(rec);
            return Ok(Done::Skipped(Box::new(prev)));
        }
        let t0 = std::time::Instant::now();
        let out = body(&mut rec);
        rec.seconds = t0.elapsed().as_secs_f64();
        match out {
            Ok(v) => {
                if rec.detail.is_null() {
                    rec.detail = serde_json::to_value(&v)?;
                }
                lineage::record(self.wh, &rec)?;
                self.report.push(json!({ "stage": stage, "status": rec.status, "run_id": rec.run_id, "key": rec.key, "result": v }));
                self.history.push(rec);
                Ok(Done::Ran(v))
            }
            Err(e) => {
                rec.status = "failed".into();
                rec.detail = json!({ "error": format!("{e:#}") });
                // The failure is recorded when the warehouse still takes writes; the error
                // that stopped the stage is the one reported either way.
                let _ = lineage::record(self.wh, &rec);
                Err(e)
            }
        }
    }
}

/// The model folder a train run recorded, if its checkpoint is still there.
fn rec_model(wh: &Warehouse, rec: &RunRecord) -> Option<String> {
    let name = &rec.key[..16];
    wh.root()
        .join("models")
        .join(name)
        .join("checkpoint.safetensors")
        .exists()
        .then(|| name.to_string())
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let p = Pipeline::load(&a.pipeline)?;
    if a.shard.is_none() && crate::warehouse::Warehouse::names_object_store(&ctx.warehouse) {
        anyhow::bail!(
            "--warehouse {} is an object store: there `sogm run` runs only the per-session stage (--shard I/N); annotate, cache, train and eval run on a local warehouse",
            ctx.warehouse.display()
        );
    }
    // A pretraining run keeps its own sessions and models apart from the main job's.
    let root = match &p.pretrain {
        Some(pre) => ctx.warehouse.join("pretrain").join(&pre.name),
        None => ctx.warehouse.clone(),
    };
    let ctx = &Ctx {
        json: ctx.json,
        warehouse: root,
    };
    let mut done = execute(&p, &a, &ctx.warehouse)?;
    // The behaviour comparison: one sub-pipeline per crowd behaviour, each in its own
    // warehouse under <warehouse>/behaviours/<behaviour>/ (its own sessions, map and model).
    if let (Some(b), None) = (&p.behaviours, a.shard) {
        let mut rows = Vec::new();
        for sc in &b.scenarios {
            let sub = b.pipeline(&p, *sc);
            let root = ctx.warehouse.join("behaviours").join(sc.name());
            eprintln!("behaviours: {} (warehouse {})", sc.name(), root.display());
            let sub_args = Args {
                pipeline: a.pipeline.clone(),
                inbox: None,
                quick: a.quick,
                shard: None,
            };
            let d = execute(&sub, &sub_args, &root)?;
            done.lossy |= d.lossy;
            done.report.push(json!({ "stage": "behaviour", "status": "written", "behaviour": sc.name(), "warehouse": root, "stages": d.report }));
            if let Some((_, ev)) = d.main {
                rows.push((sc.name().to_string(), ev));
            }
        }
        let dir = ctx
            .warehouse
            .join("reports")
            .join(format!("behaviours-{}", p.name));
        let w = crate::eval::report::write_behaviours(&rows, &dir)?;
        eprintln!("behaviour report: {}", w.display());
        done.report.push(json!({ "stage": "behaviour_report", "status": "written", "markdown": w, "rows": rows.iter().map(|(n, e)| json!({ "behaviour": n, "model": e["predictors"]["model"]["ap_tot"], "constant_velocity": e["predictors"]["constant_velocity"]["ap_tot"], "static": e["predictors"]["static"]["ap_tot"] })).collect::<Vec<_>>() }));
    }
    let mut heldout_rows = Vec::new();
    if let (Some(h), None) = (&p.heldout, a.shard) {
        let (d, table) = heldout(h, &p, &a, &ctx.warehouse, &done.models)?;
        done.lossy |= d.lossy;
        done.report.push(json!({ "stage": "heldout", "status": "written", "world": h.name(), "warehouse": ctx.warehouse.join("heldout").join(h.name()), "stages": d.report }));
        heldout_rows = d.rows;
        done.report.push(table);
    }
    if let (Some(pre), None, Some((model, ev))) = (&p.pretrain, a.shard, &done.main) {
        let shipped = super::pretrain::ship(
            &a.pipeline,
            &p,
            pre,
            &ctx.warehouse.join("models").join(model),
            ev,
            &heldout_rows,
        )?;
        eprintln!("pretrain: shipped {}", shipped.display());
        done.report
            .push(json!({ "stage": "ship", "status": "written", "folder": shipped }));
    }
    finish(ctx, &p, &done.report, done.lossy)
}

/// What one pipeline execution did: its stage entries, whether input was lost, and the main
/// model's folder and evaluation.
struct Executed {
    report: Vec<serde_json::Value>,
    lossy: bool,
    main: Option<(String, serde_json::Value)>,
    /// Every model trained: (row name, model folder under `models/`).
    models: Vec<(String, String)>,
    /// The held-out world's evaluations: (row name, eval result).
    rows: Vec<(String, serde_json::Value)>,
}

/// What the data stages leave for the model stages: what arrived, the table versions a sample
/// is built from, and the annotated sessions.
struct Prepared {
    arrivals: super::nightly::Arrivals,
    data: BTreeMap<String, String>,
    sessions: Vec<String>,
}

impl<'a> Stages<'a> {
    fn new(wh: &'a Warehouse, pipeline: &str) -> anyhow::Result<Stages<'a>> {
        Ok(Stages {
            wh,
            pipeline: pipeline.to_string(),
            history: lineage::runs(wh)?,
            report: vec![],
            logs: vec![],
            digest: Default::default(),
            validated: BTreeMap::new(),
        })
    }
}

/// The data stages of `p` (simulate or the inbox, ingest, annotate, cache): whether input was
/// lost, and what the model stages need (None for a shard, which only ingests).
fn prepare(
    st: &mut Stages<'_>,
    p: &Pipeline,
    a: &Args,
) -> anyhow::Result<(bool, Option<Prepared>)> {
    let wh = st.wh;
    let inputs = match (&a.inbox, &p.simulate) {
        (Some(inbox), _) => vec![inbox.clone()],
        (None, Some(sim)) => {
            let world = crate::sim::world::world_text(&sim.world)?;
            let params = json!({ "simulate": sim, "logs": p.logs, "world_blake3": blake3::hash(world.as_bytes()).to_hex().to_string() });
            // The logs' digest is the output: deleting or editing a log reruns the simulation.
            st.set_logs(ingest::collect_inputs(std::slice::from_ref(&p.logs)));
            let logs = p.logs.clone();
            let ran = st.stage("simulate", params, BTreeMap::new(), |rec| {
                let pb = super::bar(sim.sessions as u64, "simulate");
                let r = crate::sim::run(sim, &logs, &|d, _| pb.set_position(d as u64))?;
                pb.finish_and_clear();
                eprintln!(
                    "simulate: {} sessions, {} frames in {:.1} s",
                    r.files.len(),
                    r.frames,
                    r.seconds
                );
                rec.outputs.insert(
                    "logs".into(),
                    logs_digest(&ingest::collect_inputs(std::slice::from_ref(&logs)))?,
                );
                Ok(r)
            })?;
            if matches!(ran, Done::Ran(_)) {
                // The simulation rewrote the logs: the digest taken before is stale.
                st.digest = Default::default();
            }
            vec![p.logs.clone()]
        }
        (None, None) => anyhow::bail!(
            "{}: no [simulate] section and no --inbox: nothing to ingest",
            a.pipeline.display()
        ),
    };
    let mut files = ingest::collect_inputs(&inputs);
    if let Some(sh) = a.shard {
        files.retain(|f| sh.owns(f));
    }
    st.set_logs(files.clone());
    let mut lossy = false;
    let ingest_in = BTreeMap::from([("logs".to_string(), st.logs_digest()?)]);
    let done = st.stage("ingest", json!({ "lidar_topic": null }), ingest_in, |rec| {
        let pb = super::bar(files.len() as u64, "ingest");
        let reports = ingest::ingest(wh, &files, &IngestOptions::default(), &|| pb.inc(1))?;
        pb.finish_and_clear();
        for r in &reports {
            eprintln!(
                "ingest: {:<8} {:>6} frames {:>9} points  {}",
                r.status, r.lidar_frames, r.lidar_points, r.path
            );
            if r.status != "clean" && r.status != "skipped" {
                rec.warnings.push(format!(
                    "{}: {} {}",
                    r.path,
                    r.status,
                    r.error.clone().unwrap_or_default()
                ));
            }
        }
        rec.outputs = lineage::versions(wh, &Table::INGEST)?;
        Ok(reports)
    })?;
    let mut arrivals = super::nightly::Arrivals::default();
    if let Done::Ran(reports) = &done {
        lossy |= reports
            .iter()
            .any(|r| r.status != "clean" && r.status != "skipped");
        arrivals.files = reports.clone();
    }
    if let Some(sh) = a.shard {
        eprintln!(
            "shard {}/{}: {} logs ingested; run `sogm run {}` once without --shard when every shard is done",
            sh.index,
            sh.count,
            files.len(),
            a.pipeline.display()
        );
        return Ok((lossy, None));
    }
    let params = json!({ "slam": p.slam, "annotate": p.annotate });
    let done = st.stage(
        "annotate",
        params,
        lineage::versions(wh, &Table::INGEST)?,
        |rec| {
            let ann =
                crate::annotate::annotate(wh, &p.slam, &p.annotate, &super::annotate::progress())?;
            super::annotate::print_report(&ann);
            rec.warnings
                .extend(ann.failed.iter().map(|f| format!("{f:?}")));
            rec.outputs = lineage::versions(wh, &ANNOTATE_OUT)?;
            Ok(ann)
        },
    )?;
    if let Done::Ran(ann) = &done {
        lossy |= !ann.failed.is_empty();
        arrivals.annotate = Some(ann.clone());
    }
    let params = json!({ "slam": p.slam, "sogm": p.sogm });
    let cache_in = lineage::versions(wh, &CACHE_IN)?;
    st.stage("cache", params, cache_in, |rec| {
        let cache = crate::sogm::build_cache(wh, &p.slam, &p.sogm, &super::annotate::progress())?;
        super::cache::print_report(&cache);
        rec.outputs = lineage::versions(wh, &[Table::Frames2d])?;
        Ok(cache)
    })?;
    // The training data: the annotated sessions at these table versions.
    let sessions = crate::annotate::annotated_sessions(wh)?;
    // Every table a sample is built from, so that `sogm rerun` can read them all at these
    // versions.
    let data = lineage::versions(
        wh,
        &[
            Table::Frames2d,
            Table::Labels,
            Table::Poses,
            Table::AnnotationRuns,
            Table::LidarPoints,
            Table::LidarFrames,
            // Samples are deskewed again from the raw points.
            Table::Odometry,
            Table::Transforms,
            // The tracker input's detector masks the permanent map of earlier sessions.
            Table::PermanentMap,
        ],
    )?;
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
fn execute(p: &Pipeline, a: &Args, root: &Path) -> anyhow::Result<Executed> {
    let wh = Warehouse::open(root)?;
    // One pipeline run per warehouse at a time; the stage history is read under the lock.
    // Shards only ingest, which is safe side by side (one commit per session), so they share.
    let _lock = match a.shard {
        None => Some(wh.lock_stages(&format!("run {}", a.pipeline.display()))?),
        Some(_) => None,
    };
    let mut st = Stages::new(&wh, &p.name)?;
    let (lossy, prepared) = prepare(&mut st, p, a)?;
    let Some(Prepared {
        arrivals,
        data,
        sessions,
    }) = prepared
    else {
        return Ok(Executed {
            report: st.report,
            lossy,
            main: None,
            models: vec![],
            rows: vec![],
        });
    };
    if let Some(n) = &p.nightly {
        let night = super::nightly::finish(&mut st, p, n, &data, &sessions, &arrivals)?;
        st.report.push(night);
        return Ok(Executed {
            report: st.report,
            lossy,
            main: None,
            models: vec![],
            rows: vec![],
        });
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
    let main_cfg = if a.quick {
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
    let main = train_eval(&mut st, p, &main_cfg, &ds)?;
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
                .apply(&p.train, a.quick.then_some(&p.quick))
                .map_err(|e| anyhow::anyhow!(e))?;
            eprintln!("ablation: {}", row.name);
            if let Some((m, ev)) = train_eval(&mut st, p, &cfg, &ds)? {
                rows.push((row.name.clone(), ev));
                models.push((row.name.clone(), m));
            }
        }
        let dir = wh
            .root()
            .join("reports")
            .join(format!("ablation-{}", p.name));
        let w = crate::eval::report::write_ablation(&rows, &dir, &ABLATION_HEADING)?;
        eprintln!("ablation report: {}", w.display());
        st.report.push(table_entry("ablation_report", &w, &rows));
    }
    Ok(Executed {
        report: st.report,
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
fn table_entry(
    stage: &str,
    markdown: &Path,
    rows: &[(String, serde_json::Value)],
) -> serde_json::Value {
    let rows: Vec<_> = rows
        .iter()
        .map(|(n, e)| {
            let m = &e["predictors"]["model"];
            json!({ "name": n, "ap_tot": m["ap_tot"], "ap_1s": m["ap_1s"], "ap_2s": m["ap_2s"] })
        })
        .collect();
    json!({ "stage": stage, "status": "written", "markdown": markdown, "rows": rows })
}

/// Scores every model of the run (`models`: row name, folder under `<root>/models/`) on the
/// held-out world's sessions, in their own warehouse (`<root>/heldout/<world>/`): its data
/// stages, one keyed eval stage per model, and the table in
/// `<root>/reports/heldout-<pipeline>/report.md`.
fn heldout(
    h: &crate::pipeline::HeldOutWorld,
    base: &Pipeline,
    a: &Args,
    root: &Path,
    models: &[(String, String)],
) -> anyhow::Result<(Executed, serde_json::Value)> {
    let sub = h.pipeline(base);
    let dir = root.join("heldout").join(h.name());
    eprintln!("held-out world: {} (warehouse {})", h.name(), dir.display());
    let wh = Warehouse::open(&dir)?;
    let _lock = wh.lock_stages(&format!("run {} (held-out world)", a.pipeline.display()))?;
    let mut st = Stages::new(&wh, &sub.name)?;
    let (lossy, prepared) = prepare(&mut st, &sub, a)?;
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
            eprintln!("held-out world: {name}");
            let ev = eval_model_at(&mut st, &sub, model, &root.join("models").join(model), &ds)?;
            rows.push((name.clone(), ev));
        }
    }
    let out = root.join("reports").join(format!("heldout-{}", base.name));
    let title = format!("Held-out world: {}", h.name());
    let intro = format!(
        "Every model of the ablation, trained in the `{}` world, scored on {} sessions of the `{}` world, which none of them saw ({} people, seed {}), beside the baselines on the same frames (dynamic channel, AP in %, MSE in 1e-4).",
        base.simulate.as_ref().map_or_else(
            || "training".into(),
            |s| crate::pipeline::world_name(&s.world)
        ),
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
    eprintln!("held-out world report: {}", w.display());
    let entry = table_entry("heldout_report", &w, &rows);
    Ok((
        Executed {
            report: st.report,
            lossy,
            main: None,
            models: vec![],
            rows,
        },
        entry,
    ))
}

/// Prints what the run did and picks the exit status.
fn finish(
    ctx: &Ctx,
    p: &Pipeline,
    report: &[serde_json::Value],
    lossy: bool,
) -> anyhow::Result<Outcome> {
    emit(
        ctx,
        &json!({ "pipeline": p.name, "stages": report }),
        || {
            let ran: Vec<&str> = report
                .iter()
                .filter(|s| s["status"] != "skipped")
                .filter_map(|s| s["stage"].as_str())
                .collect();
            format!(
                "pipeline {} done: ran {}; `sogm runs` lists every stage run, `sogm sessions` the sessions",
                p.name,
                if ran.is_empty() {
                    "nothing new".into()
                } else {
                    ran.join(", ")
                }
            )
        },
    );
    Ok(if lossy {
        Outcome::DataLoss
    } else {
        Outcome::Ok
    })
}

pub(super) fn print_eval(ev: &serde_json::Value) {
    let Some(preds) = ev["predictors"].as_object() else {
        return;
    };
    for (k, v) in preds {
        let f = |n: &str| v[n].as_f64().unwrap_or(f64::NAN);
        eprintln!(
            "eval: {k:<12} AP 1 s {:5.1}  AP 2 s {:5.1}  AP_tot {:5.1}  MSE {:6.1}e-4 ({} frames)",
            f("ap_1s"),
            f("ap_2s"),
            f("ap_tot"),
            f("mse"),
            ev["frames"]
        );
    }
}

/// `lineage.json` beside the checkpoint: what the model was trained on and with, so the folder
/// says where it came from even when copied out of the warehouse.
fn write_model_card(dir: &Path, rec: &RunRecord, model_id: &str) -> anyhow::Result<()> {
    let card = json!({
        "model_id": model_id,
        "run_id": rec.run_id,
        "stage_key": rec.key,
        "dataset": rec.inputs,
        "params": rec.params,
        "code_version": rec.code_version,
    });
    let tmp = dir.join("lineage.json.partial");
    std::fs::write(&tmp, serde_json::to_string_pretty(&card)?)?;
    std::fs::rename(&tmp, dir.join("lineage.json"))?;
    Ok(())
}

/// What a model stage works on: the table versions it reads and the session split.
pub(super) struct Dataset<'a> {
    pub versions: &'a BTreeMap<String, String>,
    pub train: &'a [String],
    /// Held out from training to choose the checkpoint on (`[train] select_sessions`).
    pub select: &'a [String],
    pub val: &'a [String],
}

/// The train stage on `train`'s settings, then eval and the report of its model; the model
/// folder and the eval result when a model came out.
fn train_eval(
    st: &mut Stages<'_>,
    p: &Pipeline,
    train: &crate::train::TrainConfig,
    ds: &Dataset<'_>,
) -> anyhow::Result<Option<(String, serde_json::Value)>> {
    let Some(model) = train_model(st, p, train, ds)? else {
        return Ok(None);
    };
    let ev = eval_model(st, p, &model, ds)?;
    Ok(Some((model, ev)))
}

/// The train stage: the model folder name under `models/` (None when the data held no sample).
pub(super) fn train_model(
    st: &mut Stages<'_>,
    p: &Pipeline,
    train: &crate::train::TrainConfig,
    ds: &Dataset<'_>,
) -> anyhow::Result<Option<String>> {
    let wh = st.wh;
    let (data, train_s, select_s, val_s) = (ds.versions, ds.train, ds.select, ds.val);
    let (train, pretrained) = super::pretrain::resolve(train)?;
    let train = &train;
    let params = json!({ "train": train, "sogm": p.sogm, "slam": p.slam, "train_sessions": train_s, "select_sessions": select_s, "val_sessions": val_s });
    let mut validated = None;
    let mut inputs = data.clone();
    // A new shipped model is a new starting point: it is an input of the stage.
    if let Some(id) = pretrained {
        inputs.insert("pretrained".into(), id);
    }
    let done = st.stage("train", params, inputs, |rec| {
        let name = rec.key[..16].to_string();
        let dir = wh.root().join("models").join(&name);
        match crate::train::train(wh, &p.slam, &p.sogm, train, &dir, &super::annotate::progress()) {
            // Logs too short for a single sample (under 3 s of future) leave nothing to train on:
            // the data stages above are kept, training and evaluation are skipped with the reason.
            // Every other refusal (a missing snapshot, an unannotated validation session) fails.
            Err(crate::train::TrainError::NoSamples(why)) => {
                eprintln!("train: skipped: {why}");
                rec.status = "skipped".into();
                rec.detail = json!({ "reason": why });
                Ok(None)
            }
            Err(e) => Err(e.into()),
            Ok(mut tr) => {
                // A snapshot's training reads its pinned tables, the eval stage the current ones.
                if let Some(ev) = tr.final_validation.take().filter(|_| train.snapshot.is_none()) {
                    validated = Some((name.clone(), (tr.val_sessions.clone(), ev)));
                }
                for e in &tr.epochs {
                    let val = e.val_ap_tot.map_or(String::new(), |v| format!(", validation AP_tot {v:.1}"));
                    eprintln!("train: epoch {} loss {:.4} (init {:.4}, propagation {:.4}, 3D {:.4}) {:.2} samples/s{val}", e.epoch, e.loss, e.loss_init, e.loss_prop, e.loss_3d, e.samples_per_s);
                }
                let model_id = crate::warehouse::registry::weights_id(&dir)?;
                write_model_card(&dir, rec, &model_id)?;
                rec.outputs.insert("model".into(), name);
                Ok(Some(json!({ "model": rec.key[..16], "model_id": model_id, "train": tr })))
            }
        }
    })?;
    if let Some((name, v)) = validated {
        st.validated.insert(name, v);
    }
    Ok(match &done {
        Done::Ran(Some(_)) => st
            .history
            .last()
            .and_then(|r| r.outputs.get("model").cloned()),
        Done::Ran(None) => None,
        Done::Skipped(prev) => prev.outputs.get("model").cloned(),
    })
}

/// The eval stage of `model` on `val_s`, then its report under `reports/<model>/`: the eval
/// result as JSON.
pub(super) fn eval_model(
    st: &mut Stages<'_>,
    p: &Pipeline,
    model: &str,
    ds: &Dataset<'_>,
) -> anyhow::Result<serde_json::Value> {
    let dir = st.wh.root().join("models").join(model);
    eval_model_at(st, p, model, &dir, ds)
}

/// The eval stage of the model in `model_dir` (named `model`, its folder name where it was
/// trained), then its report under `reports/<model>/` of this warehouse.
fn eval_model_at(
    st: &mut Stages<'_>,
    p: &Pipeline,
    model: &str,
    model_dir: &Path,
    ds: &Dataset<'_>,
) -> anyhow::Result<serde_json::Value> {
    let wh = st.wh;
    let (data, val_s) = (ds.versions, ds.val);
    let mut eval_in = data.clone();
    eval_in.insert("model".into(), model.to_string());
    let params =
        json!({ "sogm": p.sogm, "slam": p.slam, "tracker": p.tracker, "val_sessions": val_s });
    // The train stage of this run validated this very checkpoint with the same settings, on
    // the same tables (nothing is written between the two stages): the same result.
    let validated = st
        .validated
        .remove(model)
        .filter(|(sessions, _)| sessions.as_slice() == val_s)
        .map(|(_, ev)| ev);
    // (The record's detail stays the eval result itself: a later skip returns it.)
    let full = crate::eval::sogm::EvalOptions::full(&p.tracker);
    let done = st.stage("eval", params, eval_in, |_| match validated {
        Some(mut ev) => {
            eprintln!(
                "eval: {model}: the train stage's final validation, same checkpoint and sessions; \
                 scoring the baselines beside it"
            );
            let base = crate::eval::sogm::evaluate(wh, &p.slam, &p.sogm, None, None, val_s, &full)?;
            ev.add_baselines(base);
            Ok(ev)
        }
        None => Ok(crate::eval::sogm::evaluate(
            wh,
            &p.slam,
            &p.sogm,
            Some(model_dir),
            None,
            val_s,
            &full,
        )?),
    })?;
    let detail = match &done {
        Done::Ran(ev) => serde_json::to_value(ev)?,
        Done::Skipped(prev) => prev.detail.clone(),
    };
    print_eval(&detail);
    // The report is derived from the eval result alone and takes well under a second, so it
    // is rewritten on every run rather than keyed.
    let dir = wh.root().join("reports").join(model);
    std::fs::create_dir_all(&dir)?;
    let ev_path = dir.join("eval.json");
    std::fs::write(&ev_path, detail.to_string())?;
    let w = crate::eval::report::write(&ev_path, None, None, &[], &dir)?;
    eprintln!("report: {}", w.markdown.display());
    st.report.push(
        json!({ "stage": "report", "status": "written", "markdown": w.markdown, "html": w.html }),
    );
    Ok(detail)
}
