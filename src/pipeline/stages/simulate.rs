//! The simulate stage: the pipeline's `[simulate]` sessions written as logs (`sim::run`). Its
//! output is the logs' digest, so deleting or editing a log reruns it.

use crate::pipeline::runner::{Done, RunError, Runner, StageId, logs_digest};
use crate::sim::SimConfig;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::Path;

pub fn run(r: &mut Runner<'_>, sim: &SimConfig, logs: &Path) -> Result<(), RunError> {
    let world = crate::sim::world::world_text(&sim.world)?;
    let params = json!({ "simulate": sim, "logs": logs, "world_blake3": blake3::hash(world.as_bytes()).to_hex().to_string() });
    r.set_logs(crate::ingest::collect_inputs(&[logs.to_path_buf()]));
    let obs = r.obs;
    let ran = r.stage(StageId::Simulate, params, BTreeMap::new(), |rec| {
        let res = crate::sim::run(sim, logs, &|d, _| {
            obs.progress("simulate", d as u64, sim.sessions as u64)
        })?;
        obs.log(&format!(
            "simulate: {} sessions, {} frames in {:.1} s",
            res.files.len(),
            res.frames,
            res.seconds
        ));
        rec.outputs.insert(
            "logs".into(),
            logs_digest(&crate::ingest::collect_inputs(&[logs.to_path_buf()]))?,
        );
        Ok(res)
    })?;
    if matches!(ran, Done::Ran(_)) {
        // The simulation rewrote the logs: the digest taken before is stale.
        r.logs_changed();
    }
    Ok(())
}
