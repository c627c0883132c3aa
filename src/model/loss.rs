//! The per-action losses of the paper (Eqs. 5-10): MSE for Q and Q_m, BCE for the mask, each at
//! the performed action or, with the Gaussian kernel loss, averaged over the performed
//! orientation's pixels with weights w(p) = exp(-|p - p_i|^2 / (2 sigma^2)) / sum w; every label
//! of a batch (performed push, probes, free-space pushes) folded into one weight and one target
//! map per term.

use burn::tensor::{Device, Tensor, TensorData};

use crate::sim::ROTATIONS;

/// The weights one label spreads over the 16 x res x res actions of its state, as (index into
/// the state's actions, weight) summing to one: a Gaussian window (truncated at 3 sigma) on the
/// label's orientation, or the single action when `sigma_px` is None.
///
/// `same_start`: the state's fingertip start heights ([res, res], see
/// `HeightmapFrame::window_maxima`) and a tolerance. The window then keeps only the starts whose
/// height is within the tolerance of the labelled start's: a push that starts on a block rides
/// over it, so it is not "a nearby action with a similar outcome" of one that starts on the
/// table beside the block, however close the two pixels are.
pub fn action_cells(
    (k, row, col): (u32, u32, u32),
    resolution: usize,
    sigma_px: Option<f64>,
    same_start: Option<(&[f32], f32)>,
) -> Vec<(usize, f64)> {
    let base = k as usize * resolution * resolution;
    let Some(sigma) = sigma_px.filter(|&s| s > 0.0) else {
        return vec![(base + row as usize * resolution + col as usize, 1.0)];
    };
    let reach = (3.0 * sigma).ceil() as i64;
    let (r0, c0) = (row as i64, col as i64);
    let mut total = 0.0f64;
    let mut cells = Vec::new();
    for r in (r0 - reach).max(0)..=(r0 + reach).min(resolution as i64 - 1) {
        for c in (c0 - reach).max(0)..=(c0 + reach).min(resolution as i64 - 1) {
            let d2 = ((r - r0).pow(2) + (c - c0).pow(2)) as f64;
            if d2 > (3.0 * sigma).powi(2) {
                continue;
            }
            if let Some((heights, tolerance)) = same_start {
                let labelled = heights[row as usize * resolution + col as usize];
                if (heights[r as usize * resolution + c as usize] - labelled).abs() > tolerance {
                    continue;
                }
            }
            // libm's exp: the same bits on every CPU (see `fast::elementwise`).
            let w = libm::exp(-d2 / (2.0 * sigma * sigma));
            total += w;
            cells.push((base + r as usize * resolution + c as usize, w));
        }
    }
    for cell in &mut cells {
        cell.1 /= total;
    }
    cells
}

/// Every label of one loss term on a batch folded into one weight W(a) and one target T(a) per
/// action. For labels i with scale s_i, action weights w_i and targets y_i,
/// sum_i s_i sum_a w_i(a) (p(a) - y_i)^2 = sum_a W(a) (p(a) - T(a))^2 + const, with
/// W = sum_i s_i w_i and T = sum_i s_i w_i y_i / W; the cross-entropy is linear in its label, so
/// the same W and T give it exactly. The gradient is that of one term per label, but a state's
/// K labels cost one pass over the network's output instead of K.
pub struct LabelMaps {
    size: usize,
    resolution: usize,
    weight: Vec<f64>,
    weighted_target: Vec<f64>,
    /// sum_i s_i sum_a w_i(a) y_i^2: the constant that makes the folded MSE equal the sum of terms.
    weighted_square: f64,
}

impl LabelMaps {
    pub fn new(size: usize, resolution: usize) -> Self {
        let n = size * ROTATIONS as usize * resolution * resolution;
        Self { size, resolution, weight: vec![0.0; n], weighted_target: vec![0.0; n], weighted_square: 0.0 }
    }

    fn per_state(&self) -> usize {
        ROTATIONS as usize * self.resolution * self.resolution
    }

    /// Adds the label `target` of one action of state `row`, spread as [`action_cells`] spreads
    /// it, with weight `scale` against a label of scale one.
    pub fn add_action(
        &mut self,
        row: usize,
        action: (u32, u32, u32),
        target: f32,
        scale: f32,
        sigma_px: Option<f64>,
        same_start: Option<(&[f32], f32)>,
    ) {
        let base = row * self.per_state();
        let (target, scale) = (target as f64, scale as f64);
        for (index, w) in action_cells(action, self.resolution, sigma_px, same_start) {
            self.weight[base + index] += scale * w;
            self.weighted_target[base + index] += scale * w * target;
        }
        self.weighted_square += scale * target * target;
    }

    /// Adds the label `target` on every action with its weight in `weights` ([size, 16, res,
    /// res]) times `scale`.
    pub fn add_dense(&mut self, weights: &[f32], target: f32, scale: f32) {
        let (target, scale) = (target as f64, scale as f64);
        for ((w, t), &add) in self.weight.iter_mut().zip(&mut self.weighted_target).zip(weights) {
            let add = scale * add as f64;
            *w += add;
            *t += add * target;
            self.weighted_square += add * target * target;
        }
    }

    /// The maps as the network's loss reads them: W and T in f32, and the constant the MSE adds
    /// back. Pure arithmetic on the labels, so it can be built while the network still works on
    /// an earlier batch.
    pub fn prepare(&self) -> PreparedLabels {
        let weight: Vec<f32> = self.weight.iter().map(|&w| w as f32).collect();
        let target: Vec<f32> = self
            .weight
            .iter()
            .zip(&self.weighted_target)
            .map(|(&w, &t)| if w > 0.0 { (t / w) as f32 } else { 0.0 })
            .collect();
        // What folding the targets into T drops: sum_i s_i w_i y_i^2 - sum_a W T^2.
        let folded: f64 = self
            .weight
            .iter()
            .zip(&self.weighted_target)
            .filter(|(&w, _)| w > 0.0)
            .map(|(&w, &t)| t * t / w)
            .sum();
        PreparedLabels {
            shape: [self.size, ROTATIONS as usize, self.resolution, self.resolution],
            weight,
            target,
            mse_constant: ((self.weighted_square - folded) / self.size as f64) as f32,
        }
    }

    /// The sum of every label's weighted squared error, mean over the batch.
    pub fn mse(&self, prediction: Tensor<4>) -> Tensor<1> {
        self.prepare().mse(prediction)
    }

    /// The sum of every label's weighted binary cross-entropy on logits, mean over the batch.
    pub fn bce_with_logits(&self, logits: Tensor<4>) -> Tensor<1> {
        self.prepare().bce_with_logits(logits)
    }
}

/// [`LabelMaps`] ready for the loss: the f32 weight and target maps [size, 16, res, res] and the
/// squared error's folded constant.
#[derive(Debug, Clone)]
pub struct PreparedLabels {
    shape: [usize; 4],
    weight: Vec<f32>,
    target: Vec<f32>,
    mse_constant: f32,
}

impl PreparedLabels {
    /// The maps as tensors on `device`, for every term that reads them.
    pub fn on(&self, device: &Device) -> LabelTensors {
        LabelTensors {
            weight: Tensor::from_data(TensorData::new(self.weight.clone(), self.shape), device),
            target: Tensor::from_data(TensorData::new(self.target.clone(), self.shape), device),
            size: self.shape[0] as f32,
            mse_constant: self.mse_constant,
        }
    }

    /// The maps as tensors on `device`, moved rather than copied.
    pub fn into_tensors(self, device: &Device) -> LabelTensors {
        LabelTensors {
            weight: Tensor::from_data(TensorData::new(self.weight, self.shape), device),
            target: Tensor::from_data(TensorData::new(self.target, self.shape), device),
            size: self.shape[0] as f32,
            mse_constant: self.mse_constant,
        }
    }

    /// The sum of every label's weighted squared error, mean over the batch.
    pub fn mse(&self, prediction: Tensor<4>) -> Tensor<1> {
        self.on(&prediction.device()).mse(prediction)
    }

    /// The sum of every label's weighted binary cross-entropy on logits, mean over the batch.
    pub fn bce_with_logits(&self, logits: Tensor<4>) -> Tensor<1> {
        self.on(&logits.device()).bce_with_logits(logits)
    }
}

/// [`PreparedLabels`] on a device: Q and Q_m read the same maps, which are uploaded once.
pub struct LabelTensors {
    weight: Tensor<4>,
    target: Tensor<4>,
    size: f32,
    mse_constant: f32,
}

impl LabelTensors {
    /// The sum of every label's weighted squared error, mean over the batch.
    pub fn mse(&self, prediction: Tensor<4>) -> Tensor<1> {
        crate::model::fast::weighted_square_error(prediction, self.target.clone(), self.weight.clone(), crate::model::fast::Kernels::Fast)
            .sum()
            .div_scalar(self.size)
            .add_scalar(self.mse_constant)
    }

    /// The sum of every label's weighted binary cross-entropy on logits (stable form
    /// max(x, 0) - x z + log(1 + exp(-|x|))), mean over the batch.
    pub fn bce_with_logits(&self, logits: Tensor<4>) -> Tensor<1> {
        crate::model::fast::weighted_logistic_loss(logits, self.target.clone(), self.weight.clone(), crate::model::fast::Kernels::Fast)
            .sum()
            .div_scalar(self.size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The weights of `actions`, one state each, as a dense [states, 16, res, res] vector.
    fn action_weights(actions: &[(u32, u32, u32)], res: usize, sigma_px: Option<f64>, same_start: Option<(&[f32], f32)>) -> Vec<f32> {
        let per_state = 16 * res * res;
        let mut out = vec![0.0f32; actions.len() * per_state];
        for (i, &action) in actions.iter().enumerate() {
            for (index, w) in action_cells(action, res, sigma_px, same_start) {
                out[i * per_state + index] = w as f32;
            }
        }
        out
    }

    /// One label per state at `actions` with targets `targets`.
    fn labels(actions: &[(u32, u32, u32)], targets: &[f32], res: usize, sigma_px: Option<f64>) -> LabelMaps {
        let mut maps = LabelMaps::new(actions.len(), res);
        for (row, (&action, &target)) in actions.iter().zip(targets).enumerate() {
            maps.add_action(row, action, target, 1.0, sigma_px, None);
        }
        maps
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().try_to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn plain_weights_pick_the_performed_action() {
        let w = action_weights(&[(3, 2, 5), (0, 0, 0)], 8, None, None);
        assert_eq!(w.len(), 2 * 16 * 64);
        assert_eq!(w[3 * 64 + 2 * 8 + 5], 1.0);
        assert_eq!(w[16 * 64], 1.0);
        assert_eq!(w.iter().sum::<f32>(), 2.0);
    }

    #[test]
    fn kernel_weights_are_a_normalized_gaussian_on_one_orientation() {
        let w = action_weights(&[(5, 10, 10)], 32, Some(2.0), None);
        let plane = 32 * 32;
        let total: f32 = w.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
        let on_k: f32 = w[5 * plane..6 * plane].iter().sum();
        assert!((on_k - 1.0).abs() < 1e-5, "all weight on orientation 5");
        let at = |r: usize, c: usize| w[5 * plane + r * 32 + c];
        assert!(at(10, 10) > at(10, 11) && at(10, 11) > at(10, 13));
        let ratio = at(10, 12) / at(10, 10);
        assert!((ratio - (-4.0f32 / 8.0).exp()).abs() < 1e-5, "exp(-d^2 / 2 sigma^2)");
        assert_eq!(at(10, 17), 0.0, "truncated at 3 sigma");
    }

    #[test]
    fn a_start_height_tolerance_keeps_the_window_off_other_start_heights() {
        let res = 32usize;
        // Columns 12 and up start 3 cm higher (on a block); the push starts on the table at (10, 10).
        let heights: Vec<f32> = (0..res * res).map(|i| if i % res >= 12 { 0.23 } else { 0.2 }).collect();
        let plain = action_weights(&[(5, 10, 10)], res, Some(2.0), None);
        let same = action_weights(&[(5, 10, 10)], res, Some(2.0), Some((&heights, 0.01)));
        let at = |w: &[f32], r: usize, c: usize| w[5 * res * res + r * res + c];
        assert!(at(&plain, 10, 12) > 0.0);
        assert_eq!(at(&same, 10, 12), 0.0, "a start on the block gets no weight");
        assert_eq!(at(&same, 10, 16), 0.0);
        let total: f32 = same.iter().sum();
        assert!((total - 1.0).abs() < 1e-5, "still normalized");
        let ratio = at(&same, 10, 11) / at(&same, 10, 10);
        assert!((ratio - (-1.0f32 / 8.0).exp()).abs() < 1e-5, "the same Gaussian on the kept starts");
        assert!(at(&same, 10, 10) > at(&plain, 10, 10), "renormalized over fewer starts");
        // A push that starts on the block spreads only over the block.
        let on_block = action_weights(&[(5, 10, 14)], res, Some(2.0), Some((&heights, 0.01)));
        assert_eq!(at(&on_block, 10, 11), 0.0);
        assert!(at(&on_block, 10, 12) > 0.0);
    }

    #[test]
    fn the_kernel_term_equals_a_hand_computed_weighted_sum() {
        let device = Device::flex();
        let (res, sigma) = (8usize, 1.0f64);
        let prediction: Vec<f32> = (0..16 * res * res).map(|i| (i % 7) as f32 * 0.1).collect();
        let pred = Tensor::<4>::from_data(TensorData::new(prediction.clone(), [1, 16, res, res]), &device);
        let loss = scalar(labels(&[(2, 3, 4)], &[0.25], res, Some(sigma)).mse(pred));
        // By hand: Gaussian weights within 3 sigma around (3, 4) on orientation 2.
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for r in 0..res {
            for c in 0..res {
                let d2 = ((r as f64 - 3.0).powi(2) + (c as f64 - 4.0).powi(2)) as f64;
                if d2 > 9.0 * sigma * sigma {
                    continue;
                }
                let w = (-d2 / (2.0 * sigma * sigma)).exp();
                let p = prediction[2 * res * res + r * res + c] as f64;
                num += w * (p - 0.25).powi(2);
                den += w;
            }
        }
        assert!((loss as f64 - num / den).abs() < 1e-6, "{loss} vs {}", num / den);
    }

    #[test]
    fn the_kernel_term_tends_to_the_plain_term_as_sigma_shrinks() {
        let device = Device::flex();
        let res = 16;
        let prediction: Vec<f32> = (0..16 * res * res).map(|i| ((i * 37) % 11) as f32 * 0.3).collect();
        let make = || Tensor::<4>::from_data(TensorData::new(prediction.clone(), [1, 16, res, res]), &device);
        let action = [(7, 5, 9)];
        let plain = scalar(labels(&action, &[1.0], res, None).mse(make()));
        let tiny = scalar(labels(&action, &[1.0], res, Some(0.05)).mse(make()));
        let p = prediction[7 * res * res + 5 * res + 9];
        assert!((plain - (p - 1.0).powi(2)).abs() < 1e-6);
        assert!((tiny - plain).abs() < 1e-5, "{tiny} vs {plain}");
    }

    #[test]
    fn a_few_adam_steps_on_the_multi_task_kernel_loss_lower_it() {
        use crate::model::network::{Encoding, NetworkConfig, PushNetwork};
        use burn::optim::{AdamConfig, GradientsParams};

        let device = Device::flex().autodiff();
        device.seed(11);
        let res = 32;
        let config = NetworkConfig {
            resolution: res,
            front_channels: 4,
            channels: 8,
            head_kernel: 3,
            encoding: Encoding::Combined,
            q_head: true,
            mask_head: true,
        };
        let mut net = PushNetwork::new(&config, &device);
        let mut optim = AdamConfig::new().init();
        let hm = Tensor::<4>::random([4, 1, res, res], burn::tensor::Distribution::Default, &device);
        let p_box = Tensor::<2>::from_floats([[0.1, 0.5], [0.9, 0.5], [0.5, 0.1], [0.5, 0.9]], &device);
        let actions = [(0, 3, 4), (5, 20, 20), (9, 10, 30), (15, 31, 0)];
        let reward = labels(&actions, &[1.0, 0.0, 10.0, 2.5], res, Some(1.5));
        let change = labels(&actions, &[1.0, 0.0, 1.0, 1.0], res, Some(1.5));
        let mut losses = Vec::new();
        for _ in 0..25 {
            let out = net.forward(hm.clone(), p_box.clone());
            let l_q = reward.mse(out.q.clone().unwrap());
            let l_qm = reward.mse(out.q_masked().unwrap());
            let l_m = change.bce_with_logits(out.mask_logits.unwrap());
            let loss = l_q + l_qm + l_m.mul_scalar(100.0);
            losses.push(loss.clone().into_scalar::<f32>());
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(1e-2, net, grads);
        }
        assert!(losses.iter().all(|l| l.is_finite()));
        assert!(
            losses[losses.len() - 1] < 0.5 * losses[0],
            "the loss did not fall: {:?}",
            losses
        );
    }

    #[test]
    fn bce_with_logits_matches_the_definition() {
        let device = Device::flex();
        let logits = Tensor::<4>::from_data(TensorData::new(vec![2.0f32; 16], [1, 16, 1, 1]), &device);
        let loss = scalar(labels(&[(4, 0, 0)], &[1.0], 1, None).bce_with_logits(logits));
        let p = 1.0 / (1.0 + (-2.0f32).exp());
        assert!((loss + p.ln()).abs() < 1e-6);
    }

    /// Many overlapping labels folded into one map give the sum of their separate terms, value
    /// and gradient, for both the squared error and the cross-entropy.
    #[test]
    fn folded_labels_equal_the_sum_of_one_term_per_label() {
        use burn::tensor::Distribution;
        let device = Device::flex().autodiff();
        device.seed(3);
        let res = 12usize;
        let per_state = 16 * res * res;
        let base = Tensor::<4>::random([2, 16, res, res], Distribution::Normal(0.0, 2.0), &device);
        let raw = base.into_data();
        // (row, action, target, scale), overlapping on purpose; plus a dense label of target 0.
        let list: [(usize, (u32, u32, u32), f32, f32); 6] = [
            (0, (3, 5, 6), 1.5, 1.0),
            (0, (3, 6, 6), 0.0, 0.25),
            (0, (3, 5, 6), 10.0, 0.25),
            (0, (9, 1, 1), 1.0, 0.5),
            (1, (10, 11, 0), 0.5, 1.0),
            (1, (10, 10, 1), 1.0, 0.25),
        ];
        let dense: Vec<f32> = (0..2 * per_state).map(|i| if i % 13 == 0 { 0.01 } else { 0.0 }).collect();
        for sigma in [None, Some(1.5)] {
            for bce in [false, true] {
                let run = |folded: bool| -> (f32, Vec<f32>) {
                    let x = Tensor::<4>::from_data(raw.clone(), &device).require_grad();
                    let loss_of = |maps: &LabelMaps| if bce { maps.bce_with_logits(x.clone()) } else { maps.mse(x.clone()) };
                    let total = if folded {
                        let mut maps = LabelMaps::new(2, res);
                        for &(row, action, target, scale) in &list {
                            maps.add_action(row, action, target, scale, sigma, None);
                        }
                        maps.add_dense(&dense, 0.0, 2.0);
                        loss_of(&maps)
                    } else {
                        let mut sum: Option<Tensor<1>> = None;
                        for &(row, action, target, scale) in &list {
                            let mut one = LabelMaps::new(2, res);
                            one.add_action(row, action, target, scale, sigma, None);
                            let term = loss_of(&one);
                            sum = Some(match sum { Some(s) => s + term, None => term });
                        }
                        let mut free = LabelMaps::new(2, res);
                        free.add_dense(&dense, 0.0, 2.0);
                        sum.unwrap() + loss_of(&free)
                    };
                    let value = total.clone().into_scalar::<f32>();
                    let grads = total.backward();
                    let grad = x.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
                    (value, grad)
                };
                let (folded, folded_grad) = run(true);
                let (separate, separate_grad) = run(false);
                assert!((folded - separate).abs() <= 1e-4 * separate.abs().max(1.0), "sigma {sigma:?} bce {bce}: {folded} vs {separate}");
                for (a, b) in folded_grad.iter().zip(&separate_grad) {
                    assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "sigma {sigma:?} bce {bce}: gradient {a} vs {b}");
                }
            }
        }
    }
}
