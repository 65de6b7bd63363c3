//! `sogm simulate`: seeded indoor sessions with crowds, recorded as ordinary ROS 2 MCAP logs.
//!
//! There is no Gazebo here, so sogm brings the parts of the reference simulator its later stages
//! depend on (reference-implementation.md section 6): a floor plan with permanent structure and
//! per-session furniture, three crowd behaviours, a touring differential-drive robot with drifting
//! odometry, and a 32-beam lidar cast analytically. Truth (class and object of every point, actor
//! states) goes on separate topics so that real logs without it take the same path downstream.

pub mod crowd;
pub mod grid;
pub mod lidar;
pub mod picture;
pub mod record;
pub mod robot;
pub mod world;

use crowd::{Behaviour, Crowd};
use grid::Grid;
use lidar::{LidarSpec, Scan, Scanner};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use robot::{Odometry, Pose2, Robot};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use world::World;

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("world {path}: {msg}")]
    World { path: String, msg: String },
    #[error("unknown scenario {0:?}: expected one of flow, bounce, wander, mixed")]
    Scenario(String),
    #[error("bad simulation setting: {0}")]
    Setting(String),
    #[error("writing {path}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("writing MCAP {path}")]
    Mcap {
        path: String,
        source: mcap::McapError,
    },
}

/// Crowd behaviour mix of a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    Flow,
    Bounce,
    Wander,
    Mixed,
}

impl std::str::FromStr for Scenario {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        Ok(match s {
            "flow" => Scenario::Flow,
            "bounce" => Scenario::Bounce,
            "wander" => Scenario::Wander,
            "mixed" => Scenario::Mixed,
            other => return Err(SimError::Scenario(other.to_string())),
        })
    }
}

impl Scenario {
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Flow => "flow",
            Scenario::Bounce => "bounce",
            Scenario::Wander => "wander",
            Scenario::Mixed => "mixed",
        }
    }
    fn behaviours(self, n: usize) -> Vec<Behaviour> {
        (0..n)
            .map(|i| match self {
                Scenario::Flow => Behaviour::Flow,
                Scenario::Bounce => Behaviour::Bouncer,
                Scenario::Wander => Behaviour::Wanderer,
                Scenario::Mixed => {
                    [Behaviour::Bouncer, Behaviour::Wanderer, Behaviour::Flow][i % 3]
                }
            })
            .collect()
    }
}

/// The `[simulate]` section of a pipeline file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// World file, relative to the pipeline file's folder or absolute.
    pub world: PathBuf,
    pub scenario: Scenario,
    /// People in the scene.
    pub actors: usize,
    pub duration_s: f64,
    pub seed: u64,
    pub sessions: usize,
    /// Mean fraction of movable furniture slots filled per session; each session draws its own
    /// fill in [fill − 0.45, fill + 0.45] (reference: tables 0.5 ± 0.45).
    pub furniture_fill: f64,
    /// Physics and control step.
    pub step_s: f64,
    pub lidar: LidarSpec,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            world: PathBuf::from("pipelines/worlds/office.toml"),
            scenario: Scenario::Mixed,
            actors: 20,
            duration_s: 120.0,
            seed: 0,
            sessions: 1,
            furniture_fill: 0.5,
            step_s: 0.02,
            lidar: LidarSpec::default(),
        }
    }
}

/// A session's furniture fill: the mean ± 0.45, kept inside [0.05, 0.95] so a slot is neither
/// always nor never filled; a mean of 1 (or 0) fills every slot (or none), for scripted changes.
fn session_fill(mean: f64, rng: &mut ChaCha8Rng) -> f64 {
    let jitter = rng.random_range(-0.45..0.45);
    if mean >= 1.0 {
        1.0
    } else if mean <= 0.0 {
        0.0
    } else {
        (mean + jitter).clamp(0.05, 0.95)
    }
}

/// Everything a session produced, before it is written.
pub struct Session {
    pub name: String,
    pub seed: u64,
    pub t0_ns: i64,
    pub world: World,
    pub layout: world::Layout,
    pub scenario: Scenario,
    pub step_s: f64,
    /// Per physics step: true pose, odometry pose, measured (v, w).
    pub truth: Vec<Pose2>,
    pub odom: Vec<Pose2>,
    pub odom_twist: Vec<(f64, f64)>,
    /// Per physics step, per actor: position and velocity.
    pub actors: Vec<Vec<([f64; 2], [f64; 2])>>,
    pub actor_ids: Vec<u32>,
    pub behaviours: Vec<Behaviour>,
    pub frames: Vec<Scan>,
    pub frame_step: usize,
    pub lidar: LidarSpec,
}

/// Summary of a `simulate` run.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub files: Vec<String>,
    pub frames: usize,
    pub rays: u64,
    pub seconds: f64,
}

/// Seed of session `k` of a run: independent streams per session.
fn session_seed(seed: u64, k: usize) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(b"sogm-session");
    h.update(&seed.to_le_bytes());
    h.update(&(k as u64).to_le_bytes());
    let b = h.finalize();
    u64::from_le_bytes(b.as_bytes()[..8].try_into().unwrap_or([0; 8]))
}

fn lerp2(a: [f64; 2], b: [f64; 2], u: f64) -> [f64; 2] {
    [a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u]
}

/// Simulates one session (motion first, then the lidar sweeps in parallel).
pub fn simulate(cfg: &SimConfig, world: &World, k: usize) -> Result<Session, SimError> {
    if !(cfg.duration_s > 0.0 && cfg.duration_s <= 3600.0) {
        return Err(SimError::Setting(format!(
            "duration {} s must be in (0, 3600]",
            cfg.duration_s
        )));
    }
    if !(cfg.step_s > 0.0 && cfg.step_s <= 0.05) {
        return Err(SimError::Setting(format!(
            "step {} s must be in (0, 0.05]",
            cfg.step_s
        )));
    }
    let seed = session_seed(cfg.seed, k);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fill = session_fill(cfg.furniture_fill, &mut rng);
    let layout = world.layout(fill, &mut rng);
    let grid = Grid::new(&layout, world.bounds, 0.1);
    let mut robot = Robot::new(world.start, &world.tour, &grid, &world.source)?;
    let start = [world.start[0], world.start[1]];
    let mut crowd = Crowd::spawn(
        &cfg.scenario.behaviours(cfg.actors),
        &layout,
        &grid,
        &world.goals,
        world.bounds,
        start,
        &mut rng,
    )?;
    let mut odo = Odometry::new(&mut rng);
    let steps = (cfg.duration_s / cfg.step_s).round() as usize;
    let frame_step = ((1.0 / cfg.lidar.rate_hz) / cfg.step_s).round().max(1.0) as usize;
    let (mut truth, mut odom, mut twist, mut actors) = (
        Vec::with_capacity(steps + 1),
        Vec::with_capacity(steps + 1),
        Vec::with_capacity(steps + 1),
        Vec::with_capacity(steps + 1),
    );
    let snapshot = |c: &Crowd| c.actors.iter().map(|a| (a.pos, a.vel)).collect::<Vec<_>>();
    truth.push(robot.pose);
    odom.push(odo.pose);
    twist.push((0.0, 0.0));
    actors.push(snapshot(&crowd));
    for _ in 0..steps {
        let people: Vec<[f64; 2]> = crowd.actors.iter().map(|a| a.pos).collect();
        robot.step(&people, cfg.step_s);
        twist.push(odo.step(robot.v, robot.w, cfg.step_s, &mut rng));
        crowd.step(
            &layout,
            &grid,
            [robot.pose[0], robot.pose[1]],
            cfg.step_s,
            &mut rng,
        );
        truth.push(robot.pose);
        odom.push(odo.pose);
        actors.push(snapshot(&crowd));
    }
    let scanner = Scanner::new(cfg.lidar.clone());
    let n_frames = steps / frame_step;
    let actor_ids: Vec<u32> = crowd.actors.iter().map(|a| a.id).collect();
    let mount = cfg.lidar.mount_m;
    let columns = cfg.lidar.columns;
    let frames: Vec<Scan> = (0..n_frames)
        .into_par_iter()
        .map(|f| {
            let mut frng = ChaCha8Rng::seed_from_u64(
                seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(f as u64 + 1)),
            );
            let sweep_steps = frame_step as f64;
            scanner.sweep(
                &layout,
                |j, buf| {
                    let s = (f * frame_step) as f64 + sweep_steps * j as f64 / columns as f64;
                    let i0 = (s.floor() as usize).min(truth.len() - 1);
                    let i1 = (i0 + 1).min(truth.len() - 1);
                    let u = s - i0 as f64;
                    let (a, b) = (truth[i0], truth[i1]);
                    let yaw = a[2] + robot::wrap(b[2] - a[2]) * u;
                    let p = lerp2([a[0], a[1]], [b[0], b[1]], u);
                    let (sy, cy) = yaw.sin_cos();
                    let origin = [
                        p[0] + cy * mount[0] - sy * mount[1],
                        p[1] + sy * mount[0] + cy * mount[1],
                    ];
                    for (q, id) in actors[i0]
                        .iter()
                        .zip(&actors[i1])
                        .zip(&actor_ids)
                        .map(|((a, b), id)| (lerp2(a.0, b.0, u), *id))
                    {
                        buf.push((q, id));
                    }
                    (origin, yaw)
                },
                &mut frng,
            )
        })
        .collect();
    let t0_ns = 1_700_000_000_000_000_000i64 + (seed % 1_000_000) as i64 * 1_000_000_000;
    Ok(Session {
        name: format!(
            "{}-{}-s{}-{:03}",
            world.name,
            cfg.scenario.name(),
            cfg.seed,
            k
        ),
        seed,
        t0_ns,
        world: world.clone(),
        layout,
        scenario: cfg.scenario,
        step_s: cfg.step_s,
        truth,
        odom,
        odom_twist: twist,
        actors,
        actor_ids,
        behaviours: crowd.actors.iter().map(|a| a.behaviour).collect(),
        frames,
        frame_step,
        lidar: cfg.lidar.clone(),
    })
}

/// Simulates `cfg.sessions` sessions and writes one MCAP file each (plus a PNG) into `out`.
/// Nothing is written when the world or a session is invalid.
pub fn run(
    cfg: &SimConfig,
    out: &Path,
    progress: &dyn Fn(usize, usize),
) -> Result<SimReport, SimError> {
    let started = std::time::Instant::now();
    let world = World::load(&cfg.world)?;
    // Validate every session before writing any file.
    let mut files = Vec::new();
    let (mut frames, mut rays) = (0usize, 0u64);
    std::fs::create_dir_all(out).map_err(|e| SimError::Write {
        path: out.display().to_string(),
        source: e,
    })?;
    let mut sessions = Vec::new();
    for k in 0..cfg.sessions {
        sessions.push(k);
    }
    // Check the layouts of all sessions first (start pose and tour), cheaply, so a bad world
    // fails before minutes of work and before any file exists.
    // Side by side: at 10,000 sessions (`sogm bench scale`) this alone took 11 minutes serially.
    sessions
        .par_iter()
        .try_for_each(|&k| -> Result<(), SimError> {
            let mut rng = ChaCha8Rng::seed_from_u64(session_seed(cfg.seed, k));
            let fill = session_fill(cfg.furniture_fill, &mut rng);
            let layout = world.layout(fill, &mut rng);
            let grid = Grid::new(&layout, world.bounds, 0.1);
            Robot::new(world.start, &world.tour, &grid, &world.source)?;
            Ok(())
        })?;
    // Sessions side by side, a chunk of one per thread: a session's set-up (layout, crowd
    // value fields, its picture) is serial, and with a small lidar it is most of the work.
    // Each session has its own seed, so the files do not depend on the order.
    let chunk = rayon::current_num_threads().max(1);
    for part in sessions.chunks(chunk) {
        let done: Vec<(String, usize)> = part
            .par_iter()
            .map(|&k| {
                let s = simulate(cfg, &world, k)?;
                let path = out.join(format!("{}.mcap", s.name));
                record::write_mcap(&s, cfg, &path)?;
                picture::session_png(&s, &out.join(format!("{}.png", s.name)))?;
                Ok((path.display().to_string(), s.frames.len()))
            })
            .collect::<Result<_, SimError>>()?;
        for (path, n) in done {
            frames += n;
            rays += (n * cfg.lidar.beams * cfg.lidar.columns) as u64;
            files.push(path);
            progress(files.len(), sessions.len());
        }
    }
    Ok(SimReport {
        files,
        frames,
        rays,
        seconds: started.elapsed().as_secs_f64(),
    })
}
