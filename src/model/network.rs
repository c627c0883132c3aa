//! The hourglass push network of the paper (Sec. II-B, after its reference [4] and Newell et al.),
//! layer for layer the twin of `benchmarks/torch_hourglass.py`: a front (7x7 conv to F, three
//! residual blocks, the last widening to C), four levels of three blocks each with a two-block
//! skip branch from their output and a 2x2 max-pool, three blocks at the bottleneck, a decoder of
//! bilinear x2 upsampling (align corners) + skip and one block per level, and a Q head and/or a
//! mask head with one output channel per push orientation. BotEnc adds a target-parameter
//! branch (FC -> (res/16)^2 x 2 -> conv -> 8 channels) concatenated at the bottleneck and,
//! upsampled, at every higher decoder level.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::interpolate::{Interpolate2d, Interpolate2dConfig, InterpolateMode};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::model::fast::{add, batch_norm, batch_norm_add, conv2d, max_pool2x2, mul, sigmoid, upsample2x, Kernels};
use crate::sim::ROTATIONS;

/// Hourglass levels: the bottleneck is res / 2^LEVELS.
pub const LEVELS: usize = 4;
/// Channels of the BotEnc target tensor.
pub const TARGET_CHANNELS: usize = 8;

pub use crate::config::Encoding;


/// Everything needed to build one network (saved beside the weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkConfig {
    pub resolution: usize,
    /// Channels of the front (F).
    pub front_channels: usize,
    /// Channels of the hourglass (C; the paper's bottleneck has 64).
    pub channels: usize,
    /// Kernel size of both head convolutions (7 in the reference code).
    pub head_kernel: usize,
    pub encoding: Encoding,
    pub q_head: bool,
    pub mask_head: bool,
}

/// Newell et al.'s residual block: 1x1 to half the input channels, 3x3, 1x1, with a 1x1 shortcut when
/// the channel count changes; out = ReLU(BN(body + shortcut)).
#[derive(Module, Debug)]
pub struct Residual {
    reduce: Conv2d,
    reduce_bn: BatchNorm,
    spatial: Conv2d,
    spatial_bn: BatchNorm,
    expand: Conv2d,
    expand_bn: BatchNorm,
    shortcut: Option<Conv2d>,
    out_bn: BatchNorm,
}

fn conv(input: usize, output: usize, kernel: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([input, output], [kernel, kernel])
        .with_padding(PaddingConfig2d::Explicit(kernel / 2, kernel / 2, kernel / 2, kernel / 2))
        .init(device)
}

fn bn(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).init(device)
}

impl Residual {
    pub fn new(input: usize, output: usize, device: &Device) -> Self {
        // Half the input width, as in the reference code (`benchmarks/torch_hourglass.py`).
        let mid = (input / 2).max(1);
        Self {
            reduce: conv(input, mid, 1, device),
            reduce_bn: bn(mid, device),
            spatial: conv(mid, mid, 3, device),
            spatial_bn: bn(mid, device),
            expand: conv(mid, output, 1, device),
            expand_bn: bn(output, device),
            shortcut: (input != output).then(|| conv(input, output, 1, device)),
            out_bn: bn(output, device),
        }
    }

    pub fn forward(&self, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
        let body = batch_norm(&self.reduce_bn, conv2d(&self.reduce, x.clone(), kernels), true, kernels);
        let body = batch_norm(&self.spatial_bn, conv2d(&self.spatial, body, kernels), true, kernels);
        let expanded = conv2d(&self.expand, body, kernels);
        let shortcut = match &self.shortcut {
            Some(c) => conv2d(c, x, kernels),
            None => x,
        };
        batch_norm(&self.out_bn, batch_norm_add(&self.expand_bn, expanded, shortcut, kernels), true, kernels)
    }
}

/// A stack of residual blocks.
#[derive(Module, Debug)]
pub struct Stack {
    blocks: Vec<Residual>,
}

impl Stack {
    pub fn new(input: usize, output: usize, count: usize, device: &Device) -> Self {
        let blocks = (0..count)
            .map(|i| Residual::new(if i == 0 { input } else { output }, output, device))
            .collect();
        Self { blocks }
    }

    /// `count` blocks that keep `input` channels except the last, which widens to `output`
    /// (the front of the reference code).
    pub fn widening_last(input: usize, output: usize, count: usize, device: &Device) -> Self {
        let blocks = (0..count)
            .map(|i| Residual::new(input, if i + 1 == count { output } else { input }, device))
            .collect();
        Self { blocks }
    }

    pub fn forward(&self, mut x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
        for block in &self.blocks {
            x = block.forward(x, kernels);
        }
        x
    }
}

/// A prediction head: k x k conv C -> 16, BN, ReLU, k x k conv 16 -> 16 (one channel per
/// orientation).
#[derive(Module, Debug)]
pub struct Head {
    first: Conv2d,
    first_bn: BatchNorm,
    second: Conv2d,
}

impl Head {
    pub fn new(channels: usize, kernel: usize, device: &Device) -> Self {
        let k = ROTATIONS as usize;
        Self {
            first: conv(channels, k, kernel, device),
            first_bn: bn(k, device),
            second: conv(k, k, kernel, device),
        }
    }

    pub fn forward(&self, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
        let hidden = batch_norm(&self.first_bn, conv2d(&self.first, x, kernels), true, kernels);
        conv2d(&self.second, hidden, kernels)
    }
}

/// The BotEnc branch: p_box -> FC -> (res/16)^2 x 2 -> 3x3 conv -> 8 channels.
#[derive(Module, Debug)]
pub struct TargetBranch {
    fc: Linear,
    conv: Conv2d,
    side: usize,
}

impl TargetBranch {
    pub fn new(side: usize, device: &Device) -> Self {
        Self {
            fc: LinearConfig::new(2, side * side * 2).init(device),
            conv: conv(2, TARGET_CHANNELS, 3, device),
            side,
        }
    }

    /// `p_box`: [batch, 2], normalized by the resolution.
    pub fn forward(&self, p_box: Tensor<2>, kernels: Kernels) -> Tensor<4> {
        let [batch, _] = p_box.dims();
        let x = relu(linear_in_fixed_order(&self.fc, p_box)).reshape([batch, 2, self.side, self.side]);
        relu(conv2d(&self.conv, x, kernels))
    }
}

/// `fc.forward(x)` as element-wise products and sums, input by input then the bias: each output
/// rounds the same way on every CPU, where the GEMM behind `Linear::forward` blocks and fuses its
/// multiply-adds per instruction set. The layer has two inputs, so this costs nothing.
fn linear_in_fixed_order(fc: &Linear, x: Tensor<2>) -> Tensor<2> {
    let [batch, inputs] = x.dims();
    let weight = fc.weight.val();
    let [_, outputs] = weight.dims();
    let term = |i: usize| x.clone().slice([0..batch, i..i + 1]) * weight.clone().slice([i..i + 1, 0..outputs]);
    let mut y = term(0);
    for i in 1..inputs {
        y = y + term(i);
    }
    match &fc.bias {
        Some(bias) => y + bias.val().unsqueeze::<2>(),
        None => y,
    }
}

/// Network outputs, [batch, 16, res, res] each.
#[derive(Debug, Clone)]
pub struct Outputs {
    pub q: Option<Tensor<4>>,
    /// Mask probabilities (after the sigmoid).
    pub mask: Option<Tensor<4>>,
    /// Mask logits (for a numerically stable BCE).
    pub mask_logits: Option<Tensor<4>>,
}

impl Outputs {
    /// Q_m = Q (Hadamard) M, when both heads exist.
    pub fn q_masked(&self) -> Option<Tensor<4>> {
        match (&self.q, &self.mask) {
            (Some(q), Some(m)) => Some(mul(q.clone(), m.clone(), Kernels::Fast)),
            _ => None,
        }
    }

    /// The map the policy maximizes: Q * M when there is a mask, else Q.
    pub fn score(&self) -> Tensor<4> {
        match (&self.q, &self.mask) {
            (Some(q), Some(m)) => q.clone() * m.clone(),
            (Some(q), None) => q.clone(),
            (None, Some(m)) => m.clone(),
            (None, None) => unreachable!("a network has at least one head"),
        }
    }
}

#[derive(Module, Debug)]
pub struct PushNetwork {
    front_conv: Conv2d,
    front_bn: BatchNorm,
    front: Stack,
    encoder: Vec<Stack>,
    skips: Vec<Stack>,
    bottleneck: Stack,
    decoder: Vec<Residual>,
    pool: MaxPool2d,
    up: Interpolate2d,
    target: Option<TargetBranch>,
    q_head: Option<Head>,
    mask_head: Option<Head>,
    /// How the layers run (not saved: an execution choice, not part of the model).
    #[module(skip)]
    kernels: Kernels,
}

impl PushNetwork {
    pub fn new(config: &NetworkConfig, device: &Device) -> Self {
        let (f, c) = (config.front_channels, config.channels);
        let extra = if config.encoding.uses_branch() { TARGET_CHANNELS } else { 0 };
        Self {
            front_conv: conv(1, f, 7, device),
            front_bn: bn(f, device),
            front: Stack::widening_last(f, c, 3, device),
            encoder: (0..LEVELS).map(|_| Stack::new(c, c, 3, device)).collect(),
            skips: (0..LEVELS).map(|_| Stack::new(c, c, 2, device)).collect(),
            bottleneck: Stack::new(c + extra, c, 3, device),
            decoder: (0..LEVELS).map(|_| Residual::new(c + extra, c, device)).collect(),
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
            up: Interpolate2dConfig::new()
                .with_scale_factor(Some([2.0, 2.0]))
                .with_mode(InterpolateMode::Linear)
                .with_align_corners(true)
                .init(),
            target: config
                .encoding
                .uses_branch()
                .then(|| TargetBranch::new(config.resolution >> LEVELS, device)),
            q_head: config.q_head.then(|| Head::new(c, config.head_kernel, device)),
            mask_head: config.mask_head.then(|| Head::new(c, config.head_kernel, device)),
            kernels: Kernels::default(),
        }
    }

    /// The same network running on `kernels`.
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// `heightmap`: [batch, 1, res, res] normalized input; `p_box`: [batch, 2] normalized.
    pub fn forward(&self, heightmap: Tensor<4>, p_box: Tensor<2>) -> Outputs {
        let kernels = self.kernels;
        let x = batch_norm(&self.front_bn, conv2d(&self.front_conv, heightmap, kernels), true, kernels);
        let mut x = self.front.forward(x, kernels);
        let mut skips = Vec::with_capacity(LEVELS);
        // Each level: three blocks, a two-block skip branch from their output, then the pool.
        for level in 0..LEVELS {
            x = self.encoder[level].forward(x, kernels);
            skips.push(self.skips[level].forward(x.clone(), kernels));
            x = max_pool2x2(&self.pool, x, kernels);
        }
        let target = self.target.as_ref().map(|t| t.forward(p_box, kernels));
        if let Some(t) = &target {
            x = Tensor::cat(vec![x, t.clone()], 1);
        }
        x = self.bottleneck.forward(x, kernels);
        let mut target_up = target;
        for level in (0..LEVELS).rev() {
            x = add(upsample2x(&self.up, x, kernels), skips[level].clone(), kernels);
            if let Some(t) = target_up.take() {
                let t = upsample2x(&self.up, t, kernels);
                x = Tensor::cat(vec![x, t.clone()], 1);
                target_up = Some(t);
            }
            x = self.decoder[LEVELS - 1 - level].forward(x, kernels);
        }
        let q = self.q_head.as_ref().map(|h| h.forward(x.clone(), kernels));
        let mask_logits = self.mask_head.as_ref().map(|h| h.forward(x, kernels));
        Outputs {
            mask: mask_logits.clone().map(|logits| sigmoid(logits, kernels)),
            mask_logits,
            q,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(resolution: usize, encoding: Encoding, q_head: bool, mask_head: bool) -> NetworkConfig {
        NetworkConfig {
            resolution,
            front_channels: 4,
            channels: 8,
            head_kernel: 3,
            encoding,
            q_head,
            mask_head,
        }
    }

    #[test]
    fn output_shapes_for_every_head_set_and_encoding() {
        let device = Device::flex();
        for resolution in [32, 64] {
            for encoding in [Encoding::BotEnc, Encoding::VisEnc, Encoding::Combined] {
                for (q_head, mask_head) in [(true, false), (false, true), (true, true)] {
                    let net = PushNetwork::new(&config(resolution, encoding, q_head, mask_head), &device);
                    let hm = Tensor::<4>::zeros([2, 1, resolution, resolution], &device);
                    let p = Tensor::<2>::from_floats([[0.5, 0.9], [0.1, 0.5]], &device);
                    let out = net.forward(hm, p);
                    let want = [2, ROTATIONS as usize, resolution, resolution];
                    assert_eq!(out.q.as_ref().map(|t| t.dims()), q_head.then_some(want));
                    assert_eq!(out.mask.as_ref().map(|t| t.dims()), mask_head.then_some(want));
                    assert_eq!(out.q_masked().is_some(), q_head && mask_head);
                }
            }
        }
    }

    #[test]
    fn botenc_q_values_change_with_p_box_and_visenc_ignores_it() {
        let device = Device::flex();
        device.seed(3);
        let hm = Tensor::<4>::random([1, 1, 32, 32], burn::tensor::Distribution::Default, &device);
        for (encoding, should_change) in [(Encoding::BotEnc, true), (Encoding::VisEnc, false)] {
            let net = PushNetwork::new(&config(32, encoding, true, false), &device);
            let q = |p: [f32; 2]| net.forward(hm.clone(), Tensor::<2>::from_floats([p], &device)).q.unwrap();
            let difference: f32 = (q([0.1, 0.2]) - q([0.9, 0.6])).abs().sum().into_scalar();
            assert_eq!(difference > 1e-6, should_change, "{encoding:?}: difference {difference}");
        }
    }

    /// The counter sees every convolution: the count equals the one worked out from the
    /// architecture (front 7x7 conv, the residual blocks of every level, both heads).
    #[test]
    fn counted_multiply_adds_match_the_architecture() {
        let device = Device::flex();
        let (res, f, c, k) = (32usize, 4usize, 8usize, 3usize);
        let net = PushNetwork::new(&config(res, Encoding::VisEnc, true, true), &device);
        let hm = Tensor::<4>::zeros([2, 1, res, res], &device);
        let p = Tensor::<2>::zeros([2, 2], &device);
        let (_, counted) = crate::model::fast::count_multiply_adds(|| net.forward(hm, p));
        // Per output pixel of a residual block (in -> out, mid = in / 2).
        let block = |i: usize, o: usize| {
            let mid = i / 2;
            i * mid + mid * mid * 9 + mid * o + if i != o { i * o } else { 0 }
        };
        let plane = |level: usize| (res >> level) * (res >> level);
        let mut per_image = f * 49 * plane(0) + (2 * block(f, f) + block(f, c)) * plane(0);
        for level in 0..LEVELS {
            // Three encoder blocks, two skip blocks, one decoder block.
            per_image += 6 * block(c, c) * plane(level);
        }
        per_image += 3 * block(c, c) * plane(LEVELS);
        per_image += 2 * (c * 16 * k * k + 16 * 16 * k * k) * plane(0);
        assert_eq!(counted, 2 * per_image as u64);
    }

    #[test]
    fn the_target_branch_output_depends_on_p_box() {
        let device = Device::flex();
        let branch = TargetBranch::new(4, &device);
        let a = branch.forward(Tensor::<2>::from_floats([[0.2, 0.8]], &device), Kernels::Fast);
        let b = branch.forward(Tensor::<2>::from_floats([[0.7, 0.1]], &device), Kernels::Fast);
        assert_eq!(a.dims(), [1, TARGET_CHANNELS, 4, 4]);
        let difference: f32 = (a - b).abs().sum().into_scalar();
        assert!(difference > 1e-4, "BotEnc ignores p_box");
    }
}
