//! The hourglass's resampling, forward and backward, on contiguous NCHW f32 slices: 2x2 max
//! pooling with stride 2, and x2 bilinear upsampling with aligned corners.
//!
//! Burn Flex runs both single-threaded (pooling as a 3D pool); here planes run in parallel, and
//! each plane's gradient is accumulated in a fixed order, so results do not depend on threads.

use rayon::prelude::*;

/// `planes` maps of `height` x `width` (planes = batch * channels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Planes {
    pub planes: usize,
    pub height: usize,
    pub width: usize,
}

/// One output row of the 2x2 max pool: `y[c]` the largest of `top[2c]`, `top[2c + 1]`,
/// `bottom[2c]`, `bottom[2c + 1]` and `winner[c]` its place among them (the first on ties; a NaN
/// only when all four are).
fn pool_row(top: &[f32], bottom: &[f32], y: &mut [f32], winner: &mut [u8]) {
    for c in 0..y.len() {
        let candidates = [top[2 * c], top[2 * c + 1], bottom[2 * c], bottom[2 * c + 1]];
        let mut best = 0;
        for (i, &v) in candidates.iter().enumerate().skip(1) {
            if v > candidates[best] || (candidates[best].is_nan() && !v.is_nan()) {
                best = i;
            }
        }
        y[c] = candidates[best];
        winner[c] = best as u8;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// [`super::pool_row`] 16 outputs at a time, with the same comparisons in the same order.
    ///
    /// # Safety
    /// The CPU must support AVX-512F; `top` and `bottom` hold `2 * y.len()` values and `winner`
    /// `y.len()`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pool_row(top: &[f32], bottom: &[f32], y: &mut [f32], winner: &mut [u8]) {
        let (even, odd) = (
            _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30),
            _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31),
        );
        let mut c = 0;
        while c < y.len() {
            let outputs = (y.len() - c).min(16);
            let inputs = 2 * outputs;
            let (low, high) = (mask(inputs.min(16)), mask(inputs.saturating_sub(16)));
            // The two 16-value halves of 32 inputs, split into their even and odd columns.
            let pair = |row: &[f32]| {
                let at = row.as_ptr().add(2 * c);
                let (a, b) = (_mm512_maskz_loadu_ps(low, at), _mm512_maskz_loadu_ps(high, at.add(16)));
                (_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b))
            };
            let ((c0, c1), (c2, c3)) = (pair(top), pair(bottom));
            let mut best = c0;
            let mut place = _mm512_setzero_si512();
            for (i, v) in [(1, c1), (2, c2), (3, c3)] {
                let greater = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, best);
                let over_nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(best, best) & _mm512_cmp_ps_mask::<_CMP_ORD_Q>(v, v);
                let take = greater | over_nan;
                best = _mm512_mask_mov_ps(best, take, v);
                place = _mm512_mask_mov_epi32(place, take, _mm512_set1_epi32(i));
            }
            let out = mask(outputs);
            _mm512_mask_storeu_ps(y.as_mut_ptr().add(c), out, best);
            _mm512_mask_cvtepi32_storeu_epi8(winner.as_mut_ptr().add(c) as *mut i8, out, place);
            c += outputs;
        }
    }

    fn mask(lanes: usize) -> __mmask16 {
        if lanes >= 16 { u16::MAX } else { (1u16 << lanes) - 1 }
    }
}

impl Planes {
    fn plane(&self) -> usize {
        self.height * self.width
    }

    fn len(&self) -> usize {
        self.planes * self.plane()
    }

    /// y = 2x2 max pool (floor of odd sizes) and, per output, which of its four inputs won
    /// (row-major; the first on ties).
    pub fn max_pool2x2(&self, x: &[f32]) -> (Vec<f32>, Vec<u8>) {
        assert_eq!(x.len(), self.len(), "max pool input length for {self:?}");
        let (oh, ow) = (self.height / 2, self.width / 2);
        let mut y = vec![0.0f32; self.planes * oh * ow];
        let mut winner = vec![0u8; self.planes * oh * ow];
        if oh * ow == 0 {
            return (y, winner);
        }
        #[cfg(target_arch = "x86_64")]
        let vector_rows = super::path::kernel_path() == super::path::KernelPath::Avx512;
        y.par_chunks_mut(oh * ow)
            .zip(winner.par_chunks_mut(oh * ow))
            .zip(x.par_chunks(self.plane()))
            .for_each(|((y, winner), x)| {
                for r in 0..oh {
                    let (top, bottom) = (&x[2 * r * self.width..][..2 * ow], &x[(2 * r + 1) * self.width..][..2 * ow]);
                    let (y, winner) = (&mut y[r * ow..][..ow], &mut winner[r * ow..][..ow]);
                    #[cfg(target_arch = "x86_64")]
                    if vector_rows {
                        // SAFETY: the AVX-512 path is selected only on a CPU that has AVX-512F.
                        unsafe { avx512::pool_row(top, bottom, y, winner) };
                        continue;
                    }
                    pool_row(top, bottom, y, winner);
                }
            });
        (y, winner)
    }

    /// The input gradient of `max_pool2x2`: each output's gradient goes to its winner.
    pub fn max_pool2x2_backward(&self, grad_y: &[f32], winner: &[u8]) -> Vec<f32> {
        let (oh, ow) = (self.height / 2, self.width / 2);
        assert!(grad_y.len() == self.planes * oh * ow && winner.len() == grad_y.len(), "max pool gradient length for {self:?}");
        let mut dx = vec![0.0f32; self.len()];
        if oh * ow == 0 {
            return dx;
        }
        dx.par_chunks_mut(self.plane())
            .zip(grad_y.par_chunks(oh * ow).zip(winner.par_chunks(oh * ow)))
            .for_each(|(dx, (g, winner))| {
                for r in 0..oh {
                    for c in 0..ow {
                        let w = winner[r * ow + c] as usize;
                        dx[(2 * r + w / 2) * self.width + 2 * c + w % 2] = g[r * ow + c];
                    }
                }
            });
        dx
    }

    /// Source index and weight of the upper neighbour for each of `2n` aligned-corner outputs.
    fn taps(n: usize) -> Vec<(usize, usize, f32)> {
        let out = 2 * n;
        (0..out)
            .map(|o| {
                if n == 1 {
                    return (0, 0, 0.0);
                }
                let source = o as f64 * (n - 1) as f64 / (out - 1) as f64;
                let low = (source.floor() as usize).min(n - 1);
                let high = (low + 1).min(n - 1);
                (low, high, (source - low as f64) as f32)
            })
            .collect()
    }

    /// x2 bilinear upsampling with aligned corners: [planes, h, w] -> [planes, 2h, 2w].
    ///
    /// Each output is `upper + (lower - upper) * fr`, where `upper` and `lower` interpolate the
    /// two source rows along the columns, `row[c0] + (row[c1] - row[c0]) * fc`. That column
    /// interpolation depends on the source row and the output column only, so it is computed
    /// once per source row (not once for each of the two or so output rows that read it) and
    /// the rows are then blended as whole vectors: the same operations on the same values as
    /// per output, so the same bits.
    pub fn upsample2x(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.len(), "upsample input length for {self:?}");
        let (rows, cols) = (Self::taps(self.height), Taps::of(self.width));
        let (oh, ow) = (2 * self.height, 2 * self.width);
        let mut y = vec![0.0f32; self.planes * oh * ow];
        y.par_chunks_mut(oh * ow).zip(x.par_chunks(self.plane())).for_each(|(y, x)| {
            super::vectorized(|| {
                let mut across = vec![0.0f32; self.height * ow];
                for (source, out) in x.chunks_exact(self.width).zip(across.chunks_exact_mut(ow)) {
                    cols.interpolate(source, out);
                }
                for (r, &(r0, r1, fr)) in rows.iter().enumerate() {
                    let (upper, lower) = (&across[r0 * ow..][..ow], &across[r1 * ow..][..ow]);
                    for ((y, &upper), &lower) in y[r * ow..][..ow].iter_mut().zip(upper).zip(lower) {
                        *y = upper + (lower - upper) * fr;
                    }
                }
            })
        });
        y
    }

    /// The input gradient of `upsample2x`.
    pub fn upsample2x_backward(&self, grad_y: &[f32]) -> Vec<f32> {
        let (rows, cols) = (Self::taps(self.height), Self::taps(self.width));
        let (oh, ow) = (2 * self.height, 2 * self.width);
        assert_eq!(grad_y.len(), self.planes * oh * ow, "upsample gradient length for {self:?}");
        let mut dx = vec![0.0f32; self.len()];
        dx.par_chunks_mut(self.plane()).zip(grad_y.par_chunks(oh * ow)).for_each(|(dx, g)| {
            for (r, &(r0, r1, fr)) in rows.iter().enumerate() {
                for (c, &(c0, c1, fc)) in cols.iter().enumerate() {
                    let v = g[r * ow + c];
                    dx[r0 * self.width + c0] += v * (1.0 - fr) * (1.0 - fc);
                    dx[r0 * self.width + c1] += v * (1.0 - fr) * fc;
                    dx[r1 * self.width + c0] += v * fr * (1.0 - fc);
                    dx[r1 * self.width + c1] += v * fr * fc;
                }
            }
        });
        dx
    }
}

/// The column taps of the upsampling, as separate arrays for vector loads.
struct Taps {
    low: Vec<u32>,
    high: Vec<u32>,
    weight: Vec<f32>,
    /// The source width every index is below.
    width: usize,
}

impl Taps {
    fn of(width: usize) -> Self {
        let taps = Planes::taps(width);
        assert!(taps.iter().all(|&(low, high, _)| low < width && high < width), "taps outside the row");
        Self {
            low: taps.iter().map(|t| t.0 as u32).collect(),
            high: taps.iter().map(|t| t.1 as u32).collect(),
            weight: taps.iter().map(|t| t.2).collect(),
            width,
        }
    }

    /// `out[c] = row[low] + (row[high] - row[low]) * weight` for every output column.
    #[inline(always)]
    fn interpolate(&self, row: &[f32], out: &mut [f32]) {
        assert!(row.len() == self.width && out.len() == self.weight.len(), "interpolation lengths");
        for (c, out) in out.iter_mut().enumerate() {
            // SAFETY: `of` checked every index against the width, and `row` has that width.
            let (low, high) = unsafe {
                (*row.get_unchecked(*self.low.get_unchecked(c) as usize), *row.get_unchecked(*self.high.get_unchecked(c) as usize))
            };
            *out = low + (high - low) * self.weight[c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The upsampling as it was first written, one output at a time: the reference for the
    /// row passes' bits.
    fn upsample_per_output(planes: &Planes, x: &[f32]) -> Vec<f32> {
        let (rows, cols) = (Planes::taps(planes.height), Planes::taps(planes.width));
        let (oh, ow) = (2 * planes.height, 2 * planes.width);
        let mut y = vec![0.0f32; planes.planes * oh * ow];
        for (y, x) in y.chunks_mut(oh * ow).zip(x.chunks(planes.plane())) {
            for (r, &(r0, r1, fr)) in rows.iter().enumerate() {
                let (top, bottom) = (&x[r0 * planes.width..][..planes.width], &x[r1 * planes.width..][..planes.width]);
                for (c, &(c0, c1, fc)) in cols.iter().enumerate() {
                    let upper = top[c0] + (top[c1] - top[c0]) * fc;
                    let lower = bottom[c0] + (bottom[c1] - bottom[c0]) * fc;
                    y[r * ow + c] = upper + (lower - upper) * fr;
                }
            }
        }
        y
    }

    /// The row passes give the per-output loop's bits on maps of every size from 1 to 9 and the
    /// hourglass's 12, 24, 28 and 56, with signed zeros, subnormals and infinities among the
    /// values (and NaNs, compared as NaN: which NaN an operation returns when both operands are
    /// NaN is not ours to fix).
    #[test]
    fn the_upsampling_row_passes_equal_the_per_output_loop_bit_for_bit() {
        let special = [0.0, -0.0, 1e-40, -3.5e-39, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 1.0];
        let mut state = 2463534242u32;
        let sizes = [1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 24, 28, 56];
        let bits = |v: &[f32]| v.iter().map(|v| if v.is_nan() { u32::MAX } else { v.to_bits() }).collect::<Vec<_>>();
        for (i, &height) in sizes.iter().enumerate() {
            for &width in &sizes[i.saturating_sub(2)..(i + 3).min(sizes.len())] {
                for round in 0..3 {
                    let planes = Planes { planes: 3, height, width };
                    let mut draw = |len: usize| -> Vec<f32> {
                        (0..len)
                            .map(|_| {
                                state ^= state << 13;
                                state ^= state >> 17;
                                state ^= state << 5;
                                match round {
                                    0 => (state % 2001) as f32 / 1000.0 - 1.0,
                                    1 if state % 7 == 0 => special[(state >> 8) as usize % special.len()],
                                    _ => f32::from_bits(0x3f80_0000 | (state >> 9)) - 1.5,
                                }
                            })
                            .collect()
                    };
                    let x = draw(planes.len());
                    assert_eq!(bits(&planes.upsample2x(&x)), bits(&upsample_per_output(&planes, &x)), "{planes:?} round {round}");
                }
            }
        }
    }

    #[test]
    fn upsampling_keeps_corners_and_interpolates_linearly() {
        let planes = Planes { planes: 1, height: 2, width: 3 };
        let x = [0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        let y = planes.upsample2x(&x);
        assert_eq!(y.len(), 4 * 6);
        assert_eq!((y[0], y[5], y[18], y[23]), (0.0, 2.0, 10.0, 12.0));
        // A linear ramp stays a linear ramp.
        for r in 0..4 {
            for c in 0..6 {
                let want = 10.0 * r as f32 / 3.0 + 2.0 * c as f32 / 5.0;
                assert!((y[r * 6 + c] - want).abs() < 1e-5, "({r}, {c}): {} vs {want}", y[r * 6 + c]);
            }
        }
    }

    #[test]
    fn upsampling_backward_is_the_adjoint() {
        // <up(x), g> == <x, up^T(g)> for any x, g.
        let planes = Planes { planes: 2, height: 3, width: 5 };
        let x: Vec<f32> = (0..planes.len()).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        let g: Vec<f32> = (0..4 * planes.len()).map(|i| ((i * 104729) % 11) as f32 - 5.0).collect();
        let terms = |a: &[f32], b: &[f32]| -> (f64, f64) {
            a.iter().zip(b).fold((0.0, 0.0), |(sum, size), (u, v)| (sum + *u as f64 * *v as f64, size + (*u as f64 * *v as f64).abs()))
        };
        let (lhs, lhs_size) = terms(&planes.upsample2x(&x), &g);
        let (rhs, rhs_size) = terms(&x, &planes.upsample2x_backward(&g));
        // Integer data: the only rounding is each f32 output of up and up^T (two interpolation
        // terms, each rounded once: at most 2 ulps, 2 x 2^-23 of its size) and the f64 sums (none
        // that matters), so the sides differ by at most that much of their terms' sizes.
        let bound = 2.0 * f32::EPSILON as f64 * (lhs_size + rhs_size);
        assert!((lhs - rhs).abs() <= bound, "{lhs} vs {rhs} (bound {bound})");
    }

    /// The AVX-512 row gives the scalar row's values (bits) and winners, on rows of every length up
    /// to three vectors and a part, with ties, NaNs, signed zeros and infinities among the values.
    #[test]
    fn the_vector_pooling_row_is_the_scalar_one() {
        #[cfg(target_arch = "x86_64")]
        {
            if !std::arch::is_x86_feature_detected!("avx512f") {
                println!("no AVX-512F on this CPU: the vector row is not tested here");
                return;
            }
            let special = [f32::NAN, 0.0, -0.0, 1.0, 1.0, f32::INFINITY, f32::NEG_INFINITY, -2.5];
            let mut state = 12345u32;
            for outputs in 1..=53 {
                for round in 0..20 {
                    let mut draw = || {
                        state ^= state << 13;
                        state ^= state >> 17;
                        state ^= state << 5;
                        if round % 2 == 0 { special[(state % 8) as usize] } else { (state % 5) as f32 - 2.0 }
                    };
                    let top: Vec<f32> = (0..2 * outputs).map(|_| draw()).collect();
                    let bottom: Vec<f32> = (0..2 * outputs).map(|_| draw()).collect();
                    let (mut y_scalar, mut w_scalar) = (vec![0.0f32; outputs], vec![0u8; outputs]);
                    let (mut y_vector, mut w_vector) = (vec![7.0f32; outputs], vec![9u8; outputs]);
                    pool_row(&top, &bottom, &mut y_scalar, &mut w_scalar);
                    // SAFETY: the CPU has AVX-512F (checked above); the lengths fit.
                    unsafe { avx512::pool_row(&top, &bottom, &mut y_vector, &mut w_vector) };
                    let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&y_vector), bits(&y_scalar), "{outputs} outputs, round {round}: values");
                    assert_eq!(w_vector, w_scalar, "{outputs} outputs, round {round}: winners");
                }
            }
        }
    }

    #[test]
    fn max_pool_routes_the_gradient_to_the_winner() {
        let planes = Planes { planes: 1, height: 2, width: 4 };
        let x = [1.0, 5.0, 3.0, 3.0, 2.0, 0.0, 9.0, 3.0];
        let (y, winner) = planes.max_pool2x2(&x);
        assert_eq!(y, vec![5.0, 9.0]);
        assert_eq!(planes.max_pool2x2_backward(&[1.0, 2.0], &winner), vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0]);
    }
}
