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
    /// Each counterfactual probe label's weight against the performed push's (0: none).
    pub(super) probe_weight: f32,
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
            probe_weight: train.probe_weight as f32,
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
        // Each probe slot: its actions' weights (kernel and start-height window as for the
        // performed push, zero on rows without that probe), its rewards as labels.
        let probes: Vec<(Tensor<4>, Tensor<4>, Tensor<1>, Tensor<1>)> = batch
            .probe_slots
            .iter()
            .map(|slot| {
                let present = Tensor::<1>::from_data(
                    TensorData::new(slot.present.iter().map(|&p| p as u8 as f32).collect::<Vec<_>>(), [batch.size]),
                    device,
                )
                .reshape([batch.size, 1, 1, 1]);
                let plain = || action_weights(&slot.actions, self.resolution, None, None, device) * present.clone();
                // Each map only where a trained term uses it: probes multiply this work by K.
                let with_kernel = kernel && self.sigma_px.is_some();
                let kernel_map = with_kernel
                    .then(|| action_weights(&slot.actions, self.resolution, self.sigma_px, same_start, device) * present.clone());
                let plain = match &kernel_map {
                    Some(map) if self.losses.iter().all(|t| self.kernel_terms.contains(t)) => map.clone(),
                    _ => plain(),
                };
                let kernel = kernel_map.unwrap_or_else(|| plain.clone());
                let y = Tensor::<1>::from_data(TensorData::new(slot.reward_push.clone(), [batch.size]), device);
                let c = Tensor::<1>::from_data(TensorData::new(slot.reward_change.clone(), [batch.size]), device);
                (plain, kernel, y, c)
            })
            .collect();
        self.losses
            .iter()
            .map(|&term| {
                let mut value = term_loss(term, y.clone(), change.clone(), weights_for(term));
                if let Some((weights, zeros)) = &free {
                    value = value + term_loss(term, zeros.clone(), zeros.clone(), weights.clone()).mul_scalar(self.free_space_weight);
                }
                for (plain, kernel, y, c) in &probes {
                    let weights = if self.kernel_terms.contains(&term) { kernel } else { plain };
                    value = value + term_loss(term, y.clone(), c.clone(), weights.clone()).mul_scalar(self.probe_weight);
                }
                (term, value)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::train::batches::ProbeSlot;

    const RES: usize = 16;

    fn outputs(device: &Device) -> Outputs {
        let n = 2 * 16 * RES * RES;
        let values = |scale: f32| -> Tensor<4> {
            let data: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 / 101.0 - 0.3) * scale).collect();
            Tensor::from_data(TensorData::new(data, [2, 16, RES, RES]), device)
        };
        let logits = values(3.0);
        Outputs { q: Some(values(2.0)), mask: Some(burn::tensor::activation::sigmoid(logits.clone())), mask_logits: Some(logits) }
    }

    fn batch(probe_slots: Vec<ProbeSlot>) -> Batch {
        Batch {
            size: 2,
            input: vec![0.0; 2 * RES * RES],
            next_input: None,
            p_box: vec![0.5; 4],
            actions: vec![(3, 5, 6), (10, 1, 12)],
            reward_push: vec![1.5, 0.0],
            reward_change: vec![1.0, 0.0],
            bootstrap: vec![1.0, 1.0],
            free_weights: None,
            start_heights: None,
            probe_slots,
        }
    }

    fn assembly(probe_weight: f32, sigma_px: Option<f64>) -> LossAssembly {
        LossAssembly {
            losses: LossTerm::ALL.to_vec(),
            kernel_terms: LossTerm::ALL.to_vec(),
            resolution: RES,
            sigma_px,
            start_height_tolerance: None,
            free_space_weight: 0.0,
            probe_weight,
            gamma: 0.0,
        }
    }

    fn values(terms: Vec<(LossTerm, Tensor<1>)>) -> Vec<f32> {
        terms.into_iter().map(|(_, v)| v.into_scalar::<f32>()).collect()
    }

    #[test]
    fn a_probe_label_adds_its_weight_times_the_loss_of_that_label_and_an_absent_probe_adds_nothing() {
        let device = Device::flex();
        let out = outputs(&device);
        for sigma in [None, Some(1.5)] {
            let plain = values(assembly(0.0, sigma).terms(&out, &batch(vec![]), vec![1.5, 0.0], true, &device));
            // A probe that repeats each row's performed push and labels: the loss grows by 1 + w.
            let same = ProbeSlot {
                actions: vec![(3, 5, 6), (10, 1, 12)],
                reward_push: vec![1.5, 0.0],
                reward_change: vec![1.0, 0.0],
                present: vec![true, true],
            };
            let with = values(assembly(0.25, sigma).terms(&out, &batch(vec![same]), vec![1.5, 0.0], true, &device));
            for (p, w) in plain.iter().zip(&with) {
                assert!((w - 1.25 * p).abs() <= 1e-5 * p.abs().max(1.0), "sigma {sigma:?}: {w} vs 1.25 x {p}");
            }
            // A slot where no row has a probe changes nothing.
            let absent = ProbeSlot {
                actions: vec![(0, 0, 0); 2],
                reward_push: vec![9.0; 2],
                reward_change: vec![1.0; 2],
                present: vec![false, false],
            };
            let none = values(assembly(0.25, sigma).terms(&out, &batch(vec![absent]), vec![1.5, 0.0], true, &device));
            assert_eq!(none, plain, "sigma {sigma:?}");
        }
    }
}
