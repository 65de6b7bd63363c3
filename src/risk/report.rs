//! The study report (`sogm report`): the tables and plots of an evaluation's JSON and of the
//! closed-loop trials' (`eval::report::write`), with a model's predictions drawn on the session
//! the evaluation scored.

use crate::eval::report::{ReportError, Written};
use crate::sogm::SogmConfig;
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StudyReportError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Report(#[from] ReportError),
}

/// The model whose predictions the report draws, and the settings of its samples.
pub struct Pictures<'a> {
    pub model_dir: &'a Path,
    pub sogm: &'a SogmConfig,
}

/// The inputs of the report and where it goes.
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// Output of `sogm eval sogm --json`.
    pub eval: PathBuf,
    /// Output of `sogm navigate --json`.
    pub navigate: Option<PathBuf>,
    /// The episode pictures of `sogm navigate --png-dir`.
    pub episodes_dir: Option<PathBuf>,
    pub out: PathBuf,
    /// The session of the pictures (the evaluation's first session by default).
    pub session: Option<String>,
    /// Frames in the GIF.
    pub frames: usize,
}

/// Writes the report, with `pictures` of the warehouse at `warehouse` when given.
pub fn write(
    warehouse: &Path,
    pictures: Option<Pictures<'_>>,
    o: &ReportOptions,
) -> Result<Written, StudyReportError> {
    let mut drawn = Vec::new();
    if let Some(p) = pictures {
        let wh = Warehouse::open(warehouse)?;
        // The pictures show the session the evaluation scored, unless told otherwise.
        let ev: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&o.eval)?).unwrap_or_default();
        let wanted = o
            .session
            .clone()
            .or_else(|| ev["sessions"][0].as_str().map(String::from));
        let session = crate::annotate::annotated_session(&wh, wanted.as_deref(), true)?;
        drawn = crate::eval::report::write_predictions(
            &wh,
            p.sogm,
            p.model_dir,
            &session,
            o.frames,
            &o.out,
        )?;
    }
    Ok(crate::eval::report::write(
        &o.eval,
        o.navigate.as_deref(),
        o.episodes_dir.as_deref(),
        &drawn,
        &o.out,
    )?)
}
