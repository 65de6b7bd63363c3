//! The model registry as people read it (`sogm models`, the dashboard, the `models` table of
//! `sogm query`): every model folder under `<warehouse>/models/` with what its checkpoint
//! record says (epochs, network, validation score), its lineage card, its aliases, and its
//! main-job score from `<warehouse>/reports/<id>/eval.json`. The folders and aliases themselves
//! are `warehouse::registry`; reading what is inside them is this module's.

use crate::eval::sogm::SogmEval;
use crate::model::checkpoint::CheckpointRecord;
use crate::warehouse::registry::{ModelCard, RegistryError, aliases};
use polars::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Serialize)]
pub struct ModelEntry {
    /// Folder name under `models/` (the train stage's key prefix for the main job's models).
    pub id: String,
    /// First 16 hex digits of the BLAKE3 of the weights, when the lineage card records it.
    pub weights_id: Option<String>,
    pub epochs_done: u64,
    pub kpconv: Option<bool>,
    pub val_ap_tot: Option<f64>,
    /// AP_tot of the main job's evaluation of this model, when it ran.
    pub eval_ap_tot: Option<f64>,
    /// The model it was fine-tuned from (`[train] init_from`), if any.
    pub parent: Option<String>,
    pub dataset: Option<BTreeMap<String, String>>,
    pub code_version: Option<String>,
    pub aliases: Vec<String>,
    pub path: PathBuf,
}

/// Every model folder, oldest first.
pub fn list(warehouse: &Path) -> Result<Vec<ModelEntry>, RegistryError> {
    let dir = warehouse.join("models");
    let (alias_map, _) = aliases(warehouse)?;
    let mut out: Vec<(std::time::SystemTime, ModelEntry)> = std::fs::read_dir(&dir)
        .map(|r| r.filter_map(|e| e.ok()).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .filter_map(|e| {
            let path = e.path();
            // A folder without a readable checkpoint record is not a model (yet).
            let ck = CheckpointRecord::read(&path).ok()?;
            let id = e.file_name().to_string_lossy().into_owned();
            // A listing shows what it can: a folder whose card is damaged lists without lineage.
            let card = ModelCard::read(&path).ok().flatten();
            let eval = SogmEval::read(&warehouse.join("reports").join(&id).join("eval.json")).ok();
            let created = std::fs::metadata(path.join(CheckpointRecord::FILE))
                .and_then(|m| m.modified())
                .unwrap_or(std::time::UNIX_EPOCH);
            let parent = card.as_ref().and_then(|c| {
                c.params["train"]["init_from"].as_str().map(|p| {
                    Path::new(p)
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_else(|| p.to_string())
                })
            });
            let entry = ModelEntry {
                weights_id: card.as_ref().map(|c| c.model_id.clone()),
                epochs_done: ck.epochs_done as u64,
                kpconv: Some(ck.model.kpconv),
                val_ap_tot: ck.last.val_ap_tot,
                eval_ap_tot: eval.as_ref().and_then(|e| e.model()).map(|m| m.ap_tot),
                parent,
                dataset: card.as_ref().map(|c| c.dataset.clone()),
                code_version: card.as_ref().map(|c| c.code_version.clone()),
                aliases: alias_map
                    .iter()
                    .filter(|(_, v)| **v == id)
                    .map(|(k, _)| k.clone())
                    .collect(),
                path,
                id,
            };
            Some((created, entry))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.id.cmp(&b.1.id)));
    Ok(out.into_iter().map(|(_, e)| e).collect())
}

/// The listing as the table `models` of `sogm query`.
pub fn frame(m: &[ModelEntry]) -> Result<DataFrame, PolarsError> {
    let s = |f: &dyn Fn(&ModelEntry) -> Option<String>| {
        m.iter().map(f).collect::<Vec<Option<String>>>()
    };
    let cols = vec![
        Column::new("id".into(), s(&|e| Some(e.id.clone()))),
        Column::new("weights_id".into(), s(&|e| e.weights_id.clone())),
        Column::new(
            "epochs_done".into(),
            m.iter().map(|e| e.epochs_done).collect::<Vec<u64>>(),
        ),
        Column::new(
            "kpconv".into(),
            m.iter().map(|e| e.kpconv).collect::<Vec<Option<bool>>>(),
        ),
        Column::new(
            "val_ap_tot".into(),
            m.iter().map(|e| e.val_ap_tot).collect::<Vec<Option<f64>>>(),
        ),
        Column::new(
            "eval_ap_tot".into(),
            m.iter()
                .map(|e| e.eval_ap_tot)
                .collect::<Vec<Option<f64>>>(),
        ),
        Column::new("parent".into(), s(&|e| e.parent.clone())),
        Column::new("aliases".into(), s(&|e| Some(e.aliases.join(",")))),
        Column::new("code_version".into(), s(&|e| e.code_version.clone())),
        Column::new(
            "dataset".into(),
            s(&|e| {
                e.dataset
                    .as_ref()
                    .and_then(|d| serde_json::to_string(d).ok())
            }),
        ),
    ];
    Ok(DataFrame::new(m.len(), cols)?)
}
