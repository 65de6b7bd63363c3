//! The SOGM a risk map is computed from: occupancy probabilities per layer and channel on an
//! axis-aligned grid, from a network's prediction or from a sample's true future.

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
