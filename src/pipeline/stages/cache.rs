//! The cache stage: the 2D frames of every annotated session brought up to date with its
//! labels (`sogm::build_cache`), keyed by every table the cache reads (`CACHE_IN`).

use super::CACHE_IN;
use crate::pipeline::Pipeline;
use crate::pipeline::lineage;
use crate::pipeline::runner::{RunError, Runner, StageId};
use crate::warehouse::Table;
use serde_json::json;

pub fn run(r: &mut Runner<'_>, p: &Pipeline) -> Result<(), RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let params = json!({ "slam": p.slam, "sogm": p.sogm });
    let inputs = lineage::versions(wh, &CACHE_IN)?;
    r.stage(StageId::Cache, params, inputs, |rec| {
        let progress = |w: &str, d, t| obs.progress(w, d, t);
        let cache = crate::sogm::build_cache(wh, &p.slam, &p.sogm, &progress)?;
        obs.log(&cache.log_line());
        rec.outputs = lineage::versions(wh, &[Table::Frames2d])?;
        Ok(cache)
    })?;
    Ok(())
}
