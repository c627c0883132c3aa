//! A trained model as a push policy: the argmax of its variant's score map (Q for SHead, Q * M
//! for TNets and MHead) over all 16 x res x res actions, in inference mode.

use std::time::{Duration, Instant};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::model::input::{BoxInfo, InputEncoder};
use crate::model::saved::PushModel;
use crate::sim::policy::{Choice, PolicyContext, PushPolicy};
use crate::sim::{Action, PushSource, ROTATIONS};

pub struct LearnedPolicy {
    model: PushModel,
    encoder: InputEncoder,
    device: Device,
    /// Time spent in the network (input encoding and forward pass included).
    pub inference: Duration,
}

impl LearnedPolicy {
    /// `model` must already be on `device` and in inference mode (`valid()`).
    pub fn new(model: PushModel, encoder: InputEncoder, device: Device) -> Self {
        Self {
            model: model.valid(),
            encoder,
            device,
            inference: Duration::ZERO,
        }
    }
}

/// The maps of one state, flattened [16 * res * res].
pub struct ScoreMaps {
    pub score: Vec<f32>,
    pub q: Vec<f32>,
    pub mask: Option<Vec<f32>>,
}

impl LearnedPolicy {
    pub fn maps(&self, hm1: &[f32], info: &BoxInfo) -> Result<ScoreMaps> {
        let n = self.encoder.resolution();
        let mut input = Vec::with_capacity(n * n);
        self.encoder.push_input(&mut input, hm1, info);
        let heightmap = Tensor::<4>::from_data(TensorData::new(input, [1, 1, n, n]), &self.device);
        let p_box = Tensor::<2>::from_data(TensorData::new(self.encoder.normalized_p_box(info).to_vec(), [1, 2]), &self.device);
        let outputs = self.model.forward(heightmap, p_box);
        let values = |t: Tensor<4>| -> Result<Vec<f32>> {
            t.into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::Invalid(format!("reading the network output: {e:?}")))
        };
        Ok(ScoreMaps {
            score: values(outputs.score())?,
            q: values(outputs.q.clone().expect("every variant has a Q head"))?,
            mask: outputs.mask.clone().map(values).transpose()?,
        })
    }
}

impl PushPolicy for LearnedPolicy {
    fn choose(&mut self, context: &PolicyContext, _rng: &mut ChaCha8Rng) -> Result<Choice> {
        let started = Instant::now();
        let world = context.world;
        let (x, y) = world.box_placement.p_box_m();
        let (u, v) = world.frame.world_to_uv(x, y);
        let info = BoxInfo {
            uv: [u as f32, v as f32],
            side: world.box_placement.side as u8,
            inner_width_m: world.box_placement.inner_width_m as f32,
        };
        let maps = self.maps(context.hm1, &info)?;
        let n = self.encoder.resolution();
        let plane = n * n;
        let index_of = |a: &Action| a.rotation as usize * plane + a.row as usize * n + a.col as usize;
        let banned: Vec<usize> = context.banned.iter().map(index_of).collect();
        // The first maximum in (k, row, col) order: ties resolve the same way every run.
        let mut best: Option<(usize, f32)> = None;
        for (i, &s) in maps.score.iter().enumerate() {
            if s.is_nan() || banned.contains(&i) {
                continue;
            }
            if best.is_none_or(|(_, b)| s > b) {
                best = Some((i, s));
            }
        }
        let (index, _) = best.ok_or_else(|| Error::Invalid("the network's score map holds no number".into()))?;
        let k = index / plane;
        let action = Action {
            rotation: k as u32,
            row: ((index % plane) / n) as u32,
            col: (index % n) as u32,
        };
        debug_assert!(k < ROTATIONS as usize);
        let choice = Choice {
            action,
            source: PushSource::Policy,
            q_value: maps.q[index] as f64,
            mask_value: maps.mask.as_ref().map_or(f64::NAN, |m| m[index] as f64),
            score_map: Some(maps.score[k * plane..(k + 1) * plane].to_vec()),
        };
        self.inference += started.elapsed();
        Ok(choice)
    }
}

/// A round of collection driven by a trained model: with probability `model_push_fraction` the
/// model's push, else one from the exploration mix, so that the next round's data holds the
/// states the model itself reaches (with their probes) besides the exploration's.
pub struct ModelExplorationPolicy {
    model: LearnedPolicy,
    exploration: crate::sim::policy::ExplorationPolicy,
    model_push_fraction: f64,
}

impl ModelExplorationPolicy {
    pub fn new(model: LearnedPolicy, model_push_fraction: f64) -> Self {
        Self {
            model,
            exploration: crate::sim::policy::ExplorationPolicy::new(None),
            model_push_fraction,
        }
    }
}

impl PushPolicy for ModelExplorationPolicy {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        // One draw per push whatever the fraction, so that the episode's random stream does not
        // depend on which side won.
        let draw: f64 = rand::Rng::random(rng);
        if draw < self.model_push_fraction {
            self.model.choose(context, rng)
        } else {
            self.exploration.choose(context, rng)
        }
    }
}
