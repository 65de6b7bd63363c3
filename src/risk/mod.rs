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
//!
//! The convolution is sparse: the hysteresis leaves most cells at exactly zero, so each
//! non-zero cell scatters its kernel, one contiguous row at a time.

use serde::{Deserialize, Serialize};

pub mod navigate;
pub mod planner;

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

/// Occupancy probabilities of one prediction: `data[((layer * 3 + channel) * grid + i) * grid + j]`,
/// channel 0 permanent, 1 movable, 2 dynamic; i along the grid's x, j along its y; layer 0 is
/// t0 (the input frame), layer k is t0 + k·dt.
#[derive(Debug, Clone)]
pub struct Sogm {
    pub layers: usize,
    pub grid: usize,
    pub dl_m: f32,
    pub dt_s: f32,
    /// Map-frame centre of cell (0, 0), and the time of layer 0.
    pub corner: [f64; 2],
    pub t0: f64,
    pub data: Vec<f32>,
}

impl Sogm {
    /// `data` laid on the SOGM grid centred on `centre` (map frame, axis-aligned as evaluation
    /// samples are), layer 0 at `t0` seconds; the layer count follows from the data's length.
    pub fn around(
        centre: [f64; 2],
        t0: f64,
        cfg: &crate::sogm::SogmConfig,
        data: Vec<f32>,
    ) -> Sogm {
        let t = crate::sogm::sample::ticks(cfg);
        let (g, first) = (t.len(), t.first().copied().unwrap_or(0.0) as f64);
        Sogm {
            layers: data.len() / (3 * g * g).max(1),
            grid: g,
            dl_m: cfg.dl_2d_m,
            dt_s: cfg.horizon_s / cfg.n_2d_layers as f32,
            corner: [centre[0] + first, centre[1] + first],
            t0,
            data,
        }
    }

    /// A network's prediction (`eval::sogm::Predictor::predict`, `[layers][3][grid][grid]`).
    pub fn predicted(
        sample: &crate::sogm::sample::SogmSample,
        cfg: &crate::sogm::SogmConfig,
        stamp_ns: i64,
        probs: Vec<f32>,
    ) -> Sogm {
        Sogm::around(
            [sample.origin[0], sample.origin[1]],
            stamp_ns as f64 * 1e-9,
            cfg,
            probs,
        )
    }

    /// The ground truth of a sample from its current stamp on (the upper bound of any
    /// prediction): soft targets re-laid channel-major.
    pub fn truth(
        sample: &crate::sogm::sample::SogmSample,
        cfg: &crate::sogm::SogmConfig,
        stamp_ns: i64,
    ) -> Sogm {
        let g = sample.grid;
        let cells = g * g;
        let now = sample
            .stamps
            .iter()
            .position(|t| t.abs() < 1e-6)
            .unwrap_or(0);
        let layers = sample.stamps.len() - now;
        let mut data = vec![0f32; layers * 3 * cells];
        for l in 0..layers {
            for c in 0..3 {
                for cell in 0..cells {
                    data[(l * 3 + c) * cells + cell] =
                        sample.sogm[((now + l) * cells + cell) * 3 + c];
                }
            }
        }
        Sogm::around(
            [sample.origin[0], sample.origin[1]],
            stamp_ns as f64 * 1e-9,
            cfg,
            data,
        )
    }
}

/// The risk of one SOGM: `risk[(layer * grid + i) * grid + j]` in [0, 1], and its two parts.
#[derive(Debug, Clone)]
pub struct RiskMap {
    pub layers: usize,
    pub grid: usize,
    pub dl_m: f32,
    pub dt_s: f32,
    pub corner: [f64; 2],
    pub t0: f64,
    pub risk: Vec<f32>,
    /// [grid x grid] static part (tiled over the layers in `risk`).
    pub static_risk: Vec<f32>,
    /// [layers x grid x grid] dynamic part.
    pub dynamic_risk: Vec<f32>,
}

/// The influence kernel, row by row: for each row offset, the first column offset and the
/// weights `max(0, 1 − d·dl/d0)^p` of its non-zero run.
struct Kernel {
    rows: Vec<(isize, isize, Vec<f32>)>,
}

impl Kernel {
    fn taps(&self) -> usize {
        self.rows.iter().map(|r| r.2.len()).sum()
    }

    fn new(dl: f32, radius: f32, p: f32) -> Kernel {
        let r = (radius / dl).ceil() as isize;
        let mut rows = Vec::new();
        for di in -r..=r {
            let w: Vec<(isize, f32)> = (-r..=r)
                .filter_map(|dj| {
                    let d = ((di * di + dj * dj) as f32).sqrt() * dl / radius;
                    // Influence below 1% of the peak is left out (a risk under 0.01).
                    (d < 0.99).then(|| (dj, (1.0 - d).powf(p)))
                })
                .collect();
            if let Some(&(first, _)) = w.first() {
                rows.push((di, first, w.into_iter().map(|(_, v)| v).collect()));
            }
        }
        Kernel { rows }
    }

    /// `out = K ⊛ src` on a `g x g` grid with zero padding; zero cells of `src` cost nothing.
    // The one unsafe call of the crate: a feature-gated function needs it even after the check.
    #[allow(unsafe_code)]
    fn convolve(&self, src: &[f32], g: usize, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.convolve_avx2(src, g, out) };
        }
        self.convolve_portable(src, g, out)
    }

    /// The same loop compiled for 8-wide vectors. Rust never contracts `w * v + o` into an
    /// FMA, so both versions give the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(unsafe_code)]
    unsafe fn convolve_avx2(&self, src: &[f32], g: usize, out: &mut [f32]) {
        self.convolve_portable(src, g, out)
    }

    #[inline(always)]
    fn convolve_portable(&self, src: &[f32], g: usize, out: &mut [f32]) {
        out.fill(0.0);
        let gi = g as isize;
        for i in 0..gi {
            for j in 0..gi {
                let v = src[(i * gi + j) as usize];
                if v == 0.0 {
                    continue;
                }
                for (di, dj0, w) in &self.rows {
                    let ii = i + di;
                    if ii < 0 || ii >= gi {
                        continue;
                    }
                    let start = j + dj0;
                    let (a, b) = (start.max(0), (start + w.len() as isize).min(gi));
                    if a >= b {
                        continue;
                    }
                    let row = &mut out[(ii * gi + a) as usize..(ii * gi + b) as usize];
                    let ws = &w[(a - start) as usize..(b - start) as usize];
                    for (o, w) in row.iter_mut().zip(ws) {
                        *o += w * v;
                    }
                }
            }
        }
    }
}

/// FFT convolution with the same kernel for dense layers: two layers ride in one complex
/// transform (real and imaginary parts; the kernel is real), on an n x n square with n ≥ g + 2r
/// so nothing wraps around. f64, so that cells the kernel does not reach come out at 1e-13
/// rather than at an f32 rounding noise whose cube root would show as risk.
struct FftConv {
    n: usize,
    g: usize,
    fwd: std::sync::Arc<dyn rustfft::Fft<f64>>,
    inv: std::sync::Arc<dyn rustfft::Fft<f64>>,
    /// Kernel spectrum in the transposed layout the transforms leave behind, scaled by 1/n².
    kernel: Vec<rustfft::num_complex::Complex<f64>>,
}

type C64 = rustfft::num_complex::Complex<f64>;

impl FftConv {
    fn new(k: &Kernel, g: usize) -> FftConv {
        let r = k
            .rows
            .iter()
            .map(|(di, _, _)| di.unsigned_abs())
            .max()
            .unwrap_or(0);
        let n = (g + 2 * r).next_power_of_two();
        let mut planner = rustfft::FftPlanner::<f64>::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let mut kernel = vec![C64::new(0.0, 0.0); n * n];
        for (di, dj0, w) in &k.rows {
            for (t, &v) in w.iter().enumerate() {
                let (i, j) = (
                    di.rem_euclid(n as isize) as usize,
                    (dj0 + t as isize).rem_euclid(n as isize) as usize,
                );
                kernel[i * n + j] = C64::new(v as f64, 0.0);
            }
        }
        let mut c = FftConv {
            n,
            g: n,
            fwd,
            inv,
            kernel: vec![],
        };
        c.forward(&mut kernel);
        let scale = 1.0 / (n * n) as f64;
        kernel.iter_mut().for_each(|v| *v *= scale);
        c.kernel = kernel;
        c.g = g;
        c
    }

    /// 2D forward transform of a square whose rows past `g` are zero; leaves it transposed.
    fn forward(&self, buf: &mut [C64]) {
        let n = self.n;
        let mut scratch = vec![C64::new(0.0, 0.0); self.fwd.get_inplace_scratch_len()];
        self.fwd
            .process_with_scratch(&mut buf[..self.g * n], &mut scratch);
        transpose(buf, n);
        self.fwd.process_with_scratch(buf, &mut scratch);
    }

    /// `(a, b) -> (K ⊛ a, K ⊛ b)` for two g x g layers.
    fn convolve_pair(
        &self,
        a: &[f32],
        b: Option<&[f32]>,
        out_a: &mut [f32],
        out_b: Option<&mut [f32]>,
        buf: &mut Vec<C64>,
    ) {
        let (n, g) = (self.n, self.g);
        buf.clear();
        buf.resize(n * n, C64::new(0.0, 0.0));
        for i in 0..g {
            for j in 0..g {
                buf[i * n + j] =
                    C64::new(a[i * g + j] as f64, b.map_or(0.0, |b| b[i * g + j] as f64));
            }
        }
        self.forward(buf);
        for (v, k) in buf.iter_mut().zip(&self.kernel) {
            *v *= k;
        }
        let mut scratch = vec![C64::new(0.0, 0.0); self.inv.get_inplace_scratch_len()];
        self.inv.process_with_scratch(buf, &mut scratch);
        transpose(buf, n);
        self.inv
            .process_with_scratch(&mut buf[..g * n], &mut scratch);
        // Exact results are sums of non-negative terms: what is left below 1e-9 is rounding.
        let clean = |v: f64| if v < 1e-9 { 0.0 } else { v as f32 };
        for i in 0..g {
            for j in 0..g {
                out_a[i * g + j] = clean(buf[i * n + j].re);
            }
        }
        if let Some(ob) = out_b {
            for i in 0..g {
                for j in 0..g {
                    ob[i * g + j] = clean(buf[i * n + j].im);
                }
            }
        }
    }
}

/// In-place square transpose by 16 x 16 tiles (the column pass touches a tile's cache lines
/// once instead of once per element).
fn transpose(buf: &mut [C64], n: usize) {
    const T: usize = 16;
    for bi in (0..n).step_by(T) {
        for bj in (bi..n).step_by(T) {
            for i in bi..(bi + T).min(n) {
                let j0 = if bi == bj { i + 1 } else { bj };
                for j in j0..(bj + T).min(n) {
                    buf.swap(i * n + j, j * n + i);
                }
            }
        }
    }
}

/// Soft hysteresis of the reference: 0 at or below `lo`, `p·(1 − ((p − hi)/(hi − lo))²)²`
/// between, `p` above `hi`.
#[inline]
fn hysteresis(p: f32, lo: f32, hi: f32) -> f32 {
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
fn root(x: f32, p: f32) -> f32 {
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

impl RiskMap {
    #[inline]
    pub fn cell(&self, layer: usize, i: usize, j: usize) -> f32 {
        self.risk[(layer * self.grid + i) * self.grid + j]
    }

    /// Risk at a map-frame point and time by trilinear interpolation between cell centres and
    /// layers. `None` past the last layer or before t0 (the planner ignores such poses, as the
    /// paper's TEB does); 0 off the grid, where nothing was predicted.
    pub fn at(&self, x: f64, y: f64, t: f64) -> Option<f32> {
        self.interpolate(&self.risk, x, y, t)
    }

    /// The dynamic part alone, interpolated the same way.
    pub fn dynamic_at(&self, x: f64, y: f64, t: f64) -> Option<f32> {
        self.interpolate(&self.dynamic_risk, x, y, t)
    }

    fn interpolate(&self, data: &[f32], x: f64, y: f64, t: f64) -> Option<f32> {
        let w = (t - self.t0) / self.dt_s as f64;
        if !(0.0..=(self.layers - 1) as f64).contains(&w) {
            return None;
        }
        let g = self.grid as f64;
        let u = (x - self.corner[0]) / self.dl_m as f64;
        let v = (y - self.corner[1]) / self.dl_m as f64;
        if !(-0.5..=g - 0.5).contains(&u) || !(-0.5..=g - 0.5).contains(&v) {
            return Some(0.0);
        }
        // Half a cell at the border takes the border value.
        let split = |a: f64, n: usize| -> (usize, usize, f32) {
            let a = a.clamp(0.0, (n - 1) as f64);
            let i0 = a.floor() as usize;
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, (a - i0 as f64) as f32)
        };
        let ((i0, i1, fu), (j0, j1, fv), (k0, k1, fw)) = (
            split(u, self.grid),
            split(v, self.grid),
            split(w, self.layers),
        );
        let g = self.grid;
        let cell = |k: usize, i: usize, j: usize| data[(k * g + i) * g + j];
        let bil = |k: usize| {
            let a = cell(k, i0, j0) * (1.0 - fv) + cell(k, i0, j1) * fv;
            let b = cell(k, i1, j0) * (1.0 - fv) + cell(k, i1, j1) * fv;
            a * (1.0 - fu) + b * fu
        };
        Some(bil(k0) * (1.0 - fw) + bil(k1) * fw)
    }

    /// PNG strip of `layers` (indices) side by side, x to the right and y up, risk as a heat
    /// colour (white 0 to dark red 1), 4 pixels per cell, a grey gap between layers.
    pub fn write_png(&self, path: &std::path::Path, layers: &[usize]) -> Result<(), RiskError> {
        const PX: u32 = 4;
        let g = self.grid as u32;
        let n = layers.len().max(1) as u32;
        let mut img =
            image::RgbImage::from_pixel(n * (g * PX + 4), g * PX, image::Rgb([128, 128, 128]));
        for (slot, &layer) in layers.iter().enumerate() {
            let layer = layer.min(self.layers - 1);
            for i in 0..self.grid {
                for j in 0..self.grid {
                    let c = heat(self.cell(layer, i, j));
                    let (x0, y0) = (
                        slot as u32 * (g * PX + 4) + i as u32 * PX,
                        (g - 1 - j as u32) * PX,
                    );
                    for dx in 0..PX {
                        for dy in 0..PX {
                            img.put_pixel(x0 + dx, y0 + dy, image::Rgb(c));
                        }
                    }
                }
            }
        }
        img.save(path).map_err(|e| RiskError::Io {
            path: path.display().to_string(),
            msg: e.to_string(),
        })
    }
}

/// Stores a risk map in `risk_maps`: the cells above zero of every layer, in one commit that
/// replaces the rows of the same (session, frame, source). Returns the rows written and the
/// table version.
pub fn store(
    wh: &crate::warehouse::Warehouse,
    session: &str,
    frame: i32,
    stamp_ns: i64,
    source: &str,
    m: &RiskMap,
) -> Result<(usize, u64), crate::warehouse::WarehouseError> {
    use crate::warehouse::Table;
    use arrow::array::{ArrayRef, Float32Array, Int16Array, Int32Array, Int64Array, StringArray};
    let t = Table::RiskMaps;
    let cells = m.grid * m.grid;
    let (mut layer, mut xs, mut ys, mut r, mut st, mut dy) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for l in 0..m.layers {
        for i in 0..m.grid {
            for j in 0..m.grid {
                let c = i * m.grid + j;
                let v = m.risk[l * cells + c];
                if v > 0.0 {
                    layer.push(l as i16);
                    xs.push((m.corner[0] + i as f64 * m.dl_m as f64) as f32);
                    ys.push((m.corner[1] + j as f64 * m.dl_m as f64) as f32);
                    r.push(v);
                    st.push(m.static_risk[c]);
                    dy.push(m.dynamic_risk[l * cells + c]);
                }
            }
        }
    }
    let n = r.len();
    let cols: Vec<ArrayRef> = vec![
        std::sync::Arc::new(Int32Array::from(vec![frame; n])),
        std::sync::Arc::new(StringArray::from(vec![source; n])),
        std::sync::Arc::new(Int64Array::from(vec![stamp_ns; n])),
        std::sync::Arc::new(Int16Array::from(layer)),
        std::sync::Arc::new(Float32Array::from(vec![m.dt_s; n])),
        std::sync::Arc::new(Float32Array::from(xs)),
        std::sync::Arc::new(Float32Array::from(ys)),
        std::sync::Arc::new(Float32Array::from(r)),
        std::sync::Arc::new(Float32Array::from(st)),
        std::sync::Arc::new(Float32Array::from(dy)),
    ];
    let batch = arrow::record_batch::RecordBatch::try_new(t.file_schema(), cols).map_err(|e| {
        crate::warehouse::WarehouseError::Write {
            path: t.name().into(),
            msg: e.to_string(),
        }
    })?;
    // Files are named by their triple, plus a nonce so a replacement never overwrites a file
    // an older table version still points to.
    let safe: String = source
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect();
    let prefix = format!("{safe}-f{frame}-");
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let staged = wh.stage(
        t,
        session,
        &format!("{prefix}{nonce}"),
        0,
        &mut std::iter::once(batch),
    )?;
    let old_dir = format!("data/{session}/{prefix}");
    let removes: Vec<String> = wh
        .session_files(t, session, None)?
        .into_iter()
        .filter(|f| f.starts_with(&old_dir))
        .collect();
    let v = wh.commit(t, &[staged], &removes)?;
    Ok((n, v))
}

/// White through yellow and orange to dark red.
pub(crate) fn heat(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0);
    let r = 255.0 - 100.0 * (v - 0.5).max(0.0) * 2.0;
    let gch = 255.0 * (1.0 - v).powf(0.8);
    let b = 255.0 * (1.0 - 2.0 * v).max(0.0);
    [r as u8, gch as u8, b as u8]
}

#[cfg(test)]
mod tests {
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
