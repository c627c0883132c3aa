//! The AVX2 copy of the direct kernels, blocked for AVX2's sixteen 8-lane registers.
//!
//! The generic kernels hold 8 output channels x 3 vectors of 16 lanes (forward) or K x CB sums
//! (weight gradient) in registers: 24-28 AVX-512 registers of 32, but twice as many AVX2
//! registers as there are, so most accumulators would live on the stack. Here every 16-lane
//! vector is split into its two 8-lane halves (a half with no valid lane is skipped), and the
//! blocks are sized to fit without spilling: 4 output channels x 2 halves forward, and
//! (K, CB) = (1, 8), (3, 2), (5, 1), (7, 1) for the weight gradient, whose low and high halves
//! run one after the other. (4 x 3 forward and (3, 4) use all sixteen registers, and the
//! compiler then keeps accumulators on the stack.)
//!
//! The bits are the generic kernels': each output value is the same chain of fused
//! multiply-adds over (input channel, ky, kx) from the same start, and each weight-gradient sum
//! keeps lane i's chain over the item's vectors in order (lanes 0-7 only ever meet low halves,
//! lanes 8-15 high halves) and is reduced by the same tree. A skipped half would only have
//! added masked (zero) dy lanes times tile values: with finite activations exact zeros, added to
//! sums that never hold -0, so nothing changes. (With a non-finite activation the copies could
//! differ in which weight-gradient entries are NaN; training stops on a non-finite loss.)

use std::arch::x86_64::*;

use super::{avx2_masks, weight_any_kernel, Avx2Lanes, Lanes, SameConv, Tile, Vector, BLOCK};

/// One 8-lane half of a 16-pixel vector: its output row (relative to the item), first column
/// and valid lanes.
#[derive(Debug, Clone, Copy)]
struct Half {
    row: usize,
    col: usize,
    mask: u8,
}

/// The halves of `list` that have a valid lane: the low halves (lanes 0-7) in the order of
/// `list`, then the high halves (lanes 8-15) in the same order, and where the high ones start.
fn halves(list: &[Vector]) -> (Vec<Half>, usize) {
    let mut all = Vec::with_capacity(2 * list.len());
    let low = |v: &Vector| ((v.mask & 0xff) as u8 != 0).then_some(Half { row: v.row, col: v.col, mask: v.mask as u8 });
    let high = |v: &Vector| ((v.mask >> 8) != 0).then_some(Half { row: v.row, col: v.col + 8, mask: (v.mask >> 8) as u8 });
    all.extend(list.iter().filter_map(low));
    let split = all.len();
    all.extend(list.iter().filter_map(high));
    (all, split)
}

#[inline(always)]
unsafe fn load_masked(mask: u8, at: *const f32) -> __m256 {
    if mask == u8::MAX {
        _mm256_loadu_ps(at)
    } else {
        _mm256_maskload_ps(at, avx2_masks(mask as u16).0)
    }
}

#[inline(always)]
unsafe fn store_masked(value: __m256, mask: u8, at: *mut f32) {
    if mask == u8::MAX {
        _mm256_storeu_ps(at, value)
    } else {
        _mm256_maskstore_ps(at, avx2_masks(mask as u16).0, value)
    }
}

/// Output channels per forward register block.
const QUAD: usize = 4;
/// Halves per forward register block: 4 x 2 sums, 2 inputs and a broadcast weight.
const FORWARD_HALVES: usize = 2;

/// The AVX2 [`super::forward_blocks`]: the same outputs, bit for bit.
///
/// # Safety
/// As [`super::forward_item`]; the CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn forward_blocks(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    list: &[Vector],
    out: *mut f32,
) {
    // Every output lane is its own sum, so the halves' order does not matter here.
    let (all, _) = halves(list);
    let plane = shape.height * shape.width;
    let block_len = shape.c_in * shape.kernel * shape.kernel * BLOCK;
    for block in 0..shape.c_out.div_ceil(BLOCK) {
        let channels = (shape.c_out - block * BLOCK).min(BLOCK);
        for quad in 0..channels.div_ceil(QUAD) {
            let first = quad * QUAD;
            let stored = (channels - first).min(QUAD);
            let mut b = [0.0f32; QUAD];
            if let Some(bias) = bias {
                b[..stored].copy_from_slice(&bias[block * BLOCK + first..][..stored]);
            }
            let weights = packed[block * block_len + first..].as_ptr();
            let out = out.add((block * BLOCK + first) * plane);
            let mut groups = all.chunks_exact(FORWARD_HALVES);
            for group in &mut groups {
                forward_group::<FORWARD_HALVES>(shape, tile, buffer, weights, b, stored, group, out);
            }
            if let [one] = groups.remainder() {
                forward_group::<1>(shape, tile, buffer, weights, b, stored, &[*one], out);
            }
        }
    }
}

/// 4 output channels (of a packed block of 8, from `weights`) x NH halves: the sums of
/// [`super::forward_group`] for those channels and lanes, in the same order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_group<const NH: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    weights: *const f32,
    bias: [f32; QUAD],
    stored: usize,
    group: &[Half],
    out: *mut f32,
) {
    let (k, stride, tile_plane) = (shape.kernel, tile.stride, tile.plane);
    let plane = shape.height * shape.width;
    let base = buffer.as_ptr();
    let mut starts = [base; NH];
    for n in 0..NH {
        starts[n] = base.add(group[n].row * stride + group[n].col);
    }
    let mut acc = [[_mm256_setzero_ps(); NH]; QUAD];
    for c in 0..QUAD {
        for n in 0..NH {
            acc[c][n] = _mm256_set1_ps(bias[c]);
        }
    }
    let mut w = weights;
    for ci in 0..shape.c_in {
        for ky in 0..k {
            let offset = ci * tile_plane + ky * stride;
            for kx in 0..k {
                let mut xv = [_mm256_setzero_ps(); NH];
                for n in 0..NH {
                    xv[n] = _mm256_loadu_ps(starts[n].add(offset + kx));
                }
                for c in 0..QUAD {
                    let wv = _mm256_broadcast_ss(&*w.add(c));
                    for n in 0..NH {
                        acc[c][n] = _mm256_fmadd_ps(wv, xv[n], acc[c][n]);
                    }
                }
                w = w.add(BLOCK);
            }
        }
    }
    for c in 0..stored {
        for n in 0..NH {
            let at = out.add(c * plane + group[n].row * shape.width + group[n].col);
            store_masked(acc[c][n], group[n].mask, at);
        }
    }
}

/// The AVX2 weight gradient of one item: the same sums as [`super::weight_kernel`], bit for
/// bit; kernels 1, 3, 5 and 7 blocked for AVX2, others as the generic unblocked copy.
///
/// # Safety
/// As [`super::weight_item`]; the CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn weight_kernel(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    list: &[Vector],
    partial: &mut [f32],
) {
    let (all, split) = halves(list);
    let (low, high) = all.split_at(split);
    let c_out = shape.c_out;
    macro_rules! blocked {
        ($k:literal, $cb:literal) => {{
            let blocked = c_out / $cb * $cb;
            weight_blocks::<$k, $cb>(shape, tile, buffer, dy, low, high, partial, 0..blocked);
            weight_blocks::<$k, 1>(shape, tile, buffer, dy, low, high, partial, blocked..c_out);
        }};
    }
    match shape.kernel {
        1 => blocked!(1, 8),
        3 => blocked!(3, 2),
        5 => blocked!(5, 1),
        7 => blocked!(7, 1),
        _ => weight_any_kernel::<Avx2Lanes>(shape, tile, buffer, dy, list, partial),
    }
}

/// K x CB sums of 8 lanes over `halves` (all low or all high) for channels `first..first + CB`,
/// input channel row pointer `rows`.
#[inline(always)]
unsafe fn half_sums<const K: usize, const CB: usize>(
    shape: &SameConv,
    stride: usize,
    rows: *const f32,
    dy_block: *const f32,
    halves: &[Half],
) -> [[__m256; K]; CB] {
    let plane = shape.height * shape.width;
    let mut acc = [[_mm256_setzero_ps(); K]; CB];
    for h in halves {
        let x_at = rows.add(h.row * stride + h.col);
        let mut xv = [_mm256_setzero_ps(); K];
        for kx in 0..K {
            xv[kx] = _mm256_loadu_ps(x_at.add(kx));
        }
        let dy_at = dy_block.add(h.row * shape.width + h.col);
        for c in 0..CB {
            let g = load_masked(h.mask, dy_at.add(c * plane));
            for kx in 0..K {
                acc[c][kx] = _mm256_fmadd_ps(g, xv[kx], acc[c][kx]);
            }
        }
    }
    acc
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn weight_blocks<const K: usize, const CB: usize>(
    shape: &SameConv,
    tile: &Tile,
    buffer: &[f32],
    dy: &[f32],
    low: &[Half],
    high: &[Half],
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
                let lows = half_sums::<K, CB>(shape, stride, rows, dy_block, low);
                let highs = half_sums::<K, CB>(shape, stride, rows, dy_block, high);
                for c in 0..CB {
                    let at = (((first + c) * shape.c_in + ci) * K + ky) * K;
                    for kx in 0..K {
                        // Lanes 0-7 and 8-15 as one vector, reduced by the other copies' tree.
                        partial[at + kx] += Avx2Lanes(lows[c][kx], highs[c][kx]).sum();
                    }
                }
            }
        }
    }
}
