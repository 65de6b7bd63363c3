//! A spatiotemporal local planner on risk maps (paper section III-D; reference section 5.2
//! describes the authors' modified TEB).
//!
//! TEB bends an elastic band of timed poses to lower travel time plus the risk read at each
//! pose's (x, y, t). This planner keeps that cost but searches instead of optimising: it rolls
//! out a fixed family of controls over the horizon under the robot's speed and acceleration
//! limits (steady arcs, and path following at several speeds, after waiting 0 to 1.5 s), scores
//! each rollout by the time still needed to reach the goal from its end plus the risk integrated
//! along it, and executes the first step of the best, replanning every `replan_s`. A search
//! cannot miss a gap that a gradient would not cross, and is deterministic.

use super::RiskMap;
use crate::sim::grid::Grid;
use serde::{Deserialize, Serialize};

/// `[navigate.planner]` settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Rollout horizon and step (the SOGM's 3 s in 0.1 s steps).
    pub horizon_s: f64,
    pub dt_s: f64,
    /// Seconds of travel time that one second spent at risk 1 is worth (TEB's
    /// weight_predicted_costmap plays this part: the reference sim used 2.0, on its own scale;
    /// 4.0 froze the robot behind flow followers in doorways).
    pub risk_weight: f64,
    /// Dynamic risk above this means the rollout's pose would touch a confidently predicted person:
    /// 1 − 0.6 m / 1.9 m, the robot's and a person's radii over the SRM's influence distance.
    pub contact_risk: f64,
    /// Seconds per (risk above `contact_risk`) · s: the linear risk alone (weight 2) would drive
    /// through a person predicted to stand in the way rather than take a longer path.
    pub contact_weight: f64,
    /// Jackal-class limits, as the simulated robot's (`sim::robot`).
    pub v_max: f64,
    pub a_max: f64,
    pub w_max: f64,
    pub alpha_max: f64,
    /// Rollouts closer than this to a wall or furniture are discarded (the robot's radius
    /// plus a margin).
    pub min_clearance_m: f64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            horizon_s: 3.0,
            dt_s: 0.1,
            risk_weight: 2.0,
            contact_risk: 0.68,
            contact_weight: 50.0,
            v_max: 1.0,
            a_max: 0.8,
            w_max: 1.5,
            alpha_max: 3.0,
            min_clearance_m: crate::sim::robot::ROBOT_RADIUS + 0.05,
        }
    }
}

/// The robot's planar state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Base {
    pub pose: [f64; 3],
    pub v: f64,
    pub w: f64,
}

impl Base {
    /// One step toward the commanded speeds under the acceleration limits (the same unicycle
    /// integration as `sim::robot::Robot::step`).
    pub fn step(&mut self, v_cmd: f64, w_cmd: f64, dt: f64, cfg: &PlannerConfig) {
        self.v += (v_cmd.clamp(0.0, cfg.v_max) - self.v).clamp(-cfg.a_max * dt, cfg.a_max * dt);
        self.w += (w_cmd.clamp(-cfg.w_max, cfg.w_max) - self.w)
            .clamp(-cfg.alpha_max * dt, cfg.alpha_max * dt);
        let [x, y, yaw] = self.pose;
        let mid = yaw + 0.5 * self.w * dt;
        self.pose = [
            x + self.v * dt * mid.cos(),
            y + self.v * dt * mid.sin(),
            crate::sim::robot::wrap(yaw + self.w * dt),
        ];
    }
}

/// The chosen control and what its rollout costs.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Plan {
    pub v: f64,
    pub w: f64,
    pub cost: f64,
    /// Dynamic risk integrated along the chosen rollout (risk · s).
    pub risk: f64,
    pub feasible: usize,
}

#[derive(Debug, Clone, Copy)]
enum Control {
    /// Hold (v, w).
    Arc(f64, f64),
    /// Stand still for this long, then follow the cost-to-go field at this speed.
    Follow { wait_s: f64, v: f64 },
}

pub struct Planner<'g> {
    cfg: PlannerConfig,
    grid: &'g Grid,
    /// Cost to go (metres, clearance-weighted) to the goal.
    to_go: Vec<f32>,
    pub goal: [f64; 2],
    controls: Vec<Control>,
}

impl<'g> Planner<'g> {
    /// `None` when the goal cannot be reached on the static map.
    pub fn new(
        cfg: &PlannerConfig,
        grid: &'g Grid,
        goal: [f64; 2],
        start: [f64; 2],
    ) -> Option<Planner<'g>> {
        let to_go = grid.value_field(goal, cfg.min_clearance_m, 1.0, 0.5);
        if !grid.cell(start).is_some_and(|c| to_go[c].is_finite()) {
            return None;
        }
        let mut controls = Vec::new();
        for k in 0..=4 {
            for m in 0..=10 {
                controls.push(Control::Arc(
                    cfg.v_max * k as f64 / 4.0,
                    cfg.w_max * (m as f64 / 5.0 - 1.0),
                ));
            }
        }
        for wait_s in [0.0, 0.5, 1.0, 1.5] {
            for f in [0.25, 0.5, 0.75, 1.0] {
                controls.push(Control::Follow {
                    wait_s,
                    v: cfg.v_max * f,
                });
            }
        }
        Some(Planner {
            cfg: cfg.clone(),
            grid,
            to_go,
            goal,
            controls,
        })
    }

    fn to_go_at(&self, p: [f64; 2]) -> f64 {
        self.grid
            .cell(p)
            .map_or(f64::INFINITY, |c| self.to_go[c] as f64)
    }

    fn clear_at(&self, p: [f64; 2]) -> f64 {
        self.grid.cell(p).map_or(0.0, |c| self.grid.clear[c] as f64)
    }

    /// The steering of path following: toward the steepest descent of the cost to go.
    fn follow_w(&self, b: &Base) -> f64 {
        let p = [b.pose[0], b.pose[1]];
        let dir = match self.grid.descent(&self.to_go, p) {
            Some((d, _)) => d,
            None => [self.goal[0] - p[0], self.goal[1] - p[1]],
        };
        let err = crate::sim::robot::wrap(dir[1].atan2(dir[0]) - b.pose[2]);
        2.0 * err
    }

    /// Best control from `base` at time `now` (seconds on the risk maps' clock); `risk`
    /// `None` plans on the static map alone.
    pub fn plan(&self, base: &Base, now: f64, risk: Option<&RiskMap>) -> Plan {
        let steps = (self.cfg.horizon_s / self.cfg.dt_s).round() as usize;
        let mut best = Plan {
            v: 0.0,
            w: 0.0,
            cost: f64::INFINITY,
            risk: 0.0,
            feasible: 0,
        };
        for (idx, c) in self.controls.iter().enumerate() {
            let mut b = *base;
            let mut integral = 0.0;
            let mut contact = 0.0;
            let mut ok = true;
            let mut first = (0.0, 0.0);
            for k in 0..steps {
                let t = k as f64 * self.cfg.dt_s;
                let (v, w) = match *c {
                    Control::Arc(v, w) => (v, w),
                    Control::Follow { wait_s, v } => {
                        if t < wait_s {
                            (0.0, 0.0)
                        } else {
                            let w = self.follow_w(&b);
                            // Turn on the spot when facing away.
                            (v * (w.abs() < 1.5) as u8 as f64, w)
                        }
                    }
                };
                if k == 0 {
                    first = (v, w);
                }
                b.step(v, w, self.cfg.dt_s, &self.cfg);
                let p = [b.pose[0], b.pose[1]];
                if self.clear_at(p) < self.cfg.min_clearance_m {
                    ok = false;
                    break;
                }
                // Only the dynamic risk is integrated. The static part is time-invariant and lies
                // on every way to the goal (a doorway's jambs); charging it inside a 3 s window,
                // but not in the cost to go, made "wait, then go" always look cheaper than going
                // now and froze the robot in front of doors. Walls are kept off by the clearance
                // check and the clearance-weighted cost to go instead.
                if let Some(r) =
                    risk.and_then(|m| m.dynamic_at(p[0], p[1], now + t + self.cfg.dt_s))
                {
                    integral += r as f64 * self.cfg.dt_s;
                    contact += (r as f64 - self.cfg.contact_risk).max(0.0) * self.cfg.dt_s;
                }
                if ((p[0] - self.goal[0]).powi(2) + (p[1] - self.goal[1]).powi(2)).sqrt() < 0.3 {
                    break;
                }
            }
            if !ok {
                continue;
            }
            let end = [b.pose[0], b.pose[1]];
            let cost = self.cfg.horizon_s
                + self.to_go_at(end) / self.cfg.v_max
                + self.cfg.risk_weight * integral
                + self.cfg.contact_weight * contact;
            best.feasible += 1;
            // Ties go to the earlier control: deterministic.
            if cost < best.cost - 1e-12 || (idx == 0 && best.cost.is_infinite()) {
                best = Plan {
                    v: first.0,
                    w: first.1,
                    cost,
                    risk: integral,
                    feasible: best.feasible,
                };
            }
        }
        if best.cost.is_infinite() {
            // Every rollout grazes an obstacle: turn in place toward the path.
            best.w = self.follow_w(base);
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::risk::{RiskBuilder, RiskConfig, Sogm};

    fn room() -> Grid {
        let world = crate::sim::world::World::parse(
            r#"
name = "room"
bounds = [0.0, 0.0, 12.0, 6.0]
goals = [[11.0, 3.0]]
[[walls]]
points = [[0.0, 0.0], [12.0, 0.0], [12.0, 6.0], [0.0, 6.0], [0.0, 0.0]]
[robot]
start = [1.0, 3.0]
tour = [[11.0, 3.0]]
"#,
            "room",
        )
        .unwrap();
        let layout = world.layout(
            0.0,
            &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0),
        );
        Grid::new(&layout, world.bounds, 0.1)
    }

    #[test]
    fn goes_straight_to_the_goal_on_an_empty_map() {
        let grid = room();
        let cfg = PlannerConfig::default();
        let p = Planner::new(&cfg, &grid, [11.0, 3.0], [1.0, 3.0]).unwrap();
        let mut b = Base {
            pose: [1.0, 3.0, 0.0],
            v: 0.0,
            w: 0.0,
        };
        let mut t = 0.0;
        while t < 20.0 && ((b.pose[0] - 11.0).powi(2) + (b.pose[1] - 3.0).powi(2)).sqrt() > 0.3 {
            let plan = p.plan(&b, t, None);
            for _ in 0..5 {
                b.step(plan.v, plan.w, 0.02, &cfg);
            }
            t += 0.1;
        }
        // 10 m at 1 m/s with a 1.25 s ramp: about 10.6 s.
        assert!(t < 12.5, "reached in {t:.1} s");
        assert!((b.pose[1] - 3.0).abs() < 0.3);
    }

    #[test]
    fn waits_or_swerves_for_a_predicted_crossing() {
        let grid = room();
        let cfg = PlannerConfig::default();
        let p = Planner::new(&cfg, &grid, [11.0, 3.0], [4.0, 3.0]).unwrap();
        // A person predicted to stand on the robot's line 1.5 m ahead from 0.5 s to 2.5 s.
        let g = 95;
        let corner = [4.0 - 47.0 * 0.12, 3.0 - 47.0 * 0.12];
        let mut s = Sogm {
            layers: 31,
            grid: g,
            dl_m: 0.12,
            dt_s: 0.1,
            corner,
            t0: 0.0,
            data: vec![0.0; 31 * 3 * g * g],
        };
        let (ci, cj) = (
            ((5.5 - corner[0]) / 0.12).round() as usize,
            ((3.0 - corner[1]) / 0.12).round() as usize,
        );
        for l in 5..=25 {
            for di in 0..5 {
                for dj in 0..5 {
                    s.data[((l * 3 + 2) * g + ci + di - 2) * g + cj + dj - 2] = 1.0;
                }
            }
        }
        let risk = RiskBuilder::new(&RiskConfig::default(), 0.12)
            .unwrap()
            .compute(&s)
            .unwrap();
        let b = Base {
            pose: [4.0, 3.0, 0.0],
            v: 1.0,
            w: 0.0,
        };
        let blind = p.plan(&b, 0.0, None);
        let aware = p.plan(&b, 0.0, Some(&risk));
        assert!(blind.v > 0.9 && blind.w.abs() < 0.2, "{blind:?}");
        // With the prediction: slower, or turning away, and a rollout with less risk than
        // driving straight through.
        assert!(aware.v < 0.9 || aware.w.abs() > 0.2, "{aware:?}");
        let mut straight = b;
        let mut through = 0.0;
        for k in 0..30 {
            straight.step(1.0, 0.0, 0.1, &cfg);
            through += risk
                .at(straight.pose[0], straight.pose[1], (k + 1) as f64 * 0.1)
                .unwrap_or(0.0) as f64
                * 0.1;
        }
        // Some risk is unavoidable: the robot starts inside the person's 1.9 m influence.
        assert!(aware.risk < 0.8 * through, "{} vs {through}", aware.risk);
    }
}
