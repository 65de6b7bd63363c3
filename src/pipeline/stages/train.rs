//! The train stage: the network trained on the dataset's training sessions, its checkpoint
//! chosen on the selection sessions and validated on the validation ones (`train::train`),
//! into `<warehouse>/models/<first 16 hex digits of the stage key>/` with a `lineage.json`.
//! A shipped model it starts from (`[train] pretrained`) is one of its inputs.

use crate::pipeline::Pipeline;
use crate::pipeline::lineage::RunRecord;
use crate::pipeline::runner::{Dataset, Done, RunError, Runner, StageId};
use crate::warehouse::registry::ModelCard;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::Path;

/// What the stage is keyed and replayed by: the training settings with their starting point
/// resolved, the sample settings, and the session split.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Params {
    pub train: crate::train::TrainConfig,
    pub sogm: crate::sogm::SogmConfig,
    pub train_sessions: Vec<String>,
    #[serde(default)]
    pub select_sessions: Vec<String>,
    pub val_sessions: Vec<String>,
}

/// The stage's work on `wh` into the model folder `dir`, with no key or record: what `run`
/// records and `sogm rerun` replays. The training error is kept as it is, for `run` to tell a
/// dataset without samples from a failure.
pub fn body(
    wh: &crate::warehouse::Warehouse,
    params: &Params,
    dir: &Path,
    obs: &dyn crate::pipeline::runner::Observer,
) -> Result<crate::train::TrainReport, crate::train::TrainError> {
    let progress = |w: &str, d, t| obs.progress(w, d, t);
    // A starting model in an object-store warehouse is named by its place in the bucket (so
    // the stage key is the same on every machine) and read from a local copy.
    let mut cfg = params.train.clone();
    if let Some(from) = &cfg.init_from {
        let local = wh
            .local(from)
            .map_err(|e| crate::train::TrainError::Checkpoint {
                path: from.display().to_string(),
                msg: format!("copying the starting model down: {e}"),
            })?;
        cfg.init_from = Some(local);
    }
    crate::train::train(wh, &params.sogm, &cfg, dir, &progress)
}

/// Trains on `train`'s settings: the model folder name under `models/` (None when the data
/// held no sample).
pub fn run(
    r: &mut Runner<'_>,
    p: &Pipeline,
    train: &crate::train::TrainConfig,
    ds: &Dataset<'_>,
) -> Result<Option<String>, RunError> {
    let (wh, obs) = (r.wh, r.obs);
    let (train, pretrained) = crate::pipeline::ship::resolve(train, obs)?;
    let train = &train;
    let params = Params {
        train: train.clone(),
        sogm: p.sogm.clone(),
        train_sessions: ds.train.to_vec(),
        select_sessions: ds.select.to_vec(),
        val_sessions: ds.val.to_vec(),
    };
    let mut validated = None;
    let mut inputs = ds.versions.clone();
    // A new shipped model is a new starting point: it is an input of the stage.
    if let Some(id) = pretrained {
        inputs.insert("pretrained".into(), id);
    }
    let done = r.stage(StageId::Train, serde_json::to_value(&params)?, inputs, |rec| {
        let name = rec.key[..16].to_string();
        // On an object store, an interrupted run's last published checkpoint resumes.
        let dir = wh.fetch(&format!("models/{name}"))?;
        match body(wh, &params, &dir, obs) {
            // Logs too short for a single sample (under 3 s of future) leave nothing to train on:
            // the data stages above are kept, training and evaluation are skipped with the reason.
            // Every other refusal (a missing snapshot, an unannotated validation session) fails.
            Err(crate::train::TrainError::NoSamples(why)) => {
                obs.log(&format!("train: skipped: {why}"));
                rec.status = crate::pipeline::lineage::RunStatus::Skipped;
                rec.detail = json!({ "reason": why });
                Ok(None)
            }
            Err(e) => Err(e.into()),
            Ok(mut tr) => {
                // A snapshot's training reads its pinned tables, the eval stage the current ones.
                if let Some(ev) = tr.final_validation.take().filter(|_| train.snapshot.is_none()) {
                    validated = Some((name.clone(), (tr.val_sessions.clone(), ev)));
                }
                for e in &tr.epochs {
                    let val = e.val_ap_tot.map_or(String::new(), |v| format!(", validation AP_tot {v:.1}"));
                    obs.log(&format!("train: epoch {} loss {:.4} (init {:.4}, propagation {:.4}, 3D {:.4}) {:.2} samples/s{val}", e.epoch, e.loss, e.loss_init, e.loss_prop, e.loss_3d, e.samples_per_s));
                }
                let model_id = crate::warehouse::registry::weights_id(&dir)?;
                write_model_card(&dir, rec, &model_id)?;
                wh.publish(&format!("models/{name}"))?;
                rec.outputs.insert("model".into(), name);
                Ok(Some(json!({ "model": rec.key[..16], "model_id": model_id, "train": tr })))
            }
        }
    })?;
    if let Some((name, v)) = validated {
        r.validated.insert(name, v);
    }
    Ok(match &done {
        Done::Ran(Some(_)) => r.last_outputs().and_then(|o| o.get("model").cloned()),
        Done::Ran(None) => None,
        Done::Skipped(prev) => prev.outputs.get("model").cloned(),
    })
}

/// `lineage.json` beside the checkpoint: what the model was trained on and with, so the folder
/// says where it came from even when copied out of the warehouse.
fn write_model_card(dir: &Path, rec: &RunRecord, model_id: &str) -> Result<(), RunError> {
    let card = ModelCard {
        model_id: model_id.to_string(),
        run_id: rec.run_id.clone(),
        stage_key: rec.key.clone(),
        dataset: rec.inputs.clone(),
        params: rec.params.clone(),
        code_version: rec.code_version.clone(),
    };
    Ok(card.write(dir)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the nightly job reads of its champion's card: the shipped card's parameters read as
    /// this stage's.
    #[test]
    fn a_model_cards_parameters_read_as_the_train_stages() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pretrained/office-flow");
        let card = ModelCard::read(&dir).expect("card").expect("there");
        let p = Params::deserialize(&card.params).expect("train parameters");
        assert_eq!(p.val_sessions.len(), 1);
    }
}
