//! `RiskBuilder`: a SOGM to its risk map (the static part from t0, the dynamic part per layer,
//! each normalised, combined by the pixel-wise maximum).

use super::kernel::{FftConv, Kernel};
use super::{RiskConfig, RiskError, RiskMap, Sogm};

/// Soft hysteresis of the reference: 0 at or below `lo`, `p·(1 − ((p − hi)/(hi − lo))²)²`
/// between, `p` above `hi`.
#[inline]
pub(crate) fn hysteresis(p: f32, lo: f32, hi: f32) -> f32 {
    if p <= lo {
        0.0
    } else if p < hi {
        let r = (p - hi) / (hi - lo);
        p * (1.0 - r * r).powi(2)
    } else {
        p
    }
}

/// The 1/p power, with the common p = 3 on the fast cube root.
#[inline]
pub(crate) fn root(x: f32, p: f32) -> f32 {
    if x <= 0.0 {
        0.0
    } else if p == 3.0 {
        x.cbrt()
    } else {
        x.powf(1.0 / p)
    }
}

/// Reusable kernel and buffers: build once, compute many maps.
pub struct RiskBuilder {
    cfg: RiskConfig,
    kernel: Kernel,
    dl: f32,
    /// Built on first use for a grid size.
    fft: std::sync::Mutex<Option<std::sync::Arc<FftConv>>>,
    fft_above_macs: usize,
}

/// A layer goes through the FFT when its non-zero cells times the kernel's taps exceed this
/// many multiply-adds (measured crossover on this machine: `sogm bench srm`).
const FFT_ABOVE_MACS: usize = 300_000;

impl RiskBuilder {
    pub fn new(cfg: &RiskConfig, dl_m: f32) -> Result<RiskBuilder, RiskError> {
        if !(cfg.radius_m > 0.0
            && cfg.p >= 1.0
            && cfg.hysteresis[0] < cfg.hysteresis[1]
            && dl_m > 0.0)
        {
            return Err(RiskError::Config(format!(
                "radius_m must be > 0, p >= 1 and hysteresis [low, high] increasing (got radius {} m, p {}, hysteresis {:?}, cell {} m)",
                cfg.radius_m, cfg.p, cfg.hysteresis, dl_m
            )));
        }
        Ok(RiskBuilder {
            cfg: cfg.clone(),
            kernel: Kernel::new(dl_m, cfg.radius_m, cfg.p),
            dl: dl_m,
            fft: std::sync::Mutex::new(None),
            fft_above_macs: FFT_ABOVE_MACS,
        })
    }

    /// Every layer by the sparse scatter (the benchmark's peer for the FFT path).
    pub fn sparse_only(mut self) -> RiskBuilder {
        self.fft_above_macs = usize::MAX;
        self
    }

    fn fft_for(&self, g: usize) -> std::sync::Arc<FftConv> {
        let mut slot = self.fft.lock().unwrap_or_else(|e| e.into_inner());
        match &*slot {
            Some(f) if f.g == g => f.clone(),
            _ => {
                let f = std::sync::Arc::new(FftConv::new(&self.kernel, g));
                *slot = Some(f.clone());
                f
            }
        }
    }

    pub fn compute(&self, s: &Sogm) -> Result<RiskMap, RiskError> {
        let (g, layers) = (s.grid, s.layers);
        let cells = g * g;
        if s.data.len() != layers * 3 * cells || layers == 0 {
            return Err(RiskError::Shape {
                got: s.data.len(),
                layers,
                grid: g,
            });
        }
        if (s.dl_m - self.dl).abs() > 1e-6 {
            return Err(RiskError::Config(format!(
                "the kernel was built for {} m cells, the SOGM has {} m",
                self.dl, s.dl_m
            )));
        }
        let [lo, hi] = self.cfg.hysteresis;
        let p = self.cfg.p;
        let chan =
            |layer: usize, c: usize| &s.data[(layer * 3 + c) * cells..(layer * 3 + c + 1) * cells];
        let (mut src, mut conv) = (vec![0f32; cells], vec![0f32; cells]);

        // Static: S = max(permanent, movable) at t0, normalised by its own diffusion.
        for ((o, &a), &b) in src.iter_mut().zip(chan(0, 0)).zip(chan(0, 1)) {
            *o = hysteresis(a.max(b), lo, hi);
        }
        self.kernel.convolve(&src, g, &mut conv);
        for (o, &c) in src.iter_mut().zip(&conv) {
            *o /= c + 1e-6;
        }
        self.kernel.convolve(&src, g, &mut conv);
        let mut static_risk: Vec<f32> = conv.iter().map(|&c| root(c, p)).collect();

        // Dynamic layers: sparse ones scatter the kernel, dense ones go through the FFT in pairs.
        let mut dynamic_risk = vec![0f32; layers * cells];
        let mut dense: Vec<(usize, Vec<f32>)> = Vec::new();
        for layer in 0..layers {
            for (o, &a) in src.iter_mut().zip(chan(layer, 2)) {
                *o = hysteresis(a, lo, hi);
            }
            if src.iter().filter(|&&v| v != 0.0).count() * self.kernel.taps() > self.fft_above_macs
            {
                dense.push((layer, src.clone()));
                continue;
            }
            self.kernel.convolve(&src, g, &mut conv);
            for (o, &c) in dynamic_risk[layer * cells..(layer + 1) * cells]
                .iter_mut()
                .zip(&conv)
            {
                *o = root(c, p);
            }
        }
        if !dense.is_empty() {
            let fft = self.fft_for(g);
            let mut buf = Vec::new();
            let mut conv_b = vec![0f32; cells];
            for pair in dense.chunks(2) {
                fft.convolve_pair(
                    &pair[0].1,
                    pair.get(1).map(|x| x.1.as_slice()),
                    &mut conv,
                    pair.get(1).map(|_| conv_b.as_mut_slice()),
                    &mut buf,
                );
                for (k, (layer, _)) in pair.iter().enumerate() {
                    let c = if k == 0 { &conv } else { &conv_b };
                    for (o, &c) in dynamic_risk[layer * cells..(layer + 1) * cells]
                        .iter_mut()
                        .zip(c)
                    {
                        *o = root(c, p);
                    }
                }
            }
        }
        if self.cfg.normalize {
            for part in [&mut static_risk, &mut dynamic_risk] {
                let m = part.iter().fold(0f32, |a, &b| a.max(b));
                if m > 0.0 {
                    part.iter_mut().for_each(|v| *v /= m);
                }
            }
        }
        let mut risk = vec![0f32; layers * cells];
        for layer in 0..layers {
            for ((o, &d), &st) in risk[layer * cells..(layer + 1) * cells]
                .iter_mut()
                .zip(&dynamic_risk[layer * cells..])
                .zip(&static_risk)
            {
                *o = d.max(st).min(1.0);
            }
        }
        Ok(RiskMap {
            layers,
            grid: g,
            dl_m: s.dl_m,
            dt_s: s.dt_s,
            corner: s.corner,
            t0: s.t0,
            risk,
            static_risk,
            dynamic_risk,
        })
    }
}
