//! Closed-loop risk-aware navigation in the simulator (`sogm navigate`): the evaluation the
//! paper leaves to future work.
//!
//! Each episode puts the robot at the world's start with a goal among its tour waypoints and
//! a crowd of one behaviour, on a seed no training session uses. Every 0.1 s the robot takes a
//! lidar sweep, a predictor turns what it has seen into a SOGM around the robot, the SOGM
//! becomes a risk map (`risk::RiskBuilder`) and the planner (`risk::planner`) picks the next
//! control on the latest map available, so a prediction made from the sweep at t is used from
//! t + delay on (the delay is measured, or fixed for reproducible runs).
//!
//! The static part of every map is the same for every predictor (the current sweep's walls and
//! furniture, from the simulator's point classes), so the planners differ only in how they
//! foresee people:
//! - `static`: the people the online tracker (`eval::tracker`, as in the evaluation) finds in
//!   the sweeps so far stay where the sweep saw them;
//! - `constant_velocity`: the same tracker's people move with their filtered velocities;
//! - `sogm`: a trained network on the last three sweeps;
//! - references that read what a robot does not have: `static_truth` and
//!   `constant_velocity_truth` take the person points from the simulator's point classes (the
//!   tracker then only follows them), and `oracle` the people's true future (a copy of the
//!   crowd run ahead with the robot held in place), the upper bound.
//!
//! The tracker's permanent map is the world's structure and fixed furniture: what the map of
//! earlier sessions in this building holds; the furniture drawn for the episode is not in it.

use super::planner::{Base, Planner, PlannerConfig};
use super::{RiskBuilder, RiskConfig, RiskMap, Sogm};
use crate::sim::crowd::{ACTOR_RADIUS, Behaviour, Crowd};
use crate::sim::grid::Grid;
use crate::sim::lidar::{LidarSpec, Scanner};
use crate::sim::robot::ROBOT_RADIUS;
use crate::sim::world::World;
use crate::sogm::SogmConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// `[navigate]` settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavigateConfig {
    pub world: std::path::PathBuf,
    /// Episodes per behaviour.
    pub episodes: usize,
    pub actors: usize,
    /// An episode that has not reached its goal by then counts as a failure.
    pub max_time_s: f64,
    /// First episode seed; training sessions use small seeds, so these are held out.
    pub seed: u64,
    /// Seconds from a sweep to its prediction's use; `None` measures the predictor's wall time.
    pub prediction_delay_s: Option<f64>,
    /// A person closer than this (surface to surface) is a near miss.
    pub near_miss_m: f64,
    pub planner: PlannerConfig,
}

impl Default for NavigateConfig {
    fn default() -> Self {
        NavigateConfig {
            world: "pipelines/worlds/office.toml".into(),
            episodes: 2,
            actors: 30,
            max_time_s: 40.0,
            seed: 10_000,
            prediction_delay_s: None,
            near_miss_m: 0.5,
            planner: PlannerConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum NavigateError {
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error("episode seed {seed}: {msg}")]
    Episode { seed: u64, msg: String },
    #[error(transparent)]
    Risk(#[from] super::RiskError),
}

/// How a planner foresees people.
pub enum Predictor<'a> {
    /// The online tracker's people, kept in place or moved.
    Static,
    ConstantVelocity,
    /// The same from the simulator's person points (references).
    StaticTruth,
    ConstantVelocityTruth,
    /// A trained network, with the KPConv neighbour limits of its warehouse.
    Sogm(
        &'a crate::eval::sogm::Predictor,
        &'a crate::sogm::pyramid::Limits,
    ),
    Oracle,
}

impl Predictor<'_> {
    pub fn name(&self) -> &'static str {
        match self {
            Predictor::Static => "static",
            Predictor::ConstantVelocity => "constant_velocity",
            Predictor::StaticTruth => "static_truth",
            Predictor::ConstantVelocityTruth => "constant_velocity_truth",
            Predictor::Sogm(..) => "sogm",
            Predictor::Oracle => "oracle",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Episode {
    pub planner: String,
    pub behaviour: String,
    pub seed: u64,
    pub reached: bool,
    pub time_s: f64,
    pub path_length_m: f64,
    /// Contacts (a person's body touching the robot's), counted once per approach.
    pub collisions: usize,
    pub near_misses: usize,
    /// Smallest surface-to-surface distance to any person.
    pub min_distance_m: f64,
    pub predictions: usize,
    pub mean_prediction_ms: f64,
    /// For the picture: the robot's path, where it touched someone, the goal, the floor.
    #[serde(skip)]
    pub track: Vec<[f64; 2]>,
    #[serde(skip)]
    pub contacts: Vec<[f64; 2]>,
    #[serde(skip)]
    pub goal: [f64; 2],
    #[serde(skip)]
    pub layout: Option<crate::sim::world::Layout>,
}

/// One sweep as the network's sample builder wants it (map frame, labels from the simulator's
/// classes) plus its 2D flattening and its person points.
struct Sweep {
    frame: crate::session::LabelledFrame,
    flat: crate::sogm::Frame2d,
    people: Vec<[f32; 2]>,
    statics: Vec<([f32; 2], usize)>,
}

fn sweep(
    scanner: &Scanner,
    layout: &crate::sim::world::Layout,
    base: &Base,
    crowd: &Crowd,
    k: i32,
    now: f64,
    sc: &SogmConfig,
    rng: &mut ChaCha8Rng,
) -> Sweep {
    let spec = scanner.spec();
    let [x, y, yaw] = base.pose;
    let (sy, cy) = yaw.sin_cos();
    let origin = [
        x + cy * spec.mount_m[0] - sy * spec.mount_m[1],
        y + sy * spec.mount_m[0] + cy * spec.mount_m[1],
    ];
    let people: Vec<([f64; 2], u32)> = crowd.actors.iter().map(|a| (a.pos, a.id)).collect();
    // The robot is held still for the sweep: its 0.1 s motion blur is not what is studied here.
    let scan = scanner.sweep(
        layout,
        |_, buf| {
            buf.extend_from_slice(&people);
            (origin, yaw)
        },
        rng,
    );
    let h = spec.mount_m[2];
    let mut pts = Vec::with_capacity(scan.len());
    let mut labels = Vec::with_capacity(scan.len());
    let (mut ppl, mut statics) = (Vec::new(), Vec::new());
    for i in 0..scan.len() {
        let (px, py) = (scan.x[i] as f64, scan.y[i] as f64);
        let p = [
            (origin[0] + cy * px - sy * py) as f32,
            (origin[1] + sy * px + cy * py) as f32,
            (scan.z[i] as f64 + h) as f32,
        ];
        let label = crate::eval::truth_label(scan.class[i] as i8)
            .map_or(crate::geom::label::UNCERTAIN, |l| l as i8);
        if p[2] > sc.ground_clearance_m {
            match label {
                crate::geom::label::DYNAMIC => ppl.push([p[0], p[1]]),
                crate::geom::label::PERMANENT => statics.push(([p[0], p[1]], 0)),
                crate::geom::label::MOVABLE => statics.push(([p[0], p[1]], 1)),
                _ => {}
            }
        }
        pts.push(p);
        labels.push(label);
    }
    let pose = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(origin[0], origin[1], h),
        nalgebra::Vector3::new(0.0, 0.0, yaw),
    );
    let frame = crate::session::LabelledFrame {
        frame: k,
        stamp_ns: (now * 1e9).round() as i64,
        pose,
        pts,
        labels,
    };
    let flat = crate::sogm::flatten(&frame, Some([0.0, 0.0, 1.0, 0.0]), sc);
    Sweep {
        frame,
        flat,
        people: ppl,
        statics,
    }
}

impl Sogm {
    fn splat(&mut self, layer: usize, channel: usize, p: [f64; 2], radius: f64, value: f32) {
        let (g, dl) = (self.grid as isize, self.dl_m as f64);
        let (u, v) = ((p[0] - self.corner[0]) / dl, (p[1] - self.corner[1]) / dl);
        let r = (radius / dl).ceil() as isize + 1;
        let (iu, iv) = (u.round() as isize, v.round() as isize);
        for i in (iu - r).max(0)..(iu + r + 1).min(g) {
            for j in (iv - r).max(0)..(iv + r + 1).min(g) {
                let d2 = (i as f64 - u).powi(2) + (j as f64 - v).powi(2);
                if d2 * dl * dl <= radius * radius {
                    let c = &mut self.data
                        [((layer * 3 + channel) * self.grid + i as usize) * self.grid + j as usize];
                    *c = c.max(value);
                }
            }
        }
    }
}

/// Points on the world's structure and fixed furniture every 5 cm, 1 m up: the permanent map
/// of earlier sessions in this building, for the tracker's map differencing.
fn prior_map(world: &World, layout: &crate::sim::world::Layout) -> Vec<[f32; 3]> {
    let fixed = world.fixed_furniture_ids();
    let step = 0.05;
    let mut out = Vec::new();
    for s in layout
        .solids
        .iter()
        .filter(|s| world.structure.iter().any(|w| w.id == s.id) || fixed.contains(&s.id))
    {
        let (c, r) = s.foot.bound();
        let n = (r / step).ceil() as i64;
        for i in -n..=n {
            for j in -n..=n {
                let p = [c[0] + i as f64 * step, c[1] + j as f64 * step];
                if s.foot.distance(p).0 <= step {
                    out.push([p[0] as f32, p[1] as f32, 1.0]);
                }
            }
        }
    }
    out
}

/// A planner's tracker and its input: the online one finds people in the sweep, the truth one
/// reads the simulator's person points.
struct Tracking {
    detector: Option<crate::track::Detector>,
    tracker: crate::track::Tracker,
    cfg: crate::track::TrackerConfig,
}

impl Tracking {
    fn new(
        predictor: &Predictor,
        world: &World,
        layout: &crate::sim::world::Layout,
        cfg: &crate::track::TrackerConfig,
    ) -> Option<Tracking> {
        let online = match predictor {
            Predictor::Static | Predictor::ConstantVelocity => true,
            Predictor::StaticTruth | Predictor::ConstantVelocityTruth => false,
            _ => return None,
        };
        Some(Tracking {
            detector: online
                .then(|| crate::track::Detector::new(cfg, &prior_map(world, layout), Some(0.0))),
            tracker: crate::track::Tracker::new(cfg, online),
            cfg: cfg.clone(),
        })
    }

    /// One sweep in; the people foreseen at every layer (layer 0: the present).
    fn step(&mut self, sw: &Sweep, now: f64, layers: usize, dt: f64) -> Vec<Vec<[f32; 2]>> {
        use crate::track::clusters;
        let points = match &mut self.detector {
            Some(d) => {
                let o = sw.frame.pose.translation.vector;
                d.candidates(&sw.frame.pts, [o.x as f32, o.y as f32, o.z as f32])
            }
            None => sw.people.clone(),
        };
        self.tracker.step(now, &clusters(&points, &self.cfg));
        (0..layers)
            .map(|l| self.tracker.points_at(l as f64 * dt, l == 0))
            .collect()
    }
}

/// Runs one episode with one predictor.
#[allow(clippy::too_many_arguments)]
pub fn episode(
    world: &World,
    behaviour: Behaviour,
    seed: u64,
    predictor: &Predictor,
    cfg: &NavigateConfig,
    sc: &SogmConfig,
    risk_cfg: &RiskConfig,
    tracker_cfg: &crate::track::TrackerConfig,
) -> Result<Episode, NavigateError> {
    let ep_err = |msg: String| NavigateError::Episode { seed, msg };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fill: f64 = rng.random_range(0.1..0.9);
    let layout = world.layout(fill, &mut rng);
    let grid = Grid::new(&layout, world.bounds, 0.1);
    let start = [world.start[0], world.start[1]];
    // The goal: a tour waypoint 8 to 20 m away (a walk of about half a minute), drawn by the seed.
    let far: Vec<[f64; 2]> = world
        .tour
        .iter()
        .copied()
        .filter(|w| {
            (8.0..=20.0).contains(&((w[0] - start[0]).powi(2) + (w[1] - start[1]).powi(2)).sqrt())
        })
        .collect();
    let choices = if far.is_empty() {
        world.tour.clone()
    } else {
        far
    };
    let goal = *choices
        .get(rng.random_range(0..choices.len().max(1)))
        .ok_or_else(|| ep_err("the world has no tour waypoint to use as a goal".into()))?;
    let planner = Planner::new(&cfg.planner, &grid, goal, start).ok_or_else(|| {
        ep_err(format!(
            "goal ({:.1}, {:.1}) cannot be reached from the start",
            goal[0], goal[1]
        ))
    })?;
    let mut crowd = Crowd::spawn(
        &vec![behaviour; cfg.actors],
        &layout,
        &grid,
        &world.goals,
        world.bounds,
        start,
        &mut rng,
    )?;
    // The lidar has its own generator, so its noise never shifts the crowd's.
    let mut lidar_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_11DA);
    let scanner = Scanner::new(LidarSpec::default());
    let builder = RiskBuilder::new(risk_cfg, sc.dl_2d_m)?;
    let grid_cells = crate::sogm::sample::ticks(sc).len().pow(2);
    let mut base = Base {
        pose: world.start,
        v: 0.0,
        w: 0.0,
    };
    let step_s = 0.02;
    let replan_every = 5;
    let (mut history, mut flats): (
        Vec<crate::session::LabelledFrame>,
        Vec<crate::sogm::Frame2d>,
    ) = (Vec::new(), Vec::new());
    let mut tracking = Tracking::new(predictor, world, &layout, tracker_cfg);
    // A network that reads the tracker masks the same permanent map.
    let prior_mask = std::sync::Arc::new(crate::track::PermanentMask::new(
        &crate::track::TrackerConfig::default(),
        &prior_map(world, &layout),
        Some(0.0),
    ));
    let mut maps: Vec<(f64, RiskMap)> = Vec::new();
    let mut current: Option<RiskMap> = None;
    let mut plan = planner.plan(&base, 0.0, None);
    let (mut collisions, mut near, mut min_d, mut path, mut predictions, mut pred_ms) =
        (0usize, 0usize, f64::INFINITY, 0.0, 0usize, 0.0);
    let mut touching = vec![false; crowd.actors.len()];
    let mut close = vec![false; crowd.actors.len()];
    let steps = (cfg.max_time_s / step_s).round() as usize;
    let mut reached_at = None;
    let (mut track, mut contacts) = (vec![start], Vec::new());
    for k in 0..steps {
        let now = k as f64 * step_s;
        if k % replan_every == 0 {
            let mut sw = sweep(
                &scanner,
                &layout,
                &base,
                &crowd,
                (k / replan_every) as i32,
                now,
                sc,
                &mut lidar_rng,
            );
            let t = std::time::Instant::now();
            let centre = [
                sw.frame.pose.translation.vector[0],
                sw.frame.pose.translation.vector[1],
            ];
            let statics = std::mem::take(&mut sw.statics);
            let mut sogm = Sogm::around(
                centre,
                now,
                sc,
                vec![0.0; (sc.n_2d_layers + 1) * 3 * grid_cells],
            );
            // A point counts in the cells whose centre is within dl/√2 (the SOGM's rule).
            let member = sc.dl_2d_m as f64 / std::f64::consts::SQRT_2;
            for &(p, c) in &statics {
                sogm.splat(0, c, [p[0] as f64, p[1] as f64], member, 1.0);
            }
            let layers = sogm.layers;
            match predictor {
                Predictor::Static
                | Predictor::StaticTruth
                | Predictor::ConstantVelocity
                | Predictor::ConstantVelocityTruth => {
                    let moving = matches!(
                        predictor,
                        Predictor::ConstantVelocity | Predictor::ConstantVelocityTruth
                    );
                    let dt = sogm.dt_s as f64;
                    if let Some(tr) = tracking.as_mut() {
                        let foreseen = tr.step(&sw, now, layers, dt);
                        for l in 0..layers {
                            let at = if moving { &foreseen[l] } else { &foreseen[0] };
                            for p in at {
                                sogm.splat(l, 2, [p[0] as f64, p[1] as f64], member, 1.0);
                            }
                        }
                    }
                }
                Predictor::Oracle => {
                    let mut ghost = crowd.clone();
                    let mut ghost_rng = rng.clone();
                    let per_layer = (sogm.dt_s as f64 / step_s).round() as usize;
                    for l in 0..layers {
                        if l > 0 {
                            for _ in 0..per_layer {
                                ghost.step(
                                    &layout,
                                    &grid,
                                    [base.pose[0], base.pose[1]],
                                    step_s,
                                    &mut ghost_rng,
                                );
                            }
                        }
                        for a in &ghost.actors {
                            sogm.splat(l, 2, a.pos, ACTOR_RADIUS, 1.0);
                        }
                    }
                }
                Predictor::Sogm(net, limits) => {
                    // The sweeps the network reads: its three 3D frames and its history grids.
                    let sc = &net.samples(sc);
                    let keep = crate::sogm::sample::SampleSource::frames_back(sc) + 1;
                    history.push(sw.frame);
                    flats.push(sw.flat);
                    if history.len() > keep {
                        history.remove(0);
                        flats.remove(0);
                    }
                    if history.len() >= sc.n_frames {
                        let mut src = crate::sogm::sample::SampleSource::new(
                            "navigate".into(),
                            std::mem::take(&mut history),
                            std::mem::take(&mut flats),
                        );
                        src.set_permanent(prior_mask.clone());
                        let sample = src.sample(src.frames.len() - 1, sc, 0, limits, false);
                        (history, flats) = (src.frames, src.frames_2d);
                        let probs = net.predict_as(&sample, sc.n_2d_layers, risk_cfg.calibrated);
                        let cells = sogm.grid * sogm.grid;
                        // The network's dynamic channel; the static channels stay the sweep's.
                        for l in 0..layers.min(probs.len() / (3 * cells)) {
                            let dst = (l * 3 + 2) * cells;
                            sogm.data[dst..dst + cells].copy_from_slice(&probs[dst..dst + cells]);
                        }
                    }
                }
            }
            let map = builder.compute(&sogm)?;
            let elapsed = t.elapsed().as_secs_f64();
            predictions += 1;
            pred_ms += elapsed * 1e3;
            let delay = cfg.prediction_delay_s.unwrap_or(elapsed);
            maps.push((now + delay, map));
            // The newest map whose prediction is ready.
            while maps.first().is_some_and(|(ready, _)| *ready <= now + 1e-9) {
                current = Some(maps.remove(0).1);
            }
            plan = planner.plan(&base, now, current.as_ref());
        }
        let before = [base.pose[0], base.pose[1]];
        base.step(plan.v, plan.w, step_s, &cfg.planner);
        path += ((base.pose[0] - before[0]).powi(2) + (base.pose[1] - before[1]).powi(2)).sqrt();
        if k % 5 == 4 {
            track.push([base.pose[0], base.pose[1]]);
        }
        crowd.step(
            &layout,
            &grid,
            [base.pose[0], base.pose[1]],
            step_s,
            &mut rng,
        );
        for (i, a) in crowd.actors.iter().enumerate() {
            let d = ((a.pos[0] - base.pose[0]).powi(2) + (a.pos[1] - base.pose[1]).powi(2)).sqrt()
                - ROBOT_RADIUS
                - ACTOR_RADIUS;
            min_d = min_d.min(d);
            let (t, c) = (d <= 0.0, d < cfg.near_miss_m);
            if t && !touching[i] {
                contacts.push([base.pose[0], base.pose[1]]);
            }
            collisions += (t && !touching[i]) as usize;
            near += (c && !close[i]) as usize;
            touching[i] = t;
            close[i] = c;
        }
        if ((base.pose[0] - goal[0]).powi(2) + (base.pose[1] - goal[1]).powi(2)).sqrt() < 0.3 {
            reached_at = Some(now + step_s);
            break;
        }
    }
    Ok(Episode {
        planner: predictor.name().into(),
        behaviour: format!("{behaviour:?}").to_lowercase(),
        seed,
        reached: reached_at.is_some(),
        time_s: reached_at.unwrap_or(cfg.max_time_s),
        path_length_m: path,
        collisions,
        near_misses: near,
        min_distance_m: min_d,
        predictions,
        mean_prediction_ms: pred_ms / predictions.max(1) as f64,
        track,
        contacts,
        goal,
        layout: Some(layout),
    })
}
