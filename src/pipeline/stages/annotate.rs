//! The annotate stage: SLAM, ray tracing and labels over every new session, relabelling
//! earlier ones (`annotate::annotate`), keyed by the ingest tables' versions. A session that
//! fails is a warning of the run; the others are annotated.

use crate::annotate::AnnotateReport;
use crate::pipeline::Pipeline;
use crate::pipeline::lineage;
use crate::pipeline::runner::{Done, Observer, RunError, Runner, StageId};
use crate::warehouse::{Table, Warehouse};
use serde::{Deserialize, Serialize};

/// The tables annotation writes.
pub const OUT: [Table; 5] = [
    Table::Poses,
    Table::MapPoints,
    Table::PermanentMap,
    Table::Labels,
    Table::AnnotationRuns,
];

/// What the stage is keyed and replayed by.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Params {
    pub slam: crate::slam::SlamConfig,
    pub annotate: crate::annotate::AnnotateConfig,
}

impl Params {
    pub fn of(p: &Pipeline) -> Params {
        Params {
            slam: p.slam.clone(),
            annotate: p.annotate.clone(),
        }
    }
}

/// The stage's work on `wh`, with no key or record: what `run` records and `sogm rerun` replays.
pub fn body(
    wh: &Warehouse,
    params: &Params,
    obs: &dyn Observer,
) -> Result<AnnotateReport, RunError> {
    let progress = |w: &str, d, t| obs.progress(w, d, t);
    let ann = crate::annotate::annotate(wh, &params.slam, &params.annotate, &progress)?;
    for l in ann.log_lines() {
        obs.log(&l);
    }
    Ok(ann)
}

/// Annotates: the report when the stage ran (None when skipped).
pub fn run(r: &mut Runner<'_>, p: &Pipeline) -> Result<Option<AnnotateReport>, RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let params = Params::of(p);
    let inputs = lineage::versions(wh, &Table::INGEST)?;
    let done = r.stage(
        StageId::Annotate,
        serde_json::to_value(&params)?,
        inputs,
        |rec| {
            let ann = body(wh, &params, obs)?;
            rec.warnings
                .extend(ann.failed.iter().map(|f| format!("{f:?}")));
            rec.outputs = lineage::versions(wh, &OUT)?;
            Ok(ann)
        },
    )?;
    Ok(match done {
        Done::Ran(a) => Some(a),
        Done::Skipped(_) => None,
    })
}
