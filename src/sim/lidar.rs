//! A spinning 32-beam lidar cast analytically against the world's prisms, the actors and the ground.
//!
//! Every solid is a vertical prism, so one 2D ray per azimuth column yields the intervals
//! [s_in, s_out] (horizontal distance) of everything in its way; each beam then finds its first
//! hit by the elevation slope alone. That is one 2D cast per 32 rays. The sensor pose and the
//! actors are taken at each column's firing time, as a real spinning lidar sees them, and points
//! are given in the lidar frame at that time with their time offset from the sweep start.
//! Reference values: section 6.4 (32 beams, −25°…+15°, 1024 columns, 10 Hz, 30 m, σ = 8 mm).

use super::world::{Class, Layout, ray_circle};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Lidar model; defaults are the reference's simulated VLP-32C.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarSpec {
    pub beams: usize,
    pub min_elevation_deg: f64,
    pub max_elevation_deg: f64,
    pub columns: usize,
    pub rate_hz: f64,
    pub max_range_m: f64,
    pub min_range_m: f64,
    pub range_noise_m: f64,
    /// Lidar origin in base_link (base_link is on the ground): about 0.58 m up, as derived in
    /// the reference (0.539 m support + 0.0377 m scan offset).
    pub mount_m: [f64; 3],
}

impl Default for LidarSpec {
    fn default() -> Self {
        LidarSpec {
            beams: 32,
            min_elevation_deg: -25.0,
            max_elevation_deg: 15.0,
            columns: 1024,
            rate_hz: 10.0,
            max_range_m: 30.0,
            min_range_m: 0.3,
            range_noise_m: 0.008,
            mount_m: [0.05, 0.0, 0.58],
        }
    }
}

/// One sweep, columnar, in the lidar frame.
#[derive(Debug, Default, Clone)]
pub struct Scan {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub intensity: Vec<f32>,
    pub ring: Vec<u16>,
    /// Seconds since the sweep start (the header stamp).
    pub time: Vec<f32>,
    pub class: Vec<u8>,
    pub object: Vec<u32>,
}

impl Scan {
    pub fn len(&self) -> usize {
        self.x.len()
    }
}

struct Interval {
    s_in: f64,
    s_out: f64,
    z0: f64,
    z1: f64,
    class: Class,
    id: u32,
}

pub struct Scanner {
    spec: LidarSpec,
    slopes: Vec<(f64, f64, f64)>,
    noise: Normal<f64>,
}

impl Scanner {
    pub fn new(spec: LidarSpec) -> Scanner {
        let n = spec.beams.max(1);
        let slopes = (0..n)
            .map(|k| {
                let e = if n == 1 {
                    spec.min_elevation_deg
                } else {
                    spec.min_elevation_deg
                        + (spec.max_elevation_deg - spec.min_elevation_deg) * k as f64
                            / (n - 1) as f64
                }
                .to_radians();
                (e.tan(), e.cos(), e.sin())
            })
            .collect();
        let noise = Normal::new(0.0, spec.range_noise_m.max(0.0))
            .unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero"));
        Scanner {
            spec,
            slopes,
            noise,
        }
    }

    pub fn spec(&self) -> &LidarSpec {
        &self.spec
    }

    /// Casts one sweep. `state(j, actors)` fills the actor centres and ids at column j's firing
    /// time and returns the lidar origin (x, y) in the world and its heading.
    pub fn sweep(
        &self,
        layout: &Layout,
        mut state: impl FnMut(usize, &mut Vec<([f64; 2], u32)>) -> ([f64; 2], f64),
        rng: &mut ChaCha8Rng,
    ) -> Scan {
        use super::crowd::{ACTOR_HEIGHT, ACTOR_RADIUS};
        let spec = &self.spec;
        let h = spec.mount_m[2];
        let mut scan = Scan::default();
        let cap = spec.columns * spec.beams / 2;
        for v in [
            &mut scan.x,
            &mut scan.y,
            &mut scan.z,
            &mut scan.intensity,
            &mut scan.time,
        ] {
            v.reserve(cap);
        }
        let reach = spec.max_range_m;
        let mut ivs: Vec<Interval> = Vec::with_capacity(64);
        let mut actors: Vec<([f64; 2], u32)> = Vec::with_capacity(64);
        for j in 0..spec.columns {
            actors.clear();
            let (o, yaw) = state(j, &mut actors);
            let phi = std::f64::consts::TAU * j as f64 / spec.columns as f64;
            let (sp, cp) = (yaw + phi).sin_cos();
            let d = [cp, sp];
            ivs.clear();
            for s in &layout.solids {
                let (c, r) = s.foot.bound();
                let (fx, fy) = (c[0] - o[0], c[1] - o[1]);
                let along = fx * d[0] + fy * d[1];
                let perp = (fx * d[1] - fy * d[0]).abs();
                if perp > r || along + r < 0.0 || along - r > reach {
                    continue;
                }
                if let Some((a, b)) = s.foot.ray(o, d) {
                    ivs.push(Interval {
                        s_in: a,
                        s_out: b,
                        z0: s.z0,
                        z1: s.z1,
                        class: s.class,
                        id: s.id,
                    });
                }
            }
            for &(c, id) in &actors {
                if let Some((a, b)) = ray_circle(o, d, c, ACTOR_RADIUS) {
                    ivs.push(Interval {
                        s_in: a,
                        s_out: b,
                        z0: 0.0,
                        z1: ACTOR_HEIGHT,
                        class: Class::Actor,
                        id,
                    });
                }
            }
            let t = (j as f64 / spec.columns as f64 / spec.rate_hz) as f32;
            let (sl, cl) = phi.sin_cos();
            for (k, &(m, ce, se)) in self.slopes.iter().enumerate() {
                let mut best = if m < 0.0 { h / -m } else { f64::INFINITY };
                let (mut class, mut id) = (Class::Ground, 0u32);
                for iv in &ivs {
                    if iv.s_in >= best {
                        continue;
                    }
                    let z_in = h + m * iv.s_in;
                    let s = if z_in >= iv.z0 && z_in <= iv.z1 {
                        iv.s_in
                    } else if z_in > iv.z1 && m < 0.0 {
                        (iv.z1 - h) / m
                    } else if z_in < iv.z0 && m > 0.0 {
                        (iv.z0 - h) / m
                    } else {
                        continue;
                    };
                    if s <= iv.s_out && s < best {
                        best = s;
                        class = iv.class;
                        id = iv.id;
                    }
                }
                let r = best / ce;
                if !(r >= spec.min_range_m && r <= spec.max_range_m) {
                    continue;
                }
                let r = r + self.noise.sample(rng);
                let rc = r * ce;
                scan.x.push((rc * cl) as f32);
                scan.y.push((rc * sl) as f32);
                scan.z.push((r * se) as f32);
                let base = match class {
                    Class::Ground => 20.0,
                    Class::Wall => 90.0,
                    Class::Furniture | Class::MovableFurniture => 55.0,
                    Class::Actor => 35.0,
                };
                scan.intensity
                    .push((base * (1.0 - r / 60.0) + rng.random_range(0.0..5.0)) as f32);
                scan.ring.push(k as u16);
                scan.time.push(t);
                scan.class.push(class as u8);
                scan.object.push(id);
            }
        }
        scan
    }
}
