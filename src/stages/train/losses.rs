//! Loss assembly for one batch: the regression target (R^p, or the double-DQN target with
//! gamma > 0) and each trained term of Eq. 8 with its action weights (the performed action, or
//! the Gaussian kernel with its start-height window) plus the free-space term's exact labels.

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor};

use super::batches::Batch;
use crate::config::{LossTerm, TrainConfig};
use crate::model::loss::{LabelMaps, LabelTensors, PreparedLabels};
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
    /// Each term's labels (the performed push, the probes, the free-space pushes) are folded into
    /// one weight and one target map ([`LabelMaps`]), so probes add no pass over the outputs.
    pub(super) fn terms(&self, outputs: &Outputs, batch: &Batch, y: Vec<f32>, kernel: bool) -> Vec<(LossTerm, Tensor<1>)> {
        self.terms_with(outputs, self.labels(batch, &y, kernel))
    }

    /// Each trained term's labels for one batch, built from the batch and its targets alone (no
    /// network output), so training builds the next batch's while the network runs.
    pub(super) fn labels(&self, batch: &Batch, y: &[f32], kernel: bool) -> BatchLabels {
        let plane = self.resolution * self.resolution;
        let same_start = match (&batch.start_heights, self.start_height_tolerance) {
            (Some(maps), Some(tolerance)) => Some((maps.as_slice(), tolerance)),
            _ => None,
        };
        // The maps of a weighting (kernel or plain) and a label (R^p / y, or R^c).
        let maps = |with_kernel: bool, change: bool| -> PreparedLabels {
            let sigma = if with_kernel { self.sigma_px } else { None };
            let mut maps = LabelMaps::new(batch.size, self.resolution);
            for row in 0..batch.size {
                let start = same_start
                    .filter(|_| with_kernel)
                    .map(|(heights, tolerance)| (&heights[row * plane..(row + 1) * plane], tolerance));
                let target = if change { batch.reward_change[row] } else { y[row] };
                maps.add_action(row, batch.actions[row], target, 1.0, sigma, start);
                for probe in &batch.probes[row] {
                    let target = if change { probe.reward_change } else { probe.reward_push };
                    maps.add_action(row, probe.action, target, self.probe_weight, sigma, start);
                }
            }
            // Free-space pushes have the exact labels y = 0 and R^c = 0.
            if let Some(free) = &batch.free_weights {
                maps.add_dense(free, 0.0, self.free_space_weight);
            }
            maps.prepare()
        };
        let with_kernel = |term: LossTerm| kernel && self.sigma_px.is_some() && self.kernel_terms.contains(&term);
        // Built once per (kernel, label) pair that a term uses: Q and Q_m share theirs.
        let mut keys: Vec<(bool, bool)> = Vec::new();
        let mut maps_built = Vec::new();
        let terms = self
            .losses
            .iter()
            .map(|&term| {
                let key = (with_kernel(term), term == LossTerm::M);
                let index = keys.iter().position(|&k| k == key).unwrap_or_else(|| {
                    keys.push(key);
                    maps_built.push(maps(key.0, key.1));
                    keys.len() - 1
                });
                (term, index)
            })
            .collect();
        BatchLabels { maps: maps_built, terms }
    }

    /// The loss terms on one batch's outputs, from labels [`LossAssembly::labels`] built; each
    /// set of maps goes to the device once (moved, not copied), for every term that reads it.
    pub(super) fn terms_with(&self, outputs: &Outputs, labels: BatchLabels) -> Vec<(LossTerm, Tensor<1>)> {
        let mut on_device: Vec<Option<LabelTensors>> = labels.maps.iter().map(|_| None).collect();
        let mut maps: Vec<Option<PreparedLabels>> = labels.maps.into_iter().map(Some).collect();
        labels
            .terms
            .iter()
            .map(|&(term, index)| {
                let prediction = match term {
                    LossTerm::Q => outputs.q.clone().expect("Q head"),
                    LossTerm::Qm => outputs.q_masked().expect("both heads"),
                    LossTerm::M => outputs.mask_logits.clone().expect("mask head"),
                };
                let maps = on_device[index].get_or_insert_with(|| {
                    maps[index].take().expect("each set of maps goes to the device once").into_tensors(&prediction.device())
                });
                let value = match term {
                    LossTerm::M => maps.bce_with_logits(prediction),
                    LossTerm::Q | LossTerm::Qm => maps.mse(prediction),
                };
                (term, value)
            })
            .collect()
    }
}

/// One batch's label maps (see [`LossAssembly::labels`]).
pub(super) struct BatchLabels {
    maps: Vec<PreparedLabels>,
    /// Each trained term, in order, with the index of its maps.
    terms: Vec<(LossTerm, usize)>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::data::ProbeLabel;
    use burn::tensor::TensorData;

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

    fn batch(probes: Vec<Vec<ProbeLabel>>) -> Batch {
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
            probes: if probes.is_empty() { vec![Vec::new(); 2] } else { probes },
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
    fn a_probe_label_adds_its_weight_times_the_loss_of_that_label_and_no_probe_adds_nothing() {
        let device = Device::flex();
        let out = outputs(&device);
        for sigma in [None, Some(1.5)] {
            let plain = values(assembly(0.0, sigma).terms(&out, &batch(vec![]), vec![1.5, 0.0], true));
            // A probe that repeats each row's performed push and labels: the loss grows by 1 + w.
            let same = vec![
                vec![ProbeLabel { action: (3, 5, 6), reward_push: 1.5, reward_change: 1.0 }],
                vec![ProbeLabel { action: (10, 1, 12), reward_push: 0.0, reward_change: 0.0 }],
            ];
            let with = values(assembly(0.25, sigma).terms(&out, &batch(same), vec![1.5, 0.0], true));
            for (p, w) in plain.iter().zip(&with) {
                assert!((w - 1.25 * p).abs() <= 1e-5 * p.abs().max(1.0), "sigma {sigma:?}: {w} vs 1.25 x {p}");
            }
            // Rows without probes change nothing.
            let none = values(assembly(0.25, sigma).terms(&out, &batch(vec![Vec::new(), Vec::new()]), vec![1.5, 0.0], true));
            assert_eq!(none, plain, "sigma {sigma:?}");
        }
    }

    /// The double-DQN target of Eq. 4 on a hand-made batch: after a truncated push (bootstrap 1)
    /// y = R^p + gamma Q_target(s', a'), with a' the argmax of the live network's score map on
    /// s', found here by a plain scan of the maps; after a terminated push y = R^p exactly.
    #[test]
    fn the_double_dqn_target_bootstraps_after_a_truncated_push_only() {
        use crate::model::network::{Encoding, NetworkConfig};
        let device = Device::flex();
        let config = NetworkConfig {
            resolution: RES,
            front_channels: 4,
            channels: 8,
            head_kernel: 3,
            encoding: Encoding::VisEnc,
            q_head: true,
            mask_head: true,
        };
        device.seed(3);
        let live = PushModel::new(&config, None, &device);
        let target = PushModel::new(&config, None, &device);
        let next: Vec<f32> = (0..2 * RES * RES).map(|i| ((i * 53 % 97) as f32 / 97.0) - 0.4).collect();
        let mut batch = batch(vec![]);
        batch.next_input = Some(next.clone());
        batch.reward_push = vec![1.5, -0.5];
        batch.bootstrap = vec![1.0, 0.0];
        let assembly = LossAssembly { gamma: 0.9, ..assembly(0.0, None) };
        let y = assembly.targets(&live, Some(&target), &batch, &device);

        let maps = |model: &PushModel| -> (Vec<f32>, Vec<f32>) {
            let out = model.forward(batch.heightmaps(&next, RES, &device), batch.p_box(&device));
            let flat = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
            (flat(out.score()), flat(out.q.unwrap()))
        };
        let (live_score, _) = maps(&live);
        let (target_score, target_q) = maps(&target);
        let plane = 16 * RES * RES;
        let argmax = |v: &[f32]| (0..v.len()).fold(0, |best, i| if v[i] > v[best] { i } else { best });
        let chosen = argmax(&live_score[..plane]);
        assert_ne!(chosen, argmax(&target_score[..plane]), "the test needs the two networks to choose differently");
        let expected = 1.5 + 0.9 * target_q[chosen];
        assert!((y[0] - expected).abs() <= 1e-6 * expected.abs().max(1.0), "truncated: {} vs {expected}", y[0]);
        assert!((y[0] - 1.5).abs() > 1e-4, "the bootstrap term is present");
        assert_eq!(y[1], -0.5, "terminated: no bootstrap term");
        // Without a target network the target is R^p.
        assert_eq!(assembly.targets(&live, None, &batch, &device), vec![1.5, -0.5]);
    }
}
