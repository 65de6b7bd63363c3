//! The input cloud of a sample (reference section 2.2 `get_input_2D`): the current frame and the
//! ones before merged in the map frame, cropped to the input sphere and subsampled on the first
//! grid, each frame reduced to its cells once; then put in cell order.

use super::SampleSource;
use crate::geom::voxel::{KeyMap, cell, pack};
use crate::session::LabelledFrame;
use crate::sogm::SogmConfig;

/// One frame's points in map-aligned cells of the input subsampling: sums, counts, label votes.
///
/// The cells are shifted down half a cell in z: a map's z = 0 is usually the floor, and floor
/// points straddling a cell boundary would fill two layers of cells (16% more input points on
/// the simulated office).
pub(super) struct FrameCells {
    dl: f32,
    cells: Vec<(u64, [f64; 3], u32, [u32; 5])>,
}

impl FrameCells {
    fn new(f: &LabelledFrame, dl: f32) -> FrameCells {
        let inv = 1.0 / dl;
        let mut idx: KeyMap<usize> = KeyMap::default();
        let mut cells: Vec<(u64, [f64; 3], u32, [u32; 5])> = Vec::new();
        for (p, &l) in f.pts.iter().zip(&f.labels) {
            let key = pack(cell([p[0], p[1], p[2] + 0.5 * dl], inv));
            let i = *idx.entry(key).or_insert_with(|| {
                cells.push((key, [0.0; 3], 0, [0; 5]));
                cells.len() - 1
            });
            let c = &mut cells[i];
            for a in 0..3 {
                c.1[a] += p[a] as f64;
            }
            c.2 += 1;
            c.3[l.clamp(0, 4) as usize] += 1;
        }
        FrameCells { dl, cells }
    }
}

impl SampleSource {
    /// The input cloud of frame `k` before augmentation, centred on the current lidar
    /// position: the three frames' map-aligned cells merged (barycentres, averaged one-hot
    /// frame features, voted labels), cells whose barycentre lies outside the sphere dropped.
    pub(super) fn cloud(
        &self,
        k: usize,
        cfg: &SogmConfig,
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<i8>) {
        let o = self.frames[k].pose.translation.vector;
        let r2 = (cfg.in_radius_m as f64).powi(2);
        let mut idx: KeyMap<usize> = KeyMap::default();
        // sum xyz, n, per-age counts, label votes
        let mut acc: Vec<([f64; 3], u32, [u32; 3], [u32; 5])> = Vec::new();
        let mut scratch;
        for age in 0..cfg.n_frames.min(k + 1) {
            let j = k - age;
            assert!(
                self.loaded[j],
                "session {}: frame {j} was not read (SampleSource::with_points missed sample {k})",
                self.session
            );
            let mut fc =
                self.cells[j].get_or_init(|| FrameCells::new(&self.frames[j], cfg.first_dl_m));
            if fc.dl != cfg.first_dl_m {
                scratch = FrameCells::new(&self.frames[j], cfg.first_dl_m);
                fc = &scratch;
            }
            for (key, sum, n, votes) in &fc.cells {
                let nf = *n as f64;
                let d = [sum[0] / nf - o.x, sum[1] / nf - o.y, sum[2] / nf - o.z];
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > r2 {
                    continue;
                }
                let i = *idx.entry(*key).or_insert_with(|| {
                    acc.push(([0.0; 3], 0, [0; 3], [0; 5]));
                    acc.len() - 1
                });
                let a = &mut acc[i];
                for c in 0..3 {
                    a.0[c] += sum[c];
                }
                a.1 += n;
                a.2[age.min(2)] += n;
                for c in 0..5 {
                    a.3[c] += votes[c];
                }
            }
        }
        let mut pts = Vec::with_capacity(acc.len());
        let mut feats = Vec::with_capacity(acc.len());
        let mut labels = Vec::with_capacity(acc.len());
        for (s, n, f, v) in acc {
            let n = n as f64;
            pts.push([
                (s[0] / n - o.x) as f32,
                (s[1] / n - o.y) as f32,
                (s[2] / n - o.z) as f32,
            ]);
            feats.push([
                (f[0] as f64 / n) as f32,
                (f[1] as f64 / n) as f32,
                (f[2] as f64 / n) as f32,
            ]);
            labels.push(
                (0..5)
                    .max_by_key(|&c| (v[c], std::cmp::Reverse(c)))
                    .unwrap_or(0) as i8,
            );
        }
        (pts, feats, labels)
    }
}

/// The cloud sorted by cell of `cell_m`, features and labels alike.
pub(super) fn cell_order(
    pts: Vec<[f32; 3]>,
    f: Vec<[f32; 3]>,
    l: Vec<i8>,
    cell_m: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<i8>) {
    let inv = 1.0 / cell_m;
    let mut idx: Vec<(u64, u32)> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| (pack(cell(*p, inv)), i as u32))
        .collect();
    idx.sort_unstable();
    (
        idx.iter().map(|x| pts[x.1 as usize]).collect(),
        idx.iter().map(|x| f[x.1 as usize]).collect(),
        idx.iter().map(|x| l[x.1 as usize]).collect(),
    )
}

#[cfg(test)]
mod tests {
    use crate::geom::label::PERMANENT;
    use crate::sogm::SogmConfig;
    use crate::sogm::sample::tests::source;

    #[test]
    fn cloud_is_cropped_to_the_input_sphere_and_features_are_one_hot_averages() {
        let cfg = SogmConfig::default();
        let mut src = source(5, |_| [0.0, 0.0]);
        src.frames[4].pts.push([20.0, 0.0, 0.0]);
        src.frames[4].labels.push(PERMANENT);
        let (pts, feats, _) = src.cloud(4, &cfg);
        assert!(
            pts.iter()
                .all(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 8.0)
        );
        // Every point is seen in frames 4, 3, 2: features average to one third each.
        for f in &feats {
            assert!(
                (f[0] - 1.0 / 3.0).abs() < 1e-6
                    && (f[1] - 1.0 / 3.0).abs() < 1e-6
                    && (f[2] - 1.0 / 3.0).abs() < 1e-6,
                "{f:?}"
            );
        }
    }
}
