//! An evaluation as `sogm eval sogm` asks for one: the model and the 2D-only baseline named by
//! checkpoint folder, registry alias or stored id, the validation sessions by id prefix (the
//! last annotated session by default), scored with every baseline (`sogm::evaluate`).

use super::sogm::{EvalOptions, SogmEval};
use crate::sogm::SogmConfig;
use crate::track::TrackerConfig;
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error(transparent)]
    Registry(#[from] crate::warehouse::registry::RegistryError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Eval(#[from] super::EvalError),
    #[error("{0}")]
    Sessions(String),
}

/// What to score, each as the user names it.
#[derive(Debug, Clone, Default)]
pub struct EvalRequest {
    pub model: Option<String>,
    /// A 2D-only network scored as the `2d_only` baseline.
    pub baseline_2d: Option<String>,
    /// Session id prefixes.
    pub sessions: Vec<String>,
}

/// The evaluation and the model folder it scored.
pub struct Evaluated {
    pub eval: SogmEval,
    pub model: Option<PathBuf>,
}

impl Evaluated {
    /// The evaluation with the model's scores at the top (and its folder as `model`), every
    /// other predictor under `baselines`.
    pub fn json(&self) -> Result<serde_json::Value, serde_json::Error> {
        let r = &self.eval;
        let mut v = serde_json::to_value(r)?;
        if let Some(m) = r.predictors.get("model") {
            for (k, x) in serde_json::to_value(m)?.as_object().into_iter().flatten() {
                v[k.as_str()] = x.clone();
            }
            v["model"] = serde_json::json!(self.model.as_ref().map(|p| p.display().to_string()));
        }
        v["baselines"] = serde_json::to_value(
            r.predictors
                .iter()
                .filter(|(k, _)| k.as_str() != "model")
                .collect::<std::collections::BTreeMap<_, _>>(),
        )?;
        Ok(v)
    }

    /// The scores of every predictor as a Markdown table.
    pub fn table(&self) -> String {
        let r = &self.eval;
        let mut s = format!(
            "{} frames of {} session(s)\n| predictor | AP 1 s | AP 2 s | AP_tot | MSE (1e-4) |\n|---|---|---|---|---|\n",
            r.frames,
            r.sessions.len()
        );
        for (k, v) in &r.predictors {
            s.push_str(&format!(
                "| {k} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                v.ap_1s, v.ap_2s, v.ap_tot, v.mse
            ));
        }
        s
    }
}

/// Scores `r` on the warehouse at `warehouse`.
pub fn evaluate(
    warehouse: &Path,
    sc: &SogmConfig,
    tracker: &TrackerConfig,
    r: &EvalRequest,
) -> Result<Evaluated, RequestError> {
    let wh = Warehouse::open(warehouse)?;
    let all = crate::annotate::annotated_sessions(&wh)?;
    let chosen: Vec<String> = if r.sessions.is_empty() {
        all.last().cloned().into_iter().collect()
    } else {
        r.sessions
            .iter()
            .map(|p| {
                all.iter()
                    .find(|s| s.starts_with(p.as_str()))
                    .cloned()
                    .ok_or_else(|| {
                        RequestError::Sessions(format!("no annotated session starts with {p:?}"))
                    })
            })
            .collect::<Result<_, _>>()?
    };
    if chosen.is_empty() {
        return Err(RequestError::Sessions(format!(
            "no annotated session in {}: run `sogm annotate` and `sogm cache` first",
            warehouse.display()
        )));
    }
    let resolve = |m: &Option<String>| {
        m.as_deref()
            .map(|m| crate::warehouse::registry::resolve_in(&wh, m))
            .transpose()
    };
    let model = resolve(&r.model)?;
    let base_2d = resolve(&r.baseline_2d)?;
    let eval = super::sogm::evaluate(
        &wh,
        sc,
        model.as_deref(),
        base_2d.as_deref(),
        &chosen,
        &EvalOptions::full(tracker),
    )?;
    Ok(Evaluated { eval, model })
}
