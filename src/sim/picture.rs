//! Top-down PNG of a session: floor plan, furniture, the robot's true path, actor tracks.

use super::world::Class;
use super::{Session, SimError};
use image::{Rgb, RgbImage};
use std::path::Path;

const PX_PER_M: f64 = 20.0;

pub(crate) struct Canvas {
    pub img: RgbImage,
    origin: [f64; 2],
    h: u32,
}

impl Canvas {
    pub fn new(bounds: [f64; 4]) -> Canvas {
        let w = ((bounds[2] - bounds[0] + 2.0) * PX_PER_M) as u32;
        let h = ((bounds[3] - bounds[1] + 2.0) * PX_PER_M) as u32;
        Canvas {
            img: RgbImage::from_pixel(w.max(1), h.max(1), Rgb([250, 250, 250])),
            origin: [bounds[0] - 1.0, bounds[1] - 1.0],
            h,
        }
    }
    fn px(&self, p: [f64; 2]) -> Option<(u32, u32)> {
        let x = ((p[0] - self.origin[0]) * PX_PER_M).floor();
        let y = self.h as f64 - 1.0 - ((p[1] - self.origin[1]) * PX_PER_M).floor();
        (x >= 0.0 && y >= 0.0 && (x as u32) < self.img.width() && (y as u32) < self.img.height())
            .then(|| (x as u32, y as u32))
    }
    pub fn dot(&mut self, p: [f64; 2], r: i32, c: [u8; 3]) {
        if let Some((x, y)) = self.px(p) {
            for dy in -r..=r {
                for dx in -r..=r {
                    let (a, b) = (x as i64 + dx as i64, y as i64 + dy as i64);
                    if a >= 0
                        && b >= 0
                        && (a as u32) < self.img.width()
                        && (b as u32) < self.img.height()
                    {
                        self.img.put_pixel(a as u32, b as u32, Rgb(c));
                    }
                }
            }
        }
    }
    /// Walls dark grey, furniture brown.
    pub fn floor_plan(&mut self, layout: &super::world::Layout) {
        let (w, h) = (self.img.width(), self.img.height());
        for y in 0..h {
            for x in 0..w {
                let p = self.center_of(x, y);
                for solid in &layout.solids {
                    let (cc, r) = solid.foot.bound();
                    if (p[0] - cc[0]).abs() > r || (p[1] - cc[1]).abs() > r {
                        continue;
                    }
                    if solid.foot.distance(p).0 <= 0.0 {
                        let col = if solid.class == Class::Wall {
                            [60, 60, 60]
                        } else {
                            [170, 120, 60]
                        };
                        self.img.put_pixel(x, y, Rgb(col));
                        break;
                    }
                }
            }
        }
    }

    pub fn center_of(&self, x: u32, y: u32) -> [f64; 2] {
        [
            self.origin[0] + (x as f64 + 0.5) / PX_PER_M,
            self.origin[1] + ((self.h - 1 - y) as f64 + 0.5) / PX_PER_M,
        ]
    }
    pub fn save(&self, path: &Path) -> Result<(), SimError> {
        self.img.save(path).map_err(|e| SimError::Write {
            path: path.display().to_string(),
            source: std::io::Error::other(e),
        })
    }
}

pub fn session_png(s: &Session, path: &Path) -> Result<(), SimError> {
    let mut c = Canvas::new(s.world.bounds);
    c.floor_plan(&s.layout);
    let palette = [[220, 40, 40], [40, 160, 40], [40, 120, 220]];
    for (k, step) in s.actors.iter().enumerate().step_by(5) {
        let _ = k;
        for (a, b) in step.iter().zip(&s.behaviours) {
            c.dot(a.0, 0, palette[*b as usize % 3]);
        }
    }
    for p in s.truth.iter().step_by(2) {
        c.dot([p[0], p[1]], 1, [20, 20, 200]);
    }
    for wp in &s.world.tour {
        c.dot(*wp, 3, [240, 160, 0]);
    }
    c.save(path)
}
