//! The annotate stage: SLAM, ray tracing and labels over every new session, relabelling
//! earlier ones (`annotate::annotate`), keyed by the ingest tables' versions. A session that
//! fails is a warning of the run; the others are annotated.

use crate::annotate::AnnotateReport;
use crate::pipeline::Pipeline;
use crate::pipeline::lineage;
use crate::pipeline::runner::{Done, RunError, Runner, StageId};
use crate::warehouse::Table;
use serde_json::json;

/// The tables annotation writes.
pub const OUT: [Table; 5] = [
    Table::Poses,
    Table::MapPoints,
    Table::PermanentMap,
    Table::Labels,
    Table::AnnotationRuns,
];

/// Annotates: the report when the stage ran (None when skipped).
pub fn run(r: &mut Runner<'_>, p: &Pipeline) -> Result<Option<AnnotateReport>, RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let params = json!({ "slam": p.slam, "annotate": p.annotate });
    let inputs = lineage::versions(wh, &Table::INGEST)?;
    let done = r.stage(StageId::Annotate, params, inputs, |rec| {
        let progress = |w: &str, d, t| obs.progress(w, d, t);
        let ann = crate::annotate::annotate(wh, &p.slam, &p.annotate, &progress)?;
        for l in ann.log_lines() {
            obs.log(&l);
        }
        rec.warnings
            .extend(ann.failed.iter().map(|f| format!("{f:?}")));
        rec.outputs = lineage::versions(wh, &OUT)?;
        Ok(ann)
    })?;
    Ok(match done {
        Done::Ran(a) => Some(a),
        Done::Skipped(_) => None,
    })
}
