//! A model's predictions on consecutive frames of a session, drawn as the panels of
//! `eval::panels` (after the paper's figure of predictions) for the report to show.

use super::ReportError;
use std::path::{Path, PathBuf};

/// Panels of a model's predictions on consecutive frames of a session: `panels.png` (the
/// middle frame) and `predictions.gif` (every frame, 0.1 s apart, shown at real time).
pub fn write_predictions(
    wh: &crate::warehouse::Warehouse,
    sc: &crate::sogm::SogmConfig,
    model_dir: &Path,
    session: &str,
    frames: usize,
    out: &Path,
) -> Result<Vec<PathBuf>, ReportError> {
    let bad = |msg: String| ReportError::Input {
        path: model_dir.display().to_string(),
        msg,
    };
    std::fs::create_dir_all(out).map_err(|e| ReportError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    let net = crate::eval::sogm::Predictor::load(model_dir, sc).map_err(|e| bad(e.to_string()))?;
    let sc = &net.samples(sc);
    let src = crate::sogm::sample::SampleSource::load_for(wh, session, sc)
        .map_err(|e| bad(e.to_string()))?;
    let limits = crate::sogm::neighbour_limits(wh, &src, sc).map_err(|e| bad(e.to_string()))?;
    let valid = src.valid(sc);
    if valid.is_empty() {
        return Err(bad(format!(
            "session {session} has no frame with a full horizon"
        )));
    }
    let start = valid.len().saturating_sub(frames) / 2;
    let layer = crate::eval::panels::layer_2_5s(sc);
    let mut imgs = Vec::new();
    for &k in valid.iter().skip(start).take(frames.max(1)) {
        let s = src.sample(k, sc, 0, &limits, false);
        let probs = net.predict_calibrated(&s, sc.n_2d_layers);
        imgs.push(crate::eval::panels::panel(&s, &probs, layer));
    }
    let (png, gif) = (out.join("panels.png"), out.join("predictions.gif"));
    imgs[imgs.len() / 2]
        .save(&png)
        .map_err(|e| ReportError::Write {
            path: png.display().to_string(),
            msg: e.to_string(),
        })?;
    crate::eval::panels::write_gif(&imgs, &gif, 100).map_err(|msg| ReportError::Write {
        path: gif.display().to_string(),
        msg,
    })?;
    Ok(vec![png, gif])
}
