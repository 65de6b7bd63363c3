//! A frame of the 2D cache (reference-implementation.md section 2.1): each annotated frame in the
//! map frame, ground within 0.2 m of the session's ground plane and uncertain points dropped, z
//! set to 0, 3 cm grid subsampling with a majority label; and a session's frames read back from
//! the `frames_2d` table.

use super::{SogmConfig, SogmError};
use crate::geom::label::{DYNAMIC, GROUND, MOVABLE, PERMANENT};
use crate::session::LabelledFrame;
use crate::warehouse::{Table, Warehouse, column};
use arrow::array::{Float32Array, Int8Array, Int32Array, Int64Array};

/// A frame of the 2D cache.
#[derive(Debug, Clone, Default)]
pub struct Frame2d {
    pub frame: i32,
    pub stamp_ns: i64,
    pub xy: Vec<[f32; 2]>,
    pub label: Vec<i8>,
    pub digest: i64,
}

/// The session's ground plane: RANSAC over its day map's ground points.
pub(super) fn ground_plane(
    wh: &Warehouse,
    session: &str,
    cfg: &SogmConfig,
) -> Result<Option<[f32; 4]>, SogmError> {
    let pts: Vec<[f32; 3]> = crate::session::map_points(wh, session)?
        .into_iter()
        .filter(|(_, l)| *l == GROUND)
        .map(|(p, _)| p)
        .collect();
    let cand: Vec<u32> = (0..pts.len() as u32).collect();
    Ok(crate::geom::plane::ransac_plane(
        &pts,
        &cand,
        100,
        cfg.ground_ransac_m,
        cfg.seed,
    ))
}

/// One frame of the 2D cache (reference collision_annotation steps 1 to 4).
pub(crate) fn flatten(f: &LabelledFrame, plane: Option<[f32; 4]>, cfg: &SogmConfig) -> Frame2d {
    let inv = 1.0 / cfg.cache_dl_m;
    let mut cells: crate::geom::voxel::KeyMap<usize> = Default::default();
    // (sum x, sum y, n, votes for permanent / movable / dynamic)
    let mut acc: Vec<([f64; 2], u32, [u32; 3])> = Vec::new();
    for (p, &l) in f.pts.iter().zip(&f.labels) {
        if !(l == PERMANENT || l == MOVABLE || l == DYNAMIC) {
            continue;
        }
        if let Some(pl) = plane {
            if crate::geom::plane::plane_dist(&pl, *p).abs() <= cfg.ground_clearance_m {
                continue;
            }
        }
        let key = crate::geom::voxel::pack([
            crate::geom::voxel::ffloor(p[0] * inv),
            crate::geom::voxel::ffloor(p[1] * inv),
            0,
        ]);
        let i = *cells.entry(key).or_insert_with(|| {
            acc.push(([0.0; 2], 0, [0; 3]));
            acc.len() - 1
        });
        let a = &mut acc[i];
        a.0[0] += p[0] as f64;
        a.0[1] += p[1] as f64;
        a.1 += 1;
        a.2[(l - PERMANENT) as usize] += 1;
    }
    let mut out = Frame2d {
        frame: f.frame,
        stamp_ns: f.stamp_ns,
        digest: labels_digest(&f.labels),
        ..Default::default()
    };
    for (s, n, v) in acc {
        out.xy
            .push([(s[0] / n as f64) as f32, (s[1] / n as f64) as f32]);
        // Majority vote; ties go to the more dynamic class (the one the network must not miss).
        let k = (0..3).rev().max_by_key(|&k| v[k]).unwrap_or(0);
        out.label.push(PERMANENT + k as i8);
    }
    out
}

/// Digest of a frame's labels: a cached frame is rebuilt only when it changes.
pub(super) fn labels_digest(l: &[i8]) -> i64 {
    let bytes: Vec<u8> = l.iter().map(|x| *x as u8).collect();
    let h = blake3::hash(&bytes);
    i64::from_le_bytes(h.as_bytes()[..8].try_into().unwrap_or([0; 8]))
}

/// Reads a session's 2D cache.
pub fn read_frames_2d(wh: &Warehouse, session: &str) -> Result<Vec<Frame2d>, SogmError> {
    let t = Table::Frames2d;
    let mut out: Vec<Frame2d> = Vec::new();
    for b in wh.read_session(t, session, None)? {
        let (f, st, x, y, l, d) = (
            column::<Int32Array>(t, &b, "frame")?,
            column::<Int64Array>(t, &b, "stamp_ns")?,
            column::<Float32Array>(t, &b, "x")?,
            column::<Float32Array>(t, &b, "y")?,
            column::<Int8Array>(t, &b, "label")?,
            column::<Int64Array>(t, &b, "labels_digest")?,
        );
        for i in 0..b.num_rows() {
            if out.last().is_none_or(|fr| fr.frame != f.value(i)) {
                out.push(Frame2d {
                    frame: f.value(i),
                    stamp_ns: st.value(i),
                    digest: d.value(i),
                    ..Default::default()
                });
            }
            if let Some(fr) = out.last_mut() {
                // A frame with no point is stored as one row at NaN so its digest survives.
                if x.value(i).is_finite() {
                    fr.xy.push([x.value(i), y.value(i)]);
                    fr.label.push(l.value(i));
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    #[test]
    fn flattening_drops_ground_and_uncertain_and_votes_per_cell() {
        let f = LabelledFrame {
            frame: 0,
            stamp_ns: 0,
            pose: Isometry3::identity(),
            // Two dynamic and one movable point in one 3 cm cell at z = 1, a permanent one in
            // another; a low point and an uncertain one that must go.
            pts: vec![
                [0.01, 0.01, 1.0],
                [0.02, 0.02, 1.5],
                [0.015, 0.01, 1.2],
                [1.0, 1.0, 1.0],
                [2.0, 2.0, 0.1],
                [3.0, 3.0, 1.0],
            ],
            labels: vec![DYNAMIC, DYNAMIC, MOVABLE, PERMANENT, PERMANENT, 0],
        };
        let c = flatten(&f, Some([0.0, 0.0, 1.0, 0.0]), &SogmConfig::default());
        assert_eq!(c.xy.len(), 2);
        assert_eq!(c.label, vec![DYNAMIC, PERMANENT]);
        assert!((c.xy[0][0] - 0.015).abs() < 1e-6 && (c.xy[0][1] - 0.013_333).abs() < 1e-5);
    }
}
