//! The robot: a differential-drive base that follows an A* path through its tour (pure pursuit
//! under speed and acceleration limits of a Jackal-class robot), and its drifting wheel odometry.

use super::SimError;
use super::grid::Grid;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub const ROBOT_RADIUS: f64 = 0.35;
const V_MAX: f64 = 1.0;
const A_MAX: f64 = 0.8;
const W_MAX: f64 = 1.5;
const ALPHA_MAX: f64 = 3.0;
const LOOKAHEAD: f64 = 0.7;

/// Planar pose (x, y, yaw).
pub type Pose2 = [f64; 3];

pub struct Robot {
    pub pose: Pose2,
    pub v: f64,
    pub w: f64,
    legs: Vec<Vec<[f64; 2]>>,
    leg: usize,
    cursor: usize,
}

pub fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl Robot {
    /// Plans every leg of the tour (start → w0 → w1 → … → w0) or says which cannot be reached.
    pub fn new(
        start: Pose2,
        tour: &[[f64; 2]],
        grid: &Grid,
        world: &str,
    ) -> Result<Robot, SimError> {
        let s = [start[0], start[1]];
        match grid.cell(s) {
            Some(c) if grid.clear[c] as f64 > ROBOT_RADIUS => {}
            _ => {
                return Err(SimError::World {
                    path: world.to_string(),
                    msg: format!(
                        "robot.start ({:.2}, {:.2}) is inside a wall or furniture, or off the floor",
                        s[0], s[1]
                    ),
                });
            }
        }
        let mut legs = Vec::new();
        let mut from = s;
        let n = tour.len();
        for k in 0..=n {
            let to = tour[k % n];
            let path = grid.astar(from, to, ROBOT_RADIUS).ok_or_else(|| SimError::World {
                path: world.to_string(),
                msg: format!(
                    "robot.tour waypoint {} ({:.2}, {:.2}) cannot be reached from ({:.2}, {:.2})",
                    k % n,
                    to[0],
                    to[1],
                    from[0],
                    from[1]
                ),
            })?;
            legs.push(path);
            from = to;
        }
        Ok(Robot {
            pose: start,
            v: 0.0,
            w: 0.0,
            legs,
            leg: 0,
            cursor: 0,
        })
    }

    /// One control step: pure pursuit, slowing for people just ahead.
    pub fn step(&mut self, people: &[[f64; 2]], dt: f64) {
        let [x, y, yaw] = self.pose;
        let path = &self.legs[self.leg];
        // Advance the cursor to the first path point at least LOOKAHEAD away.
        while self.cursor + 1 < path.len() {
            let p = path[self.cursor];
            if ((p[0] - x).powi(2) + (p[1] - y).powi(2)).sqrt() < LOOKAHEAD {
                self.cursor += 1;
            } else {
                break;
            }
        }
        let target = path[self.cursor];
        let dist_end = {
            let e = path[path.len() - 1];
            ((e[0] - x).powi(2) + (e[1] - y).powi(2)).sqrt()
        };
        if self.cursor + 1 >= path.len() && dist_end < 0.3 {
            // Loop legs 1..: leg 0 is start -> first waypoint.
            self.leg = if self.leg + 1 < self.legs.len() {
                self.leg + 1
            } else {
                1.min(self.legs.len() - 1)
            };
            self.cursor = 0;
        }
        let err = wrap((target[1] - y).atan2(target[0] - x) - yaw);
        let blocked = people.iter().any(|p| {
            let (dx, dy) = (p[0] - x, p[1] - y);
            let d = (dx * dx + dy * dy).sqrt();
            d < 1.0 && wrap(dy.atan2(dx) - yaw).abs() < 1.0
        });
        let v_cmd = if blocked {
            0.0
        } else {
            V_MAX * err.cos().max(0.0).powi(2)
        };
        let w_cmd = (2.0 * err).clamp(-W_MAX, W_MAX);
        self.v += (v_cmd - self.v).clamp(-A_MAX * dt, A_MAX * dt);
        self.w += (w_cmd - self.w).clamp(-ALPHA_MAX * dt, ALPHA_MAX * dt);
        let mid = yaw + 0.5 * self.w * dt;
        self.pose = [
            x + self.v * dt * mid.cos(),
            y + self.v * dt * mid.sin(),
            wrap(yaw + self.w * dt),
        ];
    }
}

/// Wheel odometry: a per-session scale error and gyro-like bias plus white noise, integrated.
pub struct Odometry {
    pub pose: Pose2,
    scale: f64,
    bias: f64,
    noise_v: Normal<f64>,
    noise_w: Normal<f64>,
}

impl Odometry {
    pub fn new(rng: &mut ChaCha8Rng) -> Odometry {
        let n = |s: f64| {
            Normal::new(0.0, s).unwrap_or_else(|_| Normal::new(0.0, 1.0).expect("unit normal"))
        };
        Odometry {
            pose: [0.0, 0.0, 0.0],
            scale: 1.0 + n(0.02).sample(rng),
            bias: n(0.003).sample(rng),
            noise_v: n(0.02),
            noise_w: n(0.02),
        }
    }

    /// Integrates one step of measured wheel motion; returns the measured (v, w).
    pub fn step(&mut self, v: f64, w: f64, dt: f64, rng: &mut ChaCha8Rng) -> (f64, f64) {
        let vm = v * self.scale + self.noise_v.sample(rng) * v.abs().min(1.0);
        let wm = w + self.bias + self.noise_w.sample(rng) * 0.5;
        let [x, y, yaw] = self.pose;
        let mid = yaw + 0.5 * wm * dt;
        self.pose = [
            x + vm * dt * mid.cos(),
            y + vm * dt * mid.sin(),
            wrap(yaw + wm * dt),
        ];
        (vm, wm)
    }
}
