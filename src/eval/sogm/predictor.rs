//! A trained network loaded from a checkpoint folder (`sogm train --out`) for inference: the
//! raw occupancy probabilities, the Platt-calibrated ones (`eval::calibration`) and the 3D
//! head's class per point, as the evaluation, the exports, the risk maps and the server read
//! them.

use crate::model::{ModelConfig, SogmNet};
use crate::sogm::SogmConfig;
use crate::sogm::sample::SogmSample;
use burn::tensor::{Device, Tensor};

/// A trained network loaded for inference (CPU device, no autodiff).
pub struct Predictor {
    net: SogmNet,
    device: Device,
    pub config: ModelConfig,
    /// The Platt scaling fitted when the model was trained with held-out selection sessions
    /// (`eval::calibration`); `predict_calibrated` applies it, `predict` does not.
    pub calibration: Option<crate::eval::calibration::Calibration>,
}

impl Predictor {
    /// Loads a checkpoint folder of `sogm train --out` (its `checkpoint.json` names the model
    /// settings).
    pub fn load(
        dir: &std::path::Path,
        sc: &SogmConfig,
    ) -> Result<Predictor, crate::eval::EvalError> {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let bad = |e: String| crate::eval::EvalError::Nothing(format!("{}: {e}", dir.display()));
        let rec = crate::model::checkpoint::CheckpointRecord::read(dir)
            .map_err(|e| crate::eval::EvalError::Nothing(e.to_string()))?;
        let cfg: ModelConfig = rec.model;
        let device = Device::default();
        let mut net = SogmNet::new(&cfg, &crate::model::Geometry::of(sc), &device);
        let calibration = rec.calibration;
        let mut store = SafetensorsStore::from_file(dir.join("checkpoint.safetensors"));
        net.load_from(&mut store)
            .map_err(|e| bad(format!("{e:?}")))?;
        Ok(Predictor {
            net,
            device,
            config: cfg,
            calibration,
        })
    }

    /// `sc` with the samples this network reads (its history grids).
    pub fn samples(&self, sc: &SogmConfig) -> SogmConfig {
        self.config.samples(sc)
    }

    /// Occupancy probabilities `[1 + steps][3][grid][grid]`: layer 0 from the t = 0 head, then
    /// one layer per propagation step, as the network gives them (raw).
    pub fn predict(&self, sample: &SogmSample, steps: usize) -> Vec<f32> {
        self.predict_with_classes(sample, steps).0
    }

    /// `predict` with the future dynamic channel calibrated when the model carries a
    /// calibration: the chance that a cell holds a person, which the exports, the dashboard
    /// and the report panels show. The risk maps read it only with `[risk] calibrated`.
    pub fn predict_calibrated(&self, sample: &SogmSample, steps: usize) -> Vec<f32> {
        self.calibrated(self.predict(sample, steps), steps)
    }

    /// `predict_calibrated` when `calibrated`, else `predict`: what a consumer with that
    /// setting (`[risk] calibrated`) reads.
    pub fn predict_as(&self, sample: &SogmSample, steps: usize, calibrated: bool) -> Vec<f32> {
        if calibrated {
            self.predict_calibrated(sample, steps)
        } else {
            self.predict(sample, steps)
        }
    }

    /// Raw probabilities of `predict` made calibrated ones (unchanged without a calibration).
    pub fn calibrated(&self, mut v: Vec<f32>, steps: usize) -> Vec<f32> {
        if let Some(cal) = &self.calibration {
            let cells = v.len() / (3 * (steps + 1)).max(1);
            for l in 1..=steps {
                if let Some(layer) = v.get_mut((l * 3 + 2) * cells..(l * 3 + 3) * cells) {
                    cal.apply(l - 1, layer);
                }
            }
        }
        v
    }

    /// `predict`, plus the 3D head's class per level-0 point (0 ground, 1 permanent,
    /// 2 movable, 3 dynamic) when the network has the KPConv back-end.
    pub fn predict_with_classes(
        &self,
        sample: &SogmSample,
        steps: usize,
    ) -> (Vec<f32>, Option<Vec<u8>>) {
        let b = crate::batch::batch(std::slice::from_ref(sample), &self.device);
        let clouds = if self.net.has_back_end() {
            vec![crate::batch::cloud(sample, &self.device)]
        } else {
            vec![]
        };
        // Samples built for a network with more history carry more grids, newest first; ones
        // with fewer (built without `samples`) read as frames before the session's start.
        let need = self.config.history_frames.max(1);
        let [bn, have, g, _] = b.history.dims();
        let history = if have >= need {
            b.history.narrow(1, 0, need)
        } else {
            let pad = Tensor::<4>::zeros([bn, need - have, g, g], &self.device);
            Tensor::cat(vec![b.history, pad], 1)
        };
        let both = self
            .net
            .forward(b.input, history, b.tracked, &clouds, steps);
        let classes = both.logits_3d.into_iter().next().map(|l| {
            l.argmax(1)
                .into_data()
                .convert::<i64>()
                .try_to_vec::<i64>()
                .unwrap_or_default()
                .into_iter()
                .map(|c| c as u8)
                .collect()
        });
        let out = both.out;
        let probs = |x| {
            burn::tensor::activation::sigmoid(x)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default()
        };
        let mut v = probs(out.init);
        for x in out.future {
            v.extend(probs(x));
        }
        (v, classes)
    }
}
