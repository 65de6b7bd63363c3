//! The closed-loop trials of `sogm navigate`: every planner on the same episodes of every crowd
//! behaviour (`navigate::episode`, run in parallel), the table of their outcomes and one
//! picture per episode.

use super::RiskConfig;
use super::navigate::{Episode, NavigateConfig, NavigateError, Predictor, episode};
use crate::sim::SimError;
use crate::sim::crowd::Behaviour;
use crate::sim::world::World;
use crate::sogm::SogmConfig;
use crate::track::TrackerConfig;
use crate::warehouse::Warehouse;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The planners `sogm navigate` compares, in the order they run.
pub const PLANNERS: [&str; 6] = [
    "static",
    "constant_velocity",
    "sogm",
    "static_truth",
    "constant_velocity_truth",
    "oracle",
];

#[derive(Debug, thiserror::Error)]
pub enum TrialsError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Navigate(#[from] NavigateError),
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error(transparent)]
    Registry(#[from] crate::warehouse::registry::RegistryError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Sogm(#[from] crate::sogm::SogmError),
    #[error("{0}")]
    Usage(String),
}

/// The pipeline sections the trials read: `[navigate]` the episodes, `[sogm]` and `[risk]` the
/// maps, `[tracker]` the tracking predictors.
#[derive(Debug, Clone, Copy)]
pub struct Settings<'a> {
    pub navigate: &'a NavigateConfig,
    pub sogm: &'a SogmConfig,
    pub risk: &'a RiskConfig,
    pub tracker: &'a TrackerConfig,
}

/// What a run changes from `[navigate]`, and what it compares.
#[derive(Debug, Clone, Default)]
pub struct TrialOptions {
    /// Model for the SOGM planner (checkpoint folder, alias or stored id); without it that
    /// planner is left out.
    pub model: Option<String>,
    pub episodes: Option<usize>,
    /// bouncer, wanderer, flow (all when empty).
    pub behaviours: Vec<String>,
    /// Names from `PLANNERS` (all when empty).
    pub planners: Vec<String>,
    /// A fixed prediction delay instead of each prediction's measured time.
    pub delay_ms: Option<f64>,
    pub actors: Option<usize>,
    pub max_time_s: Option<f64>,
    /// One PNG per episode into this folder.
    pub png_dir: Option<PathBuf>,
}

/// Trials ready to run: the world, the behaviours, the planners and the network they need.
pub struct Trials<'a> {
    s: Settings<'a>,
    cfg: NavigateConfig,
    world: World,
    behaviours: Vec<Behaviour>,
    planners: Vec<String>,
    /// The network, and the KPConv neighbour limits of the warehouse it was trained on.
    net: Option<(crate::eval::sogm::Predictor, crate::sogm::pyramid::Limits)>,
    png_dir: Option<PathBuf>,
}

/// The outcome of every episode and the table over them.
#[derive(Debug, Clone, Serialize)]
pub struct TrialReport {
    pub rows: Vec<Row>,
    pub episodes: Vec<Episode>,
    pub delay_s: Option<f64>,
    pub actors: usize,
    pub pngs: Vec<PathBuf>,
}

impl<'a> Trials<'a> {
    /// Checks the options and loads the world and the model (its warehouse is `warehouse`).
    pub fn new(warehouse: &Path, s: Settings<'a>, o: &TrialOptions) -> Result<Self, TrialsError> {
        let mut cfg = s.navigate.clone();
        if let Some(e) = o.episodes {
            cfg.episodes = e;
        }
        if let Some(d) = o.delay_ms {
            cfg.prediction_delay_s = Some(d / 1e3);
        }
        if let Some(n) = o.actors {
            cfg.actors = n;
        }
        if let Some(t) = o.max_time_s {
            cfg.max_time_s = t;
        }
        let world = World::load(&cfg.world)?;
        let behaviours: Vec<Behaviour> = if o.behaviours.is_empty() {
            vec![Behaviour::Bouncer, Behaviour::Wanderer, Behaviour::Flow]
        } else {
            o.behaviours
                .iter()
                .map(|b| match b.as_str() {
                    "bouncer" | "bounce" => Ok(Behaviour::Bouncer),
                    "wanderer" | "wander" => Ok(Behaviour::Wanderer),
                    "flow" => Ok(Behaviour::Flow),
                    other => Err(TrialsError::Usage(format!(
                        "--behaviours takes bouncer, wanderer and flow (got {other:?})"
                    ))),
                })
                .collect::<Result<_, _>>()?
        };
        let planners: Vec<String> = if o.planners.is_empty() {
            PLANNERS.map(String::from).to_vec()
        } else {
            o.planners.clone()
        };
        if let Some(w) = planners.iter().find(|w| !PLANNERS.contains(&w.as_str())) {
            return Err(TrialsError::Usage(format!(
                "--planners takes {} (got {w:?})",
                PLANNERS.join(", ")
            )));
        }
        let net = match o
            .model
            .as_deref()
            .map(|m| crate::warehouse::registry::resolve(warehouse, m))
            .transpose()?
        {
            Some(dir) => {
                let net = crate::eval::sogm::Predictor::load(&dir, s.sogm)?;
                let wh = Warehouse::open(warehouse)?;
                let first = crate::annotate::annotated_sessions(&wh)?.into_iter().next().ok_or_else(|| TrialsError::Usage("the SOGM planner needs the warehouse the model was trained on (--warehouse): it has no annotated session".into()))?;
                let src = crate::sogm::sample::SampleSource::load(&wh, &first)?;
                let limits = crate::sogm::neighbour_limits(&wh, &src, s.sogm)?;
                Some((net, limits))
            }
            None => None,
        };
        Ok(Trials {
            s,
            cfg,
            world,
            behaviours,
            planners,
            net,
            png_dir: o.png_dir.clone(),
        })
    }

    /// The SOGM planner was asked for, but there is no model to drive it.
    pub fn sogm_left_out(&self) -> bool {
        self.net.is_none() && self.planners.iter().any(|w| w == "sogm")
    }

    fn predictors(&self) -> Vec<Predictor<'_>> {
        let mut out = Vec::new();
        for w in &self.planners {
            match w.as_str() {
                "static" => out.push(Predictor::Static),
                "constant_velocity" => out.push(Predictor::ConstantVelocity),
                "static_truth" => out.push(Predictor::StaticTruth),
                "constant_velocity_truth" => out.push(Predictor::ConstantVelocityTruth),
                "oracle" => out.push(Predictor::Oracle),
                _ => {
                    if let Some((n, l)) = &self.net {
                        out.push(Predictor::Sogm(n, l));
                    }
                }
            }
        }
        out
    }

    /// (behaviour, seed, predictor index) of every episode: each behaviour's seeds are the
    /// same for every planner.
    fn jobs(&self, predictors: usize) -> Vec<(Behaviour, u64, usize)> {
        let cfg = &self.cfg;
        self.behaviours
            .iter()
            .enumerate()
            .flat_map(|(bi, &b)| {
                (0..cfg.episodes).flat_map(move |e| {
                    (0..predictors).map(move |pi| (b, cfg.seed + (bi * 1000 + e) as u64, pi))
                })
            })
            .collect()
    }

    /// Episodes to run.
    pub fn episode_count(&self) -> usize {
        self.jobs(self.predictors().len()).len()
    }

    /// Runs every episode, `tick` after each.
    pub fn run(&self, tick: &(dyn Fn() + Sync)) -> Result<TrialReport, TrialsError> {
        use rayon::prelude::*;
        let predictors = self.predictors();
        // Episodes run in parallel; each is deterministic on its own (with a fixed delay).
        let episodes: Vec<Episode> = self
            .jobs(predictors.len())
            .par_iter()
            .map(|&(b, seed, pi)| {
                let r = episode(
                    &self.world,
                    b,
                    seed,
                    &predictors[pi],
                    &self.cfg,
                    self.s.sogm,
                    self.s.risk,
                    self.s.tracker,
                );
                tick();
                r
            })
            .collect::<Result<_, _>>()?;
        let rows = table(&episodes);
        let pngs = match &self.png_dir {
            Some(d) => write_pngs(&self.world, &episodes, d)?,
            None => vec![],
        };
        Ok(TrialReport {
            rows,
            episodes,
            delay_s: self.cfg.prediction_delay_s,
            actors: self.cfg.actors,
            pngs,
        })
    }
}

/// One row of the evaluation table: a planner on one behaviour, over its episodes.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub planner: String,
    pub behaviour: String,
    pub episodes: usize,
    /// Episodes with at least one collision.
    pub collision_rate: f64,
    pub collisions_per_episode: f64,
    pub near_misses_per_episode: f64,
    pub mean_min_distance_m: f64,
    pub success_rate: f64,
    /// Over the episodes that reached the goal.
    pub mean_time_to_goal_s: Option<f64>,
    pub mean_path_length_m: f64,
    pub mean_prediction_ms: f64,
}

pub fn table(episodes: &[Episode]) -> Vec<Row> {
    let mut keys: Vec<(String, String)> = episodes
        .iter()
        .map(|e| (e.planner.clone(), e.behaviour.clone()))
        .collect();
    keys.dedup();
    let mut seen = std::collections::BTreeSet::new();
    keys.retain(|k| seen.insert(k.clone()));
    keys.iter()
        .map(|(p, b)| {
            let es: Vec<&Episode> = episodes
                .iter()
                .filter(|e| &e.planner == p && &e.behaviour == b)
                .collect();
            let n = es.len().max(1) as f64;
            let mean = |f: &dyn Fn(&Episode) -> f64| es.iter().map(|e| f(e)).sum::<f64>() / n;
            let reached: Vec<&&Episode> = es.iter().filter(|e| e.reached).collect();
            Row {
                planner: p.clone(),
                behaviour: b.clone(),
                episodes: es.len(),
                collision_rate: mean(&|e| (e.collisions > 0) as u8 as f64),
                collisions_per_episode: mean(&|e| e.collisions as f64),
                near_misses_per_episode: mean(&|e| e.near_misses as f64),
                mean_min_distance_m: mean(&|e| e.min_distance_m),
                success_rate: reached.len() as f64 / n,
                mean_time_to_goal_s: (!reached.is_empty())
                    .then(|| reached.iter().map(|e| e.time_s).sum::<f64>() / reached.len() as f64),
                mean_path_length_m: mean(&|e| e.path_length_m),
                mean_prediction_ms: mean(&|e| e.mean_prediction_ms),
            }
        })
        .collect()
}

/// The rows as a Markdown table, one line per planner and behaviour.
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from(
        "| planner | behaviour | episodes | collision rate | collisions / ep | near misses / ep | min distance (m) | reached | time to goal (s) | path (m) | ms / prediction |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {:.1} | {:.1} |\n",
            r.planner,
            r.behaviour,
            r.episodes,
            r.collision_rate,
            r.collisions_per_episode,
            r.near_misses_per_episode,
            r.mean_min_distance_m,
            r.success_rate,
            r.mean_time_to_goal_s
                .map_or("-".into(), |t| format!("{t:.1}")),
            r.mean_path_length_m,
            r.mean_prediction_ms
        ));
    }
    s
}

/// Planner colours of the pictures: static grey-blue, constant velocity orange, SOGM green,
/// oracle purple.
fn colour(planner: &str) -> [u8; 3] {
    match planner {
        "static" => [70, 110, 200],
        "constant_velocity" => [240, 140, 20],
        "static_truth" => [150, 180, 230],
        "constant_velocity_truth" => [250, 200, 120],
        "sogm" => [20, 170, 60],
        _ => [150, 60, 200],
    }
}

/// One PNG per episode seed: the floor, every planner's path in its colour, contacts as red
/// dots, the start and goal in gold.
pub fn write_pngs(
    world: &World,
    episodes: &[Episode],
    dir: &std::path::Path,
) -> Result<Vec<std::path::PathBuf>, crate::sim::SimError> {
    std::fs::create_dir_all(dir).map_err(|e| crate::sim::SimError::Write {
        path: dir.display().to_string(),
        source: e,
    })?;
    let mut seeds: Vec<(u64, String)> = episodes
        .iter()
        .map(|e| (e.seed, e.behaviour.clone()))
        .collect();
    seeds.sort();
    seeds.dedup();
    let mut out = Vec::new();
    for (seed, behaviour) in seeds {
        let eps: Vec<&Episode> = episodes.iter().filter(|e| e.seed == seed).collect();
        let mut c = crate::sim::picture::Canvas::new(world.bounds);
        if let Some(l) = eps.first().and_then(|e| e.layout.as_ref()) {
            c.floor_plan(l);
        }
        for e in &eps {
            for p in &e.track {
                c.dot(*p, 1, colour(&e.planner));
            }
        }
        for e in &eps {
            for p in &e.contacts {
                c.dot(*p, 4, [220, 20, 20]);
            }
        }
        if let Some(e) = eps.first() {
            c.dot([world.start[0], world.start[1]], 4, [230, 180, 0]);
            c.dot(e.goal, 4, [230, 180, 0]);
        }
        let path = dir.join(format!("episode-{behaviour}-{seed}.png"));
        c.save(&path)?;
        out.push(path);
    }
    Ok(out)
}
