//! Direct stride-1 "same" convolution for every kernel size and channel count of the push
//! network: the forward pass (also the input gradient, through the flipped kernel) and the
//! weight gradient, with no patch matrix.
//!
//! The im2col + GEMM path moves k^2 copies of the input through memory and then has the GEMM
//! pack them again; for the push network's 7x7 heads (16 output channels, ~70% of its
//! arithmetic) that traffic, not the arithmetic, set the speed. Here each work item copies its
//! input rows once into a zero-padded tile (or, for a 1x1 layer over small planes of whole
//! vectors, reads them where they are), and the kernels vectorize along output pixels: the
//! forward pass keeps 8 output channels x `NB` 16-pixel vectors in registers and reads each
//! weight as a broadcast (output channels past a multiple of 8 run as zero weights and are not
//! stored); the weight gradient keeps k x `CB` (kx, output channel) sums of 16-pixel products in
//! registers and reduces them once per row tile.
//!
//! Every sum runs in an order fixed by the shapes alone (items, vectors, channels), so results
//! are bit for bit the same for any thread count; the register blocking (8, `NB`, `CB`) changes
//! which sums are in flight, never the order of one sum.
//!
//! The kernels are written once over a 16-lane vector type ([`Lanes`]) and compiled for
//! AVX-512 registers and for plain arrays with a fused multiply-add per lane; the AVX2 copy
//! ([`avx2`]) runs the same sums on 8-lane halves with register blocks sized for AVX2's sixteen
//! registers (the 16-lane blocking would keep most of its accumulators on the stack). All do the
//! same operations in the same order with the same reduction tree, so they agree bit for bit,
//! and a result does not depend on the CPU.

use rayon::prelude::*;

use super::conv::{add_partials, fixed_groups, sum_in_fixed_groups, written_by, SameConv, SharedOut};

#[cfg(target_arch = "x86_64")]
mod avx2;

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
/// L1 bytes that one pass of the forward kernel's input rows may take ([`forward_pass_inputs`]).
const FORWARD_PASS_BYTES: usize = 32 * 1024;
/// Items per call the forward tiling aims for.
const TARGET_ITEMS: usize = 16;
/// The largest plane (64 x 64) whose rows a tile reads in place ([`Tile::in_place`]).
const IN_PLACE_PLANE: usize = 64 * 64;

thread_local! {
    /// Each worker's padded input tile, kept across calls.
    static TILE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

pub use super::path::KernelPath;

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
    /// The [`Lanes::sum`] of each of four vectors, each with the same additions in the same order.
    #[inline(always)]
    unsafe fn sum4(vectors: [Self; 4]) -> [f32; 4] {
        vectors.map(|v| v.sum())
    }
}

/// `partial[at(i)] += sum of vectors[i]` for every vector, four at a time through
/// [`Lanes::sum4`] (the weight gradient's register sums of one item, reduced once).
#[inline(always)]
unsafe fn add_sums<V: Lanes>(vectors: &[V], partial: &mut [f32], at: impl Fn(usize) -> usize) {
    let mut quads = vectors.chunks_exact(4);
    let mut i = 0;
    for quad in &mut quads {
        let sums = V::sum4([quad[0], quad[1], quad[2], quad[3]]);
        for (j, sum) in sums.into_iter().enumerate() {
            partial[at(i + j)] += sum;
        }
        i += 4;
    }
    for v in quads.remainder() {
        partial[at(i)] += v.sum();
        i += 1;
    }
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
    /// The four reductions side by side, one register operation serving all four at each step:
    /// the 256-bit halves, then the 128-bit quarters, then pairs within each quarter, then the
    /// two left. Each sum's lanes meet in [`Lanes::sum`]'s order (an f32 addition gives the same
    /// bits either way round).
    #[inline(always)]
    unsafe fn sum4(vectors: [Self; 4]) -> [f32; 4] {
        use std::arch::x86_64::*;
        let [a, b, c, d] = vectors.map(|v| v.0);
        // [a lanes 0-7 + 8-15, b the same], [c, d].
        let ab = _mm512_add_ps(_mm512_shuffle_f32x4::<0x44>(a, b), _mm512_shuffle_f32x4::<0xEE>(a, b));
        let cd = _mm512_add_ps(_mm512_shuffle_f32x4::<0x44>(c, d), _mm512_shuffle_f32x4::<0xEE>(c, d));
        // One quarter per vector: lanes i + (i + 4) of its eight.
        let four = _mm512_add_ps(_mm512_shuffle_f32x4::<0x88>(ab, cd), _mm512_shuffle_f32x4::<0xDD>(ab, cd));
        // Within each quarter: lanes 0 + 2 and 1 + 3, then those two.
        let two = _mm512_add_ps(four, _mm512_permute_ps::<0x4E>(four));
        let one = _mm512_add_ps(two, _mm512_permute_ps::<0xB1>(two));
        let mut lanes = [0.0f32; 16];
        _mm512_storeu_ps(lanes.as_mut_ptr(), one);
        [lanes[0], lanes[4], lanes[8], lanes[12]]
    }
}

/// 16 lanes as two AVX2 registers: lanes 0-7 and 8-15.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx2Lanes(std::arch::x86_64::__m256, std::arch::x86_64::__m256);

/// The AVX2 lane masks (all bits set where `mask` has its bit) of lanes 0-7 and 8-15.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn avx2_masks(mask: u16) -> (std::arch::x86_64::__m256i, std::arch::x86_64::__m256i) {
    use std::arch::x86_64::*;
    let bits = _mm256_set1_epi32(mask as i32);
    let low = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let high = _mm256_setr_epi32(256, 512, 1024, 2048, 4096, 8192, 16384, 32768);
    (
        _mm256_cmpeq_epi32(_mm256_and_si256(bits, low), low),
        _mm256_cmpeq_epi32(_mm256_and_si256(bits, high), high),
    )
}

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx2Lanes {
    #[inline(always)]
    unsafe fn zero() -> Self {
        use std::arch::x86_64::*;
        Self(_mm256_setzero_ps(), _mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn splat(value: f32) -> Self {
        use std::arch::x86_64::*;
        Self(_mm256_set1_ps(value), _mm256_set1_ps(value))
    }
    #[inline(always)]
    unsafe fn load(at: *const f32) -> Self {
        use std::arch::x86_64::*;
        Self(_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8)))
    }
    #[inline(always)]
    unsafe fn load_masked(mask: u16, at: *const f32) -> Self {
        use std::arch::x86_64::*;
        let (low, high) = avx2_masks(mask);
        Self(_mm256_maskload_ps(at, low), _mm256_maskload_ps(at.add(8), high))
    }
    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        use std::arch::x86_64::*;
        Self(_mm256_fmadd_ps(a.0, b.0, c.0), _mm256_fmadd_ps(a.1, b.1, c.1))
    }
    #[inline(always)]
    unsafe fn store_masked(self, mask: u16, at: *mut f32) {
        use std::arch::x86_64::*;
        let (low, high) = avx2_masks(mask);
        _mm256_maskstore_ps(at, low, self.0);
        _mm256_maskstore_ps(at.add(8), high, self.1);
    }
    #[inline(always)]
    unsafe fn sum(self) -> f32 {
        use std::arch::x86_64::*;
        // Lanes i + 8, then i + 4, then i + 2, then the two left: the tree of the other copies.
        let eight = _mm256_add_ps(self.0, self.1);
        let four = _mm_add_ps(_mm256_castps256_ps128(eight), _mm256_extractf128_ps(eight, 1));
        let two = _mm_add_ps(four, _mm_movehl_ps(four, four));
        _mm_cvtss_f32(_mm_add_ss(two, _mm_shuffle_ps(two, two, 1)))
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

/// Whether the direct forward kernel's tiling takes `shape`: any odd kernel, any channels.
pub fn fits_forward(shape: &SameConv) -> bool {
    shape.kernel % 2 == 1 && shape.c_out > 0 && shape.c_in > 0
}

/// Whether the direct weight-gradient kernel takes `shape`: any odd kernel, any channels.
pub fn fits_weight_gradient(shape: &SameConv) -> bool {
    fits_forward(shape)
}

/// Output channels per weight-gradient block: CB x k sums stay in the registers (for a 1x1
/// kernel, CB x [`GRADIENT_INPUTS_1X1`]). A 7x7 block of 3 takes 21 sums, 7 shifted inputs and
/// a dy vector, 29 of AVX-512's 32 registers; a block of 4 would keep some of its 28 sums on the
/// stack, stored and reloaded for every vector.
fn gradient_block(kernel: usize) -> usize {
    match kernel {
        1 => 8,
        3 | 5 => 4,
        _ => 3,
    }
}

/// The zero-padded input rows of one item: `c_in` planes of `rows + 2 pad` rows, each
/// `stride` values wide, the input's columns starting at `pad`, one plane every `plane` values.
#[derive(Debug, Clone, Copy)]
struct Tile {
    rows: usize,
    stride: usize,
    plane: usize,
}

impl Tile {
    fn new(shape: &SameConv, rows: usize) -> Self {
        let pad = shape.kernel / 2;
        let rows = rows + 2 * pad;
        // Every 16-lane load of the last (partial) vector, shifted by up to 2 pad, stays inside.
        let stride = shape.width.div_ceil(LANES) * LANES + 2 * pad;
        Self { rows, stride, plane: rows * stride }
    }

    /// The item's rows read in place from the image ([c_in, h, w]), where they already are the
    /// tile: a 1x1 kernel (no padding) over rows of whole 16-lane vectors, on planes of at most
    /// [`IN_PLACE_PLANE`] values. Most of the layers at the quick network's full resolution are
    /// such, and the copy would be all of their tile's cost; on larger planes an item's rows of
    /// every channel lie too far apart, and the copy's contiguous tile reads faster.
    fn in_place(shape: &SameConv, rows: usize) -> Option<Self> {
        let plane = shape.height * shape.width;
        (shape.kernel == 1 && shape.width % LANES == 0 && plane <= IN_PLACE_PLANE).then_some(Self {
            rows,
            stride: shape.width,
            plane,
        })
    }

    /// The tile of the item whose first row is `row0` in `x_image` ([c_in, h, w]): the image
    /// itself from that row when the rows can be read in place, else `buffer` filled.
    fn of<'a>(shape: &SameConv, rows: usize, x_image: &'a [f32], row0: usize, buffer: &'a mut Vec<f32>) -> (Self, &'a [f32]) {
        match Self::in_place(shape, rows) {
            Some(tile) => (tile, &x_image[row0 * shape.width..]),
            None => {
                let tile = Self::new(shape, rows);
                tile.fill(shape, x_image, row0, buffer);
                (tile, buffer.as_slice())
            }
        }
    }

    /// Fills `buffer` with input rows `row0 - pad .. row0 + rows + pad` of `x_image`
    /// ([c_in, h, w]), zero outside the image.
    fn fill(&self, shape: &SameConv, x_image: &[f32], row0: usize, buffer: &mut Vec<f32>) {
        let (pad, h, w) = (shape.kernel / 2, shape.height, shape.width);
        let len = shape.c_in * self.plane;
        buffer.clear();
        buffer.resize(len, 0.0);
        for ci in 0..shape.c_in {
            let plane = &x_image[ci * h * w..(ci + 1) * h * w];
            let out = &mut buffer[ci * self.plane..(ci + 1) * self.plane];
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

/// weight [c_out, c_in, k, k] as [ceil(c_out / 8)][c_in][k][k][8], zero past c_out, so that
/// one block's broadcasts are read in order.
fn pack_weight(shape: &SameConv, weight: &[f32]) -> Vec<f32> {
    let kk = shape.kernel * shape.kernel;
    let blocks = shape.c_out.div_ceil(BLOCK);
    let mut packed = vec![0.0f32; blocks * BLOCK * shape.c_in * kk];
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
    forward_on(super::path::kernel_path(), shape, x, weight, bias)
}

/// [`forward`] on the given copy of the kernels.
pub fn forward_on(copy: KernelPath, shape: &SameConv, x: &[f32], weight: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    assert!(fits_forward(shape) && copy.runs_here(), "direct forward ({copy:?}) cannot run {shape:?} here");
    let packed = pack_weight(shape, weight);
    let work = items(shape, FORWARD_ROWS, TARGET_ITEMS);
    // SAFETY: the items tile every (image, row) once and each writes all c_out channels of its
    // rows (every valid lane of every vector), reading none of the output.
    unsafe {
        written_by(shape.output_len(), |y| {
            let y = SharedOut(y);
            work.par_iter().for_each(|&item| forward_one(copy, shape, x, &packed, bias, item, y))
        })
    }
}

/// One forward work item: output rows `row0..row0 + rows` of `image`, every channel.
///
/// # Safety
/// `y` points at the NCHW output of `shape`, whose item rows no other thread touches; `copy`
/// runs here; `packed` is [`pack_weight`]'s.
unsafe fn forward_one(
    copy: KernelPath,
    shape: &SameConv,
    x: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    (image, row0, rows): (usize, usize, usize),
    y: SharedOut,
) {
    let plane = shape.height * shape.width;
    let image_len = shape.c_in * plane;
    TILE.with_borrow_mut(|buffer| {
        let (tile, input) = Tile::of(shape, rows, &x[image * image_len..][..image_len], row0, buffer);
        let list = vectors(shape.width, rows);
        let out = y.0.add(image * shape.c_out * plane + row0 * shape.width);
        forward_item(copy, shape, &tile, input, packed, bias, &list, out);
    })
}

/// Whether [`backward_on`] takes `shape`: the direct forward kernel runs its input gradient and the
/// direct weight-gradient kernel its weight gradient.
pub fn fits_backward(shape: &SameConv) -> bool {
    fits_forward(&shape.transposed()) && fits_weight_gradient(shape)
}

/// One unit of a backward pass's work: a group of the weight gradient's items, an item of the
/// input gradient's convolution, or one output channel's bias gradient.
#[derive(Debug, Clone, Copy)]
enum BackwardItem {
    WeightGroup(usize),
    Input(usize),
    Bias(usize),
}

/// What one [`BackwardItem`] gives back: a weight group's partial sums, a bias channel's sum, or
/// nothing (an input item writes its rows of dx in place).
enum BackwardPart {
    Partial(Vec<f32>),
    Sum(f32),
    Written,
}

/// The input gradient (when `flipped`, the kernel [`SameConv::backward`] convolves dy with, is
/// given), the weight gradient (when `want_weight`) and the bias gradient (when `bias_channel`
/// gives it channel by channel) of `shape`, on the kernel copy `copy`.
///
/// Each is computed as on its own (the input gradient as [`forward`] of dy, the weight gradient
/// as [`weight_gradient`], with the same groups summed in the same order), so the bits are the
/// same; but all their work items go to one parallel loop, split down to single items. Run side
/// by side as three loops, each split into a few large pieces, a thread that finished its own
/// loop's pieces found none left to take in the others and waited.
pub fn backward_on(
    copy: KernelPath,
    shape: &SameConv,
    x: &[f32],
    grad_y: &[f32],
    flipped: Option<&[f32]>,
    want_weight: bool,
    bias_channel: Option<&(dyn Fn(usize) -> f32 + Sync)>,
) -> [Option<Vec<f32>>; 3] {
    let transposed = shape.transposed();
    assert!(fits_backward(shape) && copy.runs_here(), "direct backward ({copy:?}) cannot run {shape:?} here");
    let packed = flipped.map(|flipped| pack_weight(&transposed, flipped));
    let input_work = if flipped.is_some() { items(&transposed, FORWARD_ROWS, TARGET_ITEMS) } else { Vec::new() };
    let weight_work = if want_weight { items(shape, GRADIENT_ROWS, 1) } else { Vec::new() };
    let groups: Vec<&[(usize, usize, usize)]> = fixed_groups(&weight_work).collect();
    let biases = if bias_channel.is_some() { shape.c_out } else { 0 };
    // The weight groups first: the largest pieces start while the rest can still be split.
    let work: Vec<BackwardItem> = (0..groups.len())
        .map(BackwardItem::WeightGroup)
        .chain((0..input_work.len()).map(BackwardItem::Input))
        .chain((0..biases).map(BackwardItem::Bias))
        .collect();
    let run = |dx: Option<(SharedOut, &[f32])>| -> Vec<BackwardPart> {
        work.par_iter()
            .with_max_len(1)
            .map(|&item| match (item, dx, bias_channel) {
                (BackwardItem::WeightGroup(group), _, _) => {
                    let mut partial = vec![0.0f32; shape.weight_len()];
                    weight_group(copy, shape, x, grad_y, groups[group], &mut partial);
                    BackwardPart::Partial(partial)
                }
                (BackwardItem::Input(index), Some((dx, packed)), _) => {
                    // SAFETY: the input items tile every (image, row) of dx once, as in `forward`.
                    unsafe { forward_one(copy, &transposed, grad_y, packed, None, input_work[index], dx) };
                    BackwardPart::Written
                }
                (BackwardItem::Bias(co), _, Some(bias_channel)) => BackwardPart::Sum(bias_channel(co)),
                (BackwardItem::Input(_) | BackwardItem::Bias(_), _, _) => {
                    unreachable!("input items are made only with dx, bias items only with their sums")
                }
            })
            .collect()
    };
    let mut results = Vec::new();
    let dx = packed.as_deref().map(|packed| {
        // SAFETY: the input items write every value of dx (see `forward`) and read none of it.
        unsafe { written_by(transposed.output_len(), |dx| results = run(Some((SharedOut(dx), packed)))) }
    });
    if dx.is_none() {
        results = run(None);
    }
    let partials = results.iter().filter_map(|part| match part {
        BackwardPart::Partial(partial) => Some(partial.as_slice()),
        _ => None,
    });
    let weight = want_weight.then(|| add_partials(partials, shape.weight_len()));
    let sums = results.iter().filter_map(|part| match part {
        BackwardPart::Sum(sum) => Some(*sum),
        _ => None,
    });
    let bias = bias_channel.map(|_| sums.collect());
    [dx, weight, bias]
}

/// # Safety
/// `out` points at (channel 0, first row) of the item in an NCHW output with `c_out` channels
/// and room for all its vectors; `buffer` holds the item's filled tile; `copy` runs here.
#[allow(clippy::too_many_arguments)]
unsafe fn forward_item(
    copy: KernelPath,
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
        KernelPath::Avx512 => forward_blocks_avx512(shape, tile, buffer, packed, bias, list, out),
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => avx2::forward_blocks(shape, tile, buffer, packed, bias, list, out),
        #[cfg(not(target_arch = "x86_64"))]
        KernelPath::Avx512 | KernelPath::Avx2 => unreachable!("only the portable copy runs off x86-64"),
        KernelPath::Portable => forward_blocks::<PortableLanes>(shape, tile, buffer, packed, bias, list, out),
    }
}

// One function per instruction set, compiled with its features, into which the generic kernel
// (`#[inline(always)]`) and its intrinsics inline. (A closure handed to a target-feature function
// is inlined into it only while it is small; out of line, every intrinsic becomes a call.) The
// AVX2 copy's own kernels ([`avx2`]) are compiled with its features where they are defined.

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn forward_blocks_avx512(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    list: &[Vector],
    out: *mut f32,
) {
    forward_blocks::<Avx512Lanes>(shape, tile, buffer, packed, bias, list, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn weight_kernel_avx512(shape: &SameConv, tile: &Tile, buffer: &[f32], dy: &[f32], list: &[Vector], partial: &mut [f32]) {
    weight_kernel::<Avx512Lanes>(shape, tile, buffer, dy, list, partial)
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
    let tap_len = shape.kernel * shape.kernel * BLOCK;
    let block_len = shape.c_in * tap_len;
    let pass = forward_pass_inputs(shape);
    for block in 0..shape.c_out.div_ceil(BLOCK) {
        let weights = packed[block * block_len..][..block_len].as_ptr();
        let channels = (shape.c_out - block * BLOCK).min(BLOCK);
        let mut b = [0.0f32; BLOCK];
        if let Some(bias) = bias {
            b[..channels].copy_from_slice(&bias[block * BLOCK..][..channels]);
        }
        let out = out.add(block * BLOCK * plane);
        for first in (0..shape.c_in).step_by(pass) {
            let inputs = first..(first + pass).min(shape.c_in);
            let weights = weights.add(first * tap_len);
            let mut groups = list.chunks_exact(3);
            for group in &mut groups {
                forward_group::<V, 3>(shape, tile, buffer, weights, b, channels, group, inputs.clone(), out);
            }
            match groups.remainder() {
                [] => {}
                [one] => forward_group::<V, 1>(shape, tile, buffer, weights, b, channels, &[*one], inputs, out),
                rest => forward_group::<V, 2>(shape, tile, buffer, weights, b, channels, rest, inputs, out),
            }
        }
    }
}

/// Input channels per pass of the forward kernel over an item. One group of vectors reads
/// `kernel` rows of every input channel of its pass; when those rows outgrow L1 (wide maps with
/// many channels), the next group's overlapping rows come back from L2, so the channels are taken
/// in passes whose rows fit, in equal parts. The sums carry over between passes through the
/// output, stored and reloaded exactly, so every output adds its terms in the same order
/// whatever the pass size.
pub(crate) fn forward_pass_inputs(shape: &SameConv) -> usize {
    // A group's three vectors and the kernel's overhang span this many 64-byte lines of a row
    // (16 values each), one more when the row does not start on a line.
    let group_lines = (3 * LANES + shape.kernel - 1).div_ceil(16) + 1;
    let per_channel = shape.kernel * group_lines * 64;
    let most = (FORWARD_PASS_BYTES / per_channel).max(1);
    let passes = shape.c_in.div_ceil(most);
    shape.c_in.div_ceil(passes.max(1)).max(1)
}

/// 8 output channels x NB vectors: for every input channel and tap, NB shifted loads of the
/// tile and 8 weight broadcasts feed 8 x NB fused multiply-adds; the first `channels` of the 8
/// are stored.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_group<V: Lanes, const NB: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    weights: *const f32,
    bias: [f32; BLOCK],
    channels: usize,
    group: &[Vector],
    inputs: std::ops::Range<usize>,
    out: *mut f32,
) {
    let (k, stride, tile_plane) = (shape.kernel, tile.stride, tile.plane);
    let plane = shape.height * shape.width;
    let base = buffer.as_ptr();
    let mut starts = [base; NB];
    for n in 0..NB {
        starts[n] = base.add(group[n].row * stride + group[n].col);
    }
    // Where vector v of output channel c lies: the earlier passes' sums are read back from where
    // they were stored.
    let output_at = |c: usize, v: &Vector| out.add(c * plane + v.row * shape.width + v.col);
    let mut acc = [[V::zero(); NB]; BLOCK];
    if inputs.start == 0 {
        for c in 0..BLOCK {
            for n in 0..NB {
                acc[c][n] = V::splat(bias[c]);
            }
        }
    } else {
        // The sums of the earlier passes, which this group stored.
        for c in 0..channels {
            for n in 0..NB {
                acc[c][n] = V::load_masked(group[n].mask, output_at(c, &group[n]));
            }
        }
    }
    let mut w = weights;
    for ci in inputs {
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
    for c in 0..channels {
        for n in 0..NB {
            acc[c][n].store_masked(group[n].mask, output_at(c, &group[n]));
        }
    }
}

/// dW = sum over pixels of dy * (the shifted input), as `SameConv`'s weight gradient (the
/// caller checked the lengths and `handles_weight_gradient`).
pub fn weight_gradient(shape: &SameConv, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
    weight_gradient_on(super::path::kernel_path(), shape, x, grad_y)
}

/// [`weight_gradient`] on the given copy of the kernels.
pub fn weight_gradient_on(copy: KernelPath, shape: &SameConv, x: &[f32], grad_y: &[f32]) -> Vec<f32> {
    assert!(
        fits_weight_gradient(shape) && copy.runs_here(),
        "direct weight gradient ({copy:?}) cannot run {shape:?} here"
    );
    let work = items(shape, GRADIENT_ROWS, 1);
    sum_in_fixed_groups(&work, shape.weight_len(), |group, partial| weight_group(copy, shape, x, grad_y, group, partial))
}

/// One group of the weight gradient's items, accumulated into `partial` item by item (`copy`
/// runs here; the caller checked).
fn weight_group(copy: KernelPath, shape: &SameConv, x: &[f32], grad_y: &[f32], group: &[(usize, usize, usize)], partial: &mut [f32]) {
    let plane = shape.height * shape.width;
    let image_len = shape.c_in * plane;
    TILE.with_borrow_mut(|buffer| {
        for &(image, row0, rows) in group {
            let (tile, input) = Tile::of(shape, rows, &x[image * image_len..][..image_len], row0, buffer);
            let list = vectors(shape.width, rows);
            let dy = &grad_y[image * shape.c_out * plane + row0 * shape.width..];
            // SAFETY: dy holds all c_out channels of the item's rows from this offset.
            unsafe { weight_item(copy, shape, &tile, input, dy, &list, partial) };
        }
    })
}

/// # Safety
/// `dy` starts at (channel 0, first row) of the item in an NCHW gradient with `c_out` channels;
/// `copy` runs here.
unsafe fn weight_item(
    copy: KernelPath,
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
) {
    match copy {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => weight_kernel_avx512(shape, tile, buffer, dy, list, partial),
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => avx2::weight_kernel(shape, tile, buffer, dy, list, partial),
        #[cfg(not(target_arch = "x86_64"))]
        KernelPath::Avx512 | KernelPath::Avx2 => unreachable!("only the portable copy runs off x86-64"),
        KernelPath::Portable => weight_kernel::<PortableLanes>(shape, tile, buffer, dy, list, partial),
    }
}

#[inline(always)]
unsafe fn weight_kernel<V: Lanes>(shape: &SameConv, tile: &Tile, buffer: &[f32], dy: &[f32], list: &[Vector], partial: &mut [f32]) {
    // Whole blocks of CB channels, then the channels left one at a time: each (co, ci, ky, kx)
    // sum is the same chain of multiply-adds either way.
    let blocked = shape.c_out / gradient_block(shape.kernel) * gradient_block(shape.kernel);
    match shape.kernel {
        1 => {
            weight_blocks_1x1::<V, 8, GRADIENT_INPUTS_1X1>(shape, tile, buffer, dy, list, partial, 0..blocked);
            weight_blocks::<V, 1, 1>(shape, tile, buffer, dy, list, partial, blocked..shape.c_out);
        }
        3 => {
            weight_blocks::<V, 3, 4>(shape, tile, buffer, dy, list, partial, 0..blocked);
            weight_blocks::<V, 3, 1>(shape, tile, buffer, dy, list, partial, blocked..shape.c_out);
        }
        5 => {
            weight_blocks::<V, 5, 4>(shape, tile, buffer, dy, list, partial, 0..blocked);
            weight_blocks::<V, 5, 1>(shape, tile, buffer, dy, list, partial, blocked..shape.c_out);
        }
        7 => {
            weight_blocks::<V, 7, 3>(shape, tile, buffer, dy, list, partial, 0..blocked);
            weight_blocks::<V, 7, 1>(shape, tile, buffer, dy, list, partial, blocked..shape.c_out);
        }
        _ => weight_any_kernel::<V>(shape, tile, buffer, dy, list, partial),
    }
}

/// The weight gradient for a kernel size without a register-blocked copy (9 and up), one sum at
/// a time: each (co, ci, ky, kx) sum is the same chain of multiply-adds over the item's vectors
/// as in [`weight_blocks`], so the result does not depend on which of the two ran.
#[inline(always)]
unsafe fn weight_any_kernel<V: Lanes>(shape: &SameConv, tile: &Tile, buffer: &[f32], dy: &[f32], list: &[Vector], partial: &mut [f32]) {
    let (k, stride, tile_plane) = (shape.kernel, tile.stride, tile.plane);
    let plane = shape.height * shape.width;
    let (base, dy) = (buffer.as_ptr(), dy.as_ptr());
    for co in 0..shape.c_out {
        for ci in 0..shape.c_in {
            for ky in 0..k {
                let rows = base.add(ci * tile_plane + ky * stride);
                for kx in 0..k {
                    let mut acc = V::zero();
                    for v in list {
                        let g = V::load_masked(v.mask, dy.add(co * plane + v.row * shape.width + v.col));
                        acc = V::mul_add(g, V::load(rows.add(v.row * stride + v.col + kx)), acc);
                    }
                    partial[((co * shape.c_in + ci) * k + ky) * k + kx] += acc.sum();
                }
            }
        }
    }
}

/// Input channels per 1x1 weight-gradient block: 8 output x 3 input channels of sums take 24
/// registers, and each pixel vector costs 8 + 3 loads for 24 multiply-adds (a block of 16
/// output channels x 1 input channel loads 17 vectors for 16, and its 16 rows of dy outgrow the
/// first-level cache).
const GRADIENT_INPUTS_1X1: usize = 3;

/// The 1x1 weight gradient for the blocks of CB output channels in `channels` (a multiple of CB
/// long), CI input channels at a time (the input channels left after the last whole group run
/// one by one): CB x CI vector sums over the item's pixels of dy[co] * x[ci], reduced into
/// `partial`. Each (co, ci) sum is the same chain of multiply-adds over the item's vectors as in
/// [`weight_blocks`], so the blocking changes no bit.
#[inline(always)]
unsafe fn weight_blocks_1x1<V: Lanes, const CB: usize, const CI: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
    channels: std::ops::Range<usize>,
) {
    let grouped = shape.c_in / CI * CI;
    for first in channels.step_by(CB) {
        for ci in (0..grouped).step_by(CI) {
            inputs_1x1::<V, CB, CI>(shape, tile, buffer, dy, list, partial, first, ci);
        }
        for ci in grouped..shape.c_in {
            inputs_1x1::<V, CB, 1>(shape, tile, buffer, dy, list, partial, first, ci);
        }
    }
}

/// Output channels `first .. first + CB` x input channels `first_in .. first_in + CI` of a 1x1
/// weight gradient over one item.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn inputs_1x1<V: Lanes, const CB: usize, const CI: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
    first: usize,
    first_in: usize,
) {
    let plane = shape.height * shape.width;
    let rows = buffer.as_ptr().add(first_in * tile.plane);
    let acc = item_sums::<V, CI, CB>(shape, tile, rows, tile.plane, dy.as_ptr().add(first * plane), list);
    for c in 0..CB {
        for j in 0..CI {
            partial[(first + c) * shape.c_in + first_in + j] += acc[c][j].sum();
        }
    }
}

/// CB x N vector sums over the item's vectors of dy[c] * x[n], where x[n] of a vector is read
/// `tap_stride * n` values after its place in the tile rows at `rows`: the shifts of one kernel
/// row (`tap_stride` 1, N = k) or the input planes of a 1x1 group (`tap_stride` the tile's plane).
/// dy_block points at (the block's first channel, the item's first row).
#[inline(always)]
unsafe fn item_sums<V: Lanes, const N: usize, const CB: usize>(
    shape: &SameConv,
    tile: &Tile,
    rows: *const f32,
    tap_stride: usize,
    dy_block: *const f32,
    list: &[Vector],
) -> [[V; N]; CB] {
    let plane = shape.height * shape.width;
    let mut acc = [[V::zero(); N]; CB];
    // The list's vectors row by row, a row's whole vectors and then its partial one: the list's
    // order, with no per-vector loads of its positions and masks in the loop.
    let (whole, partial_lanes) = (shape.width / LANES, shape.width % LANES);
    let rows_here = list.len() / shape.width.div_ceil(LANES);
    for row in 0..rows_here {
        let x_row = rows.add(row * tile.stride);
        let dy_row = dy_block.add(row * shape.width);
        for j in 0..whole {
            accumulate::<V, N, CB, false>(&mut acc, x_row.add(j * LANES), tap_stride, dy_row.add(j * LANES), plane, u16::MAX);
        }
        if partial_lanes > 0 {
            let mask = (1u16 << partial_lanes) - 1;
            accumulate::<V, N, CB, true>(&mut acc, x_row.add(whole * LANES), tap_stride, dy_row.add(whole * LANES), plane, mask);
        }
    }
    acc
}

/// One vector's terms of [`item_sums`]: `acc[c][n] += dy[c] * x[n]`, dy read under `mask` when
/// `MASKED` (a row's partial last vector).
#[inline(always)]
unsafe fn accumulate<V: Lanes, const N: usize, const CB: usize, const MASKED: bool>(
    acc: &mut [[V; N]; CB],
    x_at: *const f32,
    tap_stride: usize,
    dy_at: *const f32,
    plane: usize,
    mask: u16,
) {
    let mut xv = [V::zero(); N];
    for n in 0..N {
        xv[n] = V::load(x_at.add(n * tap_stride));
    }
    for c in 0..CB {
        let g = if MASKED { V::load_masked(mask, dy_at.add(c * plane)) } else { V::load(dy_at.add(c * plane)) };
        for n in 0..N {
            acc[c][n] = V::mul_add(g, xv[n], acc[c][n]);
        }
    }
}

/// For each block of CB output channels in `channels` (a multiple of CB long), input channel and
/// kernel row: K x CB vector sums over the item's pixels of dy[c] * tile[ci, row + ky,
/// col + kx .. + 16], reduced into `partial`.
#[inline(always)]
unsafe fn weight_blocks<V: Lanes, const K: usize, const CB: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
    channels: std::ops::Range<usize>,
) {
    let (stride, tile_plane) = (tile.stride, tile.plane);
    let plane = shape.height * shape.width;
    let base = buffer.as_ptr();
    let dy = dy.as_ptr();
    for first in channels.step_by(CB) {
        let dy_block = dy.add(first * plane);
        for ci in 0..shape.c_in {
            for ky in 0..K {
                let rows = base.add(ci * tile_plane + ky * stride);
                let acc = item_sums::<V, K, CB>(shape, tile, rows, 1, dy_block, list);
                let at = ((first * shape.c_in + ci) * K + ky) * K;
                if K <= 5 {
                    // Four reductions at a time pay where an item has few vectors per sum (the
                    // small maps); the 7x7 blocks' 28 sums run as fast one by one.
                    add_sums(acc.as_flattened(), partial, |i| at + (i / K) * shape.c_in * K * K + i % K);
                } else {
                    for c in 0..CB {
                        for kx in 0..K {
                            partial[at + c * shape.c_in * K * K + kx] += acc[c][kx].sum();
                        }
                    }
                }
            }
        }
    }
}
