//! `sogm bench sim`: the lidar simulation of one session, rays/s and frames/s of motion + lidar
//! (no file writing), then the MCAP writing on its own. Also the simulated sessions of the
//! harnesses that add one session to N (`bench annotate`, `bench nightly`).

use super::{BenchError, Measured, Progress};
use crate::sim::{self, SimConfig};
use std::path::{Path, PathBuf};

pub struct SimOptions {
    pub world: PathBuf,
    pub duration_s: f64,
    pub actors: usize,
}

/// Times motion + lidar (no file writing) and then the MCAP writing, for one session.
pub fn run(o: &SimOptions) -> Result<Measured, BenchError> {
    let cfg = SimConfig {
        world: o.world.clone(),
        actors: o.actors,
        duration_s: o.duration_s,
        ..SimConfig::default()
    };
    let world = sim::world::World::load(&cfg.world)?;
    let t = std::time::Instant::now();
    let s = sim::simulate(&cfg, &world, 0)?;
    let sim_s = t.elapsed().as_secs_f64();
    let rays = (s.frames.len() * cfg.lidar.beams * cfg.lidar.columns) as f64;
    let points: usize = s.frames.iter().map(|f| f.len()).sum();
    let dir = super::scratch("sim");
    std::fs::create_dir_all(&dir).map_err(super::io(&dir))?;
    let path = dir.join("bench.mcap");
    let t = std::time::Instant::now();
    sim::record::write_mcap(&s, &cfg, &path)?;
    let write_s = t.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_dir_all(&dir);
    let threads = rayon::current_num_threads();
    let json = serde_json::json!({
        "frames": s.frames.len(), "rays": rays as u64, "points": points,
        "simulate_s": sim_s, "rays_per_s": rays / sim_s, "frames_per_s": s.frames.len() as f64 / sim_s,
        "write_s": write_s, "mcap_bytes": bytes, "write_mb_per_s": bytes as f64 / 1e6 / write_s,
        "threads": threads,
    });
    let table = format!(
        "| what | value |\n|---|---|\n| frames | {} |\n| rays | {:.0} |\n| simulate (motion + lidar) | {:.2} s |\n| rays/s | {:.2e} |\n| frames/s | {:.1} |\n| MCAP write (zstd-1) | {:.2} s, {:.1} MB/s of file |\n| threads | {} |",
        s.frames.len(),
        rays,
        sim_s,
        rays / sim_s,
        s.frames.len() as f64 / sim_s,
        write_s,
        bytes as f64 / 1e6 / write_s,
        threads
    );
    Ok(Measured { json, table })
}

/// The simulated sessions of a harness that adds one session to N (`bench annotate`,
/// `bench nightly`).
pub struct Sessions {
    pub world: PathBuf,
    /// Sessions in the warehouse before the one that is added.
    pub sessions: usize,
    pub duration_s: f64,
    /// The session length as the user gave it (`10s`), for the reports.
    pub duration: String,
    pub actors: usize,
    pub seed: u64,
}

impl Sessions {
    /// Simulates the N + 1 sessions into `<dir>/logs`; their files, sorted (the added one last).
    pub fn simulate(&self, dir: &Path, progress: Progress) -> Result<Vec<PathBuf>, BenchError> {
        let cfg = SimConfig {
            world: self.world.clone(),
            actors: self.actors,
            duration_s: self.duration_s,
            seed: self.seed,
            sessions: self.sessions + 1,
            ..SimConfig::default()
        };
        let sim = sim::run(&cfg, &dir.join("logs"), &|d, n| {
            progress("simulate", d as u64, n as u64)
        })?;
        let mut files: Vec<PathBuf> = sim.files.iter().map(PathBuf::from).collect();
        files.sort();
        Ok(files)
    }
}
