//! Pipeline files (`pipelines/*.toml`): which stages run, with which settings; `lineage` keys
//! each stage run and records it in the `runs` table.
//!
//! A pipeline simulates sessions (unless an inbox of real logs is given), ingests them,
//! annotates them (SLAM, ray tracing, labels), builds the 2D cache, trains and evaluates.

pub mod lineage;
pub mod maintenance;
pub mod nightly;
pub mod rerun;
pub mod run;
pub mod runner;
pub mod ship;
pub mod stages;

use crate::sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("pipeline {path}: {msg}")]
    File { path: String, msg: String },
}

/// One of N workers of a per-session stage (`--shard I/N`): a log belongs to the shard its file
/// name hashes to, so every worker, given the same inbox, picks a disjoint part of it and
/// together they cover it, whatever order the files are listed in or arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<u64>().map_err(|_| bad())?,
            n.trim().parse::<u64>().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// Whether the log at `path` is this shard's.
    pub fn owns(&self, path: &Path) -> bool {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let h = blake3::hash(name.as_bytes());
        let mut first = [0u8; 8];
        first.copy_from_slice(&h.as_bytes()[..8]);
        u64::from_le_bytes(first) % self.count == self.index
    }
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
    /// The online tracking baseline of `sogm eval sogm` and `sogm navigate`.
    #[serde(default)]
    pub tracker: crate::track::TrackerConfig,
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
    /// The comparison across crowd behaviours (`pipelines/ablation.toml`).
    #[serde(default)]
    pub behaviours: Option<BehaviourStudy>,
    /// Evaluation on a world no model was trained in (`pipelines/ablation.toml`).
    #[serde(default)]
    pub heldout: Option<HeldOutWorld>,
    /// Present in `pipelines/pretrain.toml`: the run lives in its own warehouse
    /// (`<warehouse>/pretrain/<name>/`) and its model is shipped to `<dir>/<name>/`.
    #[serde(default)]
    pub pretrain: Option<PretrainConfig>,
}

/// `[pretrain]`: a long training run whose model ships with the repository, for the main and
/// nightly jobs to fine-tune from (`[train] pretrained`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    /// The shipped model's folder name.
    pub name: String,
    /// Where shipped models live (relative to the repository root).
    #[serde(default = "default_pretrained_dir")]
    pub dir: PathBuf,
}

fn default_pretrained_dir() -> PathBuf {
    PathBuf::from("pretrained")
}

/// A world's name for folders and reports: its file's stem.
pub fn world_name(world: &Path) -> String {
    world
        .file_stem()
        .map_or_else(|| "world".into(), |s| s.to_string_lossy().into_owned())
}

/// Sessions simulated in a world that no model of the pipeline was trained in, with their own
/// seeds, ingested, annotated and cached in their own warehouse (`<warehouse>/heldout/<name>/`).
/// Every model the pipeline trained (the `[train]` one and each ablation row) is scored there,
/// beside the baselines on the same frames: the paper's question of whether what was learnt in
/// one place carries to another.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeldOutWorld {
    /// World file, relative to the repository root like `[simulate].world`.
    pub world: PathBuf,
    pub scenario: crate::sim::Scenario,
    /// Sessions, all evaluated (none is trained on).
    pub sessions: usize,
    pub duration_s: f64,
    pub actors: usize,
    pub seed: u64,
}

impl Default for HeldOutWorld {
    fn default() -> Self {
        HeldOutWorld {
            world: PathBuf::from("pipelines/worlds/hall.toml"),
            scenario: crate::sim::Scenario::Mixed,
            sessions: 2,
            duration_s: 30.0,
            actors: 20,
            seed: 200,
        }
    }
}

impl HeldOutWorld {
    /// The world's name for folders and reports.
    pub fn name(&self) -> String {
        world_name(&self.world)
    }

    /// The data-only sub-pipeline of the held-out sessions: `base`'s stage settings, this
    /// world and these sessions.
    pub fn pipeline(&self, base: &Pipeline) -> Pipeline {
        base.sub_pipeline(
            &format!("heldout-{}", self.name()),
            SimConfig {
                world: self.world.clone(),
                scenario: self.scenario,
                actors: self.actors,
                duration_s: self.duration_s,
                seed: self.seed,
                sessions: self.sessions,
                ..base.simulate.clone().unwrap_or_default()
            },
        )
    }
}

/// The paper's comparison of crowd behaviours (bouncers, wanderers, flow followers): per
/// behaviour, its own simulated sessions in its own warehouse (`<warehouse>/behaviours/<name>/`),
/// annotated and cached there, a `[train]` model trained on all but the last session and
/// evaluated on the last beside the baselines.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BehaviourStudy {
    pub scenarios: Vec<crate::sim::Scenario>,
    /// Sessions per behaviour (the last is held out).
    pub sessions: usize,
    pub duration_s: f64,
    pub actors: usize,
    pub seed: u64,
}

impl Default for BehaviourStudy {
    fn default() -> Self {
        BehaviourStudy {
            scenarios: vec![
                crate::sim::Scenario::Bounce,
                crate::sim::Scenario::Wander,
                crate::sim::Scenario::Flow,
            ],
            sessions: 3,
            duration_s: 30.0,
            actors: 20,
            seed: 100,
        }
    }
}

impl BehaviourStudy {
    /// The sub-pipeline of one behaviour: `base`'s stage settings and world, this study's
    /// sessions, no ablation rows.
    pub fn pipeline(&self, base: &Pipeline, scenario: crate::sim::Scenario) -> Pipeline {
        let world = base.simulate.as_ref().map_or_else(
            || PathBuf::from("pipelines/worlds/office.toml"),
            |s| s.world.clone(),
        );
        base.sub_pipeline(
            scenario.name(),
            SimConfig {
                world,
                scenario,
                actors: self.actors,
                duration_s: self.duration_s,
                seed: self.seed,
                sessions: self.sessions,
                ..base.simulate.clone().unwrap_or_default()
            },
        )
    }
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
    /// `blocks` (the paper's) or `flow` (`model::flow`).
    pub propagation: Option<crate::model::Propagation>,
    /// Unlabelled history grids the 2D front-end reads.
    pub history_frames: Option<usize>,
    /// The online tracker's velocities and points as input.
    pub tracker_input: Option<bool>,
    /// Propagation blocks that start as the identity (`ModelConfig::identity_init`).
    pub identity_init: Option<bool>,
    /// Per-step batch norms around shared weights (`ModelConfig::step_norms`).
    pub step_norms: Option<bool>,
    /// The mean gradient of shared weights over the steps (`ModelConfig::mean_grad`).
    pub mean_grad: Option<bool>,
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
    /// A row whose `arch` is not a preset is refused with its name: training the base network
    /// under that row's name would report an ablation that never ran.
    pub fn apply(
        &self,
        base: &crate::train::TrainConfig,
        quick: Option<&QuickProfile>,
    ) -> Result<crate::train::TrainConfig, String> {
        let mut t = base.clone();
        if let Some(a) = &self.arch {
            let width = if t.model.width >= 100 { "paper" } else { "cpu" };
            let m = crate::model::ModelConfig::preset(a, width).ok_or_else(|| {
                format!(
                    "ablation row {:?}: arch {a:?} is not a preset (4-4-3, 3-2-2 or 2-2-1)",
                    self.name
                )
            })?;
            // The preset sets the sizes only; what the base chose beside them (propagation,
            // history, tracker input, shared weights, ...) stays.
            t.model = crate::model::ModelConfig {
                levels: m.levels,
                resnets: m.resnets,
                prop_resnets: m.prop_resnets,
                width: m.width,
                ..t.model
            };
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
        if let Some(p) = self.propagation {
            t.model.propagation = p;
        }
        if let Some(h) = self.history_frames {
            t.model.history_frames = h;
        }
        if let Some(k) = self.tracker_input {
            t.model.tracker_input = k;
        }
        if let Some(i) = self.identity_init {
            t.model.identity_init = i;
        }
        if let Some(n) = self.step_norms {
            t.model.step_norms = n;
        }
        if let Some(g) = self.mean_grad {
            t.model.mean_grad = g;
        }
        Ok(match quick {
            Some(q) => q.apply(&t),
            None => t,
        })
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
            tracker: Default::default(),
            risk: Default::default(),
            navigate: Default::default(),
            ablation: vec![],
            quick: Default::default(),
            nightly: None,
            behaviours: None,
            heldout: None,
            pretrain: None,
        }
    }
}

impl Pipeline {
    /// A pipeline of this one's stage settings on its own simulated sessions: named and with
    /// logs `<name>-<suffix>` (beside this one's logs, not inside: the simulation's digest
    /// covers its whole folder), no ablation rows and no studies of its own.
    fn sub_pipeline(&self, suffix: &str, sim: SimConfig) -> Pipeline {
        Pipeline {
            name: format!("{}-{suffix}", self.name),
            logs: PathBuf::from(format!("{}-{suffix}", self.logs.display())),
            simulate: Some(sim),
            ablation: vec![],
            behaviours: None,
            heldout: None,
            nightly: None,
            pretrain: None,
            ..self.clone()
        }
    }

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
        let root = path
            .parent()
            .and_then(Path::parent)
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let rebase = |w: &mut PathBuf| {
            if w.is_relative() {
                *w = root.join(&*w);
            }
        };
        if let Some(sim) = p.simulate.as_mut() {
            rebase(&mut sim.world);
        }
        if let Some(h) = p.heldout.as_mut() {
            rebase(&mut h.world);
        }
        rebase(&mut p.navigate.world);
        p.train.pretrained = p
            .train
            .pretrained
            .take()
            .filter(|d| !d.as_os_str().is_empty())
            .map(|mut d| {
                rebase(&mut d);
                d
            });
        if let Some(pre) = p.pretrain.as_mut() {
            rebase(&mut pre.dir);
        }
        // A misspelt row is refused before any stage runs.
        for row in &p.ablation {
            row.apply(&p.train, None).map_err(err)?;
        }
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row's preset changes the sizes of the base network and nothing the base chose beside
    /// them; a row's own keys apply on top.
    #[test]
    fn an_ablation_row_changes_only_what_it_names() {
        let mut base = crate::train::TrainConfig::default();
        base.model.propagation = crate::model::Propagation::Flow;
        base.model.history_frames = 6;
        base.model.tracker_input = true;
        let row: AblationRow = toml::from_str("name = \"big\"\narch = \"4-4-3\"").expect("row");
        let t = row.apply(&base, None).expect("a preset");
        let m = &t.model;
        assert_eq!(
            (m.levels, m.resnets, m.prop_resnets, m.width),
            (4, 4, 3, 16)
        );
        assert_eq!(m.propagation, crate::model::Propagation::Flow);
        assert_eq!((m.history_frames, m.tracker_input), (6, true));
        let row: AblationRow = toml::from_str(
            "name = \"blocks\"\npropagation = \"blocks\"\nhistory_frames = 0\nkpconv = false",
        )
        .expect("row");
        let m = row.apply(&base, None).expect("no preset").model;
        assert_eq!(m.propagation, crate::model::Propagation::Blocks);
        assert_eq!(
            (m.history_frames, m.tracker_input, m.kpconv),
            (0, true, false)
        );
        assert_eq!((m.levels, m.width), (base.model.levels, base.model.width));
    }

    #[test]
    fn a_misspelt_arch_in_an_ablation_row_is_refused_when_the_pipeline_loads() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("ablation.toml");
        let text = "name = \"a\"\n[[ablation]]\nname = \"small\"\narch = \"3-2-2\"\n\
                    [[ablation]]\nname = \"tiny\"\narch = \"2-1-1\"\n";
        std::fs::write(&path, text).expect("write");
        let err = Pipeline::load(&path)
            .expect_err("2-1-1 is no preset")
            .to_string();
        assert!(err.contains("\"tiny\"") && err.contains("2-1-1"), "{err}");
        std::fs::write(&path, text.replace("2-1-1", "2-2-1")).expect("write");
        assert_eq!(Pipeline::load(&path).expect("presets").ablation.len(), 2);
    }

    #[test]
    fn shards_split_an_inbox_into_disjoint_parts_that_cover_it() {
        let files: Vec<PathBuf> = (0..200)
            .map(|i| PathBuf::from(format!("inbox/office-s{i}.mcap")))
            .collect();
        let shards: Vec<Shard> = (0..3)
            .map(|i| format!("{i}/3").parse().expect("shard"))
            .collect();
        for f in &files {
            assert_eq!(shards.iter().filter(|s| s.owns(f)).count(), 1, "{f:?}");
        }
        for s in &shards {
            let n = files.iter().filter(|f| s.owns(f)).count();
            assert!((40..=95).contains(&n), "a shard's share: {n} of 200");
        }
        // The folder does not matter, only the name.
        assert_eq!(
            shards[0].owns(Path::new("a/x.mcap")),
            shards[0].owns(Path::new("b/x.mcap"))
        );
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
