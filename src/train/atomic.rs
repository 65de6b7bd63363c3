//! Atomic replacement of a run folder's files: written or copied beside, then renamed over, so
//! a killed run never leaves half a checkpoint, state file or selection behind.

use super::TrainError;

/// Writes `text` beside `path` (`<name>.partial`) and renames it over, so a kill never leaves
/// half a file.
pub(super) fn write_atomic(path: &std::path::Path, text: &str) -> Result<(), TrainError> {
    crate::warehouse::replace(path, text).map_err(|(p, e)| TrainError::Checkpoint {
        path: p.display().to_string(),
        msg: e.to_string(),
    })
}

/// Copies `from` beside and renames it over `to`, so a kill never leaves half a file.
pub(super) fn copy_atomic(from: &std::path::Path, to: &std::path::Path) -> Result<(), TrainError> {
    let werr = |p: &std::path::Path, e: std::io::Error| TrainError::Checkpoint {
        path: p.display().to_string(),
        msg: e.to_string(),
    };
    let tmp = to.with_extension("partial");
    std::fs::copy(from, &tmp).map_err(|e| werr(from, e))?;
    std::fs::rename(&tmp, to).map_err(|e| werr(to, e))
}
