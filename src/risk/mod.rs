//! Spatiotemporal risk maps (SRM, paper section III-D, equation 4; reference section 5.1).
//!
//! A predicted SOGM (per layer t = t0 + k·dt, per channel: permanent, movable, dynamic
//! occupancy probabilities) becomes a map of collision risk that decreases linearly with the
//! distance to occupied space. Each occupied cell j contributes the linear influence
//! C(i, j) = max(0, 1 − d(i, j)·dl / d0) to cell i, and the contributions are combined as a
//! p-norm, `risk_i = (Σ_j C(i, j)^p · P_j)^(1/p)`, which tends to the largest single influence
//! as p grows. The paper's equation 4 prints the 1/p power inside the sum; the released code
//! (and the "behaves like a p-norm" text) take it outside, and so does this module.
//!
//! Settings follow the code's first version (`fast_collider.py`, July 2021), the most likely one
//! behind the paper's figures:
//! - d0 = 1.9 m (the paper says 2 m) and p = 3;
//! - soft hysteresis on the probabilities (0 up to 0.06, a smooth ramp to 0.09);
//! - static risk from max(permanent, movable) at t0, density-normalised so that a long wall is
//!   no riskier than a post, then tiled over time (the paper computes one SRM per channel; the
//!   code merges the two static channels first, and so does this module);
//! - dynamic risk per layer; each part divided by its global maximum, and the SRM is the
//!   pixel-wise maximum of the two.
//!//!
//! The files: `occupancy` (the SOGM read), `kernel` (the influence kernel and its sparse and FFT
//! convolutions), `builder` (the map), `map` (reading and drawing it), `store` (the `risk_maps`
//! table), `frame` (`sogm risk`: one recorded frame), `planner`, `navigate` (closed-loop
//! episodes), `trials` (`sogm navigate`: every planner on every behaviour) and `report`
//! (`sogm report`).

use serde::{Deserialize, Serialize};

mod builder;
pub mod frame;
mod kernel;
mod map;
pub mod navigate;
mod occupancy;
pub mod planner;
pub mod report;
mod store;
pub mod trials;

pub use builder::RiskBuilder;
pub use map::RiskMap;
pub use occupancy::Sogm;
pub use store::store;

/// `[risk]` settings of a pipeline file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RiskConfig {
    /// Influence distance d0 (reference v1 1.9 m; the paper 2 m).
    pub radius_m: f32,
    /// Exponent of the p-norm (reference v1 and paper 3).
    pub p: f32,
    /// Soft hysteresis: probabilities up to `[0]` are dropped, ramped up to `[1]`
    /// (reference v1 0.06 / 0.09).
    pub hysteresis: [f32; 2],
    /// Divide the static and the dynamic risk by their global maxima (reference v1).
    pub normalize: bool,
    /// Read the model's calibrated probabilities instead of its raw ones (default false). The
    /// hysteresis above is the reference's, set on probabilities that a loss weighting occupied
    /// dynamic cells up inflates, as sogm's does; calibrated ones are up to 20 times smaller
    /// at the far horizon. Measured with the shipped model, 12 episodes a behaviour: calibrated,
    /// the SOGM planner collided twice with bouncers (none raw) and had more near misses
    /// (BENCHMARKS.md, "Closed loop with calibrated probabilities").
    pub calibrated: bool,
}

impl Default for RiskConfig {
    fn default() -> Self {
        RiskConfig {
            radius_m: 1.9,
            p: 3.0,
            hysteresis: [0.06, 0.09],
            normalize: true,
            calibrated: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RiskError {
    #[error("SOGM of {got} values does not hold {layers} layers of 3 x {grid} x {grid}")]
    Shape {
        got: usize,
        layers: usize,
        grid: usize,
    },
    #[error("[risk] {0}")]
    Config(String),
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
}

#[cfg(test)]
mod tests {
    use super::builder::{hysteresis, root};
    use super::kernel::{FftConv, Kernel};
    use super::*;

    fn empty(layers: usize, g: usize) -> Sogm {
        Sogm {
            layers,
            grid: g,
            dl_m: 0.12,
            dt_s: 0.1,
            corner: [0.0, 0.0],
            t0: 0.0,
            data: vec![0.0; layers * 3 * g * g],
        }
    }
    fn set(s: &mut Sogm, layer: usize, c: usize, i: usize, j: usize, v: f32) {
        let g = s.grid;
        s.data[((layer * 3 + c) * g + i) * g + j] = v;
    }
    fn unnormalised() -> RiskBuilder {
        RiskBuilder::new(
            &RiskConfig {
                normalize: false,
                ..RiskConfig::default()
            },
            0.12,
        )
        .unwrap()
    }

    #[test]
    fn a_single_dynamic_cell_gives_the_linear_profile() {
        let mut s = empty(2, 61);
        set(&mut s, 1, 2, 30, 30, 1.0);
        let m = unnormalised().compute(&s).unwrap();
        let r = (1.9f32 / 0.12).ceil() as usize;
        for d in 0..=r + 2 {
            let want = (1.0 - d as f32 * 0.12 / 1.9).max(0.0);
            assert!(
                (m.cell(1, 30 + d, 30) - want).abs() < 1e-4,
                "d {d}: {} vs {want}",
                m.cell(1, 30 + d, 30)
            );
            assert!(
                (m.cell(1, 30, 30 - d.min(30)) - (1.0 - d.min(30) as f32 * 0.12 / 1.9).max(0.0))
                    .abs()
                    < 1e-4
            );
        }
        // Diagonal: Euclidean distance.
        let want = 1.0 - (50f32).sqrt() * 0.12 / 1.9;
        assert!((m.cell(1, 35, 35) - want).abs() < 1e-4);
        // Nothing at layer 0, and a probability scales the risk by P^(1/p).
        assert!(m.risk[..61 * 61].iter().all(|&v| v == 0.0));
        set(&mut s, 1, 2, 30, 30, 0.5);
        let half = unnormalised().compute(&s).unwrap();
        assert!((half.cell(1, 30, 30) - 0.5f32.cbrt()).abs() < 1e-5);
    }

    #[test]
    fn two_cells_combine_as_a_p_norm() {
        let mut s = empty(1, 41);
        set(&mut s, 0, 2, 15, 20, 1.0);
        set(&mut s, 0, 2, 25, 20, 1.0);
        let m = unnormalised().compute(&s).unwrap();
        let (a, b) = (1.0 - 3.0 * 0.12 / 1.9f32, 1.0 - 7.0 * 0.12 / 1.9f32);
        let want = (a.powi(3) + b.powi(3)).cbrt();
        assert!(
            (m.cell(0, 18, 20) - want).abs() < 1e-4,
            "{} vs {want}",
            m.cell(0, 18, 20)
        );
        // Below the sum and above the max: a p-norm.
        assert!(want > a && want < a + b);
    }

    #[test]
    fn hysteresis_drops_faint_cells_and_ramps_smoothly() {
        assert_eq!(hysteresis(0.06, 0.06, 0.09), 0.0);
        assert_eq!(hysteresis(0.5, 0.06, 0.09), 0.5);
        let mid = hysteresis(0.075, 0.06, 0.09);
        assert!(mid > 0.0 && mid < 0.075);
        assert!((hysteresis(0.0899, 0.06, 0.09) - 0.0899).abs() < 1e-3);
        let mut s = empty(1, 21);
        set(&mut s, 0, 2, 10, 10, 0.05);
        assert!(
            unnormalised()
                .compute(&s)
                .unwrap()
                .risk
                .iter()
                .all(|&v| v == 0.0)
        );
    }

    #[test]
    fn static_risk_is_density_normalised_and_tiled() {
        let mut post = empty(3, 61);
        set(&mut post, 0, 0, 30, 30, 1.0);
        let mut wall = empty(3, 61);
        for j in 0..61 {
            set(&mut wall, 0, 1, 30, j, 1.0);
        }
        let b = unnormalised();
        let (p, w) = (b.compute(&post).unwrap(), b.compute(&wall).unwrap());
        // A post: the linear profile; every layer carries it.
        assert!((p.cell(0, 30, 30) - 1.0).abs() < 1e-3);
        assert!((p.cell(2, 34, 30) - (1.0 - 4.0 * 0.12 / 1.9)).abs() < 1e-3);
        // A wall of 61 cells: without normalisation its risk would be about 61^(1/3) ≈ 3.9
        // times a post's; normalised, it stays within 2x.
        let ratio = w.cell(1, 30, 30) / p.cell(1, 30, 30);
        assert!(ratio > 0.5 && ratio < 2.0, "wall/post {ratio}");
        assert!(w.cell(1, 30, 30) > w.cell(1, 36, 30));
    }

    #[test]
    fn normalised_parts_peak_at_one_and_combine_by_maximum() {
        let mut s = empty(2, 41);
        set(&mut s, 0, 0, 5, 5, 1.0);
        set(&mut s, 1, 2, 30, 30, 0.3);
        let m = RiskBuilder::new(&RiskConfig::default(), 0.12)
            .unwrap()
            .compute(&s)
            .unwrap();
        assert!((m.static_risk.iter().cloned().fold(0.0, f32::max) - 1.0).abs() < 1e-5);
        assert!((m.dynamic_risk.iter().cloned().fold(0.0, f32::max) - 1.0).abs() < 1e-5);
        for (k, &v) in m.risk.iter().enumerate() {
            let c = k % (41 * 41);
            assert_eq!(v, m.dynamic_risk[k].max(m.static_risk[c]));
        }
    }

    #[test]
    fn interpolation_between_cells_and_layers() {
        let mut s = empty(3, 21);
        s.corner = [10.0, -5.0];
        s.t0 = 100.0;
        set(&mut s, 1, 2, 10, 10, 1.0);
        let m = unnormalised().compute(&s).unwrap();
        let (cx, cy) = (10.0 + 10.0 * 0.12, -5.0 + 10.0 * 0.12);
        // At a cell centre and layer: the cell.
        assert!((m.at(cx, cy, 100.1).unwrap() - 1.0).abs() < 1e-4);
        // Halfway in x between two centres: the mean.
        let half = m.at(cx + 0.06, cy, 100.1).unwrap();
        assert!((half - (m.cell(1, 10, 10) + m.cell(1, 11, 10)) / 2.0).abs() < 1e-5);
        // Halfway in time between layer 1 and the empty layer 2.
        assert!((m.at(cx, cy, 100.15).unwrap() - 0.5).abs() < 1e-4);
        // A quarter of the way from layer 0 (empty) to layer 1.
        assert!((m.at(cx, cy, 100.025).unwrap() - 0.25).abs() < 1e-4);
        // Past the horizon: ignored; off the grid: no risk.
        assert_eq!(m.at(cx, cy, 100.3001), None);
        assert_eq!(m.at(cx, cy, 99.9), None);
        assert_eq!(m.at(cx + 10.0, cy, 100.1), Some(0.0));
    }

    #[test]
    fn fft_and_sparse_convolutions_agree_and_stay_zero_out_of_reach() {
        let k = Kernel::new(0.12, 1.9, 3.0);
        let g = 95;
        let fft = FftConv::new(&k, g);
        // Two layers: a dense random block in one corner, a single cell in the other.
        let mut a = vec![0f32; g * g];
        let mut b = vec![0f32; g * g];
        let mut x = 12345u32;
        for i in 0..30 {
            for j in 0..30 {
                x = x.wrapping_mul(1664525).wrapping_add(1013904223);
                // Above the hysteresis, so the builder sees the same input.
                a[i * g + j] = 0.1 + 0.9 * (x >> 8) as f32 / (1u32 << 24) as f32;
            }
        }
        b[80 * g + 90] = 0.7;
        let (mut sa, mut sb, mut fa, mut fb) = (
            vec![0f32; g * g],
            vec![0f32; g * g],
            vec![0f32; g * g],
            vec![0f32; g * g],
        );
        k.convolve(&a, g, &mut sa);
        k.convolve(&b, g, &mut sb);
        fft.convolve_pair(&a, Some(&b), &mut fa, Some(&mut fb), &mut Vec::new());
        for c in 0..g * g {
            assert!(
                (sa[c] - fa[c]).abs() <= 1e-4 * sa[c].max(1.0),
                "cell {c}: {} vs {}",
                sa[c],
                fa[c]
            );
            assert!(
                (sb[c] - fb[c]).abs() <= 1e-5,
                "cell {c}: {} vs {}",
                sb[c],
                fb[c]
            );
            // Out of the kernel's reach both are exactly zero (no rounding noise left).
            for (sp, ff) in [(sa[c], fa[c]), (sb[c], fb[c])] {
                assert!(
                    sp != 0.0 || ff == 0.0,
                    "cell {c}: FFT noise {ff} where the kernel does not reach"
                );
                assert!(ff != 0.0 || sp < 1e-8, "cell {c}: FFT lost {sp}");
            }
        }
        // And the builder gives the same map whichever path a layer takes.
        let mut s = empty(3, g);
        for c in 0..g * g {
            s.data[(3 + 2) * g * g + c] = a[c];
            s.data[(6 + 2) * g * g + c] = b[c];
        }
        let m = unnormalised().compute(&s).unwrap();
        for c in 0..g * g {
            assert!((m.dynamic_risk[g * g + c] - root(sa[c], 3.0)).abs() < 1e-3);
            assert!((m.dynamic_risk[2 * g * g + c] - root(sb[c], 3.0)).abs() < 1e-6);
        }
    }

    #[test]
    fn bad_shapes_and_settings_are_refused() {
        let mut s = empty(2, 11);
        s.data.pop();
        assert!(matches!(
            unnormalised().compute(&s),
            Err(RiskError::Shape { .. })
        ));
        assert!(
            RiskBuilder::new(
                &RiskConfig {
                    hysteresis: [0.2, 0.1],
                    ..RiskConfig::default()
                },
                0.12
            )
            .is_err()
        );
        assert!(
            RiskBuilder::new(
                &RiskConfig {
                    radius_m: 0.0,
                    ..RiskConfig::default()
                },
                0.12
            )
            .is_err()
        );
    }
}
