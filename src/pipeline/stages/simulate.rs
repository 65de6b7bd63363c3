//! The simulate stage: the pipeline's `[simulate]` sessions written as logs (`sim::run`). Its
//! output is the logs' digest, so deleting or editing a log reruns it.

use crate::pipeline::runner::{Done, Observer, RunError, Runner, StageId, logs_digest};
use crate::sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What the stage is keyed and replayed by: the settings, where the logs go, and the world
/// file's digest (the file is read by path, so an edit must change the key).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Params {
    pub simulate: SimConfig,
    pub logs: PathBuf,
    pub world_blake3: String,
}

impl Params {
    pub fn of(sim: &SimConfig, logs: &Path) -> Result<Params, RunError> {
        let world = crate::sim::world::world_text(&sim.world)?;
        Ok(Params {
            simulate: sim.clone(),
            logs: logs.to_path_buf(),
            world_blake3: blake3::hash(world.as_bytes()).to_hex().to_string(),
        })
    }
}

/// The stage's work, with no key or record: the logs written to `logs`, and their digest.
pub fn body(
    params: &Params,
    logs: &Path,
    obs: &dyn Observer,
) -> Result<(crate::sim::SimReport, String), RunError> {
    let sim = &params.simulate;
    let res = crate::sim::run(sim, logs, &|d, _| {
        obs.progress("simulate", d as u64, sim.sessions as u64)
    })?;
    obs.log(&format!(
        "simulate: {} sessions, {} frames in {:.1} s",
        res.files.len(),
        res.frames,
        res.seconds
    ));
    let digest = logs_digest(&crate::ingest::collect_inputs(&[logs.to_path_buf()]))?;
    Ok((res, digest))
}

pub fn run(r: &mut Runner<'_>, sim: &SimConfig, logs: &Path) -> Result<(), RunError> {
    let params = Params::of(sim, logs)?;
    r.set_logs(crate::ingest::collect_inputs(&[logs.to_path_buf()]));
    let obs = r.obs;
    let ran = r.stage(
        StageId::Simulate,
        serde_json::to_value(&params)?,
        BTreeMap::new(),
        |rec| {
            let (res, digest) = body(&params, logs, obs)?;
            rec.outputs.insert("logs".into(), digest);
            Ok(res)
        },
    )?;
    if matches!(ran, Done::Ran(_)) {
        // The simulation rewrote the logs: the digest taken before is stale.
        r.logs_changed();
    }
    Ok(())
}
