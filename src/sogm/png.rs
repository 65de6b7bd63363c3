//! The top-down picture of a sample (what `plot sample` draws), coloured like the paper's
//! figures.

use super::SogmError;
use super::sample::SogmSample;

/// Top-down PNG of a sample: static channels in grey, the dynamic channel's time steps merged
/// and coloured from cyan (now) to green (+horizon), like the paper's figures.
pub fn sample_png(s: &SogmSample, out: &std::path::Path) -> Result<(), SogmError> {
    let g = s.grid;
    let px = 6u32;
    let mut img =
        image::RgbImage::from_pixel(g as u32 * px, g as u32 * px, image::Rgb([255, 255, 255]));
    let now = s.stamps.iter().position(|t| t.abs() < 1e-6).unwrap_or(0);
    let n_future = s.stamps.len() - now;
    for i in 0..g {
        for j in 0..g {
            let stat = s.at(now, i, j, 0).max(s.at(now, i, j, 1));
            let mut col = if stat > 0.0 {
                let v = (200.0 - 150.0 * stat) as u8;
                [v, v, v]
            } else {
                [255, 255, 255]
            };
            // Latest future stamp wins, so the picture shows where people are going.
            for k in (now..s.stamps.len()).rev() {
                let v = s.at(k, i, j, 2);
                if v >= 0.5 {
                    let a = (k - now) as f32 / (n_future.max(2) - 1) as f32;
                    col = [0, 255, (255.0 * (1.0 - a)) as u8];
                    break;
                }
            }
            // Grid i is x (right), j is y (up).
            for dx in 0..px {
                for dy in 0..px {
                    img.put_pixel(
                        i as u32 * px + dx,
                        (g - 1 - j) as u32 * px + dy,
                        image::Rgb(col),
                    );
                }
            }
        }
    }
    // The robot at the centre.
    let c = g as u32 * px / 2;
    for d in 0..5 {
        for e in 0..5 {
            img.put_pixel(c + d - 2, c + e - 2, image::Rgb([220, 30, 60]));
        }
    }
    if let Some(dir) = out.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    img.save(out)
        .map_err(|e| SogmError::Usage(format!("writing {}: {e}", out.display())))
}
