//! The stage runner: the one place that keys a stage from its declared parameters and inputs,
//! skips it when an earlier run with that key still holds (same inputs, parameters and code,
//! outputs still in place), runs it otherwise, and records the run in the `runs` table with its
//! warnings and outputs (`pipeline::lineage`). Stages (`pipeline::stages`) declare what they
//! read and write; compositions (`pipeline::run`, `pipeline::nightly`) call them in order.

use super::lineage::{self, LineageError, RunRecord};
use crate::warehouse::{Table, Warehouse, WarehouseError};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Why a pipeline run stopped: the failing stage's own error, or a refusal of the run itself.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Pipeline(#[from] super::PipelineError),
    #[error(transparent)]
    Lineage(#[from] LineageError),
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error(transparent)]
    Registry(#[from] crate::warehouse::registry::RegistryError),
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Ingest(#[from] crate::ingest::IngestError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Sogm(#[from] crate::sogm::SogmError),
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Report(#[from] crate::eval::report::ReportError),
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
    /// A pipeline file or option that cannot run as given; the text says what to change.
    #[error("{0}")]
    Usage(String),
}

impl RunError {
    pub(crate) fn io(path: &std::path::Path, e: impl std::fmt::Display) -> RunError {
        RunError::Io {
            path: path.display().to_string(),
            msg: e.to_string(),
        }
    }
}

impl From<serde_json::Error> for RunError {
    fn from(e: serde_json::Error) -> RunError {
        RunError::Io {
            path: "(json)".into(),
            msg: e.to_string(),
        }
    }
}

/// Writes `text` beside `path` (`<name>.partial`) and renames it over, so a killed run never
/// leaves half a file behind.
pub(crate) fn write_atomic(path: &std::path::Path, text: &str) -> Result<(), RunError> {
    crate::warehouse::replace(path, text).map_err(|(p, e)| RunError::io(&p, e))
}

/// What a run tells the person watching it: progress of long steps and log lines. The command
/// line draws bars and prints to stderr; a program calling the library may drop both
/// (`Silent`).
pub trait Observer: Sync {
    /// `done` of `total` of the step `what` (a new `what` starts a new step).
    fn progress(&self, what: &str, done: u64, total: u64);
    /// One line of the run's log.
    fn log(&self, line: &str);
}

/// An observer that shows nothing.
pub struct Silent;

impl Observer for Silent {
    fn progress(&self, _: &str, _: u64, _: u64) {}
    fn log(&self, _: &str) {}
}

/// The stages a pipeline is made of. The name is what the `runs` table records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StageId {
    Simulate,
    Ingest,
    Annotate,
    Cache,
    Train,
    Eval,
    Promote,
}

impl StageId {
    pub const ALL: [StageId; 7] = [
        StageId::Simulate,
        StageId::Ingest,
        StageId::Annotate,
        StageId::Cache,
        StageId::Train,
        StageId::Eval,
        StageId::Promote,
    ];

    pub fn name(self) -> &'static str {
        match self {
            StageId::Simulate => "simulate",
            StageId::Ingest => "ingest",
            StageId::Annotate => "annotate",
            StageId::Cache => "cache",
            StageId::Train => "train",
            StageId::Eval => "eval",
            StageId::Promote => "promote",
        }
    }

    /// The stage a `runs` row names (None for a name no stage has).
    pub fn from_name(name: &str) -> Option<StageId> {
        StageId::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl std::fmt::Display for StageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Digest of a set of log files: names, sizes and contents (length-prefixed).
pub fn logs_digest(files: &[PathBuf]) -> Result<String, RunError> {
    let mut h = blake3::Hasher::new();
    for f in files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        h.update(&(name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        let mut fh = blake3::Hasher::new();
        fh.update_reader(std::fs::File::open(f).map_err(|e| RunError::io(f, e))?)
            .map_err(|e| RunError::io(f, e))?;
        h.update(fh.finalize().as_bytes());
    }
    Ok(h.finalize().to_hex()[..16].to_string())
}

/// A stage's outcome: what its body returned, or the earlier run it reused.
pub enum Done<T> {
    Ran(T),
    /// Reused an earlier run (its record).
    Skipped(Box<RunRecord>),
}

/// Runs stages against one warehouse and records each in `runs`.
pub struct Runner<'a> {
    pub wh: &'a Warehouse,
    pub obs: &'a dyn Observer,
    pipeline: String,
    pub(crate) history: Vec<RunRecord>,
    /// What this invocation did, stage by stage, for `--json`.
    pub report: Vec<serde_json::Value>,
    /// The log files whose digest is the simulate stage's output and the ingest stage's input,
    /// and that digest once computed (hashing the logs is most of a run that skips everything).
    logs: Vec<PathBuf>,
    digest: std::cell::OnceCell<String>,
    /// Models trained by this invocation, with their final validation (the sessions and the
    /// result): the eval stage that follows on the same sessions takes it instead of
    /// evaluating the same checkpoint on the same tables again.
    pub(crate) validated: BTreeMap<String, (Vec<String>, crate::eval::sogm::SogmEval)>,
}

impl<'a> Runner<'a> {
    /// A runner for pipeline `pipeline` on `wh`, with the stage history read now (callers hold
    /// the warehouse's stage lock).
    pub fn new(
        wh: &'a Warehouse,
        pipeline: &str,
        obs: &'a dyn Observer,
    ) -> Result<Runner<'a>, RunError> {
        // Every stage run adds a file to `runs`: merged once enough accumulate, so that reading
        // the history stays flat over years of nightly runs (best effort; see
        // `warehouse::compact`).
        wh.compact_due(&[Table::Runs, Table::AnnotationRuns]);
        Ok(Runner {
            wh,
            obs,
            pipeline: pipeline.to_string(),
            history: lineage::runs(wh)?,
            report: vec![],
            logs: vec![],
            digest: Default::default(),
            validated: BTreeMap::new(),
        })
    }

    /// The current value of a recorded output: a table's version, the logs' digest or the
    /// model an alias names (`alias.champion`); model folders are checked by `rec_model`.
    fn current(&self, name: &str) -> Option<String> {
        if let Some(alias) = name.strip_prefix("alias.") {
            // An unreadable registry reads as changed: the stage reruns and fails on it.
            self.wh
                .fetch(crate::warehouse::registry::ALIASES_FILE)
                .ok()?;
            return crate::warehouse::registry::aliases(self.wh.files_dir())
                .ok()?
                .0
                .get(alias)
                .cloned();
        }
        if let Some(t) = Table::from_name(name) {
            return self
                .wh
                .data_version(t)
                .ok()
                .map(|v| v.map_or("-".into(), |v| v.to_string()));
        }
        (name == "logs").then(|| self.logs_digest().ok()).flatten()
    }

    /// The logs from here on; a different list is hashed again.
    pub fn set_logs(&mut self, files: Vec<PathBuf>) {
        if files != self.logs {
            self.logs = files;
            self.digest = Default::default();
        }
    }

    /// Forgets the logs' digest (after a stage rewrote them).
    pub fn logs_changed(&mut self) {
        self.digest = Default::default();
    }

    pub fn logs_digest(&self) -> Result<String, RunError> {
        if let Some(d) = self.digest.get() {
            return Ok(d.clone());
        }
        let d = logs_digest(&self.logs)?;
        Ok(self.digest.get_or_init(|| d).clone())
    }

    /// Runs `body` unless an earlier run with the same key still holds; records the run.
    pub fn stage<T: serde::Serialize>(
        &mut self,
        stage: StageId,
        params: serde_json::Value,
        inputs: BTreeMap<String, String>,
        body: impl FnOnce(&mut RunRecord) -> Result<T, RunError>,
    ) -> Result<Done<T>, RunError> {
        let name = stage.name();
        let mut rec = RunRecord::start(&self.pipeline, name, params, inputs);
        let wh = self.wh;
        let reuse = lineage::reusable(&self.history, name, &rec.key, |k| match k {
            "model" => rec_model(wh, &rec),
            k => self.current(k),
        })
        .cloned();
        if let Some(prev) = reuse {
            self.obs.log(&format!(
                "{name}: skipped: inputs, parameters and code unchanged since run {}",
                prev.run_id
            ));
            rec.status = lineage::RunStatus::Skipped;
            rec.outputs = prev.outputs.clone();
            rec.detail = json!({ "same_as": prev.run_id });
            lineage::record(self.wh, &rec)?;
            self.report.push(json!({ "stage": name, "status": "skipped", "run_id": rec.run_id, "same_as": prev.run_id, "key": rec.key }));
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
                self.report.push(json!({ "stage": name, "status": rec.status, "run_id": rec.run_id, "key": rec.key, "result": v }));
                self.history.push(rec);
                Ok(Done::Ran(v))
            }
            Err(e) => {
                rec.status = lineage::RunStatus::Failed;
                rec.detail = json!({ "error": e.to_string() });
                // The failure is recorded when the warehouse still takes writes; the error
                // that stopped the stage is the one reported either way.
                let _ = lineage::record(self.wh, &rec);
                Err(e)
            }
        }
    }

    /// The outputs the last run of this invocation recorded.
    pub(crate) fn last_outputs(&self) -> Option<&BTreeMap<String, String>> {
        self.history.last().map(|r| &r.outputs)
    }
}

/// The model folder a train run recorded, if its checkpoint is still there.
fn rec_model(wh: &Warehouse, rec: &RunRecord) -> Option<String> {
    let name = &rec.key[..16];
    wh.has_file(&format!("models/{name}/checkpoint.safetensors"))
        .ok()?
        .then(|| name.to_string())
}

/// What a model stage works on: the table versions it reads and the session split.
pub struct Dataset<'a> {
    pub versions: &'a BTreeMap<String, String>,
    pub train: &'a [String],
    /// Held out from training to choose the checkpoint on (`[train] select_sessions`).
    pub select: &'a [String],
    pub val: &'a [String],
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stage's recorded name reads back as that stage; an unknown one as none.
    #[test]
    fn stage_names_round_trip() {
        for s in StageId::ALL {
            assert_eq!(StageId::from_name(s.name()), Some(s));
        }
        assert_eq!(StageId::from_name("trian"), None);
    }
}
