//! `RiskMap`: the risk of one SOGM, read back by interpolation (the planner) or drawn as a PNG.

use super::RiskError;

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

/// White through yellow and orange to dark red.
pub(crate) fn heat(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0);
    let r = 255.0 - 100.0 * (v - 0.5).max(0.0) * 2.0;
    let gch = 255.0 * (1.0 - v).powf(0.8);
    let b = 255.0 * (1.0 - 2.0 * v).max(0.0);
    [r as u8, gch as u8, b as u8]
}
