//! `sogm plot map`: a top-down PNG of a session's day map coloured by label, with the SLAM
//! trajectories of every annotated session.

use super::AnnotateError;
use crate::geom::label::{DYNAMIC, GROUND, MOVABLE, PERMANENT};
use crate::warehouse::Warehouse;
use image::{Rgb, RgbImage};
use serde::Serialize;
use std::path::Path;

#[derive(Debug, Serialize)]
pub struct MapPlot {
    pub session: String,
    pub path: String,
    pub width: u32,
    pub height: u32,
    pub points: usize,
}

const COLOURS: [[u8; 3]; 5] = [
    [215, 215, 225],
    [235, 228, 210],
    [40, 40, 40],
    [230, 140, 20],
    [220, 30, 60],
];
const TRACKS: [[u8; 3]; 6] = [
    [20, 110, 220],
    [30, 160, 60],
    [150, 60, 200],
    [0, 170, 170],
    [200, 120, 0],
    [90, 90, 90],
];

pub fn map_png(
    wh: &Warehouse,
    session: Option<&str>,
    out: &Path,
    res: f32,
) -> Result<MapPlot, AnnotateError> {
    let sessions = super::annotated_sessions(wh)?;
    let s = match session {
        Some(p) => {
            let m: Vec<&String> = sessions.iter().filter(|s| s.starts_with(p)).collect();
            match m.as_slice() {
                [one] => (*one).clone(),
                [] => {
                    return Err(AnnotateError::Usage(format!(
                        "no annotated session starts with {p:?} (see `sogm sessions`)"
                    )));
                }
                _ => {
                    return Err(AnnotateError::Usage(format!(
                        "{p:?} matches several annotated sessions; give more of the id"
                    )));
                }
            }
        }
        None => sessions.last().cloned().ok_or_else(|| {
            AnnotateError::Usage("no annotated session; run `sogm annotate` first".into())
        })?,
    };
    let pts: Vec<(f32, f32, f32, i8)> = crate::session::map_points(wh, &s)?
        .into_iter()
        .map(|(p, l)| (p[0], p[1], p[2], l))
        .collect();
    let mut tracks = Vec::new();
    for s2 in &sessions {
        let poses = crate::session::poses(wh, s2)?;
        let tr = poses.iter().map(|p| {
            let t = p.pose.translation.vector;
            (t.x as f32, t.y as f32)
        });
        tracks.push(tr.collect::<Vec<_>>());
    }
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for p in &pts {
        lo = [lo[0].min(p.0), lo[1].min(p.1)];
        hi = [hi[0].max(p.0), hi[1].max(p.1)];
    }
    if pts.is_empty() {
        lo = [0.0; 2];
        hi = [1.0; 2];
    }
    let (w, h) = (
        (((hi[0] - lo[0]) / res) as u32 + 3).min(8000),
        (((hi[1] - lo[1]) / res) as u32 + 3).min(8000),
    );
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let px = |x: f32, y: f32| -> Option<(u32, u32)> {
        let (a, b) = (
            ((x - lo[0]) / res) as i64 + 1,
            h as i64 - 2 - ((y - lo[1]) / res) as i64,
        );
        (a >= 0 && b >= 0 && a < w as i64 && b < h as i64).then_some((a as u32, b as u32))
    };
    // Draw classes in order of importance so dynamic and movable points stay visible.
    let rank = |l: i8| match l {
        DYNAMIC => 5,
        MOVABLE => 4,
        PERMANENT => 3,
        GROUND => 1,
        _ => 2,
    };
    let mut order: Vec<usize> = (0..pts.len()).collect();
    order.sort_by_key(|&i| rank(pts[i].3));
    for i in order {
        let p = pts[i];
        if let Some((a, b)) = px(p.0, p.1) {
            img.put_pixel(a, b, Rgb(COLOURS[p.3.clamp(0, 4) as usize]));
        }
    }
    for (k, tr) in tracks.iter().enumerate() {
        for p in tr {
            if let Some((a, b)) = px(p.0, p.1) {
                for (da, db) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    if a + da < w && b + db < h {
                        img.put_pixel(a + da, b + db, Rgb(TRACKS[k % TRACKS.len()]));
                    }
                }
            }
        }
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| AnnotateError::Write {
            path: dir.display().to_string(),
            msg: e.to_string(),
        })?;
    }
    img.save(out).map_err(|e| AnnotateError::Write {
        path: out.display().to_string(),
        msg: e.to_string(),
    })?;
    Ok(MapPlot {
        session: s,
        path: out.display().to_string(),
        width: w,
        height: h,
        points: pts.len(),
    })
}
