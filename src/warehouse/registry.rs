//! The model registry's storage: the model folders under `<warehouse>/models/`, their lineage
//! cards, and the aliases `champion` and `challenger`. What a folder's checkpoint record and
//! evaluation say is read above the warehouse (`eval::models`), which knows no network.
//!
//! A model folder holds its weights and settings (`checkpoint.*`, written by `train`), its
//! lineage card (`lineage.json`, `ModelCard`, written by `sogm run`: dataset table versions,
//! parameters, code version) and, once evaluated by the main job,
//! `<warehouse>/reports/<id>/eval.json`.
//! Aliases live in `<warehouse>/models/aliases.json` with the history of every promotion,
//! replaced atomically (write beside, rename over).

use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const ALIASES: [&str; 2] = ["champion", "challenger"];

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
    #[error("{0}")]
    Usage(String),
}

/// A model's lineage card, `<model folder>/lineage.json`: what the train stage made it from,
/// so that the folder says where it came from even when copied out of the warehouse.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct ModelCard {
    /// The weights id (`weights_id`).
    pub model_id: String,
    /// The train run that wrote the model, and its stage key.
    pub run_id: String,
    pub stage_key: String,
    /// The train stage's inputs: table versions, and the shipped model it started from.
    pub dataset: BTreeMap<String, String>,
    /// The train stage's parameters as it recorded them; the pipeline reads them as that
    /// stage's own `Params`, which this layer does not know.
    pub params: Value,
    pub code_version: String,
}

impl ModelCard {
    pub(crate) const FILE: &str = "lineage.json";

    /// The card of the model in `dir`: None for a folder without one (a model trained by
    /// `sogm train`, outside a pipeline); an error naming the file when it cannot be read or
    /// holds no card.
    pub(crate) fn read(dir: &Path) -> Result<Option<ModelCard>, RegistryError> {
        let path = dir.join(ModelCard::FILE);
        let bad = |msg: String| RegistryError::Io {
            path: path.display().to_string(),
            msg: format!(
                "{msg}; the model's lineage card cannot be read (restore it from the folder the model was copied from, or move it away: the model then has no recorded lineage)"
            ),
        };
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(bad(e.to_string())),
        };
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| bad(format!("not a lineage card ({e})")))
    }

    /// Writes the card into `dir`, beside and renamed over, so a killed run never leaves half a
    /// card.
    pub(crate) fn write(&self, dir: &Path) -> Result<(), RegistryError> {
        let path = dir.join(ModelCard::FILE);
        let io = |p: &Path, e: String| RegistryError::Io {
            path: p.display().to_string(),
            msg: e,
        };
        // Through a JSON value, whose keys are sorted: the cards written before this struct
        // existed have their keys in that order.
        let text = serde_json::to_value(self)
            .and_then(|v| serde_json::to_string_pretty(&v))
            .map_err(|e| io(&path, e.to_string()))?;
        super::replace(&path, text).map_err(|(p, e)| io(&p, e.to_string()))
    }
}

/// A model's weights id: the first 16 hex digits of a BLAKE3 over the tensors of
/// `<dir>/checkpoint.safetensors` in name order (each name, dtype, shape and bytes). Not of the
/// file itself: burn writes the header's metadata from a hash map, in an order that changes from
/// one process to the next, so equal weights made files that differ.
pub fn weights_id(dir: &Path) -> Result<String, RegistryError> {
    let path = dir.join("checkpoint.safetensors");
    let bad = |msg: String| RegistryError::Io {
        path: path.display().to_string(),
        msg,
    };
    let bytes = std::fs::read(&path).map_err(|e| bad(e.to_string()))?;
    let n = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| bad("not a safetensors file (shorter than its header length)".into()))?
        as usize;
    let header: serde_json::Map<String, Value> = bytes
        .get(8..8usize.saturating_add(n))
        .ok_or_else(|| bad("safetensors header runs past the end of the file".into()))
        .and_then(|h| serde_json::from_slice(h).map_err(|e| bad(format!("header: {e}"))))?;
    let data = &bytes[8 + n..];
    let mut names: Vec<&String> = header.keys().filter(|k| *k != "__metadata__").collect();
    names.sort();
    let mut h = blake3::Hasher::new();
    for name in names {
        let t = &header[name];
        let range = t["data_offsets"]
            .as_array()
            .and_then(|o| Some(o.first()?.as_u64()? as usize..o.get(1)?.as_u64()? as usize))
            .filter(|r| r.start <= r.end && r.end <= data.len())
            .ok_or_else(|| bad(format!("tensor {name}: bad data_offsets")))?;
        let meta = format!("{name}|{}|{}", t["dtype"], t["shape"]);
        h.update(&(meta.len() as u64).to_le_bytes());
        h.update(meta.as_bytes());
        h.update(&(range.len() as u64).to_le_bytes());
        h.update(&data[range]);
    }
    Ok(h.finalize().to_hex()[..16].to_string())
}

/// Where the aliases live, relative to the warehouse's files (`Warehouse::fetch`).
pub const ALIASES_FILE: &str = "models/aliases.json";

/// Alias → model id, and the promotions so far. No `aliases.json` means no alias yet; one that
/// cannot be read or parsed is an error, never an empty registry: a `promote` on top of it would
/// overwrite the history of every promotion.
pub fn aliases(warehouse: &Path) -> Result<(BTreeMap<String, String>, Vec<Value>), RegistryError> {
    let path = warehouse.join("models").join("aliases.json");
    let bad = |msg: String| RegistryError::Io {
        path: path.display().to_string(),
        msg: format!(
            "{msg}; the model registry's aliases cannot be read (restore the file, or move it away to start a new history)"
        ),
    };
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok((BTreeMap::new(), Vec::new()));
        }
        Err(e) => return Err(bad(e.to_string())),
    };
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let Some(obj) = v["aliases"].as_object() else {
        return Err(bad("no \"aliases\" object".into()));
    };
    let map = obj
        .iter()
        .map(|(k, v)| {
            v.as_str()
                .map(|s| (k.clone(), s.to_string()))
                .ok_or_else(|| bad(format!("alias {k:?} is not a model id")))
        })
        .collect::<Result<_, _>>()?;
    let history = match &v["history"] {
        Value::Null => Vec::new(),
        Value::Array(a) => a.clone(),
        _ => return Err(bad("\"history\" is not a list".into())),
    };
    Ok((map, history))
}

/// Points `alias` at model `id` (a folder name or unique prefix) and records the promotion.
pub fn promote(
    warehouse: &Path,
    id: &str,
    alias: &str,
    reason: &str,
) -> Result<String, RegistryError> {
    if !ALIASES.contains(&alias) {
        return Err(RegistryError::Usage(format!(
            "alias must be champion or challenger (got {alias:?})"
        )));
    }
    let id = find(warehouse, id)?;
    let (mut map, mut history) = aliases(warehouse)?;
    let before = map.insert(alias.to_string(), id.clone());
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    history.push(serde_json::json!({ "alias": alias, "model": id, "replaced": before, "reason": reason, "unix_time": stamp }));
    let path = warehouse.join("models").join("aliases.json");
    let io = |e: std::io::Error| RegistryError::Io {
        path: path.display().to_string(),
        msg: e.to_string(),
    };
    let text =
        serde_json::to_string_pretty(&serde_json::json!({ "aliases": map, "history": history }))
            .unwrap_or_default();
    super::replace(&path, text).map_err(|(_, e)| io(e))?;
    Ok(id)
}

/// The model folder name under `models/` that `id` names: the whole name or a unique prefix.
fn find(warehouse: &Path, id: &str) -> Result<String, RegistryError> {
    let dir = warehouse.join("models");
    let ids: Vec<String> = std::fs::read_dir(&dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter(|e| e.path().join("checkpoint.json").exists())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    let hits: Vec<&String> = ids.iter().filter(|m| m.starts_with(id)).collect();
    match hits.as_slice() {
        [one] => Ok((*one).clone()),
        [] => Err(RegistryError::Usage(format!(
            "no model under {} has an id starting with {id:?} (there: {})",
            dir.display(),
            if ids.is_empty() {
                "none".to_string()
            } else {
                ids.join(", ")
            }
        ))),
        many => Err(RegistryError::Usage(format!(
            "model {id:?} is ambiguous: {}",
            many.iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

/// `resolve` on a warehouse that may be on an object store: the model an alias or an id
/// prefix names is copied down into the command's scratch folder first.
pub fn resolve_in(wh: &super::Warehouse, arg: &str) -> Result<PathBuf, RegistryError> {
    let store = |e: super::WarehouseError| RegistryError::Io {
        path: wh.root().display().to_string(),
        msg: e.to_string(),
    };
    if super::Warehouse::names_object_store(wh.root())
        && !Path::new(arg).join("checkpoint.json").exists()
    {
        wh.fetch(ALIASES_FILE).map_err(store)?;
        let named = aliases(wh.files_dir())?.0.get(arg).cloned();
        let id = named.or_else(|| {
            let hits: Vec<String> = wh
                .folders("models")
                .ok()?
                .into_iter()
                .filter(|m| m.starts_with(arg))
                .collect();
            (hits.len() == 1).then(|| hits[0].clone())
        });
        if let Some(id) = id {
            wh.fetch(&format!("models/{id}")).map_err(store)?;
        }
    }
    resolve(wh.files_dir(), arg)
}

/// A model argument: a checkpoint folder, an alias (`champion`, `challenger`), or the id (or
/// a unique prefix) of a model stored under `<warehouse>/models/`.
pub fn resolve(warehouse: &Path, arg: &str) -> Result<PathBuf, RegistryError> {
    let direct = PathBuf::from(arg);
    if direct.join("checkpoint.json").exists() {
        return Ok(direct);
    }
    if let Some(id) = aliases(warehouse)?.0.get(arg) {
        return Ok(warehouse.join("models").join(id));
    }
    find(warehouse, arg).map(|id| warehouse.join("models").join(id))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Equal tensors whatever order the header lists them and its metadata in; a changed
    /// byte changes the id; a truncated file is an error, not an id.
    #[test]
    fn the_weights_id_is_of_the_tensors_not_of_the_header_layout() {
        let file = |header: &str, data: &[u8]| {
            let mut b = (header.len() as u64).to_le_bytes().to_vec();
            b.extend_from_slice(header.as_bytes());
            b.extend_from_slice(data);
            let d = tempfile::tempdir().expect("tmp");
            std::fs::write(d.path().join("checkpoint.safetensors"), b).expect("write");
            d
        };
        let a = file(
            r#"{"__metadata__":{"producer":"burn","format":"safetensors"},"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
            &[1, 2, 3, 4, 5, 6, 7, 8],
        );
        let b = file(
            r#"{"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]},"__metadata__":{"format":"safetensors","producer":"burn"},"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
            &[1, 2, 3, 4, 5, 6, 7, 8],
        );
        let c = file(
            r#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
            &[1, 2, 3, 4, 5, 6, 7, 9],
        );
        let id = |d: &tempfile::TempDir| weights_id(d.path()).expect("id");
        assert_eq!(id(&a), id(&b));
        assert_ne!(id(&a), id(&c));
        let cut = file(
            r#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
            &[1, 2],
        );
        assert!(weights_id(cut.path()).is_err());
    }

    #[test]
    fn an_unreadable_alias_file_is_refused_and_promote_keeps_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let models = dir.path().join("models");
        std::fs::create_dir_all(models.join("m1")).expect("model folder");
        std::fs::write(models.join("m1").join("checkpoint.json"), "{}").expect("checkpoint");

        // No file yet: no alias, and the first promotion writes one.
        assert!(
            aliases(dir.path())
                .expect("no file is an empty registry")
                .0
                .is_empty()
        );
        promote(dir.path(), "m1", "champion", "first").expect("promote");
        let (map, history) = aliases(dir.path()).expect("written");
        assert_eq!(map.get("champion").map(String::as_str), Some("m1"));
        assert_eq!(history.len(), 1);

        // A torn or hand-edited file is an error naming it, and promote leaves it as it was.
        let path = models.join("aliases.json");
        let torn = "{\"aliases\": {\"champion\": \"m1\"}, \"history\": [";
        std::fs::write(&path, torn).expect("tear");
        let err = aliases(dir.path()).expect_err("a torn file is refused");
        assert!(err.to_string().contains("aliases.json"), "{err}");
        assert!(promote(dir.path(), "m1", "challenger", "second").is_err());
        assert!(crate::eval::models::list(dir.path()).is_err());
        assert_eq!(std::fs::read_to_string(&path).expect("still there"), torn);
    }

    #[test]
    fn a_lineage_card_reads_back_as_written_and_a_damaged_one_is_named() {
        let dir = tempfile::tempdir().expect("tmp");
        assert_eq!(ModelCard::read(dir.path()).expect("no card is none"), None);
        let card = ModelCard {
            model_id: "0123456789abcdef".into(),
            run_id: "train-01234567-1".into(),
            stage_key: "01234567".repeat(8),
            dataset: [("labels".to_string(), "3".to_string())].into(),
            params: serde_json::json!({ "val_sessions": ["s9"], "train": { "init_from": null } }),
            code_version: "0.1.0+abc".into(),
        };
        card.write(dir.path()).expect("write");
        assert_eq!(
            ModelCard::read(dir.path()).expect("read"),
            Some(card.clone())
        );
        // The keys as the cards written before the struct have them: sorted, pretty-printed.
        let text = std::fs::read_to_string(dir.path().join(ModelCard::FILE)).expect("text");
        let expect = serde_json::json!({
            "model_id": card.model_id, "run_id": card.run_id, "stage_key": card.stage_key,
            "dataset": card.dataset, "params": card.params, "code_version": card.code_version,
        });
        assert_eq!(text, serde_json::to_string_pretty(&expect).expect("json"));
        // The card shipped with the repository reads.
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("pretrained/office-flow");
        let c = ModelCard::read(&shipped)
            .expect("shipped card")
            .expect("there");
        assert_eq!(c.model_id.len(), 16);

        for bad in [&text[..text.len() / 2], r#"{"model_id": "x"}"#] {
            std::fs::write(dir.path().join(ModelCard::FILE), bad).expect("write");
            let err = ModelCard::read(dir.path())
                .expect_err("refused")
                .to_string();
            assert!(err.contains("lineage.json"), "{err}");
        }
    }
}
