//! The influence kernel of the risk map and its two convolutions: a sparse scatter (the
//! hysteresis leaves most cells at exactly zero, so each non-zero cell scatters its kernel, one
//! contiguous row at a time) and an FFT for dense layers.

/// The influence kernel, row by row: for each row offset, the first column offset and the
/// weights `max(0, 1 − d·dl/d0)^p` of its non-zero run.
pub(crate) struct Kernel {
    pub(crate) rows: Vec<(isize, isize, Vec<f32>)>,
}

impl Kernel {
    pub(crate) fn taps(&self) -> usize {
        self.rows.iter().map(|r| r.2.len()).sum()
    }

    pub(crate) fn new(dl: f32, radius: f32, p: f32) -> Kernel {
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
    pub(crate) fn convolve(&self, src: &[f32], g: usize, out: &mut [f32]) {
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
pub(crate) struct FftConv {
    n: usize,
    /// The grid side it convolves (the square is `n` wide).
    pub(crate) g: usize,
    fwd: std::sync::Arc<dyn rustfft::Fft<f64>>,
    inv: std::sync::Arc<dyn rustfft::Fft<f64>>,
    /// Kernel spectrum in the transposed layout the transforms leave behind, scaled by 1/n².
    kernel: Vec<rustfft::num_complex::Complex<f64>>,
}

type C64 = rustfft::num_complex::Complex<f64>;

impl FftConv {
    pub(crate) fn new(k: &Kernel, g: usize) -> FftConv {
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
    pub(crate) fn convolve_pair(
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
