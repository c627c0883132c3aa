//! Stride-1 "same" 2D convolution (odd square kernel, padding kernel/2, one group, bias) on
//! contiguous NCHW f32 slices, forward and backward.
//!
//! Every convolution of the push network has this form. Every shape runs on the direct kernels
//! of [`super::direct`], which give the same bits on every CPU; im2col over row tiles plus `gemm`
//! stays here as the independent reference the kernel tests compare against (and for a degenerate
//! shape the direct tiling does not take). Burn Flex runs 2D convolutions as 3D ones through an
//! NHWC copy of the input, and its weight gradient is a convolution whose kernel is the whole
//! feature map, which moves k^2 copies of the input through memory.
//!
//! Work is split into (image, row tile) items that rayon runs in parallel. Tiles depend only on
//! the shapes, never on the thread count, and the weight and bias gradients are reduced over a
//! fixed number of item groups in a fixed order, so results are bit for bit the same for any
//! number of threads and any scheduling.

use gemm::{gemm, Parallelism};

use super::direct;
use super::norm::lane_sum;
use rayon::prelude::*;

/// Most f32 values in one tile's patch matrix (4 MiB): bounds memory and keeps a tile in cache.
const PATCH_BUDGET: usize = 1 << 20;
/// Items per call the tiling aims for when the batch is small, so single-image inference still
/// spreads over threads.
const TARGET_ITEMS: usize = 16;
/// Groups the weight-gradient reduction is split into (fixed, for determinism).
const GRADIENT_GROUPS: usize = 8;

/// The geometry of one convolution call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SameConv {
    pub batch: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub height: usize,
    pub width: usize,
    pub kernel: usize,
}

/// Gradients of one convolution; each is `None` when it was not asked for.
#[derive(Debug, Default)]
pub struct ConvGradients {
    pub x: Option<Vec<f32>>,
    pub weight: Option<Vec<f32>>,
    pub bias: Option<Vec<f32>>,
}

/// One unit of parallel work: output rows `row0..row0 + rows` of image `image`.
#[derive(Debug, Clone, Copy)]
struct Item {
    image: usize,
    row0: usize,
    rows: usize,
}

thread_local! {
    /// Each worker thread's patch-matrix buffer, kept across calls: allocating and zeroing up
    /// to 4 MiB per work item cost more than the copies that fill it.
    static PATCHES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A raw pointer that rayon tasks may share because each writes a disjoint region.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub(crate) *mut f32);
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// A vector of `len` values, each written by `write` through the pointer it is given, without
/// zeroing the memory first (a full pass over memory per output tensor).
///
/// # Safety
/// `write` must write every one of the `len` values and read none before writing it.
pub(crate) unsafe fn written_by(len: usize, write: impl FnOnce(*mut f32)) -> Vec<f32> {
    let mut values = Vec::<f32>::with_capacity(len);
    write(values.as_mut_ptr());
    // SAFETY: the caller guarantees all `len` values are initialized.
    unsafe { values.set_len(len) };
    values
}

/// `items` split into at most [`GRADIENT_GROUPS`] groups of consecutive items: the same groups
/// for any thread count.
pub(crate) fn fixed_groups<T>(items: &[T]) -> std::slice::Chunks<'_, T> {
    items.chunks(items.len().div_ceil(GRADIENT_GROUPS).max(1))
}

/// The sum of the groups' partial results, in group order.
pub(crate) fn add_partials<'a>(partials: impl IntoIterator<Item = &'a [f32]>, len: usize) -> Vec<f32> {
    let mut total = vec![0.0f32; len];
    for partial in partials {
        total.iter_mut().zip(partial).for_each(|(t, p)| *t += p);
    }
    total
}

/// The sum of `len`-value partial results over `items`, split into [`fixed_groups`] that rayon
/// runs in parallel: `add` accumulates one group into its zeroed partial, and the partials are
/// summed in group order ([`add_partials`]), so the result never depends on the thread count or
/// on scheduling.
pub(crate) fn sum_in_fixed_groups<T: Sync>(
    items: &[T],
    len: usize,
    add: impl Fn(&[T], &mut [f32]) + Sync,
) -> Vec<f32> {
    let groups: Vec<&[T]> = fixed_groups(items).collect();
    let partials: Vec<Vec<f32>> = groups
        .par_iter()
        .map(|group| {
            let mut partial = vec![0.0f32; len];
            add(group, &mut partial);
            partial
        })
        .collect();
    add_partials(partials.iter().map(Vec::as_slice), len)
}

impl SameConv {
    fn plane(&self) -> usize {
        self.height * self.width
    }

    /// Rows of the patch matrix: c_in * k * k.
    fn patch(&self) -> usize {
        self.c_in * self.kernel * self.kernel
    }

    pub fn input_len(&self) -> usize {
        self.batch * self.c_in * self.plane()
    }

    pub fn output_len(&self) -> usize {
        self.batch * self.c_out * self.plane()
    }

    pub fn weight_len(&self) -> usize {
        self.c_out * self.patch()
    }

    fn check(&self, x: &[f32], weight: &[f32]) {
        assert!(
            self.kernel % 2 == 1,
            "same convolution needs an odd kernel, got {}",
            self.kernel
        );
        assert_eq!(x.len(), self.input_len(), "input length for {self:?}");
        assert_eq!(
            weight.len(),
            self.weight_len(),
            "weight length for {self:?}"
        );
    }

    fn items(&self) -> Vec<Item> {
        let per_row = self.patch() * self.width;
        let budget_rows = if self.kernel == 1 {
            self.height
        } else {
            (PATCH_BUDGET / per_row.max(1)).max(1)
        };
        let tiles_wanted = TARGET_ITEMS.div_ceil(self.batch.max(1));
        let rows = budget_rows
            .min(self.height.div_ceil(tiles_wanted))
            .clamp(1, self.height.max(1));
        let mut items = Vec::new();
        for image in 0..self.batch {
            let mut row0 = 0;
            while row0 < self.height {
                let take = rows.min(self.height - row0);
                items.push(Item {
                    image,
                    row0,
                    rows: take,
                });
                row0 += take;
            }
        }
        items
    }

    /// Fills `patches` ([c_in * k * k, rows * width], row-major) for output rows
    /// `row0..row0 + rows` of one image `x_image` ([c_in, height, width]).
    fn im2col(&self, x_image: &[f32], row0: usize, rows: usize, patches: &mut [f32]) {
        let (k, pad, h, w) = (self.kernel, self.kernel / 2, self.height, self.width);
        let n = rows * w;
        for ci in 0..self.c_in {
            let plane = &x_image[ci * h * w..(ci + 1) * h * w];
            for ky in 0..k {
                for kx in 0..k {
                    let patch_row = &mut patches[((ci * k + ky) * k + kx) * n..][..n];
                    for r in 0..rows {
                        let dst = &mut patch_row[r * w..(r + 1) * w];
                        let source_row = (row0 + r + ky) as isize - pad as isize;
                        if source_row < 0 || source_row >= h as isize {
                            dst.fill(0.0);
                            continue;
                        }
                        let src = &plane[source_row as usize * w..(source_row as usize + 1) * w];
                        // dst[c] = src[c + kx - pad], zero outside the row.
                        if kx >= pad {
                            let shift = (kx - pad).min(w);
                            dst[..w - shift].copy_from_slice(&src[shift..]);
                            dst[w - shift..].fill(0.0);
                        } else {
                            let shift = (pad - kx).min(w);
                            dst[..shift].fill(0.0);
                            dst[shift..].copy_from_slice(&src[..w - shift]);
                        }
                    }
                }
            }
        }
    }

    /// The right-hand matrix of an item, [patch, rows * width]: the input rows themselves for a
    /// 1x1 kernel, else the item's patch matrix built in `buffer`. Returns (pointer, row stride).
    fn patch_matrix(&self, x: &[f32], item: Item, buffer: &mut Vec<f32>) -> (*const f32, usize) {
        let x_image = &x[item.image * self.c_in * self.plane()..][..self.c_in * self.plane()];
        if self.kernel == 1 {
            (x_image[item.row0 * self.width..].as_ptr(), self.plane())
        } else {
            let n = item.rows * self.width;
            let needed = self.patch() * n;
            if buffer.len() < needed {
                buffer.resize(needed, 0.0);
            }
            self.im2col(x_image, item.row0, item.rows, &mut buffer[..needed]);
            (buffer.as_ptr(), n)
        }
    }

    /// y = conv(x, weight) + bias, all contiguous: x [batch, c_in, h, w], weight
    /// [c_out, c_in, k, k], bias [c_out]; returns [batch, c_out, h, w].
    pub fn forward(&self, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        self.check(x, weight);
        if let Some(bias) = bias {
            assert_eq!(bias.len(), self.c_out, "bias length for {self:?}");
        }
        if direct::fits_forward(self) {
            return direct::forward(self, x, weight, bias);
        }
        self.forward_gemm(x, weight, bias)
    }

    /// `forward` through im2col + GEMM, for every shape.
    pub(crate) fn forward_gemm(&self, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        let (plane, patch) = (self.plane(), self.patch());
        // SAFETY: the items tile every (image, row) once, and each item's GEMM writes all c_out
        // rows of its columns (read_dst = false) before the bias is added to them.
        unsafe {
            written_by(self.output_len(), |y| {
                self.forward_into(SharedOut(y), x, weight, bias, plane, patch)
            })
        }
    }

    fn forward_into(
        &self,
        out: SharedOut,
        x: &[f32],
        weight: &[f32],
        bias: Option<&[f32]>,
        plane: usize,
        patch: usize,
    ) {
        self.items().into_par_iter().for_each(|item| {
            PATCHES.with_borrow_mut(|buffer| {
                let out = out;
                let n = item.rows * self.width;
                let (rhs, rhs_rs) = self.patch_matrix(x, item, buffer);
                // SAFETY: each item writes only columns row0*w..row0*w+n of its image's c_out rows,
                // which no other item touches; all pointers stay inside their slices.
                unsafe {
                    let dst = out
                        .0
                        .add(item.image * self.c_out * plane + item.row0 * self.width);
                    gemm(
                        self.c_out,
                        n,
                        patch,
                        dst,
                        1,
                        plane as isize,
                        false,
                        weight.as_ptr(),
                        1,
                        patch as isize,
                        rhs,
                        1,
                        rhs_rs as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        Parallelism::None,
                    );
                    if let Some(bias) = bias {
                        for (co, &b) in bias.iter().enumerate() {
                            let row = std::slice::from_raw_parts_mut(dst.add(co * plane), n);
                            row.iter_mut().for_each(|v| *v += b);
                        }
                    }
                }
            })
        });
    }

    /// The gradients of `forward` for the output gradient `grad_y` ([batch, c_out, h, w]).
    pub fn backward(
        &self,
        x: &[f32],
        weight: &[f32],
        grad_y: &[f32],
        want: [bool; 3],
    ) -> ConvGradients {
        self.check(x, weight);
        assert_eq!(
            grad_y.len(),
            self.output_len(),
            "output gradient length for {self:?}"
        );
        let [want_x, want_weight, want_bias] = want;
        if direct::fits_backward(self) {
            let flipped = want_x.then(|| self.flipped(weight));
            let bias_channel = |co: usize| self.bias_channel(grad_y, co);
            let [x, weight, bias] = direct::backward_on(
                super::path::kernel_path(),
                self,
                x,
                grad_y,
                flipped.as_deref(),
                want_weight,
                want_bias.then_some(&bias_channel as &(dyn Fn(usize) -> f32 + Sync)),
            );
            return ConvGradients { x, weight, bias };
        }
        // The three gradients are independent; running them side by side gives the threads
        // more work per call than any one of them has on the small feature maps.
        let (x_grad, (weight_grad, bias_grad)) = rayon::join(
            || want_x.then(|| self.input_gradient(weight, grad_y)),
            || {
                rayon::join(
                    || want_weight.then(|| self.weight_gradient(x, grad_y)),
                    || want_bias.then(|| self.bias_gradient(grad_y)),
                )
            },
        );
        ConvGradients {
            x: x_grad,
            weight: weight_grad,
            bias: bias_grad,
        }
    }

    /// dx is the same convolution of dy with the kernel flipped and its channel axes swapped.
    fn input_gradient(&self, weight: &[f32], grad_y: &[f32]) -> Vec<f32> {
        self.transposed().forward(grad_y, &self.flipped(weight), None)
    }

    /// The input gradient's convolution: dy's channels in, x's out.
    pub(crate) fn transposed(&self) -> SameConv {
        SameConv { c_in: self.c_out, c_out: self.c_in, ..*self }
    }

    /// The kernel of the input gradient's convolution: flipped, with its channel axes swapped.
    fn flipped(&self, weight: &[f32]) -> Vec<f32> {
        let k = self.kernel;
        let mut flipped = vec![0.0f32; weight.len()];
        for co in 0..self.c_out {
            for ci in 0..self.c_in {
                for ky in 0..k {
                    for kx in 0..k {
                        flipped[((ci * self.c_out + co) * k + (k - 1 - ky)) * k + (k - 1 - kx)] =
                            weight[((co * self.c_in + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
        flipped
    }

    fn weight_gradient(&self, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
        if direct::fits_weight_gradient(self) {
            return direct::weight_gradient(self, x, grad_y);
        }
        self.weight_gradient_gemm(x, grad_y)
    }

    /// dW = sum over items of dy[:, tile] * patches(tile)^T, for every shape.
    pub(crate) fn weight_gradient_gemm(&self, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
        let items = self.items();
        let (plane, patch) = (self.plane(), self.patch());
        sum_in_fixed_groups(&items, self.weight_len(), |group, partial| {
            PATCHES.with_borrow_mut(|buffer| {
                for &item in group {
                    let n = item.rows * self.width;
                    let (patches, patches_rs) = self.patch_matrix(x, item, buffer);
                    let dy =
                        &grad_y[item.image * self.c_out * plane + item.row0 * self.width..];
                    // SAFETY: dy covers c_out rows of stride `plane` from this offset, the patch
                    // matrix covers `patch` rows of stride `patches_rs`, partial is c_out x patch.
                    unsafe {
                        gemm(
                            self.c_out,
                            patch,
                            n,
                            partial.as_mut_ptr(),
                            1,
                            patch as isize,
                            true,
                            dy.as_ptr(),
                            1,
                            plane as isize,
                            patches,
                            patches_rs as isize,
                            1,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            Parallelism::None,
                        );
                    }
                }
            })
        })
    }

    /// Per output channel, the sum of dy over images and pixels: in 16 lanes (a plain f32 sum
    /// is one serial chain of adds, 5% of a training step) and over channels in parallel, each
    /// in a fixed order.
    fn bias_gradient(&self, grad_y: &[f32]) -> Vec<f32> {
        (0..self.c_out).into_par_iter().map(|co| self.bias_channel(grad_y, co)).collect()
    }

    /// Output channel `co`'s bias gradient: its dy summed image by image.
    fn bias_channel(&self, grad_y: &[f32], co: usize) -> f32 {
        let plane = self.plane();
        let total: f64 = (0..self.batch)
            .map(|image| {
                let start = (image * self.c_out + co) * plane;
                lane_sum(&grad_y[start..start + plane], |v| v)
            })
            .sum();
        total as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, one output at a time.
    fn naive_forward(shape: &SameConv, x: &[f32], weight: &[f32], bias: &[f32]) -> Vec<f32> {
        let (k, pad, h, w) = (
            shape.kernel as isize,
            shape.kernel as isize / 2,
            shape.height as isize,
            shape.width as isize,
        );
        let mut y = vec![0.0f32; shape.output_len()];
        for b in 0..shape.batch {
            for co in 0..shape.c_out {
                for oy in 0..h {
                    for ox in 0..w {
                        let mut sum = bias[co] as f64;
                        for ci in 0..shape.c_in {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (iy, ix) = (oy + ky - pad, ox + kx - pad);
                                    if iy < 0 || iy >= h || ix < 0 || ix >= w {
                                        continue;
                                    }
                                    let xv = x[((b * shape.c_in + ci) * h as usize + iy as usize)
                                        * w as usize
                                        + ix as usize];
                                    let wv = weight[((co * shape.c_in + ci) * k as usize
                                        + ky as usize)
                                        * k as usize
                                        + kx as usize];
                                    sum += xv as f64 * wv as f64;
                                }
                            }
                        }
                        y[((b * shape.c_out + co) * h as usize + oy as usize) * w as usize
                            + ox as usize] = sum as f32;
                    }
                }
            }
        }
        y
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (state as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                "{what}[{i}]: {g} vs {w}"
            );
        }
    }

    const SHAPES: [SameConv; 4] = [
        SameConv {
            batch: 2,
            c_in: 3,
            c_out: 5,
            height: 6,
            width: 7,
            kernel: 3,
        },
        SameConv {
            batch: 1,
            c_in: 4,
            c_out: 2,
            height: 9,
            width: 5,
            kernel: 1,
        },
        SameConv {
            batch: 3,
            c_in: 2,
            c_out: 4,
            height: 5,
            width: 5,
            kernel: 7,
        },
        SameConv {
            batch: 1,
            c_in: 2,
            c_out: 3,
            height: 2,
            width: 2,
            kernel: 5,
        },
    ];

    #[test]
    fn forward_matches_the_definition() {
        for (i, shape) in SHAPES.iter().enumerate() {
            let x = values(shape.input_len(), i as u32);
            let weight = values(shape.weight_len(), 100 + i as u32);
            let bias = values(shape.c_out, 200 + i as u32);
            assert_close(
                &shape.forward(&x, &weight, Some(&bias)),
                &naive_forward(shape, &x, &weight, &bias),
                &format!("{shape:?}"),
            );
        }
    }

    /// The gradients of sum(y * g) by finite differences of the naive forward pass, in f64.
    #[test]
    fn backward_matches_finite_differences() {
        for (i, shape) in SHAPES.iter().enumerate() {
            let x = values(shape.input_len(), 10 + i as u32);
            let weight = values(shape.weight_len(), 110 + i as u32);
            let bias = values(shape.c_out, 210 + i as u32);
            let g = values(shape.output_len(), 310 + i as u32);
            let objective = |x: &[f32], weight: &[f32], bias: &[f32]| -> f64 {
                naive_forward(shape, x, weight, bias)
                    .iter()
                    .zip(&g)
                    .map(|(y, g)| *y as f64 * *g as f64)
                    .sum()
            };
            let grads = shape.backward(&x, &weight, &g, [true, true, true]);
            // The objective is linear in each argument, so a unit step gives the exact derivative.
            let derivative = |which: usize, index: usize| -> f32 {
                let (mut x2, mut w2, mut b2) = (x.clone(), weight.clone(), bias.clone());
                match which {
                    0 => x2[index] += 1.0,
                    1 => w2[index] += 1.0,
                    _ => b2[index] += 1.0,
                }
                (objective(&x2, &w2, &b2) - objective(&x, &weight, &bias)) as f32
            };
            let numeric_x: Vec<f32> = (0..x.len()).map(|j| derivative(0, j)).collect();
            let numeric_w: Vec<f32> = (0..weight.len()).map(|j| derivative(1, j)).collect();
            let numeric_b: Vec<f32> = (0..bias.len()).map(|j| derivative(2, j)).collect();
            assert_close(
                grads.x.as_ref().unwrap(),
                &numeric_x,
                &format!("dx {shape:?}"),
            );
            assert_close(
                grads.weight.as_ref().unwrap(),
                &numeric_w,
                &format!("dW {shape:?}"),
            );
            assert_close(
                grads.bias.as_ref().unwrap(),
                &numeric_b,
                &format!("db {shape:?}"),
            );
        }
    }

    use super::super::direct;
    use super::super::path::KernelPath;

    /// The copies of the direct kernels this CPU runs (the portable one always). Printed, so a
    /// test log says what ran.
    fn direct_copies_here() -> Vec<KernelPath> {
        let copies = KernelPath::runnable_here();
        println!("direct kernel copies tested: {copies:?}");
        copies
    }

    /// Shapes of every kind the network has and more: partial 16-pixel vectors, a kernel wider
    /// than the image, several row tiles and channel blocks, 1x1 kernels, and channel counts
    /// that are not a multiple of the register blocks (8 forward, 8 / 4 / 4 / 3 for the weight
    /// gradient of 1 / 3 / 5 / 7 kernels; in the AVX2 copy 4 forward, 8 / 2 / 1), widths whose
    /// last vector's upper 8 lanes are empty (5, 7, 21) or partial (9), and a 9x9 kernel (the
    /// weight gradient's unblocked copy).
    const DIRECT_SHAPES: [SameConv; 12] = [
        SameConv { batch: 2, c_in: 3, c_out: 8, height: 6, width: 7, kernel: 3 },
        SameConv { batch: 1, c_in: 5, c_out: 16, height: 9, width: 21, kernel: 5 },
        SameConv { batch: 3, c_in: 2, c_out: 8, height: 5, width: 5, kernel: 7 },
        SameConv { batch: 1, c_in: 4, c_out: 16, height: 3, width: 33, kernel: 7 },
        SameConv { batch: 2, c_in: 2, c_out: 24, height: 18, width: 16, kernel: 3 },
        SameConv { batch: 1, c_in: 8, c_out: 8, height: 5, width: 17, kernel: 3 },
        SameConv { batch: 2, c_in: 6, c_out: 20, height: 4, width: 19, kernel: 1 },
        SameConv { batch: 1, c_in: 3, c_out: 5, height: 7, width: 6, kernel: 1 },
        SameConv { batch: 2, c_in: 4, c_out: 11, height: 5, width: 9, kernel: 3 },
        SameConv { batch: 1, c_in: 2, c_out: 6, height: 6, width: 18, kernel: 7 },
        SameConv { batch: 2, c_in: 3, c_out: 9, height: 7, width: 20, kernel: 9 },
        // A 1x1 kernel over rows of whole 16-lane vectors: its rows are read in place.
        SameConv { batch: 2, c_in: 5, c_out: 12, height: 9, width: 32, kernel: 1 },
    ];

    /// The backward pass as one loop over all its items gives, on every copy here, the bits of its
    /// three gradients computed apart: the input gradient as the direct forward of dy with the
    /// flipped kernel, the weight gradient as the direct kernel's own call, the bias gradient
    /// channel by channel; for every subset of the three.
    #[test]
    fn the_one_loop_backward_equals_its_gradients_computed_apart_bit_for_bit() {
        let bits = |v: &Option<Vec<f32>>| v.as_ref().map(|v| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
        for copy in direct_copies_here() {
            for (i, shape) in DIRECT_SHAPES.iter().enumerate() {
                assert!(direct::fits_backward(shape), "{shape:?} is a direct shape");
                let x = values(shape.input_len(), 40 + i as u32);
                let weight = values(shape.weight_len(), 140 + i as u32);
                let g = values(shape.output_len(), 340 + i as u32);
                let flipped = shape.flipped(&weight);
                let apart = [
                    Some(direct::forward_on(copy, &shape.transposed(), &g, &flipped, None)),
                    Some(direct::weight_gradient_on(copy, shape, &x, &g)),
                    Some((0..shape.c_out).map(|co| shape.bias_channel(&g, co)).collect()),
                ];
                let bias_channel = |co: usize| shape.bias_channel(&g, co);
                for want in 0..8u32 {
                    let [want_x, want_weight, want_bias] = [want & 1 != 0, want & 2 != 0, want & 4 != 0];
                    let together = direct::backward_on(
                        copy,
                        shape,
                        &x,
                        &g,
                        want_x.then_some(&flipped[..]),
                        want_weight,
                        want_bias.then_some(&bias_channel as &(dyn Fn(usize) -> f32 + Sync)),
                    );
                    for (part, name) in [(0, "dx"), (1, "dW"), (2, "db")] {
                        let expected = if [want_x, want_weight, want_bias][part] { bits(&apart[part]) } else { None };
                        assert!(bits(&together[part]) == expected, "{copy:?} {shape:?} want {want:03b}: {name}");
                    }
                }
            }
        }
    }

    /// Each copy of the direct kernels, called directly (not through the dispatch): the forward
    /// pass against the definition, the weight gradient against finite differences.
    #[test]
    fn direct_kernels_match_the_definition_and_finite_differences_on_every_copy_here() {
        for copy in direct_copies_here() {
            for (i, shape) in DIRECT_SHAPES.iter().enumerate() {
                assert!(direct::fits_forward(shape) && direct::fits_weight_gradient(shape), "{shape:?} is a direct shape");
                let x = values(shape.input_len(), 20 + i as u32);
                let weight = values(shape.weight_len(), 120 + i as u32);
                let bias = values(shape.c_out, 220 + i as u32);
                let g = values(shape.output_len(), 320 + i as u32);
                assert_close(
                    &direct::forward_on(copy, shape, &x, &weight, Some(&bias)),
                    &naive_forward(shape, &x, &weight, &bias),
                    &format!("{copy:?} y {shape:?}"),
                );
                let objective = |weight: &[f32]| -> f64 {
                    naive_forward(shape, &x, weight, &bias).iter().zip(&g).map(|(y, g)| *y as f64 * *g as f64).sum()
                };
                let base = objective(&weight);
                let numeric_w: Vec<f32> = (0..weight.len())
                    .map(|j| {
                        let mut w2 = weight.clone();
                        w2[j] += 1.0;
                        (objective(&w2) - base) as f32
                    })
                    .collect();
                assert_close(&direct::weight_gradient_on(copy, shape, &x, &g), &numeric_w, &format!("{copy:?} dW {shape:?}"));
            }
        }
    }

    /// Each output of the forward kernels is the chain bias, then one fused multiply-add per input
    /// channel and tap (zero outside the image) in that order, however many passes the input
    /// channels take ([`direct::forward_pass_inputs`]): bit for bit on every copy here, on shapes
    /// of one pass and of several, a partial last pass included.
    #[test]
    fn the_forward_sums_do_not_depend_on_its_passes_over_the_input_channels() {
        let shapes = [
            SameConv { batch: 1, c_in: 8, c_out: 8, height: 5, width: 17, kernel: 3 },
            SameConv { batch: 2, c_in: 50, c_out: 11, height: 6, width: 40, kernel: 3 },
            SameConv { batch: 1, c_in: 29, c_out: 16, height: 9, width: 21, kernel: 7 },
        ];
        let passes: Vec<usize> = shapes.iter().map(|s| s.c_in.div_ceil(direct::forward_pass_inputs(s))).collect();
        assert!(passes[0] == 1 && passes[1] > 1 && passes[2] > 1, "the shapes take one pass and several: {passes:?}");
        for (i, shape) in shapes.iter().enumerate() {
            let x = values(shape.input_len(), 60 + i as u32);
            let weight = values(shape.weight_len(), 160 + i as u32);
            let bias = values(shape.c_out, 260 + i as u32);
            let (k, pad, h, w) = (shape.kernel, shape.kernel / 2, shape.height as isize, shape.width as isize);
            let mut chain = vec![0.0f32; shape.output_len()];
            for b in 0..shape.batch {
                for co in 0..shape.c_out {
                    for oy in 0..h {
                        for ox in 0..w {
                            let mut acc = bias[co];
                            for ci in 0..shape.c_in {
                                for ky in 0..k {
                                    for kx in 0..k {
                                        let (iy, ix) = (oy + ky as isize - pad as isize, ox + kx as isize - pad as isize);
                                        let inside = iy >= 0 && iy < h && ix >= 0 && ix < w;
                                        let xv = if inside { x[((b * shape.c_in + ci) * h as usize + iy as usize) * w as usize + ix as usize] } else { 0.0 };
                                        acc = weight[((co * shape.c_in + ci) * k + ky) * k + kx].mul_add(xv, acc);
                                    }
                                }
                            }
                            chain[((b * shape.c_out + co) * h as usize + oy as usize) * w as usize + ox as usize] = acc;
                        }
                    }
                }
            }
            let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            for copy in direct_copies_here() {
                let y = direct::forward_on(copy, shape, &x, &weight, Some(&bias));
                assert!(bits(&y) == bits(&chain), "{copy:?} {shape:?} ({} passes): not the chain of fused multiply-adds", passes[i]);
            }
        }
    }

    /// The AVX-512 and AVX2 registers compute what the portable copy computes, bit for bit (same
    /// operations, same order), on the direct shapes and a head shape. On a CPU with neither,
    /// only the portable copy exists, and the test says so.
    #[test]
    fn every_copy_equals_the_portable_copy_bit_for_bit() {
        let copies: Vec<KernelPath> = direct_copies_here().into_iter().filter(|&c| c != KernelPath::Portable).collect();
        if copies.is_empty() {
            println!("neither AVX-512F nor AVX2 + FMA on this CPU: the portable copy is tested alone");
        }
        let head = SameConv { batch: 2, c_in: 64, c_out: 16, height: 20, width: 20, kernel: 7 };
        for (i, shape) in DIRECT_SHAPES.iter().chain([&head]).enumerate() {
            let x = values(shape.input_len(), 40 + i as u32);
            let weight = values(shape.weight_len(), 140 + i as u32);
            let bias = values(shape.c_out, 240 + i as u32);
            let g = values(shape.output_len(), 340 + i as u32);
            let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
            let run = |copy| (bits(direct::forward_on(copy, shape, &x, &weight, Some(&bias))), bits(direct::weight_gradient_on(copy, shape, &x, &g)));
            let portable = run(KernelPath::Portable);
            for &copy in &copies {
                assert!(run(copy) == portable, "{shape:?}: the {copy:?} copy differs from the portable one");
            }
        }
    }

    /// The dispatch: forward and backward of `SameConv` (input, weight and bias gradients)
    /// against the definition and finite differences on the path this process runs.
    #[test]
    fn the_dispatched_paths_match_the_definition_on_the_direct_shapes() {
        for (i, shape) in DIRECT_SHAPES.iter().enumerate() {
            let x = values(shape.input_len(), 20 + i as u32);
            let weight = values(shape.weight_len(), 120 + i as u32);
            let bias = values(shape.c_out, 220 + i as u32);
            let g = values(shape.output_len(), 320 + i as u32);
            assert_close(
                &shape.forward(&x, &weight, Some(&bias)),
                &naive_forward(shape, &x, &weight, &bias),
                &format!("y {shape:?}"),
            );
            let grads = shape.backward(&x, &weight, &g, [true, true, false]);
            let objective = |x: &[f32], weight: &[f32]| -> f64 {
                naive_forward(shape, x, weight, &bias)
                    .iter()
                    .zip(&g)
                    .map(|(y, g)| *y as f64 * *g as f64)
                    .sum()
            };
            let base = objective(&x, &weight);
            let numeric_x: Vec<f32> = (0..x.len())
                .map(|j| {
                    let mut x2 = x.clone();
                    x2[j] += 1.0;
                    (objective(&x2, &weight) - base) as f32
                })
                .collect();
            let numeric_w: Vec<f32> = (0..weight.len())
                .map(|j| {
                    let mut w2 = weight.clone();
                    w2[j] += 1.0;
                    (objective(&x, &w2) - base) as f32
                })
                .collect();
            assert_close(grads.x.as_ref().unwrap(), &numeric_x, &format!("dx {shape:?}"));
            assert_close(grads.weight.as_ref().unwrap(), &numeric_w, &format!("dW {shape:?}"));
        }
    }

    /// The push network's head shape (C 64 -> 16, 7x7) at a small size: every copy of the direct
    /// kernels here agrees with im2col + GEMM.
    #[test]
    fn direct_and_gemm_paths_agree_on_a_head_shape() {
        let shape = SameConv { batch: 2, c_in: 64, c_out: 16, height: 20, width: 20, kernel: 7 };
        let x = values(shape.input_len(), 7);
        let weight = values(shape.weight_len(), 8);
        let bias = values(shape.c_out, 9);
        let g = values(shape.output_len(), 10);
        let scale = |v: &[f32]| v.iter().fold(0.0f32, |m, a| m.max(a.abs()));
        let close = |got: &[f32], want: &[f32], what: &str| {
            let tolerance = 1e-5 * scale(want);
            for (i, (a, b)) in got.iter().zip(want).enumerate() {
                assert!((a - b).abs() <= tolerance, "{what}[{i}]: {a} vs {b}");
            }
        };
        for copy in direct_copies_here() {
            close(&direct::forward_on(copy, &shape, &x, &weight, Some(&bias)), &shape.forward_gemm(&x, &weight, Some(&bias)), &format!("{copy:?} y"));
            close(&direct::weight_gradient_on(copy, &shape, &x, &g), &shape.weight_gradient_gemm(&x, &g), &format!("{copy:?} dW"));
            let transposed = SameConv { c_in: 16, c_out: 64, ..shape };
            let w2 = values(transposed.weight_len(), 11);
            let x2 = values(transposed.input_len(), 12);
            close(&direct::forward_on(copy, &transposed, &x2, &w2, None), &transposed.forward_gemm(&x2, &w2, None), &format!("{copy:?} dx path"));
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        for shape in [
            SameConv { batch: 3, c_in: 6, c_out: 4, height: 11, width: 9, kernel: 3 },
            SameConv { batch: 3, c_in: 8, c_out: 16, height: 37, width: 19, kernel: 7 },
        ] {
            same_results_for_any_thread_count(shape);
        }
    }

    fn same_results_for_any_thread_count(shape: SameConv) {
        let x = values(shape.input_len(), 1);
        let weight = values(shape.weight_len(), 2);
        let g = values(shape.output_len(), 3);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let grads = shape.backward(&x, &weight, &g, [true, true, true]);
                (
                    shape.forward(&x, &weight, None),
                    grads.x.unwrap(),
                    grads.weight.unwrap(),
                )
            })
        };
        let one = run(1);
        for threads in [2, 3] {
            let other = run(threads);
            assert!(
                one.0 == other.0 && one.1 == other.1 && one.2 == other.2,
                "{threads} threads differ from 1"
            );
        }
    }
}
