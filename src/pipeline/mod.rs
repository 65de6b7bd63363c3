//! Pipeline files (`pipelines/*.toml`): which stages run, with which settings; `lineage` keys
//! each stage run and records it in the `runs` table.
//!
//! A pipeline simulates sessions (unless an inbox of real logs is given), ingests them,
//! annotates them (SLAM, ray tracing, labels), builds the 2D cache, trains and evaluates.

pub mod lineage;
pub mod registry;
pub mod snapshot;

use crate::sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("pipeline {path}: {msg}")]
    File { path: String, msg: String },
}

/// A pipeline file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pipeline {
    pub name: String,
    /// Where simulated logs are written (relative to the working directory).
    #[serde(default = "default_logs")]
    pub logs: PathBuf,
    #[serde(default)]
    pub simulate: Option<SimConfig>,
    #[serde(default)]
    pub slam: crate::slam::SlamConfig,
    #[serde(default)]
    pub annotate: crate::annotate::AnnotateConfig,
    #[serde(default)]
    pub sogm: crate::sogm::SogmConfig,
    #[serde(default)]
    pub train: crate::train::TrainConfig,
    #[serde(default)]
    pub risk: crate::risk::RiskConfig,
    #[serde(default)]
    pub navigate: crate::risk::navigate::NavigateConfig,
    /// Rows of an ablation (`pipelines/ablation.toml`): each trains and evaluates the network
    /// with these settings changed from `[train]`, on the same data.
    #[serde(default)]
    pub ablation: Vec<AblationRow>,
    /// The `--quick` profile of the ablation rows.
    #[serde(default)]
    pub quick: QuickProfile,
    /// Present in `pipelines/nightly.toml`: fine-tune the champion instead of training afresh.
    #[serde(default)]
    pub nightly: Option<NightlyConfig>,
}

/// The nightly job: after ingesting and annotating what arrived, fine-tune the champion
/// (`[train]` with `init_from` set to it) on every training session, score the candidate and
/// the champion on the same fixed validation sessions, and promote the candidate to champion
/// only when its AP_tot is higher. Without a champion, the first model is trained from scratch
/// and becomes it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NightlyConfig {
    /// The fixed validation sessions. Empty: the champion's own (its lineage card's), or for
    /// the first model `[train]`'s split (the last `val_sessions`).
    pub val_session_ids: Vec<String>,
    /// The candidate must beat the champion's AP_tot by more than this many points (0: any gain).
    pub min_gain: f64,
}

/// One ablation row: a name and the settings it changes (absent ones keep `[train]`'s).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AblationRow {
    pub name: String,
    /// Architecture preset n1-n2-n3: 4-4-3, 3-2-2 or 2-2-1.
    pub arch: Option<String>,
    pub mask: Option<crate::train::Mask>,
    pub loss_3d: Option<bool>,
    pub shared: Option<bool>,
    /// false: the 2D-only network on past grids.
    pub kpconv: Option<bool>,
}

/// Shorter training for `sogm run --quick`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QuickProfile {
    pub epochs: usize,
    pub steps_per_epoch: usize,
}

impl QuickProfile {
    /// `train` shortened to this profile's length.
    pub fn apply(&self, train: &crate::train::TrainConfig) -> crate::train::TrainConfig {
        crate::train::TrainConfig {
            epochs: self.epochs,
            steps_per_epoch: self.steps_per_epoch,
            ..train.clone()
        }
    }
}

impl Default for QuickProfile {
    fn default() -> Self {
        QuickProfile {
            epochs: 1,
            steps_per_epoch: 10,
        }
    }
}

impl AblationRow {
    /// `[train]` with this row's changes (and the quick profile's length when given).
    pub fn apply(
        &self,
        base: &crate::train::TrainConfig,
        quick: Option<&QuickProfile>,
    ) -> crate::train::TrainConfig {
        let mut t = base.clone();
        if let Some(a) = &self.arch {
            let width = if t.model.width >= 100 { "paper" } else { "cpu" };
            if let Some(m) = crate::model::ModelConfig::preset(a, width) {
                t.model = crate::model::ModelConfig {
                    shared: t.model.shared,
                    kpconv: t.model.kpconv,
                    ..m
                };
            }
        }
        if let Some(m) = self.mask {
            t.mask = m;
        }
        if let Some(l) = self.loss_3d {
            t.loss_3d = l;
        }
        if let Some(s) = self.shared {
            t.model.shared = s;
        }
        if let Some(k) = self.kpconv {
            t.model.kpconv = k;
        }
        match quick {
            Some(q) => q.apply(&t),
            None => t,
        }
    }
}

fn default_logs() -> PathBuf {
    PathBuf::from("logs")
}

impl Default for Pipeline {
    /// No simulation, every stage at its defaults.
    fn default() -> Self {
        Pipeline {
            name: "default".into(),
            logs: default_logs(),
            simulate: None,
            slam: Default::default(),
            annotate: Default::default(),
            sogm: Default::default(),
            train: Default::default(),
            risk: Default::default(),
            navigate: Default::default(),
            ablation: vec![],
            quick: Default::default(),
            nightly: None,
        }
    }
}

impl Pipeline {
    /// The stage settings of a pipeline file, or every stage's defaults without one.
    pub fn load_or_default(path: Option<&Path>) -> Result<Pipeline, PipelineError> {
        path.map_or_else(|| Ok(Pipeline::default()), Pipeline::load)
    }

    pub fn load(path: &Path) -> Result<Pipeline, PipelineError> {
        let err = |msg: String| PipelineError::File {
            path: path.display().to_string(),
            msg,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let mut p: Pipeline = toml::from_str(&text).map_err(|e| err(e.to_string()))?;
        // World paths are relative to the repository root (the pipeline folder's parent).
        if let Some(sim) = p.simulate.as_mut() {
            if sim.world.is_relative() {
                let base = path
                    .parent()
                    .and_then(Path::parent)
                    .unwrap_or(Path::new("."));
                sim.world = base.join(&sim.world);
            }
        }
        if p.navigate.world.is_relative() {
            let base = path
                .parent()
                .and_then(Path::parent)
                .unwrap_or(Path::new("."));
            p.navigate.world = base.join(&p.navigate.world);
        }
        Ok(p)
    }
}
