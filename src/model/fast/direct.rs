//! Direct stride-1 "same" convolution on AVX-512, for k x k kernels (k > 1) with a multiple of
//! 8 output channels: the forward pass (also the input gradient, through the flipped kernel) and
//! the weight gradient, with no patch matrix.
//!
//! The im2col + GEMM path moves k^2 copies of the input through memory and then has the GEMM
//! pack them again; for the push network's 7x7 heads (16 output channels, ~70% of its
//! arithmetic) that traffic, not the arithmetic, set the speed. Here each work item copies its
//! input rows once into a zero-padded tile, and the kernels vectorize along output pixels: the
//! forward pass keeps 8 output channels x `NB` 16-pixel vectors in registers and reads each
//! weight as a broadcast; the weight gradient keeps k x `CB` (kx, output channel) sums of
//! 16-pixel products in registers and reduces them once per row tile.
//!
//! Every sum runs in an order fixed by the shapes alone (items, vectors, channels), so results
//! are bit for bit the same for any thread count.
//!
//! The kernels are written once over a 16-lane vector type ([`Lanes`]) and compiled twice: on
//! AVX-512 registers ([`DirectCopy::Avx512`], what training runs where the CPU has AVX-512F) and
//! on plain arrays with a fused multiply-add per lane and the same reduction tree
//! ([`DirectCopy::Portable`]). Both do the same operations in the same order, so they agree bit
//! for bit; the portable copy lets any CPU test the kernels' tiling, masks and indexing, and an
//! AVX-512 CPU test its registers against it.

use rayon::prelude::*;

use super::conv::{sum_in_fixed_groups, written_by, SameConv, SharedOut};

/// Output channels per forward block (the `c_out % BLOCK == 0` requirement).
const BLOCK: usize = 8;
/// Lanes of one AVX-512 f32 vector.
const LANES: usize = 16;
/// Output rows per forward work item, at most; fewer when the batch is small so that one image
/// still spreads over the threads.
const FORWARD_ROWS: usize = 16;
/// Output rows per weight-gradient work item: each item's register sums are reduced once, so
/// it should hold enough pixels, and its dy block (rows x width x CB) should stay in L1.
const GRADIENT_ROWS: usize = 16;
/// Items per call the forward tiling aims for.
const TARGET_ITEMS: usize = 16;

thread_local! {
    /// Each worker's padded input tile, kept across calls.
    static TILE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Which compiled copy of the direct kernels runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DirectCopy {
    /// AVX-512 registers: needs a CPU with AVX-512F ([`available`]).
    Avx512,
    /// Plain arrays, on any CPU (slow: for tests and reference).
    Portable,
}

/// 16 f32 lanes and the operations the kernels use on them. The methods are unsafe because the
/// AVX-512 copy may only run on a CPU that has it and every pointer must hold 16 values (or the
/// masked lanes).
trait Lanes: Copy {
    unsafe fn zero() -> Self;
    unsafe fn splat(value: f32) -> Self;
    unsafe fn load(at: *const f32) -> Self;
    /// The lanes of `mask` from `at`, zero elsewhere; only those lanes are read.
    unsafe fn load_masked(mask: u16, at: *const f32) -> Self;
    /// a * b + c per lane, rounded once.
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self;
    /// Writes the lanes of `mask` to `at`; only those lanes are written.
    unsafe fn store_masked(self, mask: u16, at: *mut f32);
    /// The sum of the lanes: lanes i + 8, then i + 4, then i + 2, then the two left.
    unsafe fn sum(self) -> f32;
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx512Lanes(std::arch::x86_64::__m512);

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx512Lanes {
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self(std::arch::x86_64::_mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(value: f32) -> Self {
        Self(std::arch::x86_64::_mm512_set1_ps(value))
    }
    #[inline(always)]
    unsafe fn load(at: *const f32) -> Self {
        Self(std::arch::x86_64::_mm512_loadu_ps(at))
    }
    #[inline(always)]
    unsafe fn load_masked(mask: u16, at: *const f32) -> Self {
        Self(std::arch::x86_64::_mm512_maskz_loadu_ps(mask, at))
    }
    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        Self(std::arch::x86_64::_mm512_fmadd_ps(a.0, b.0, c.0))
    }
    #[inline(always)]
    unsafe fn store_masked(self, mask: u16, at: *mut f32) {
        std::arch::x86_64::_mm512_mask_storeu_ps(at, mask, self.0)
    }
    #[inline(always)]
    unsafe fn sum(self) -> f32 {
        std::arch::x86_64::_mm512_reduce_add_ps(self.0)
    }
}

#[derive(Clone, Copy)]
struct PortableLanes([f32; LANES]);

impl Lanes for PortableLanes {
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self([0.0; LANES])
    }
    #[inline(always)]
    unsafe fn splat(value: f32) -> Self {
        Self([value; LANES])
    }
    #[inline(always)]
    unsafe fn load(at: *const f32) -> Self {
        Self(std::ptr::read_unaligned(at as *const [f32; LANES]))
    }
    #[inline(always)]
    unsafe fn load_masked(mask: u16, at: *const f32) -> Self {
        let mut lanes = [0.0; LANES];
        for (i, lane) in lanes.iter_mut().enumerate() {
            if mask & (1 << i) != 0 {
                *lane = *at.add(i);
            }
        }
        Self(lanes)
    }
    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        let mut lanes = [0.0; LANES];
        for i in 0..LANES {
            lanes[i] = a.0[i].mul_add(b.0[i], c.0[i]);
        }
        Self(lanes)
    }
    #[inline(always)]
    unsafe fn store_masked(self, mask: u16, at: *mut f32) {
        for i in 0..LANES {
            if mask & (1 << i) != 0 {
                *at.add(i) = self.0[i];
            }
        }
    }
    #[inline(always)]
    unsafe fn sum(self) -> f32 {
        let a = self.0;
        let eight: [f32; 8] = std::array::from_fn(|i| a[i] + a[i + 8]);
        let four: [f32; 4] = std::array::from_fn(|i| eight[i] + eight[i + 4]);
        let two = [four[0] + four[2], four[1] + four[3]];
        two[0] + two[1]
    }
}

/// Whether this CPU runs the direct kernels (checked once).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the direct forward kernel handles `shape` on this CPU.
pub fn handles_forward(shape: &SameConv) -> bool {
    available() && fits_forward(shape)
}

/// Whether the direct forward kernel's tiling takes `shape` (on any copy).
pub fn fits_forward(shape: &SameConv) -> bool {
    shape.kernel > 1 && shape.c_out % BLOCK == 0 && shape.c_in > 0
}

/// Whether the direct weight-gradient kernel handles `shape` on this CPU.
pub fn handles_weight_gradient(shape: &SameConv) -> bool {
    available() && fits_weight_gradient(shape)
}

/// Whether the direct weight-gradient kernel's tiling takes `shape` (on any copy).
pub fn fits_weight_gradient(shape: &SameConv) -> bool {
    matches!(shape.kernel, 3 | 5 | 7) && shape.c_out % gradient_block(shape.kernel) == 0 && shape.c_in > 0
}

/// Whether `copy` can run on this CPU.
fn runs_here(copy: DirectCopy) -> bool {
    copy == DirectCopy::Portable || available()
}

/// Output channels per weight-gradient block: CB x k sums stay in 32 registers.
fn gradient_block(kernel: usize) -> usize {
    if kernel == 3 {
        8
    } else {
        4
    }
}

/// The zero-padded input rows of one item: `c_in` planes of `rows + 2 pad` rows, each
/// `stride` values wide, the input's columns starting at `pad`.
#[derive(Debug, Clone, Copy)]
struct Tile {
    rows: usize,
    stride: usize,
}

impl Tile {
    fn new(shape: &SameConv, rows: usize) -> Self {
        let pad = shape.kernel / 2;
        Self {
            rows: rows + 2 * pad,
            // Every 16-lane load of the last (partial) vector, shifted by up to 2 pad, stays inside.
            stride: shape.width.div_ceil(LANES) * LANES + 2 * pad,
        }
    }

    fn plane(&self) -> usize {
        self.rows * self.stride
    }

    /// Fills `buffer` with input rows `row0 - pad .. row0 + rows + pad` of `x_image`
    /// ([c_in, h, w]), zero outside the image.
    fn fill(&self, shape: &SameConv, x_image: &[f32], row0: usize, buffer: &mut Vec<f32>) {
        let (pad, h, w) = (shape.kernel / 2, shape.height, shape.width);
        let len = shape.c_in * self.plane();
        buffer.clear();
        buffer.resize(len, 0.0);
        for ci in 0..shape.c_in {
            let plane = &x_image[ci * h * w..(ci + 1) * h * w];
            let out = &mut buffer[ci * self.plane()..(ci + 1) * self.plane()];
            for r in 0..self.rows {
                let source = (row0 + r) as isize - pad as isize;
                if source < 0 || source >= h as isize {
                    continue;
                }
                let source = source as usize;
                out[r * self.stride + pad..][..w].copy_from_slice(&plane[source * w..][..w]);
            }
        }
    }
}

/// One 16-pixel vector of an item: output row `row` (relative to the item), first column
/// `col`, and the mask of its valid lanes.
#[derive(Debug, Clone, Copy)]
struct Vector {
    row: usize,
    col: usize,
    mask: u16,
}

fn vectors(width: usize, rows: usize) -> Vec<Vector> {
    let mut list = Vec::with_capacity(rows * width.div_ceil(LANES));
    for row in 0..rows {
        for col in (0..width).step_by(LANES) {
            let valid = (width - col).min(LANES);
            let mask = if valid == LANES { u16::MAX } else { (1u16 << valid) - 1 };
            list.push(Vector { row, col, mask });
        }
    }
    list
}

/// (image, first row, rows) of every work item.
fn items(shape: &SameConv, max_rows: usize, target_items: usize) -> Vec<(usize, usize, usize)> {
    let tiles_wanted = target_items.div_ceil(shape.batch.max(1));
    let rows = shape.height.div_ceil(tiles_wanted).clamp(1, max_rows);
    let mut list = Vec::new();
    for image in 0..shape.batch {
        for row0 in (0..shape.height).step_by(rows) {
            list.push((image, row0, rows.min(shape.height - row0)));
        }
    }
    list
}

/// weight [c_out, c_in, k, k] as [c_out / 8][c_in][k][k][8], so that one block's broadcasts are
/// read in order.
fn pack_weight(shape: &SameConv, weight: &[f32]) -> Vec<f32> {
    let kk = shape.kernel * shape.kernel;
    let mut packed = vec![0.0f32; weight.len()];
    for co in 0..shape.c_out {
        let (block, lane) = (co / BLOCK, co % BLOCK);
        for ci in 0..shape.c_in {
            for tap in 0..kk {
                packed[((block * shape.c_in + ci) * kk + tap) * BLOCK + lane] =
                    weight[(co * shape.c_in + ci) * kk + tap];
            }
        }
    }
    packed
}

/// y = conv(x, weight) + bias, as `SameConv::forward` (the caller checked the lengths and
/// `handles_forward`).
pub fn forward(shape: &SameConv, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    forward_on(DirectCopy::Avx512, shape, x, weight, bias)
}

/// [`forward`] on the given copy of the kernels.
pub fn forward_on(copy: DirectCopy, shape: &SameConv, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    assert!(fits_forward(shape) && runs_here(copy), "direct forward ({copy:?}) cannot run {shape:?} here");
    let packed = pack_weight(shape, weight);
    let plane = shape.height * shape.width;
    let image_len = shape.c_in * plane;
    let work = items(shape, FORWARD_ROWS, TARGET_ITEMS);
    // SAFETY: the items tile every (image, row) once and each writes all c_out channels of its
    // rows (every valid lane of every vector), reading none of the output.
    unsafe {
        written_by(shape.output_len(), |y| {
            let y = SharedOut(y);
            work.par_iter().for_each(|&(image, row0, rows)| {
                let y = y;
                TILE.with_borrow_mut(|buffer| {
                    let tile = Tile::new(shape, rows);
                    tile.fill(shape, &x[image * image_len..][..image_len], row0, buffer);
                    let list = vectors(shape.width, rows);
                    let out = y.0.add(image * shape.c_out * plane + row0 * shape.width);
                    forward_item(copy, shape, &tile, buffer, &packed, bias, &list, out);
                })
            })
        })
    }
}

/// # Safety
/// `out` points at (channel 0, first row) of the item in an NCHW output with `c_out` channels
/// and room for all its vectors; `buffer` holds the item's filled tile; `copy` runs here.
#[allow(clippy::too_many_arguments)]
unsafe fn forward_item(
    copy: DirectCopy,
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    list: &[Vector],
    out: *mut f32,
) {
    match copy {
        #[cfg(target_arch = "x86_64")]
        DirectCopy::Avx512 => super::with_avx512(|| forward_blocks::<Avx512Lanes>(shape, tile, buffer, packed, bias, list, out)),
        #[cfg(not(target_arch = "x86_64"))]
        DirectCopy::Avx512 => unreachable!("the AVX-512 copy only runs where `available()`"),
        DirectCopy::Portable => forward_blocks::<PortableLanes>(shape, tile, buffer, packed, bias, list, out),
    }
}

/// Every block of 8 output channels of an item, its vectors three at a time.
#[inline(always)]
unsafe fn forward_blocks<V: Lanes>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    list: &[Vector],
    out: *mut f32,
) {
    let plane = shape.height * shape.width;
    let block_len = shape.c_in * shape.kernel * shape.kernel * BLOCK;
    for block in 0..shape.c_out / BLOCK {
        let weights = packed[block * block_len..][..block_len].as_ptr();
        let mut b = [0.0f32; BLOCK];
        if let Some(bias) = bias {
            b.copy_from_slice(&bias[block * BLOCK..][..BLOCK]);
        }
        let out = out.add(block * BLOCK * plane);
        let mut groups = list.chunks_exact(3);
        for group in &mut groups {
            forward_group::<V, 3>(shape, tile, buffer, weights, b, group, out);
        }
        match groups.remainder() {
            [] => {}
            [one] => forward_group::<V, 1>(shape, tile, buffer, weights, b, &[*one], out),
            rest => forward_group::<V, 2>(shape, tile, buffer, weights, b, rest, out),
        }
    }
}

/// 8 output channels x NB vectors: for every input channel and tap, NB shifted loads of the
/// tile and 8 weight broadcasts feed 8 x NB fused multiply-adds.
#[inline(always)]
unsafe fn forward_group<V: Lanes, const NB: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    weights: *const f32,
    bias: [f32; BLOCK],
    group: &[Vector],
    out: *mut f32,
) {
    let (k, stride, tile_plane) = (shape.kernel, tile.stride, tile.plane());
    let plane = shape.height * shape.width;
    let base = buffer.as_ptr();
    let mut starts = [base; NB];
    for n in 0..NB {
        starts[n] = base.add(group[n].row * stride + group[n].col);
    }
    let mut acc = [[V::zero(); NB]; BLOCK];
    for c in 0..BLOCK {
        for n in 0..NB {
            acc[c][n] = V::splat(bias[c]);
        }
    }
    let mut w = weights;
    for ci in 0..shape.c_in {
        for ky in 0..k {
            let offset = ci * tile_plane + ky * stride;
            for kx in 0..k {
                let mut xv = [V::zero(); NB];
                for n in 0..NB {
                    xv[n] = V::load(starts[n].add(offset + kx));
                }
                for c in 0..BLOCK {
                    let wv = V::splat(*w.add(c));
                    for n in 0..NB {
                        acc[c][n] = V::mul_add(wv, xv[n], acc[c][n]);
                    }
                }
                w = w.add(BLOCK);
            }
        }
    }
    for c in 0..BLOCK {
        for n in 0..NB {
            let at = out.add(c * plane + group[n].row * shape.width + group[n].col);
            acc[c][n].store_masked(group[n].mask, at);
        }
    }
}

/// dW = sum over pixels of dy * (the shifted input), as `SameConv`'s weight gradient (the
/// caller checked the lengths and `handles_weight_gradient`).
pub fn weight_gradient(shape: &SameConv, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
    weight_gradient_on(DirectCopy::Avx512, shape, x, grad_y)
}

/// [`weight_gradient`] on the given copy of the kernels.
pub fn weight_gradient_on(copy: DirectCopy, shape: &SameConv, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
    assert!(
        fits_weight_gradient(shape) && runs_here(copy),
        "direct weight gradient ({copy:?}) cannot run {shape:?} here"
    );
    let plane = shape.height * shape.width;
    let image_len = shape.c_in * plane;
    let work = items(shape, GRADIENT_ROWS, 1);
    sum_in_fixed_groups(&work, shape.weight_len(), |group, partial| {
        TILE.with_borrow_mut(|buffer| {
            for &(image, row0, rows) in group {
                let tile = Tile::new(shape, rows);
                tile.fill(shape, &x[image * image_len..][..image_len], row0, buffer);
                let list = vectors(shape.width, rows);
                let dy = &grad_y[image * shape.c_out * plane + row0 * shape.width..];
                // SAFETY: dy holds all c_out channels of the item's rows from this offset.
                unsafe { weight_item(copy, shape, &tile, buffer, dy, &list, partial) };
            }
        })
    })
}

/// # Safety
/// `dy` starts at (channel 0, first row) of the item in an NCHW gradient with `c_out` channels;
/// `copy` runs here.
unsafe fn weight_item(
    copy: DirectCopy,
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
) {
    match copy {
        #[cfg(target_arch = "x86_64")]
        DirectCopy::Avx512 => super::with_avx512(|| weight_kernel::<Avx512Lanes>(shape, tile, buffer, dy, list, partial)),
        #[cfg(not(target_arch = "x86_64"))]
        DirectCopy::Avx512 => unreachable!("the AVX-512 copy only runs where `available()`"),
        DirectCopy::Portable => weight_kernel::<PortableLanes>(shape, tile, buffer, dy, list, partial),
    }
}

#[inline(always)]
unsafe fn weight_kernel<V: Lanes>(shape: &SameConv, tile: &Tile, buffer: &[f32], dy: &[f32], list: &[Vector], partial: &mut [f32]) {
    match shape.kernel {
        3 => weight_blocks::<V, 3, 8>(shape, tile, buffer, dy, list, partial),
        5 => weight_blocks::<V, 5, 4>(shape, tile, buffer, dy, list, partial),
        _ => weight_blocks::<V, 7, 4>(shape, tile, buffer, dy, list, partial),
    }
}

/// For each block of CB output channels, input channel and kernel row: K x CB vector sums over
/// the item's pixels of dy[c] * tile[ci, row + ky, col + kx .. + 16], reduced into `partial`.
#[inline(always)]
unsafe fn weight_blocks<V: Lanes, const K: usize, const CB: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
) {
    let (stride, tile_plane) = (tile.stride, tile.plane());
    let plane = shape.height * shape.width;
    let base = buffer.as_ptr();
    let dy = dy.as_ptr();
    for block in 0..shape.c_out / CB {
        let dy_block = dy.add(block * CB * plane);
        for ci in 0..shape.c_in {
            for ky in 0..K {
                let rows = base.add(ci * tile_plane + ky * stride);
                let mut acc = [[V::zero(); K]; CB];
                for v in list {
                    let x_at = rows.add(v.row * stride + v.col);
                    let mut xv = [V::zero(); K];
                    for kx in 0..K {
                        xv[kx] = V::load(x_at.add(kx));
                    }
                    let dy_at = dy_block.add(v.row * shape.width + v.col);
                    for c in 0..CB {
                        let g = V::load_masked(v.mask, dy_at.add(c * plane));
                        for kx in 0..K {
                            acc[c][kx] = V::mul_add(g, xv[kx], acc[c][kx]);
                        }
                    }
                }
                for c in 0..CB {
                    let co = block * CB + c;
                    let at = ((co * shape.c_in + ci) * K + ky) * K;
                    for kx in 0..K {
                        partial[at + kx] += acc[c][kx].sum();
                    }
                }
            }
        }
    }
}
