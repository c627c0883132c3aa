//! The per-action losses of the paper (Eqs. 5-10): MSE for Q and Q_m, BCE for the mask, each at
//! the performed action or, with the Gaussian kernel loss, averaged over the performed
//! orientation's pixels with weights w(p) = exp(-|p - p_i|^2 / (2 sigma^2)) / sum w.

use burn::tensor::{Device, Tensor, TensorData};

use crate::sim::ROTATIONS;

/// Per-experience weights over all 16 x res x res actions, each experience's weights summing to
/// one: a Gaussian window (truncated at 3 sigma) on the performed orientation, or the single
/// performed action when `sigma_px` is None. Returned as [batch, 16, res, res].
///
/// `same_start`: the experiences' fingertip start heights ([batch, res, res], see
/// `HeightmapFrame::window_maxima`) and a tolerance. The window then keeps only the starts whose
/// height is within the tolerance of the performed start's: a push that starts on a block rides
/// over it, so it is not "a nearby action with a similar outcome" of one that starts on the
/// table beside the block, however close the two pixels are.
pub fn action_weights(
    actions: &[(u32, u32, u32)],
    resolution: usize,
    sigma_px: Option<f64>,
    same_start: Option<(&[f32], f32)>,
    device: &Device,
) -> Tensor<4> {
    let plane = resolution * resolution;
    let per_experience = ROTATIONS as usize * plane;
    let mut weights = vec![0.0f32; actions.len() * per_experience];
    for (i, &(k, row, col)) in actions.iter().enumerate() {
        let base = i * per_experience + k as usize * plane;
        match sigma_px {
            Some(sigma) if sigma > 0.0 => {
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
                            let map = &heights[i * plane..(i + 1) * plane];
                            let performed = map[row as usize * resolution + col as usize];
                            if (map[r as usize * resolution + c as usize] - performed).abs() > tolerance {
                                continue;
                            }
                        }
                        let w = (-d2 / (2.0 * sigma * sigma)).exp();
                        total += w;
                        cells.push((r as usize * resolution + c as usize, w));
                    }
                }
                for (index, w) in cells {
                    weights[base + index] = (w / total) as f32;
                }
            }
            _ => weights[base + row as usize * resolution + col as usize] = 1.0,
        }
    }
    Tensor::from_data(
        TensorData::new(weights, [actions.len(), ROTATIONS as usize, resolution, resolution]),
        device,
    )
}

/// Kernel-weighted MSE: mean over the batch of sum_a w(a) (prediction(a) - target)^2.
pub fn weighted_mse(prediction: Tensor<4>, target: Tensor<1>, weights: Tensor<4>) -> Tensor<1> {
    let [batch, _, _, _] = prediction.dims();
    let target = target.reshape([batch, 1, 1, 1]);
    let error = (prediction - target).powi_scalar(2);
    (error * weights).sum().div_scalar(batch as f32)
}

/// Kernel-weighted binary cross-entropy on logits (stable form
/// max(x, 0) - x z + log(1 + exp(-|x|))), mean over the batch.
pub fn weighted_bce_with_logits(logits: Tensor<4>, label: Tensor<1>, weights: Tensor<4>) -> Tensor<1> {
    let [batch, _, _, _] = logits.dims();
    let label = label.reshape([batch, 1, 1, 1]);
    let loss = logits.clone().clamp_min(0.0) - logits.clone() * label + (logits.abs().neg().exp() + 1.0).log();
    (loss * weights).sum().div_scalar(batch as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn plain_weights_pick_the_performed_action() {
        let device = Device::flex();
        let w = values(action_weights(&[(3, 2, 5), (0, 0, 0)], 8, None, None, &device));
        assert_eq!(w.len(), 2 * 16 * 64);
        assert_eq!(w[3 * 64 + 2 * 8 + 5], 1.0);
        assert_eq!(w[16 * 64], 1.0);
        assert_eq!(w.iter().sum::<f32>(), 2.0);
    }

    #[test]
    fn kernel_weights_are_a_normalized_gaussian_on_one_orientation() {
        let device = Device::flex();
        let w = values(action_weights(&[(5, 10, 10)], 32, Some(2.0), None, &device));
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
        let device = Device::flex();
        let res = 32usize;
        // Columns 12 and up start 3 cm higher (on a block); the push starts on the table at (10, 10).
        let heights: Vec<f32> = (0..res * res).map(|i| if i % res >= 12 { 0.23 } else { 0.2 }).collect();
        let plain = values(action_weights(&[(5, 10, 10)], res, Some(2.0), None, &device));
        let same = values(action_weights(&[(5, 10, 10)], res, Some(2.0), Some((&heights, 0.01)), &device));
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
        let on_block = values(action_weights(&[(5, 10, 14)], res, Some(2.0), Some((&heights, 0.01)), &device));
        assert_eq!(at(&on_block, 10, 11), 0.0);
        assert!(at(&on_block, 10, 12) > 0.0);
    }

    #[test]
    fn the_kernel_term_equals_a_hand_computed_weighted_sum() {
        let device = Device::flex();
        let (res, sigma) = (8usize, 1.0f64);
        let prediction: Vec<f32> = (0..16 * res * res).map(|i| (i % 7) as f32 * 0.1).collect();
        let pred = Tensor::<4>::from_data(TensorData::new(prediction.clone(), [1, 16, res, res]), &device);
        let target = Tensor::<1>::from_floats([0.25], &device);
        let weights = action_weights(&[(2, 3, 4)], res, Some(sigma), None, &device);
        let loss: f32 = weighted_mse(pred, target, weights).into_data().try_to_vec::<f32>().unwrap()[0];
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
        let target = || Tensor::<1>::from_floats([1.0], &device);
        let action = [(7, 5, 9)];
        let plain = weighted_mse(make(), target(), action_weights(&action, res, None, None, &device));
        let tiny = weighted_mse(make(), target(), action_weights(&action, res, Some(0.05), None, &device));
        let plain: f32 = plain.into_data().try_to_vec::<f32>().unwrap()[0];
        let tiny: f32 = tiny.into_data().try_to_vec::<f32>().unwrap()[0];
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
        let weights = action_weights(&actions, res, Some(1.5), None, &device);
        let reward = Tensor::<1>::from_floats([1.0, 0.0, 10.0, 2.5], &device);
        let change = Tensor::<1>::from_floats([1.0, 0.0, 1.0, 1.0], &device);
        let mut losses = Vec::new();
        for _ in 0..25 {
            let out = net.forward(hm.clone(), p_box.clone());
            let l_q = weighted_mse(out.q.clone().unwrap(), reward.clone(), weights.clone());
            let l_qm = weighted_mse(out.q_masked().unwrap(), reward.clone(), weights.clone());
            let l_m = weighted_bce_with_logits(out.mask_logits.unwrap(), change.clone(), weights.clone());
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
        let w = action_weights(&[(4, 0, 0)], 1, None, None, &device);
        let loss: f32 = weighted_bce_with_logits(logits, Tensor::<1>::from_floats([1.0], &device), w)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()[0];
        let p = 1.0 / (1.0 + (-2.0f32).exp());
        assert!((loss + p.ln()).abs() < 1e-6);
    }
}
