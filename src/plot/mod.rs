//! What every PNG sogm draws shares: the DejaVu Sans font compiled into the binary (its licence
//! is beside it in `fonts/`), so a machine without fonts draws the same pictures, and RGB
//! buffers written as PNG files. Reports, the lineage graph and the risk maps draw with it.

use plotters::prelude::FontStyle;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("plot {0}")]
    Plot(String),
    #[error("writing {path}: {msg}")]
    Write { path: String, msg: String },
}

static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

/// Registers the compiled-in font as plotters' "sans-serif" (once per process).
pub(crate) fn fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is compiled in and known good; a failure would only leave text out.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Writes a w x h RGB buffer (row-major, 3 bytes a pixel) as the PNG `path`.
pub(crate) fn save_rgb(path: &Path, w: u32, h: u32, buf: Vec<u8>) -> Result<(), PlotError> {
    let img = image::RgbImage::from_raw(w, h, buf)
        .ok_or_else(|| PlotError::Plot(format!("{}: buffer size", path.display())))?;
    img.save(path).map_err(|e| PlotError::Write {
        path: path.display().to_string(),
        msg: e.to_string(),
    })
}
