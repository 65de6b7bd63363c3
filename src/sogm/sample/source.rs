//! The session a sample is cut from (`SampleSource`, reference section 2.2): its labelled
//! frames and 2D cache, loaded whole, as a skeleton without points, or with the points of chosen
//! samples only; which of its frames make valid samples; and the neighbour limits calibrated
//! over some of them (reference section 3.1).

use super::cloud::FrameCells;
use super::motion::Motion;
use crate::session::LabelledFrame;
use crate::sogm::pyramid::{self, Limits};
use crate::sogm::{Frame2d, SogmConfig, SogmError};
use crate::warehouse::Warehouse;
use rayon::prelude::*;
use std::collections::BTreeSet;

/// A session's frames, ready to cut samples from.
pub struct SampleSource {
    pub session: String,
    pub frames: Vec<LabelledFrame>,
    pub frames_2d: Vec<Frame2d>,
    /// Each frame's points reduced to map-aligned input cells, built on first use: a sample
    /// then merges three frames' cells instead of hashing every raw point of three frames.
    pub(super) cells: Vec<std::sync::OnceLock<FrameCells>>,
    /// Which frames hold their points: all, except in a source cut down by `with_points`.
    pub(super) loaded: Vec<bool>,
    /// Per frame, the people of the annotation with their velocities, built on first use.
    pub(super) motion: std::sync::OnceLock<Vec<Vec<Motion>>>,
    /// The permanent map of earlier sessions as the tracker input's detector masks it.
    pub(super) permanent: std::sync::Arc<crate::track::PermanentMask>,
}

impl SampleSource {
    pub fn load(wh: &Warehouse, session: &str) -> Result<SampleSource, SogmError> {
        Self::load_frames(wh, session, None, None)
    }

    /// `load`, with what samples built by `cfg` read besides: the permanent map of earlier
    /// sessions that the tracker input's detector masks (`tracker_frames > 0`), as on the robot.
    pub fn load_for(
        wh: &Warehouse,
        session: &str,
        cfg: &SogmConfig,
    ) -> Result<SampleSource, SogmError> {
        let mut src = Self::load(wh, session)?;
        if cfg.tracker_frames > 0 {
            src.set_permanent(crate::sogm::tracker_mask(wh, session)?);
        }
        Ok(src)
    }

    /// The session's frames without their points (stamps, poses and the 2D cache only): enough
    /// to choose samples (`valid`, `calibration_keys`) before `with_points` reads what they need.
    pub fn skeleton(wh: &Warehouse, session: &str) -> Result<SampleSource, SogmError> {
        Self::load_frames(wh, session, Some(&BTreeSet::new()), None)
    }

    /// This session again, with the points of the frames that the samples `keys` read (see
    /// `input_frames`); cutting any other sample from it is a bug and panics.
    pub fn with_points(
        self,
        wh: &Warehouse,
        cfg: &SogmConfig,
        keys: &BTreeSet<usize>,
    ) -> Result<SampleSource, SogmError> {
        let mut wanted = BTreeSet::new();
        for &k in keys {
            for j in Self::input_frames(k, cfg) {
                if let Some(f) = self.frames.get(j) {
                    wanted.insert(f.frame);
                }
            }
        }
        let mut src = Self::load_frames(wh, &self.session, Some(&wanted), Some(self.frames_2d))?;
        if cfg.tracker_frames > 0 {
            src.set_permanent(crate::sogm::tracker_mask(wh, &src.session)?);
        }
        Ok(src)
    }

    fn load_frames(
        wh: &Warehouse,
        session: &str,
        only: Option<&BTreeSet<i32>>,
        frames_2d: Option<Vec<Frame2d>>,
    ) -> Result<SampleSource, SogmError> {
        let frames = crate::session::labelled_frames_of(wh, session, only, true)?;
        let frames_2d = match frames_2d {
            Some(f) => f,
            None => crate::sogm::read_frames_2d(wh, session)?,
        };
        if frames_2d.len() != frames.len() {
            return Err(SogmError::Session {
                session: session.into(),
                msg: format!(
                    "2D cache has {} frames for {} annotated frames: run `sogm cache`",
                    frames_2d.len(),
                    frames.len()
                ),
            });
        }
        let loaded = frames
            .iter()
            .map(|f| only.is_none_or(|o| o.contains(&f.frame)))
            .collect();
        let mut src = SampleSource::new(session.into(), frames, frames_2d);
        src.loaded = loaded;
        Ok(src)
    }

    /// The frames whose points the sample of frame `k` reads: it and the `n_frames - 1` before,
    /// and those its history grids reach back to.
    pub fn input_frames(k: usize, cfg: &SogmConfig) -> std::ops::RangeInclusive<usize> {
        k.saturating_sub(Self::frames_back(cfg))..=k
    }

    /// How many frames before the current one a sample reads.
    pub fn frames_back(cfg: &SogmConfig) -> usize {
        cfg.n_frames
            .saturating_sub(1)
            .max(cfg.history_frames.saturating_sub(1) * cfg.history_stride)
            .max(cfg.tracker_frames.saturating_sub(1))
    }

    pub fn new(
        session: String,
        frames: Vec<LabelledFrame>,
        frames_2d: Vec<Frame2d>,
    ) -> SampleSource {
        let cells = frames.iter().map(|_| std::sync::OnceLock::new()).collect();
        let loaded = vec![true; frames.len()];
        SampleSource {
            session,
            frames,
            frames_2d,
            cells,
            loaded,
            motion: std::sync::OnceLock::new(),
            permanent: Default::default(),
        }
    }

    /// The permanent map the tracker input's detector masks (`annotate::permanent_map_before`
    /// of this session; none by default).
    pub fn set_permanent(&mut self, mask: std::sync::Arc<crate::track::PermanentMask>) {
        self.permanent = mask;
    }

    /// The index of lidar frame `frame` among the frames with a full horizon (`valid`), or of
    /// the middle such frame by default: the frame a picture or a risk map of one sample shows.
    pub fn frame_index(&self, cfg: &SogmConfig, frame: Option<i32>) -> Result<usize, SogmError> {
        let valid = self.valid(cfg);
        match frame {
            Some(f) => valid
                .iter()
                .copied()
                .find(|&k| self.frames[k].frame == f)
                .ok_or_else(|| {
                    SogmError::Usage(format!(
                        "frame {f} has no full {} s horizon in session {}",
                        cfg.horizon_s, self.session
                    ))
                }),
            None => valid.get(valid.len() / 2).copied().ok_or_else(|| {
                SogmError::Usage(format!(
                    "session {} has no frame with a full horizon",
                    self.session
                ))
            }),
        }
    }

    /// Frames with the past frames and the whole horizon available (the reference's samples
    /// skip the first and last seconds of a session the same way).
    pub fn valid(&self, cfg: &SogmConfig) -> Vec<usize> {
        let past = cfg.n_frames.saturating_sub(1);
        let Some(last) = self.frames_2d.last().map(|f| f.stamp_ns) else {
            return vec![];
        };
        (past..self.frames.len())
            .filter(|&k| {
                self.frames[k].stamp_ns + (cfg.horizon_s as f64 * 1e9) as i64 <= last + 10_000_000
            })
            .collect()
    }

    /// The samples `calibrate` cuts: `n` valid frames spread over the session.
    pub fn calibration_keys(&self, cfg: &SogmConfig, n: usize) -> Vec<usize> {
        let valid = self.valid(cfg);
        let step = (valid.len() / n.max(1)).max(1);
        valid.into_iter().step_by(step).collect()
    }

    /// Neighbour limits: the configured quantile of neighbourhood sizes over up to `n` samples.
    pub fn calibrate(&self, cfg: &SogmConfig, n: usize) -> Limits {
        let per: Vec<(Vec<Vec<usize>>, Vec<Vec<usize>>)> = self
            .calibration_keys(cfg, n)
            .par_iter()
            .map(|&k| {
                let (pts, _, _) = self.cloud(k, cfg);
                pyramid::sizes(&pts, cfg.first_dl_m, cfg.conv_radius, cfg.levels)
            })
            .collect();
        let mut nb = vec![Vec::new(); cfg.levels];
        let mut pl = vec![Vec::new(); cfg.levels.saturating_sub(1)];
        for (a, b) in per {
            for (l, v) in a.into_iter().enumerate() {
                nb[l].extend(v);
            }
            for (l, v) in b.into_iter().enumerate() {
                pl[l].extend(v);
            }
        }
        Limits {
            neighbors: nb
                .into_iter()
                .map(|v| pyramid::quantile(v, cfg.neighbour_quantile))
                .collect(),
            pools: pl
                .into_iter()
                .map(|v| pyramid::quantile(v, cfg.neighbour_quantile))
                .collect(),
        }
    }
}
