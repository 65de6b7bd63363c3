//! `sogm simulate` and `sogm bench sim`.

use super::{Ctx, Outcome, emit};
use crate::sim::{self, Scenario, SimConfig};
use anyhow::Context;
use std::path::PathBuf;

/// Examples: `sogm simulate --scenario flow --actors 30 --duration 120s --seed 1 --sessions 3 --out logs/`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// World file (TOML floor plan).
    #[arg(long, default_value = "pipelines/worlds/office.toml")]
    world: PathBuf,
    /// Crowd behaviour: flow, bounce, wander or mixed.
    #[arg(long, default_value = "mixed")]
    scenario: String,
    /// Number of people.
    #[arg(long, default_value_t = 20)]
    actors: usize,
    /// Session length, e.g. 120s, 2m or 90.
    #[arg(long, default_value = "120s")]
    duration: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 1)]
    sessions: usize,
    /// Mean fraction of the world's movable furniture slots filled per session (each session
    /// draws its own fill within ±0.45 of it).
    #[arg(long, default_value_t = 0.5)]
    furniture_fill: f64,
    /// Output folder for the .mcap logs and .png pictures.
    #[arg(long, default_value = "logs")]
    out: PathBuf,
}

pub(crate) fn parse_duration(s: &str) -> anyhow::Result<f64> {
    let s = s.trim();
    let (num, mul) = if let Some(v) = s.strip_suffix("ms") {
        (v, 1e-3)
    } else if let Some(v) = s.strip_suffix('s') {
        (v, 1.0)
    } else if let Some(v) = s.strip_suffix('m') {
        (v, 60.0)
    } else if let Some(v) = s.strip_suffix('h') {
        (v, 3600.0)
    } else if let Some(v) = s.strip_suffix('d') {
        (v, 86400.0)
    } else {
        (s, 1.0)
    };
    let v: f64 = num
        .trim()
        .parse()
        .with_context(|| format!("duration {s:?}: expected a number with ms, s, m, h or d"))?;
    Ok(v * mul)
}

fn config(a: &Args) -> anyhow::Result<SimConfig> {
    let scenario: Scenario = a.scenario.parse()?;
    Ok(SimConfig {
        world: a.world.clone(),
        scenario,
        actors: a.actors,
        duration_s: parse_duration(&a.duration)?,
        seed: a.seed,
        sessions: a.sessions,
        furniture_fill: a.furniture_fill,
        ..SimConfig::default()
    })
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let cfg = config(&a)?;
    let pb = super::bar(cfg.sessions as u64, "simulate");
    let report = sim::run(&cfg, &a.out, &|done, _| pb.set_position(done as u64))?;
    pb.finish_and_clear();
    let v = serde_json::to_value(&report)?;
    emit(ctx, &v, || {
        format!(
            "{} session(s), {} frames, {} rays in {:.1} s\n{}",
            report.files.len(),
            report.frames,
            report.rays,
            report.seconds,
            report.files.join("\n")
        )
    });
    Ok(Outcome::Ok)
}

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[arg(long, default_value = "pipelines/worlds/office.toml")]
    world: PathBuf,
    #[arg(long, default_value = "120s")]
    duration: String,
    #[arg(long, default_value_t = 20)]
    actors: usize,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let m = crate::bench::sim::run(&crate::bench::sim::SimOptions {
        world: a.world,
        duration_s: parse_duration(&a.duration)?,
        actors: a.actors,
    })?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
}

/// The simulated sessions of a benchmark that adds one session to N (`bench annotate`,
/// `bench nightly`).
#[derive(clap::Args, Debug)]
pub struct BenchSessions {
    #[arg(long, default_value = "pipelines/worlds/office.toml")]
    pub world: PathBuf,
    /// Sessions in the warehouse before the one that is added.
    #[arg(long, default_value_t = 10)]
    pub sessions: usize,
    #[arg(long, default_value = "10s")]
    pub duration: String,
    #[arg(long, default_value_t = 20)]
    pub actors: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl BenchSessions {
    pub(crate) fn options(&self) -> anyhow::Result<crate::bench::sim::Sessions> {
        Ok(crate::bench::sim::Sessions {
            world: self.world.clone(),
            sessions: self.sessions,
            duration_s: parse_duration(&self.duration)?,
            duration: self.duration.clone(),
            actors: self.actors,
            seed: self.seed,
        })
    }
}
