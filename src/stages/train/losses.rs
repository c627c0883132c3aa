//! Loss assembly for one batch: the regression target (R^p, or the double-DQN target with
//! gamma > 0) and each trained term of Eq. 8 with its action weights (the performed action, or
//! the Gaussian kernel with its start-height window) plus the free-space term's exact labels.

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::batches::Batch;
use crate::config::{LossTerm, TrainConfig};
use crate::model::loss::{action_weights, weighted_bce_with_logits, weighted_mse};
use crate::model::network::Outputs;
use crate::model::saved::PushModel;

/// What shapes the loss terms of a run.
pub(super) struct LossAssembly {
    /// The terms trained on (train.losses or the variant's own).
    pub(super) losses: Vec<LossTerm>,
    pub(super) kernel_terms: Vec<LossTerm>,
    pub(super) resolution: usize,
    /// The kernel's sigma in pixels of this resolution; None for the plain single-action loss.
    pub(super) sigma_px: Option<f64>,
    /// The kernel window's start-height tolerance (m), when set and the kernel is on.
    pub(super) start_height_tolerance: Option<f32>,
    pub(super) free_space_weight: f32,
    pub(super) gamma: f32,
}

impl LossAssembly {
    pub(super) fn new(train: &TrainConfig, resolution: usize, sigma_px: Option<f64>, start_height_tolerance: Option<f32>) -> Self {
        Self {
            losses: train.effective_losses(),
            kernel_terms: train.kernel_terms.clone(),
            resolution,
            sigma_px,
            start_height_tolerance,
            free_space_weight: train.free_space_weight as f32,
            gamma: train.gamma as f32,
        }
    }

    /// The regression target y = R^p + gamma (1 - terminated) Q_target(s', argmax_a' score(s', a')),
    /// the double-DQN target of Eq. 4 with the variant's own score map (of the live weights)
    /// choosing a'. Without a target network (gamma = 0) it is R^p.
    pub(super) fn targets(&self, live: &PushModel, target: Option<&PushModel>, batch: &Batch, device: &Device) -> Vec<f32> {
        let (Some(target), Some(next)) = (target, batch.next_input.as_ref()) else {
            return batch.reward_push.clone();
        };
        let online = live.valid();
        let next_hm = batch.heightmaps(next, self.resolution, device);
        let p_box = batch.p_box(device);
        let plane = crate::sim::ROTATIONS as usize * self.resolution * self.resolution;
        let choice: Tensor<2, Int> = online
            .forward(next_hm.clone(), p_box.clone())
            .score()
            .reshape([batch.size, plane])
            .argmax(1);
        let q_target = target.forward(next_hm, p_box).q.expect("every variant's `net` has a Q head");
        let values: Vec<f32> = q_target
            .reshape([batch.size, plane])
            .gather(1, choice)
            .into_data()
            .try_to_vec::<f32>()
            .expect("float data");
        (0..batch.size)
            .map(|i| batch.reward_push[i] + self.gamma * batch.bootstrap[i] * values[i])
            .collect()
    }

    /// The loss terms on one batch's outputs; `kernel` applies the Gaussian kernel where configured.
    pub(super) fn terms(&self, outputs: &Outputs, batch: &Batch, y: Vec<f32>, kernel: bool, device: &Device) -> Vec<(LossTerm, Tensor<1>)> {
        let plain = action_weights(&batch.actions, self.resolution, None, None, device);
        let same_start = match (&batch.start_heights, self.start_height_tolerance) {
            (Some(maps), Some(tolerance)) => Some((maps.as_slice(), tolerance)),
            _ => None,
        };
        let kernel_weights = (kernel && self.sigma_px.is_some())
            .then(|| action_weights(&batch.actions, self.resolution, self.sigma_px, same_start, device));
        let weights_for = |term: LossTerm| match &kernel_weights {
            Some(w) if self.kernel_terms.contains(&term) => w.clone(),
            _ => plain.clone(),
        };
        let y = Tensor::<1>::from_data(TensorData::new(y, [batch.size]), device);
        let change = Tensor::<1>::from_data(TensorData::new(batch.reward_change.clone(), [batch.size]), device);
        let term_loss = |term: LossTerm, target: Tensor<1>, label: Tensor<1>, weights: Tensor<4>| match term {
            LossTerm::Q => weighted_mse(outputs.q.clone().expect("Q head"), target, weights),
            LossTerm::Qm => weighted_mse(outputs.q_masked().expect("both heads"), target, weights),
            LossTerm::M => weighted_bce_with_logits(outputs.mask_logits.clone().expect("mask head"), label, weights),
        };
        // Free-space pushes have the exact labels y = 0 and R^c = 0.
        let free = batch.free_weights.as_ref().map(|w| {
            let shape = [batch.size, crate::sim::ROTATIONS as usize, self.resolution, self.resolution];
            (Tensor::<4>::from_data(TensorData::new(w.clone(), shape), device), Tensor::<1>::zeros([batch.size], device))
        });
        self.losses
            .iter()
            .map(|&term| {
                let mut value = term_loss(term, y.clone(), change.clone(), weights_for(term));
                if let Some((weights, zeros)) = &free {
                    value = value + term_loss(term, zeros.clone(), zeros.clone(), weights.clone()).mul_scalar(self.free_space_weight);
                }
                (term, value)
            })
            .collect()
    }
}
