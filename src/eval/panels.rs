//! Pictures of predictions against the truth, after the paper's figure of predictions: on the
//! left the future steps merged (predicted probability in red, the true future of the dynamic
//! channel as dots from cyan at t0 to green at 3 s), on the right one layer at 2.5 s with the
//! true contour in black. Static cells of the target are grey in both. A GIF strings the
//! panels of consecutive frames together.

use crate::sogm::sample::SogmSample;
use image::{Rgb, RgbImage};

const PX: u32 = 4;

/// The layer 2.5 s ahead that the right panel shows, under `sc`'s horizon and layers.
pub fn layer_2_5s(sc: &crate::sogm::SogmConfig) -> usize {
    (2.5 / (sc.horizon_s / sc.n_2d_layers as f32)).round() as usize
}

/// Two panels of one sample: `probs` is `Predictor::predict`'s `[layers][3][grid][grid]`.
pub fn panel(s: &SogmSample, probs: &[f32], layer_2_5s: usize) -> RgbImage {
    let g = s.grid;
    let cells = g * g;
    let layers = probs.len() / (3 * cells).max(1);
    let now = s.stamps.iter().position(|t| t.abs() < 1e-6).unwrap_or(0);
    let truth =
        |st: usize, c: usize| s.sogm.get((st * cells + c) * 3 + 2).copied().unwrap_or(0.0) > 0.01;
    let statics =
        |c: usize| s.sogm[(now * cells + c) * 3] > 0.01 || s.sogm[(now * cells + c) * 3 + 1] > 0.01;
    let w = g as u32 * PX;
    let mut img = RgbImage::from_pixel(2 * w + 6, w, Rgb([255, 255, 255]));
    for x in w..w + 6 {
        for y in 0..w {
            img.put_pixel(x, y, Rgb([90, 90, 90]));
        }
    }
    let fill = |img: &mut RgbImage, off: u32, i: usize, j: usize, c: [u8; 3]| {
        // x to the right, y up.
        let (x0, y0) = (off + i as u32 * PX, (g - 1 - j) as u32 * PX);
        for dx in 0..PX {
            for dy in 0..PX {
                img.put_pixel(x0 + dx, y0 + dy, Rgb(c));
            }
        }
    };
    let red = |p: f32| -> [u8; 3] {
        let p = p.clamp(0.0, 1.0);
        [255, (255.0 * (1.0 - p)) as u8, (255.0 * (1.0 - p)) as u8]
    };
    let right = w + 6;
    for i in 0..g {
        for j in 0..g {
            let c = i * g + j;
            let merged = (1..layers)
                .map(|l| probs[(l * 3 + 2) * cells + c])
                .fold(0f32, f32::max);
            let single = probs
                .get((layer_2_5s.min(layers.saturating_sub(1)) * 3 + 2) * cells + c)
                .copied()
                .unwrap_or(0.0);
            let base = |p: f32| {
                if statics(c) && p < 0.2 {
                    [170, 170, 170]
                } else {
                    red(p)
                }
            };
            fill(&mut img, 0, i, j, base(merged));
            fill(&mut img, right, i, j, base(single));
        }
    }
    // True future on the left: a dot per dynamic cell, coloured by its time.
    let steps = s.stamps.len().saturating_sub(now + 1).max(1);
    for st in now + 1..s.stamps.len() {
        let u = (st - now) as f32 / steps as f32;
        let col = [0, (200.0 + 55.0 * u) as u8, (230.0 * (1.0 - u)) as u8];
        for c in (0..cells).filter(|&c| truth(st, c)) {
            let (i, j) = (c / g, c % g);
            let (x, y) = (i as u32 * PX + PX / 2, (g - 1 - j) as u32 * PX + PX / 2);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                img.put_pixel((x + dx).min(w - 1), (y + dy).min(w - 1), Rgb(col));
            }
        }
    }
    // True contour at 2.5 s on the right.
    let st = now + layer_2_5s;
    if st < s.stamps.len() {
        for i in 0..g {
            for j in 0..g {
                if !truth(st, i * g + j) {
                    continue;
                }
                let edge = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .any(|(di, dj)| {
                        let (a, b) = (i as i64 + di, j as i64 + dj);
                        a < 0
                            || b < 0
                            || a >= g as i64
                            || b >= g as i64
                            || !truth(st, a as usize * g + b as usize)
                    });
                if edge {
                    fill(&mut img, right, i, j, [0, 0, 0]);
                }
            }
        }
    }
    img
}

/// An animated GIF of panels, `delay_ms` per frame, looping.
pub fn write_gif(frames: &[RgbImage], path: &std::path::Path, delay_ms: u32) -> Result<(), String> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)
        .map_err(|e| e.to_string())?;
    for f in frames {
        let rgba = image::DynamicImage::ImageRgb8(f.clone()).to_rgba8();
        let frame =
            image::Frame::from_parts(rgba, 0, 0, image::Delay::from_numer_denom_ms(delay_ms, 1));
        enc.encode_frame(frame)
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}
