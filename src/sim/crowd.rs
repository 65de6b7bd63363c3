//! People as cylinders with the three behaviours of the reference simulator (section 6.2,
//! `vehicles.cpp`): bouncers, wanderers and flow followers. Forces, margins and speeds follow
//! `common_vehicle_params.yaml`; the physics is `a += F/m`, speed clamped, explicit Euler.

use super::grid::Grid;
use super::world::Layout;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub const ACTOR_RADIUS: f64 = 0.25;
pub const ACTOR_HEIGHT: f64 = 1.7;
const MAX_FORCE: f64 = 10.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Behaviour {
    Bouncer = 0,
    Wanderer = 1,
    Flow = 2,
}

#[derive(Debug, Clone)]
pub struct Actor {
    pub id: u32,
    pub behaviour: Behaviour,
    pub pos: [f64; 2],
    pub vel: [f64; 2],
    max_speed: f64,
    wander: f64,
    goal: usize,
}

#[derive(Clone)]
pub struct Crowd {
    pub actors: Vec<Actor>,
    fields: Vec<Vec<f32>>,
}

fn norm(v: [f64; 2]) -> f64 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

fn clamp_len(v: [f64; 2], max: f64) -> [f64; 2] {
    let n = norm(v);
    if n > max {
        [v[0] * max / n, v[1] * max / n]
    } else {
        v
    }
}

/// Specular reflection of `v` about a surface of normal `n`, only when moving into it.
fn bounce(v: [f64; 2], n: [f64; 2]) -> [f64; 2] {
    let d = v[0] * n[0] + v[1] * n[1];
    if d < 0.0 {
        [v[0] - 2.0 * d * n[0], v[1] - 2.0 * d * n[1]]
    } else {
        v
    }
}

impl Crowd {
    /// Places `behaviours.len()` actors at random free spots away from the robot start.
    pub fn spawn(
        behaviours: &[Behaviour],
        layout: &Layout,
        grid: &Grid,
        goals: &[[f64; 2]],
        bounds: [f64; 4],
        robot: [f64; 2],
        rng: &mut ChaCha8Rng,
    ) -> Result<Crowd, super::SimError> {
        let fields: Vec<Vec<f32>> = goals
            .iter()
            .map(|g| grid.value_field(*g, ACTOR_RADIUS, 0.8, 0.2))
            .collect();
        let mut actors: Vec<Actor> = Vec::new();
        for (i, &behaviour) in behaviours.iter().enumerate() {
            let speed: f64 = match behaviour {
                Behaviour::Flow => 0.9,
                _ => 1.0,
            };
            let max_speed = Normal::new(speed, 0.2)
                .map(|n| n.sample(rng))
                .unwrap_or(speed)
                .clamp(0.3, 1.6);
            // Rejection sampling of a free spot; a crowded floor may take a few hundred tries.
            let mut pos = None;
            for _ in 0..2000 {
                let p = [
                    rng.random_range(bounds[0]..bounds[2]),
                    rng.random_range(bounds[1]..bounds[3]),
                ];
                let ok = layout.clearance(p).0 > ACTOR_RADIUS + 0.2
                    && norm([p[0] - robot[0], p[1] - robot[1]]) > 2.0
                    && actors
                        .iter()
                        .all(|a| norm([a.pos[0] - p[0], a.pos[1] - p[1]]) > 1.0)
                    && (behaviour != Behaviour::Flow
                        || fields
                            .first()
                            .and_then(|f: &Vec<f32>| grid.cell(p).map(|c| f[c].is_finite()))
                            .unwrap_or(true));
                if ok {
                    pos = Some(p);
                    break;
                }
            }
            let pos = pos.ok_or_else(|| {
                super::SimError::Setting(format!(
                    "no free spot for actor {i} of {}: too many actors for this floor",
                    behaviours.len()
                ))
            })?;
            let heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let goal = if goals.is_empty() {
                0
            } else {
                rng.random_range(0..goals.len())
            };
            actors.push(Actor {
                id: 10_000 + i as u32,
                behaviour,
                pos,
                vel: [max_speed * heading.cos(), max_speed * heading.sin()],
                max_speed,
                wander: heading,
                goal,
            });
        }
        Ok(Crowd { actors, fields })
    }

    /// Advances every actor by `dt` seconds.
    pub fn step(
        &mut self,
        layout: &Layout,
        grid: &Grid,
        robot: [f64; 2],
        dt: f64,
        rng: &mut ChaCha8Rng,
    ) {
        let snapshot: Vec<([f64; 2], [f64; 2])> =
            self.actors.iter().map(|a| (a.pos, a.vel)).collect();
        let n_goals = self.fields.len();
        for (i, a) in self.actors.iter_mut().enumerate() {
            let (clear, n_obs) = layout.clearance(a.pos);
            match a.behaviour {
                Behaviour::Bouncer => {
                    if clear < ACTOR_RADIUS + 0.05 {
                        a.vel = bounce(a.vel, n_obs);
                    }
                    for (j, (p, _)) in snapshot.iter().enumerate() {
                        let d = [a.pos[0] - p[0], a.pos[1] - p[1]];
                        let dn = norm(d);
                        if j != i && dn < 0.75 && dn > 1e-9 {
                            a.vel = bounce(a.vel, [d[0] / dn, d[1] / dn]);
                        }
                    }
                    let d = [a.pos[0] - robot[0], a.pos[1] - robot[1]];
                    let dn = norm(d);
                    if dn < 0.75 && dn > 1e-9 {
                        a.vel = bounce(a.vel, [d[0] / dn, d[1] / dn]);
                    }
                    let s = norm(a.vel).max(1e-9);
                    a.vel = [a.vel[0] * a.max_speed / s, a.vel[1] * a.max_speed / s];
                }
                Behaviour::Wanderer | Behaviour::Flow => {
                    let mut f = [0.0, 0.0];
                    let mass = if a.behaviour == Behaviour::Flow {
                        0.2
                    } else {
                        1.0
                    };
                    if a.behaviour == Behaviour::Wanderer {
                        a.wander += rng.random_range(-0.4..0.4);
                        let s = norm(a.vel).max(1e-9);
                        let dir = [a.vel[0] / s, a.vel[1] / s];
                        let target = [2.0 * dir[0] + a.wander.cos(), 2.0 * dir[1] + a.wander.sin()];
                        let t = norm(target).max(1e-9);
                        let desired = [target[0] / t * a.max_speed, target[1] / t * a.max_speed];
                        let steer =
                            clamp_len([desired[0] - a.vel[0], desired[1] - a.vel[1]], MAX_FORCE);
                        f = [f[0] + steer[0], f[1] + steer[1]];
                    } else if n_goals > 0 {
                        match grid.descent(&self.fields[a.goal], a.pos) {
                            Some((dir, value)) if value >= 1.0 => {
                                let desired = [dir[0] * a.max_speed, dir[1] * a.max_speed];
                                let steer = clamp_len(
                                    [desired[0] - a.vel[0], desired[1] - a.vel[1]],
                                    MAX_FORCE,
                                );
                                f = [f[0] + steer[0], f[1] + steer[1]];
                            }
                            // Arrived, or the goal is unreachable from here: pick another one.
                            _ => {
                                a.goal =
                                    (a.goal + 1 + rng.random_range(0..n_goals.max(2) - 1)) % n_goals
                            }
                        }
                    }
                    // AvoidActors: 0.4 F exp(-((d - 0.5)/0.75)^2) within 3 m.
                    for (j, (p, _)) in snapshot.iter().enumerate() {
                        let d = [a.pos[0] - p[0], a.pos[1] - p[1]];
                        let dn = norm(d);
                        if j != i && dn < 3.0 && dn > 1e-9 {
                            let m = 0.4 * MAX_FORCE * (-((dn - 0.5) / 0.75).powi(2)).exp();
                            f = [f[0] + m * d[0] / dn, f[1] + m * d[1] / dn];
                        }
                    }
                    // AvoidRobot: 0.4 F exp(-((d - 0.2)/1.5)^2) within 3 m.
                    let d = [a.pos[0] - robot[0], a.pos[1] - robot[1]];
                    let dn = norm(d);
                    if dn < 3.0 && dn > 1e-9 {
                        let m = 0.4 * MAX_FORCE * (-((dn - 0.2) / 1.5).powi(2)).exp();
                        f = [f[0] + m * d[0] / dn, f[1] + m * d[1] / dn];
                    }
                    // AvoidObstacles: 0.8 F exp(-(d'/0.125)^2) for d' < 0.25.
                    let dp = clear - ACTOR_RADIUS;
                    if dp < 0.25 {
                        let m = 0.8 * MAX_FORCE * (-(dp.max(0.0) / 0.125).powi(2)).exp();
                        f = [f[0] + m * n_obs[0], f[1] + m * n_obs[1]];
                    }
                    let f = clamp_len(f, MAX_FORCE);
                    a.vel = clamp_len(
                        [a.vel[0] + f[0] / mass * dt, a.vel[1] + f[1] / mass * dt],
                        a.max_speed,
                    );
                }
            }
            a.pos = [a.pos[0] + a.vel[0] * dt, a.pos[1] + a.vel[1] * dt];
            // Contact: never end a step inside furniture or walls.
            let (clear, n) = layout.clearance(a.pos);
            if clear < ACTOR_RADIUS {
                let push = ACTOR_RADIUS - clear;
                a.pos = [a.pos[0] + n[0] * push, a.pos[1] + n[1] * push];
                if a.behaviour == Behaviour::Bouncer {
                    a.vel = bounce(a.vel, n);
                }
            }
        }
    }
}
