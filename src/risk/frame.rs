//! The risk map of one recorded frame (`sogm risk`): a model's prediction from the frame, or the
//! frame's true future, drawn as a PNG and on request stored in `risk_maps`.

use super::{RiskBuilder, RiskConfig, RiskError, Sogm};
use crate::sogm::sample::SampleSource;
use crate::sogm::{SogmConfig, SogmError};
use crate::warehouse::Warehouse;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error(transparent)]
    Warehouse(#[from] crate::warehouse::WarehouseError),
    #[error(transparent)]
    Registry(#[from] crate::warehouse::registry::RegistryError),
    #[error(transparent)]
    Annotate(#[from] crate::annotate::AnnotateError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Sogm(#[from] SogmError),
    #[error(transparent)]
    Risk(#[from] RiskError),
}

/// Which frame, whose prediction, and where the map goes.
#[derive(Debug, Clone)]
pub struct FrameOptions {
    /// Checkpoint folder, registry alias or stored model id; `None`: the true future.
    pub model: Option<String>,
    /// Session id prefix (the last annotated session by default).
    pub session: Option<String>,
    /// Lidar frame (the middle frame with a full horizon by default).
    pub frame: Option<i32>,
    pub png: PathBuf,
    /// Also store the map in `risk_maps`.
    pub store: bool,
}

/// What `run` computed, wrote and stored.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRisk {
    pub session: String,
    pub frame: i32,
    /// The model's weights id, or `true_future`.
    pub source: String,
    pub layers: usize,
    pub grid: usize,
    pub ms_per_srm: f64,
    pub png: PathBuf,
    /// The layers side by side in the PNG: t0, +1 s, +2 s, +3 s where the map has them.
    pub png_layers: Vec<usize>,
    pub dynamic_cells_above_half: Vec<usize>,
    pub rows_stored: Option<usize>,
    pub risk_maps_version: Option<u64>,
}

impl FrameRisk {
    /// One line: the map's source and frame, its layers and time, the PNG and what was stored.
    pub fn describe(&self) -> String {
        let st = self
            .rows_stored
            .zip(self.risk_maps_version)
            .map_or(String::new(), |(n, ver)| {
                format!("; {n} rows in risk_maps version {ver}")
            });
        format!(
            "risk of {} at frame {} of {}: {} layers in {:.2} ms, {} (layers {:?}){st}",
            self.source,
            self.frame,
            &self.session[..8.min(self.session.len())],
            self.layers,
            self.ms_per_srm,
            self.png.display(),
            self.png_layers
        )
    }
}

/// The risk map of one frame of the warehouse at `warehouse`.
pub fn run(
    warehouse: &Path,
    sc: &SogmConfig,
    risk: &RiskConfig,
    o: &FrameOptions,
) -> Result<FrameRisk, FrameError> {
    let wh = Warehouse::open(warehouse)?;
    let model = o
        .model
        .as_deref()
        .map(|m| crate::warehouse::registry::resolve(warehouse, m))
        .transpose()?;
    let net = model
        .as_deref()
        .map(|dir| crate::eval::sogm::Predictor::load(dir, sc))
        .transpose()?;
    // Samples with the history grids the network reads.
    let sc = net.as_ref().map_or(sc.clone(), |n| n.samples(sc));
    let session = crate::annotate::annotated_session(&wh, o.session.as_deref(), true)?;
    let src = SampleSource::load_for(&wh, &session, &sc)?;
    let k = src.frame_index(&sc, o.frame)?;
    let limits = crate::sogm::neighbour_limits(&wh, &src, &sc)?;
    let sample = src.sample(k, &sc, 0, &limits, false);
    let stamp = src.frames[k].stamp_ns;
    let (sogm, source) = match (&model, &net) {
        (Some(dir), Some(net)) => {
            let id = crate::warehouse::registry::weights_id(dir)?;
            (
                Sogm::predicted(
                    &sample,
                    &sc,
                    stamp,
                    net.predict_as(&sample, sc.n_2d_layers, risk.calibrated),
                ),
                id,
            )
        }
        _ => (Sogm::truth(&sample, &sc, stamp), "true_future".to_string()),
    };
    let builder = RiskBuilder::new(risk, sc.dl_2d_m)?;
    let t = std::time::Instant::now();
    let m = builder.compute(&sogm)?;
    let ms_per_srm = t.elapsed().as_secs_f64() * 1e3;
    let png_layers: Vec<usize> = [0, 10, 20, 30]
        .into_iter()
        .filter(|&l| l < m.layers)
        .collect();
    m.write_png(&o.png, &png_layers)?;
    let stored = if o.store {
        Some(super::store(
            &wh,
            &session,
            sample.frame,
            stamp,
            &source,
            &m,
        )?)
    } else {
        None
    };
    let cells = m.grid * m.grid;
    let dynamic_cells_above_half = (0..m.layers)
        .map(|l| {
            m.dynamic_risk[l * cells..(l + 1) * cells]
                .iter()
                .filter(|&&v| v > 0.5)
                .count()
        })
        .collect();
    Ok(FrameRisk {
        session,
        frame: sample.frame,
        source,
        layers: m.layers,
        grid: m.grid,
        ms_per_srm,
        png: o.png.clone(),
        png_layers,
        dynamic_cells_above_half,
        rows_stored: stored.map(|s| s.0),
        risk_maps_version: stored.map(|s| s.1),
    })
}
