//! The benchmark harnesses that `sogm bench ...` prints. Each returns its figures as JSON
//! together with the table printed without `--json`, so the command line only renders them.

pub mod annotate;
pub mod ingest;
pub mod nightly;
pub mod sample;
pub mod scale;
pub mod sim;
pub mod srm;
pub mod train;

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error(transparent)]
    Ingest(#[from] crate::ingest::IngestError),
    #[error(transparent)]
    Query(#[from] crate::warehouse::query::QueryError),
    #[error(transparent)]
    Registry(#[from] crate::warehouse::registry::RegistryError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Sogm(#[from] crate::sogm::SogmError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Risk(#[from] crate::risk::RiskError),
    #[error(transparent)]
    Pipeline(#[from] crate::pipeline::PipelineError),
    #[error(transparent)]
    Lineage(#[from] crate::pipeline::lineage::LineageError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error(transparent)]
    Pool(#[from] rayon::ThreadPoolBuildError),
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
    /// A program the harness runs (this binary, for the nightly job) failed.
    #[error("{0}")]
    Failed(String),
    #[error("{0}")]
    Usage(String),
}

/// What a harness measured: `json` is what `--json` prints, `table` the text printed otherwise.
#[derive(Debug, Clone)]
pub struct Measured {
    pub json: serde_json::Value,
    pub table: String,
}

/// Progress of a long step: what runs, done, total.
pub type Progress<'a> = &'a (dyn Fn(&str, u64, u64) + Sync);

/// The error of an I/O operation on `path`.
fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BenchError + '_ {
    move |e| BenchError::Io {
        path: path.display().to_string(),
        msg: e.to_string(),
    }
}

/// A scratch folder of this process, named after the harness, under the system temp folder
/// (the process id keeps concurrent runs apart).
fn scratch(harness: &str) -> PathBuf {
    std::env::temp_dir().join(format!("sogm-bench-{harness}-{}", std::process::id()))
}

/// Peak resident set size of this process (Linux), in kB; 0 where it cannot be read.
fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}
