//! Training-mode batch normalization fused with an optional ReLU, forward and backward, on
//! contiguous NCHW f32 slices.
//!
//! Burn's batch norm computes its statistics through transposed copies of the activation and
//! its backward through a dozen element-wise passes, each a new tensor; the ReLU after it is one
//! more pass each way. Here each channel is two read passes for the statistics and one write pass
//! forward, and backward one read pass for its two sums and one write pass, each reading the
//! forward input and the output gradient (the ReLU's mask is recomputed from the input, not read
//! from the output). Channels run in parallel and every sum runs in a fixed order, so results do
//! not depend on threads or scheduling.

use rayon::prelude::*;

use super::conv::written_by;

/// An activation [batch, channels, plane] (plane = h * w).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelLayout {
    pub batch: usize,
    pub channels: usize,
    pub plane: usize,
}

/// Forward results: the output and the batch statistics (biased variance, as burn's).
#[derive(Debug)]
pub struct NormForward {
    pub y: Vec<f32>,
    pub mean: Vec<f32>,
    pub variance: Vec<f32>,
}

#[derive(Debug)]
pub struct NormGradients {
    pub x: Vec<f32>,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

const LANES: usize = 16;

/// sum(f(x_i)) over a slice in 16 independent lanes (so it vectorizes), in a fixed order.
#[inline(always)]
pub(crate) fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut lanes = [0.0f32; LANES];
    let chunks = xs.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (acc, &v) in lanes.iter_mut().zip(chunk) {
            *acc += f(v);
        }
    }
    let mut total: f64 = lanes.iter().map(|&v| v as f64).sum();
    for &v in tail {
        total += f(v) as f64;
    }
    total
}

/// [`lane_sum`] of `f` and of `g` over pairs of slices, in one pass: each sum is formed exactly
/// as `lane_sum` forms it over `f(x_i, y_i)` (16 lanes over the whole chunks in order, the lanes
/// added up in f64, then the tail), so the results are its bits (a test checks). The two sums'
/// chains of additions advance side by side, and the slices are read once.
#[inline(always)]
fn lane_sums2(xs: &[f32], ys: &[f32], f: impl Fn(f32, f32) -> f32, g: impl Fn(f32, f32) -> f32) -> (f64, f64) {
    let (mut lanes_f, mut lanes_g) = ([0.0f32; LANES], [0.0f32; LANES]);
    let (cx, cy) = (xs.chunks_exact(LANES), ys.chunks_exact(LANES));
    let (tx, ty) = (cx.remainder(), cy.remainder());
    for (a, b) in cx.zip(cy) {
        // One lane loop for both sums: written as two, it stayed scalar in the kernel paths'
        // target-feature functions.
        for (((acc_f, acc_g), &u), &v) in lanes_f.iter_mut().zip(lanes_g.iter_mut()).zip(a).zip(b) {
            *acc_f += f(u, v);
            *acc_g += g(u, v);
        }
    }
    let mut total_f: f64 = lanes_f.iter().map(|&v| v as f64).sum();
    for (&u, &v) in tx.iter().zip(ty) {
        total_f += f(u, v) as f64;
    }
    let mut total_g: f64 = lanes_g.iter().map(|&v| v as f64).sum();
    for (&u, &v) in tx.iter().zip(ty) {
        total_g += g(u, v) as f64;
    }
    (total_f, total_g)
}

/// The gradient reaching the normalization: `grad` where the ReLU let the output through. The
/// forward output was `max(x * scale + shift, 0)`, which is positive exactly where the same
/// expression recomputed here is (a NaN gave 0 there and fails `> 0` here), so the mask is the
/// forward pass's, bit for bit, without reading its output.
#[inline(always)]
fn passed(relu: bool, x: f32, scale: f32, shift: f32, grad: f32) -> f32 {
    if relu && !(x * scale + shift > 0.0) {
        0.0
    } else {
        grad
    }
}


/// The scale and shift of one channel's training-mode normalization, y = x * scale + shift: the
/// forward pass applies them, and the backward pass recomputes them for the ReLU's mask, so both
/// must round them the same way.
#[inline(always)]
fn training_affine(gamma: f32, beta: f32, mean: f32, variance: f32, epsilon: f64) -> (f32, f32) {
    let scale = gamma / (variance + epsilon as f32).sqrt();
    (scale, beta - mean * scale)
}

/// One channel's inference statistics and parameters.
#[derive(Debug, Clone, Copy)]
struct InferenceAffine {
    mean: f32,
    std: f32,
    gamma: f32,
    beta: f32,
}

/// One channel's parameter and batch statistics, as the backward pass reads them.
#[derive(Debug, Clone, Copy)]
struct ChannelStats {
    gamma: f32,
    beta: f32,
    mean: f32,
    variance: f32,
}

/// Calls `self.$method(args)` through the copy compiled for the kernel path (AVX-512, AVX2 +
/// FMA, or the portable build): the 16-lane sums and element loops then run as one or two
/// vectors each. All perform the same operations in the same order, so the results are bit for
/// bit equal. A macro rather than [`super::vectorized`]: handed one closure for its three arms,
/// LLVM compiled these large channel bodies out of line, without the vector features (quick
/// training at 0.86x on one thread); here each arm gets a closure of its own.
macro_rules! vectorized {
    ($self:ident . $method:ident ( $($arg:expr),* $(,)? )) => {{
        match super::path::kernel_path() {
            #[cfg(target_arch = "x86_64")]
            super::path::KernelPath::Avx512 => $self.avx512(|layout| layout.$method($($arg),*)),
            #[cfg(target_arch = "x86_64")]
            super::path::KernelPath::Avx2 => $self.avx2(|layout| layout.$method($($arg),*)),
            _ => $self.$method($($arg),*),
        }
    }};
}

impl ChannelLayout {
    /// Runs `body` (inlined) in a function compiled with AVX-512 enabled.
    ///
    /// # Safety
    /// The CPU must support AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn avx512<R>(&self, body: impl FnOnce(&Self) -> R) -> R {
        super::with_avx512(|| body(self))
    }

    /// Runs `body` (inlined) in a function compiled with AVX2 and FMA enabled.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn avx2<R>(&self, body: impl FnOnce(&Self) -> R) -> R {
        super::with_avx2(|| body(self))
    }

    /// Statistics of channel `c`, then its normalized (and rectified) output written at `out`.
    ///
    /// # Safety
    /// `out` must point at an output of `self.len()` values whose channel-`c` segments no other
    /// thread touches.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_channel(
        &self,
        c: usize,
        x: &[f32],
        gamma: f32,
        beta: f32,
        epsilon: f64,
        relu: bool,
        residual: Option<&[f32]>,
        out: *mut f32,
    ) -> (f32, f32) {
        let mut sum = 0.0f64;
        for b in 0..self.batch {
            sum += lane_sum(&x[self.segment(b, c)], |v| v);
        }
        let mean = (sum / self.count()) as f32;
        let mut squares = 0.0f64;
        for b in 0..self.batch {
            squares += lane_sum(&x[self.segment(b, c)], |v| (v - mean) * (v - mean));
        }
        let variance = (squares / self.count()) as f32;
        let (scale, shift) = training_affine(gamma, beta, mean, variance, epsilon);
        for b in 0..self.batch {
            let range = self.segment(b, c);
            let seg = &x[range.clone()];
            let dst = std::slice::from_raw_parts_mut(out.add(range.start), range.len());
            match (relu, residual) {
                (true, _) => dst
                    .iter_mut()
                    .zip(seg)
                    .for_each(|(d, &v)| *d = (v * scale + shift).max(0.0)),
                (false, None) => dst.iter_mut().zip(seg).for_each(|(d, &v)| *d = v * scale + shift),
                // The normalized value, rounded, then the residual added: the bits of the two
                // operations apart.
                (false, Some(residual)) => dst
                    .iter_mut()
                    .zip(seg)
                    .zip(&residual[range.clone()])
                    .for_each(|((d, &v), &r)| *d = (v * scale + shift) + r),
            }
        }
        (mean, variance)
    }

    /// Channel `c`'s input gradient written at `out`; returns its (gamma, beta) gradients.
    ///
    /// # Safety
    /// As [`Self::forward_channel`].
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn backward_channel(
        &self,
        c: usize,
        x: &[f32],
        grad_y: &[f32],
        stats: ChannelStats,
        epsilon: f64,
        relu: bool,
        out: *mut f32,
    ) -> (f32, f32) {
        let n = self.count();
        let inv_std = 1.0 / (stats.variance + epsilon as f32).sqrt();
        let m = stats.mean;
        // The forward pass's own scale and shift, for the ReLU's mask.
        let (forward_scale, forward_shift) = training_affine(stats.gamma, stats.beta, m, stats.variance, epsilon);
        let (mut sum_g, mut sum_gx) = (0.0f64, 0.0f64);
        for b in 0..self.batch {
            let range = self.segment(b, c);
            let (xs, gs) = (&x[range.clone()], &grad_y[range]);
            let (g, gx) = lane_sums2(
                xs,
                gs,
                |xv, gv| passed(relu, xv, forward_scale, forward_shift, gv),
                |xv, gv| passed(relu, xv, forward_scale, forward_shift, gv) * (xv - m),
            );
            sum_g += g;
            sum_gx += gx * inv_std as f64;
        }
        let (mean_g, mean_gx) = ((sum_g / n) as f32, (sum_gx / n) as f32);
        let scale = stats.gamma * inv_std;
        for b in 0..self.batch {
            let range = self.segment(b, c);
            let (xs, gs) = (&x[range.clone()], &grad_y[range.clone()]);
            let dst = std::slice::from_raw_parts_mut(out.add(range.start), range.len());
            for ((d, &xv), &gv) in dst.iter_mut().zip(xs).zip(gs) {
                let xhat = (xv - m) * inv_std;
                *d = scale * (passed(relu, xv, forward_scale, forward_shift, gv) - mean_g - xhat * mean_gx);
            }
        }
        (sum_gx as f32, sum_g as f32)
    }

    fn len(&self) -> usize {
        self.batch * self.channels * self.plane
    }

    fn count(&self) -> f64 {
        (self.batch * self.plane) as f64
    }

    /// The plane of image `b`, channel `c`.
    fn segment(&self, b: usize, c: usize) -> std::ops::Range<usize> {
        let start = (b * self.channels + c) * self.plane;
        start..start + self.plane
    }

    pub fn forward(
        &self,
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        epsilon: f64,
        relu: bool,
    ) -> NormForward {
        self.forward_then_add(x, gamma, beta, epsilon, relu, None)
    }

    /// [`Self::forward`] without the ReLU, plus `residual` ([b, c, h, w] as `x`) added to every
    /// output: a residual block's last normalization and its shortcut's sum in the one write pass,
    /// with the bits of the normalization and an addition apart.
    pub fn forward_add(&self, x: &[f32], gamma: &[f32], beta: &[f32], epsilon: f64, residual: &[f32]) -> NormForward {
        assert_eq!(residual.len(), self.len(), "batch norm residual length for {self:?}");
        self.forward_then_add(x, gamma, beta, epsilon, false, Some(residual))
    }

    fn forward_then_add(
        &self,
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        epsilon: f64,
        relu: bool,
        residual: Option<&[f32]>,
    ) -> NormForward {
        assert!(!(relu && residual.is_some()), "batch norm with a residual has no ReLU");
        assert_eq!(x.len(), self.len(), "batch norm input length for {self:?}");
        assert!(
            gamma.len() == self.channels && beta.len() == self.channels,
            "batch norm parameters for {self:?}"
        );
        let mut stats = Vec::new();
        let fill = |y: *mut f32| {
            let out = SharedOut(y);
            stats = (0..self.channels)
                .into_par_iter()
                .map(|c| {
                    let out = out;
                    // SAFETY: channel c's segments are written by this task only.
                    unsafe { vectorized!(self.forward_channel(c, x, gamma[c], beta[c], epsilon, relu, residual, out.0)) }
                })
                .collect();
        };
        // SAFETY: every channel task writes all of its segments, which tile the output.
        let y = unsafe { written_by(self.len(), fill) };
        let (mean, variance) = stats.into_iter().unzip();
        NormForward { y, mean, variance }
    }

    /// Inference-mode normalization with given statistics, then ReLU when `relu`: per element
    /// ((x - mean) / sqrt(variance + epsilon)) * gamma + beta, the operations and order of burn's
    /// `batch_norm`, so the result is bit for bit burn's, in one parallel pass instead of five
    /// serial ones.
    #[allow(clippy::too_many_arguments)]
    pub fn inference(
        &self,
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        variance: &[f32],
        epsilon: f64,
        relu: bool,
    ) -> Vec<f32> {
        assert_eq!(x.len(), self.len(), "batch norm input length for {self:?}");
        assert!(
            [gamma.len(), beta.len(), mean.len(), variance.len()] == [self.channels; 4],
            "batch norm parameters for {self:?}"
        );
        let fill = |y: *mut f32| {
            let out = SharedOut(y);
            (0..self.batch * self.channels).into_par_iter().for_each(|segment| {
                let out = out;
                let c = segment % self.channels;
                let affine = InferenceAffine {
                    mean: mean[c],
                    std: (variance[c] + epsilon as f32).sqrt(),
                    gamma: gamma[c],
                    beta: beta[c],
                };
                let range = segment * self.plane..(segment + 1) * self.plane;
                // SAFETY: each task writes its own segment, and the segments tile the output.
                unsafe { vectorized!(self.inference_segment(&x[range.clone()], affine, relu, out.0.add(range.start))) }
            });
        };
        // SAFETY: the segment tasks write every value.
        unsafe { written_by(self.len(), fill) }
    }

    /// # Safety
    /// `out` must have room for `x.len()` values that no other thread touches.
    #[inline(always)]
    unsafe fn inference_segment(&self, x: &[f32], affine: InferenceAffine, relu: bool, out: *mut f32) {
        let dst = std::slice::from_raw_parts_mut(out, x.len());
        let InferenceAffine { mean, std, gamma, beta } = affine;
        if relu {
            // burn's ReLU: NaN passes through, -0.0 becomes 0.0.
            dst.iter_mut().zip(x).for_each(|(d, &v)| {
                let z = ((v - mean) / std) * gamma + beta;
                *d = if z.is_nan() || z > 0.0 { z } else { 0.0 };
            });
        } else {
            dst.iter_mut().zip(x).for_each(|(d, &v)| *d = ((v - mean) / std) * gamma + beta);
        }
    }

    /// Gradients for the output gradient `grad_y`, from the forward pass's input, parameters and
    /// statistics (which give back its ReLU mask).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        variance: &[f32],
        epsilon: f64,
        relu: bool,
        grad_y: &[f32],
    ) -> NormGradients {
        assert!(
            x.len() == self.len() && grad_y.len() == self.len(),
            "batch norm backward lengths for {self:?}"
        );
        assert!(
            [gamma.len(), beta.len(), mean.len(), variance.len()] == [self.channels; 4],
            "batch norm backward parameters for {self:?}"
        );
        let mut sums = Vec::new();
        let fill = |dx: *mut f32| {
            let out = SharedOut(dx);
            sums = (0..self.channels)
                .into_par_iter()
                .map(|c| {
                    let out = out;
                    let channel = ChannelStats { gamma: gamma[c], beta: beta[c], mean: mean[c], variance: variance[c] };
                    // SAFETY: channel c's segments are written by this task only.
                    unsafe { vectorized!(self.backward_channel(c, x, grad_y, channel, epsilon, relu, out.0)) }
                })
                .collect();
        };
        // SAFETY: every channel task writes all of its segments, which tile the gradient.
        let dx = unsafe { written_by(self.len(), fill) };
        let (gamma_grad, beta_grad) = sums.into_iter().unzip();
        NormGradients {
            x: dx,
            gamma: gamma_grad,
            beta: beta_grad,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    /// The objective sum(y * w) in f64 from the definition, on f64 inputs.
    fn objective(layout: &ChannelLayout, x: &[f64], gamma: &[f64], beta: &[f64], relu: bool, w: &[f32]) -> f64 {
        let eps = 1e-5f64;
        let mut total = 0.0;
        for c in 0..layout.channels {
            let values: Vec<f64> = (0..layout.batch).flat_map(|b| x[layout.segment(b, c)].iter().copied()).collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
            for b in 0..layout.batch {
                for i in layout.segment(b, c) {
                    let mut y = (x[i] - mean) / (var + eps).sqrt() * gamma[c] + beta[c];
                    if relu {
                        y = y.max(0.0);
                    }
                    total += y * w[i] as f64;
                }
            }
        }
        total
    }

    /// The normalized pre-activations in f64, to find the ReLU's kinks.
    fn pre_activations(layout: &ChannelLayout, x: &[f32], gamma: &[f32], beta: &[f32]) -> Vec<f64> {
        let mut out = vec![0.0; layout.len()];
        for c in 0..layout.channels {
            let values: Vec<f64> = (0..layout.batch).flat_map(|b| x[layout.segment(b, c)].iter().map(|&v| v as f64)).collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
            for b in 0..layout.batch {
                for i in layout.segment(b, c) {
                    out[i] = (x[i] as f64 - mean) / (var + 1e-5).sqrt() * gamma[c] as f64 + beta[c] as f64;
                }
            }
        }
        out
    }

    fn run_both(layout: &ChannelLayout, relu: bool, threads: usize) -> (NormForward, NormGradients) {
        let x = values(layout.len(), 5);
        let gamma = values(layout.channels, 6);
        let beta = values(layout.channels, 7);
        let g = values(layout.len(), 8);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let forward = layout.forward(&x, &gamma, &beta, 1e-5, relu);
            let grads = layout.backward(&x, &gamma, &beta, &forward.mean, &forward.variance, 1e-5, relu, &g);
            (forward, grads)
        })
    }

    fn bits(values: &[f32]) -> Vec<u32> {
        values.iter().map(|v| v.to_bits()).collect()
    }

    /// The two sums of one pass give each sum's own bits, as passes of their own would: with
    /// whole chunks, tails and tail-only slices, over signed zeros, subnormals and values of
    /// widely different sizes (so that each f32 lane's rounding depends on the order of its
    /// terms).
    #[test]
    fn both_sums_in_one_pass_equal_each_sum_on_its_own_bit_for_bit() {
        let special = [0.0, -0.0, 1e-40, -3e-39, 3.0e7, -1.1e7, 1.0 + f32::EPSILON];
        let make = |len: usize, seed: u64| -> Vec<f32> {
            let mut v = values(len, seed);
            for (i, x) in v.iter_mut().enumerate().filter(|(i, _)| i % 7 == 3) {
                *x = special[i / 7 % special.len()];
            }
            v
        };
        let f = |u: f32, v: f32| if u * 0.7 - 0.1 > 0.0 { v } else { 0.0 };
        let g = |u: f32, v: f32| f(u, v) * (u - 0.25);
        for len in [1, 9, 15, 16, 17, 36, 144, 2304, 2311] {
            let (x, y) = (make(len, len as u64), make(len, len as u64 + 99));
            // Each sum on its own: `lane_sum` of the terms.
            let alone = |h: &dyn Fn(f32, f32) -> f32| {
                let terms: Vec<f32> = x.iter().zip(&y).map(|(&u, &v)| h(u, v)).collect();
                lane_sum(&terms, |t| t)
            };
            let (sum_f, sum_g) = lane_sums2(&x, &y, f, g);
            assert_eq!(sum_f.to_bits(), alone(&f).to_bits(), "len {len}, first sum");
            assert_eq!(sum_g.to_bits(), alone(&g).to_bits(), "len {len}, second sum");
        }
    }

    /// The backward pass recomputes the ReLU's mask from the input: a gradient already masked by
    /// the forward output's sign must give the same bits as the unmasked one, which fails if the
    /// two masks differ anywhere.
    #[test]
    fn the_recomputed_relu_mask_is_the_forward_outputs() {
        let layout = ChannelLayout { batch: 3, channels: 5, plane: 53 };
        let x = values(layout.len(), 21);
        // Negative and positive scales, so both signs of the pre-activation cross zero.
        let gamma = vec![1.7, -0.6, 0.05, -2.3, 0.9];
        let beta = vec![0.3, -0.1, 0.0, 0.8, -1.2];
        let g: Vec<f32> = values(layout.len(), 22).iter().map(|v| v + 3.0).collect();
        let forward = layout.forward(&x, &gamma, &beta, 1e-5, true);
        let zeros = forward.y.iter().filter(|&&v| v == 0.0).count();
        assert!(zeros > layout.len() / 5 && zeros < layout.len() * 4 / 5, "{zeros} of {} outputs are zero", layout.len());
        let masked: Vec<f32> = g.iter().zip(&forward.y).map(|(&gv, &yv)| if yv > 0.0 { gv } else { 0.0 }).collect();
        let plain = layout.backward(&x, &gamma, &beta, &forward.mean, &forward.variance, 1e-5, true, &g);
        let premasked = layout.backward(&x, &gamma, &beta, &forward.mean, &forward.variance, 1e-5, true, &masked);
        assert_eq!(bits(&plain.x), bits(&premasked.x));
        assert_eq!(bits(&plain.gamma), bits(&premasked.gamma));
        assert_eq!(bits(&plain.beta), bits(&premasked.beta));
        // And it keeps every value the forward output let through: beta's gradient is the sum of
        // the kept gradients, each at least 1 here.
        for c in 0..layout.channels {
            let kept: f64 = (0..layout.batch)
                .flat_map(|b| layout.segment(b, c))
                .filter(|&i| forward.y[i] > 0.0)
                .map(|i| g[i] as f64)
                .sum();
            assert!((plain.beta[c] as f64 - kept).abs() < 1e-3, "channel {c}: {} against {kept}", plain.beta[c]);
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let layout = ChannelLayout { batch: 3, channels: 5, plane: 53 };
        for relu in [false, true] {
            let (f1, g1) = run_both(&layout, relu, 1);
            for threads in [2, 3] {
                let (f, g) = run_both(&layout, relu, threads);
                assert_eq!(bits(&f.y), bits(&f1.y), "y at {threads} threads");
                assert_eq!(bits(&f.mean), bits(&f1.mean));
                assert_eq!(bits(&f.variance), bits(&f1.variance));
                assert_eq!(bits(&g.x), bits(&g1.x), "dx at {threads} threads");
                assert_eq!(bits(&g.gamma), bits(&g1.gamma));
                assert_eq!(bits(&g.beta), bits(&g1.beta));
            }
        }
    }

    /// The AVX-512 and AVX2 copies of a channel's work give the portable copy's bits, on every
    /// copy this CPU runs.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vectorized_and_portable_channels_agree_bit_for_bit() {
        use crate::model::fast::path::KernelPath;
        let copies: Vec<KernelPath> = KernelPath::runnable_here().into_iter().filter(|&p| p != KernelPath::Portable).collect();
        println!("batch norm: {copies:?} against the portable copy");
        if copies.is_empty() {
            println!("neither AVX-512F nor AVX2 + FMA on this CPU: the portable copy is tested alone");
        }
        // A plane that is not a multiple of 16 exercises the scalar tails too.
        let layout = ChannelLayout { batch: 2, channels: 3, plane: 77 };
        let (x, g) = (values(layout.len(), 9), values(layout.len(), 11));
        for copy in copies {
            // The body is inlined into the copy's compiled function (a `dyn` call would not be).
            // SAFETY: `copy` runs on this CPU (checked above).
            macro_rules! on {
                (|$l:ident| $body:expr) => {
                    unsafe {
                        match copy {
                            KernelPath::Avx512 => layout.avx512(|$l| $body),
                            _ => layout.avx2(|$l| $body),
                        }
                    }
                };
            }
            for relu in [false, true] {
                for c in 0..layout.channels {
                    let (out_a, mut out_b) = (std::cell::RefCell::new(vec![0.0f32; layout.len()]), vec![0.0f32; layout.len()]);
                    // SAFETY: each output is this test's own.
                    let a = on!(|l| l.forward_channel(c, &x, 1.3, -0.2, 1e-5, relu, None, out_a.borrow_mut().as_mut_ptr()));
                    let b = unsafe { layout.forward_channel(c, &x, 1.3, -0.2, 1e-5, relu, None, out_b.as_mut_ptr()) };
                    assert_eq!((a.0.to_bits(), a.1.to_bits()), (b.0.to_bits(), b.1.to_bits()), "{copy:?}");
                    assert_eq!(bits(&out_a.borrow()), bits(&out_b), "{copy:?}");
                    let stats = ChannelStats { gamma: 1.3, beta: -0.2, mean: a.0, variance: a.1 };
                    // SAFETY: as above.
                    let a = on!(|l| l.backward_channel(c, &x, &g, stats, 1e-5, relu, out_a.borrow_mut().as_mut_ptr()));
                    let b = unsafe { layout.backward_channel(c, &x, &g, stats, 1e-5, relu, out_b.as_mut_ptr()) };
                    assert_eq!((a.0.to_bits(), a.1.to_bits()), (b.0.to_bits(), b.1.to_bits()), "{copy:?}");
                    assert_eq!(bits(&out_a.borrow()), bits(&out_b), "{copy:?}");
                }
            }
        }
    }

    #[test]
    fn gradients_match_central_differences() {
        let layout = ChannelLayout {
            batch: 3,
            channels: 4,
            plane: 37,
        };
        for relu in [false, true] {
            let x = values(layout.len(), 1);
            let gamma = values(layout.channels, 2);
            let beta = values(layout.channels, 3);
            let w = values(layout.len(), 4);
            let forward = layout.forward(&x, &gamma, &beta, 1e-5, relu);
            let grads = layout.backward(
                &x,
                &gamma,
                &beta,
                &forward.mean,
                &forward.variance,
                1e-5,
                relu,
                &w,
            );
            // Central differences of the f64 definition, stepped in f64: truncation O(h^2) ~ 1e-10,
            // so what remains is the kernel's own f32 rounding, a few units of f32's 6e-8 over
            // the 111 elements of a channel (under 1e-6 measured); the bound leaves 10x of that.
            // Steps that would cross the ReLU's kink are skipped.
            let h = 1e-5f64;
            let wide = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
            let (x64, gamma64, beta64) = (wide(&x), wide(&gamma), wide(&beta));
            let numeric = |which: usize, i: usize| -> f32 {
                let (mut xp, mut gp, mut bp) = (x64.clone(), gamma64.clone(), beta64.clone());
                let (mut xm, mut gm, mut bm) = (x64.clone(), gamma64.clone(), beta64.clone());
                match which {
                    0 => (xp[i] += h, xm[i] -= h),
                    1 => (gp[i] += h, gm[i] -= h),
                    _ => (bp[i] += h, bm[i] -= h),
                };
                ((objective(&layout, &xp, &gp, &bp, relu, &w) - objective(&layout, &xm, &gm, &bm, relu, &w)) / (2.0 * h)) as f32
            };
            let near_kink = {
                let pre = pre_activations(&layout, &x, &gamma, &beta);
                move |i: usize| relu && pre[i].abs() < 1e-3
            };
            const TOLERANCE: f32 = 1e-5;
            for i in (0..x.len()).step_by(7) {
                if near_kink(i) {
                    continue;
                }
                let want = numeric(0, i);
                assert!(
                    (grads.x[i] - want).abs() < TOLERANCE * (1.0 + want.abs()),
                    "relu {relu} dx[{i}] {} vs {want}",
                    grads.x[i]
                );
            }
            for c in 0..layout.channels {
                let (dg, db) = (numeric(1, c), numeric(2, c));
                assert!(
                    (grads.gamma[c] - dg).abs() < TOLERANCE * (1.0 + dg.abs()),
                    "relu {relu} dgamma[{c}] {} vs {dg}",
                    grads.gamma[c]
                );
                assert!(
                    (grads.beta[c] - db).abs() < TOLERANCE * (1.0 + db.abs()),
                    "relu {relu} dbeta[{c}] {} vs {db}",
                    grads.beta[c]
                );
            }
        }
    }
}
