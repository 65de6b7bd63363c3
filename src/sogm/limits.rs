//! The neighbour limits of the KPConv pyramid (reference section 3.1): calibrated once per
//! session and settings over some of its samples, and kept as JSON in the warehouse's
//! `calibration/` folder.

use super::sample::SampleSource;
use super::{SogmConfig, SogmError, pyramid};
use crate::warehouse::Warehouse;

fn limits_key(session: &str, cfg: &SogmConfig) -> String {
    let text = format!(
        "{}|{}|{}|{}|{}|{}",
        session,
        cfg.first_dl_m,
        cfg.conv_radius,
        cfg.levels,
        cfg.neighbour_quantile,
        cfg.in_radius_m
    );
    blake3::hash(text.as_bytes()).to_hex()[..16].to_string()
}

/// Samples of a session that calibrate its neighbour limits.
const CALIBRATION_SAMPLES: usize = 50;

fn limits_rel(key: &str) -> String {
    format!("calibration/neighbour-limits-{key}.json")
}

/// The folder and the file of a session's limits, copied down first on an object store (a
/// failed copy reads as not calibrated yet).
fn limits_path(wh: &Warehouse, key: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let rel = limits_rel(key);
    let path = wh.fetch(&rel).unwrap_or_else(|_| wh.files_dir().join(&rel));
    (wh.files_dir().join("calibration"), path)
}

fn read_limits(path: &std::path::Path, cfg: &SogmConfig) -> Option<pyramid::Limits> {
    let text = std::fs::read_to_string(path).ok()?;
    let l = serde_json::from_str::<pyramid::Limits>(&text).ok()?;
    (l.neighbors.len() == cfg.levels).then_some(l)
}

/// The samples whose frames `neighbour_limits` reads from `source` (a skeleton, see
/// `SampleSource::with_points`): none once the session is calibrated.
pub fn calibration_keys(wh: &Warehouse, source: &SampleSource, cfg: &SogmConfig) -> Vec<usize> {
    let (_, path) = limits_path(wh, &limits_key(&source.session, cfg));
    match read_limits(&path, cfg) {
        Some(_) => Vec::new(),
        None => source.calibration_keys(cfg, CALIBRATION_SAMPLES),
    }
}

/// Neighbour limits for a warehouse's annotated sessions: calibrated once (the configured
/// quantile over up to 50 samples of the first session) and cached in
/// `<warehouse>/calibration/` under a hash of the sessions and settings.
pub fn neighbour_limits(
    wh: &Warehouse,
    source: &SampleSource,
    cfg: &SogmConfig,
) -> Result<pyramid::Limits, SogmError> {
    let key = limits_key(&source.session, cfg);
    let (dir, path) = limits_path(wh, &key);
    if let Some(l) = read_limits(&path, cfg) {
        return Ok(l);
    }
    let l = source.calibrate(cfg, CALIBRATION_SAMPLES);
    let werr = |e: std::io::Error| SogmError::Usage(format!("writing {}: {e}", path.display()));
    std::fs::create_dir_all(&dir).map_err(werr)?;
    let text = serde_json::to_string_pretty(&l).unwrap_or_default();
    crate::warehouse::replace(&path, text).map_err(|(_, e)| werr(e))?;
    wh.publish(&limits_rel(&key))
        .map_err(|e| SogmError::Usage(format!("publishing {}: {e}", path.display())))?;
    Ok(l)
}

/// `neighbour_limits` that never writes: the cached limits when there are some, else computed
/// here and kept in memory (the dashboard reads the warehouse without changing it).
pub fn neighbour_limits_read_only(
    wh: &Warehouse,
    source: &SampleSource,
    cfg: &SogmConfig,
) -> pyramid::Limits {
    let (_, path) = limits_path(wh, &limits_key(&source.session, cfg));
    read_limits(&path, cfg).unwrap_or_else(|| source.calibrate(cfg, CALIBRATION_SAMPLES))
}
