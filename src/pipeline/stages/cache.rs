//! The cache stage: the 2D frames of every annotated session brought up to date with its
//! labels (`sogm::build_cache`), keyed by every table the cache reads (`CACHE_IN`).

use super::CACHE_IN;
use crate::pipeline::Pipeline;
use crate::pipeline::lineage;
use crate::pipeline::runner::{Observer, RunError, Runner, StageId};
use crate::sogm::CacheReport;
use crate::warehouse::{Table, Warehouse};
use serde::{Deserialize, Serialize};

/// What the stage is keyed and replayed by.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Params {
    pub sogm: crate::sogm::SogmConfig,
}

impl Params {
    pub fn of(p: &Pipeline) -> Params {
        Params {
            sogm: p.sogm.clone(),
        }
    }
}

/// The stage's work on `wh`, with no key or record: what `run` records and `sogm rerun` replays.
pub fn body(wh: &Warehouse, params: &Params, obs: &dyn Observer) -> Result<CacheReport, RunError> {
    let progress = |w: &str, d, t| obs.progress(w, d, t);
    let cache = crate::sogm::build_cache(wh, &params.sogm, &progress)?;
    obs.log(&cache.log_line());
    Ok(cache)
}

pub fn run(r: &mut Runner<'_>, p: &Pipeline) -> Result<(), RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let params = Params::of(p);
    let inputs = lineage::versions(wh, &CACHE_IN)?;
    r.stage(
        StageId::Cache,
        serde_json::to_value(&params)?,
        inputs,
        |rec| {
            let cache = body(wh, &params, obs)?;
            rec.outputs = lineage::versions(wh, &[Table::Frames2d])?;
            Ok(cache)
        },
    )?;
    Ok(())
}
