//! The promote stage of the nightly job: the candidate becomes the `challenger` and, when it
//! measured better than the champion, the `champion` (`warehouse::registry`). The alias it
//! leaves is its output, so moving the alias by hand reruns it.

use crate::pipeline::runner::{Done, RunError, Runner, StageId};
use crate::warehouse::registry;
use serde_json::json;
use std::collections::BTreeMap;

/// Promotes `candidate` (`better`: also to champion) with `reason`; whether it was promoted
/// (this run's decision, or the reused run's).
pub fn run(
    r: &mut Runner<'_>,
    candidate: &str,
    better: bool,
    reason: &str,
    params: serde_json::Value,
    inputs: BTreeMap<String, String>,
) -> Result<bool, RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let done = r.stage(StageId::Promote, params, inputs, |rec| {
        wh.fetch(registry::ALIASES_FILE)?;
        wh.fetch(&format!("models/{candidate}/checkpoint.json"))?;
        let root = wh.files_dir();
        registry::promote(root, candidate, "challenger", reason)?;
        if better {
            registry::promote(root, candidate, "champion", reason)?;
        }
        wh.publish(registry::ALIASES_FILE)?;
        if let Some(id) = registry::aliases(root)?.0.get("champion") {
            rec.outputs.insert("alias.champion".into(), id.clone());
        }
        obs.log(&format!(
            "promote: {} ({reason})",
            if better {
                format!("{candidate} is the champion")
            } else {
                format!("{candidate} is the challenger; the champion stays")
            }
        ));
        Ok(json!({ "promoted": better, "reason": reason }))
    })?;
    Ok(match done {
        Done::Ran(v) => v["promoted"].as_bool().unwrap_or(false),
        Done::Skipped(prev) => prev.detail["promoted"].as_bool().unwrap_or(false),
    })
}
