//! The mask head's sigmoid and the cross-entropy's softplus term (forward and derivative) 16
//! values at a time on the AVX-512 kernel path, bit for bit the scalar functions of
//! [`elementwise`](super::elementwise), which compute exp and log with the `libm` crate.
//!
//! A vector lane runs `libm`'s `expf` and `logf` operation for operation (the same roundings in
//! the same order, no fused multiply-adds) on the inputs where those functions take their main
//! path: e^-|x| for |x| below 87.3 (where `expf`'s result is a normal number and needs one scaling
//! by 2^k) and log(1 + e^-|x|) on (1, 2]. Any other lane (NaN, larger |x|) is computed by the
//! scalar function. The other kernel paths run the scalar functions, so every path gives the same
//! bits; tests compare the two over a dense sample of all f32 values.

use std::mem::MaybeUninit;

use super::elementwise;

/// `expf`'s constants (`libm` 0.2, after FreeBSD's `e_expf.c`).
const LN2_HI: f32 = 6.9314575195e-01;
const LN2_LO: f32 = 1.4286067653e-06;
const INV_LN2: f32 = 1.4426950216e+00;
const P1: f32 = 1.6666625440e-1;
const P2: f32 = -2.7667332906e-3;

/// `logf`'s constants (`libm` 0.2, after FreeBSD's `e_logf.c`).
const LOG_LN2_HI: f32 = 6.9313812256e-01;
const LOG_LN2_LO: f32 = 9.0580006145e-06;
const LG1: f32 = 0.66666662693;
const LG2: f32 = 0.40000972152;
const LG3: f32 = 0.28498786688;
const LG4: f32 = 0.24279078841;

/// The functions of one value that [`apply`] computes (the softplus gradient, which also reads
/// the output gradient, is [`softplus_neg_abs_gradient`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Function {
    /// [`elementwise::sigmoid`].
    Sigmoid,
    /// [`elementwise::softplus_neg_abs`].
    SoftplusNegAbs,
}

impl Function {
    fn scalar(self, x: f32) -> f32 {
        match self {
            Function::Sigmoid => elementwise::sigmoid(x),
            Function::SoftplusNegAbs => elementwise::softplus_neg_abs(x),
        }
    }
}

/// `f` of every value of `x` into `out` (the same length), every slot written.
pub fn apply(f: Function, x: &[f32], out: &mut [MaybeUninit<f32>]) {
    assert_eq!(x.len(), out.len(), "transcendental map lengths");
    #[cfg(target_arch = "x86_64")]
    if super::path::kernel_path() == super::path::KernelPath::Avx512 {
        // SAFETY: the AVX-512 path is selected only on a CPU that has AVX-512F.
        unsafe { avx512::apply(f, x, out) };
        return;
    }
    // One loop per function, so that each inlines its function.
    fn each(x: &[f32], out: &mut [MaybeUninit<f32>], scalar: impl Fn(f32) -> f32) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(scalar(v));
        }
    }
    match f {
        Function::Sigmoid => each(x, out, elementwise::sigmoid),
        Function::SoftplusNegAbs => each(x, out, elementwise::softplus_neg_abs),
    }
}

/// g * softplus_neg_abs'(x) of every pair into `out`, as
/// `g * elementwise::softplus_neg_abs_derivative(x)`.
pub fn softplus_neg_abs_gradient(x: &[f32], g: &[f32], out: &mut [MaybeUninit<f32>]) {
    assert!(x.len() == out.len() && g.len() == out.len(), "transcendental map lengths");
    #[cfg(target_arch = "x86_64")]
    if super::path::kernel_path() == super::path::KernelPath::Avx512 {
        // SAFETY: as in `apply`.
        unsafe { avx512::softplus_neg_abs_gradient(x, g, out) };
        return;
    }
    for ((o, &v), &gv) in out.iter_mut().zip(x).zip(g) {
        o.write(gv * elementwise::softplus_neg_abs_derivative(v));
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::*;

    /// Bits of |x| at or above which (87.3, or NaN) `expf` leaves its main path.
    const EXP_LARGE: u32 = 0x42aeac50;
    /// |x| above 1.5 ln 2: k from the rounded quotient.
    const EXP_ROUNDED_K: u32 = 0x3f851592;
    /// |x| above 0.5 ln 2: k = -1 (x is negative here).
    const EXP_REDUCED: u32 = 0x3eb17218;
    /// |x| at or below 2^-14: `expf` returns 1 + x.
    const EXP_TINY: u32 = 0x39000000;

    /// (e^-|x| as `libm::expf(-x.abs())` computes it, the lanes where that value is exact).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn exp_neg_abs(x: __m512) -> (__m512, __mmask16) {
        let magnitude = _mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(0x7fff_ffff));
        let t = _mm512_castsi512_ps(_mm512_or_si512(magnitude, _mm512_set1_epi32(i32::MIN)));
        let main = _mm512_cmplt_epu32_mask(magnitude, _mm512_set1_epi32(EXP_LARGE as i32));
        let rounded = _mm512_cmpgt_epu32_mask(magnitude, _mm512_set1_epi32(EXP_ROUNDED_K as i32));
        let reduced = _mm512_cmpgt_epu32_mask(magnitude, _mm512_set1_epi32(EXP_REDUCED as i32));
        let tiny = _mm512_cmple_epu32_mask(magnitude, _mm512_set1_epi32(EXP_TINY as i32));
        // k = (INV_LN2 * t + HALF[sign]) as i32, truncated; t is negative, so HALF is -0.5.
        let quotient = _mm512_add_ps(_mm512_mul_ps(_mm512_set1_ps(INV_LN2), t), _mm512_set1_ps(-0.5));
        let k_rounded = _mm512_cvttps_epi32(quotient);
        let k = _mm512_mask_mov_epi32(_mm512_setzero_si512(), reduced, _mm512_set1_epi32(-1));
        let k = _mm512_mask_mov_epi32(k, rounded, k_rounded);
        let kf = _mm512_cvtepi32_ps(k);
        let hi_reduced = _mm512_sub_ps(t, _mm512_mul_ps(kf, _mm512_set1_ps(LN2_HI)));
        let lo_reduced = _mm512_mul_ps(kf, _mm512_set1_ps(LN2_LO));
        let hi = _mm512_mask_mov_ps(t, reduced, hi_reduced);
        let lo = _mm512_mask_mov_ps(_mm512_setzero_ps(), reduced, lo_reduced);
        let r = _mm512_mask_mov_ps(t, reduced, _mm512_sub_ps(hi_reduced, lo_reduced));
        let rr = _mm512_mul_ps(r, r);
        let c = _mm512_sub_ps(r, _mm512_mul_ps(rr, _mm512_add_ps(_mm512_set1_ps(P1), _mm512_mul_ps(rr, _mm512_set1_ps(P2)))));
        let quotient = _mm512_div_ps(_mm512_mul_ps(r, c), _mm512_sub_ps(_mm512_set1_ps(2.0), c));
        let y = _mm512_add_ps(_mm512_set1_ps(1.0), _mm512_add_ps(_mm512_sub_ps(quotient, lo), hi));
        // scalbnf(y, k) for k in [-126, 0]: one product with 2^k (2^0 = 1 leaves y as it is).
        let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(k, _mm512_set1_epi32(0x7f))));
        let y = _mm512_mul_ps(y, scale);
        let y = _mm512_mask_mov_ps(y, tiny, _mm512_add_ps(_mm512_set1_ps(1.0), t));
        (y, main)
    }

    /// log(s) as `libm::logf` computes it, for s in (1, 2] (a normal, positive, finite number
    /// other than 1).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn log_above_one(s: __m512) -> __m512 {
        let ix = _mm512_add_epi32(_mm512_castps_si512(s), _mm512_set1_epi32(0x3f80_0000 - 0x3f35_04f3));
        let k = _mm512_sub_epi32(_mm512_srli_epi32::<23>(ix), _mm512_set1_epi32(0x7f));
        let ix = _mm512_add_epi32(_mm512_and_si512(ix, _mm512_set1_epi32(0x007f_ffff)), _mm512_set1_epi32(0x3f35_04f3));
        let x = _mm512_castsi512_ps(ix);
        let f = _mm512_sub_ps(x, _mm512_set1_ps(1.0));
        let s = _mm512_div_ps(f, _mm512_add_ps(_mm512_set1_ps(2.0), f));
        let z = _mm512_mul_ps(s, s);
        let w = _mm512_mul_ps(z, z);
        let t1 = _mm512_mul_ps(w, _mm512_add_ps(_mm512_set1_ps(LG2), _mm512_mul_ps(w, _mm512_set1_ps(LG4))));
        let t2 = _mm512_mul_ps(z, _mm512_add_ps(_mm512_set1_ps(LG1), _mm512_mul_ps(w, _mm512_set1_ps(LG3))));
        let r = _mm512_add_ps(t2, t1);
        let hfsq = _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5), f), f);
        let dk = _mm512_cvtepi32_ps(k);
        // s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI, left to right.
        let sum = _mm512_add_ps(_mm512_mul_ps(s, _mm512_add_ps(hfsq, r)), _mm512_mul_ps(dk, _mm512_set1_ps(LOG_LN2_LO)));
        let sum = _mm512_add_ps(_mm512_sub_ps(sum, hfsq), f);
        _mm512_add_ps(sum, _mm512_mul_ps(dk, _mm512_set1_ps(LOG_LN2_HI)))
    }

    /// `f` of 16 values, with the lanes outside the main paths left to the caller (returned
    /// mask: the lanes computed here).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn function16(f: Function, x: __m512) -> (__m512, __mmask16) {
        let (e, main) = exp_neg_abs(x);
        let one = _mm512_set1_ps(1.0);
        match f {
            Function::Sigmoid => {
                // x >= 0: 1 / (1 + e^-x); else e^x / (1 + e^x); both exponentials are e^-|x|.
                let denominator = _mm512_add_ps(one, e);
                let positive = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_setzero_ps());
                let y = _mm512_mask_mov_ps(_mm512_div_ps(e, denominator), positive, _mm512_div_ps(one, denominator));
                (y, main)
            }
            Function::SoftplusNegAbs => {
                let s = _mm512_add_ps(e, one);
                let exactly_one = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(s, one);
                let y = _mm512_mask_mov_ps(log_above_one(s), exactly_one, _mm512_setzero_ps());
                (y, main)
            }
        }
    }

    /// Stores the 16 lanes of `y` at `out`, then overwrites those outside `done` with
    /// `scalar(lane)`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn store_with_fallback(y: __m512, done: __mmask16, out: &mut [MaybeUninit<f32>], scalar: impl Fn(usize) -> f32) {
        assert_eq!(out.len(), 16);
        _mm512_storeu_ps(out.as_mut_ptr().cast::<f32>(), y);
        let mut rest = !done;
        while rest != 0 {
            let lane = rest.trailing_zeros() as usize;
            out[lane].write(scalar(lane));
            rest &= rest - 1;
        }
    }

    /// [`super::apply`] on AVX-512.
    ///
    /// # Safety
    /// The CPU must support AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn apply(f: Function, x: &[f32], out: &mut [MaybeUninit<f32>]) {
        let (chunks, tail) = (x.chunks_exact(16), x.len() / 16 * 16);
        for (i, chunk) in chunks.enumerate() {
            let (y, done) = function16(f, _mm512_loadu_ps(chunk.as_ptr()));
            store_with_fallback(y, done, &mut out[i * 16..][..16], |lane| f.scalar(chunk[lane]));
        }
        for (o, &v) in out[tail..].iter_mut().zip(&x[tail..]) {
            o.write(f.scalar(v));
        }
    }

    /// [`super::softplus_neg_abs_gradient`] on AVX-512.
    ///
    /// # Safety
    /// The CPU must support AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn softplus_neg_abs_gradient(x: &[f32], g: &[f32], out: &mut [MaybeUninit<f32>]) {
        let scalar = |v: f32, gv: f32| gv * elementwise::softplus_neg_abs_derivative(v);
        let tail = x.len() / 16 * 16;
        for (i, (chunk, gradient)) in x.chunks_exact(16).zip(g.chunks_exact(16)).enumerate() {
            let xv = _mm512_loadu_ps(chunk.as_ptr());
            let (e, main) = exp_neg_abs(xv);
            let slope = _mm512_div_ps(e, _mm512_add_ps(_mm512_set1_ps(1.0), e));
            // -slope where x > 0, slope where x < 0, 0 at 0.
            let positive = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(xv, _mm512_setzero_ps());
            let negative = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(xv, _mm512_setzero_ps());
            let negated = _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(slope), _mm512_set1_epi32(i32::MIN)));
            let derivative = _mm512_mask_mov_ps(_mm512_mask_mov_ps(_mm512_setzero_ps(), negative, slope), positive, negated);
            let y = _mm512_mul_ps(_mm512_loadu_ps(gradient.as_ptr()), derivative);
            store_with_fallback(y, main, &mut out[i * 16..][..16], |lane| scalar(chunk[lane], gradient[lane]));
        }
        for ((o, &v), &gv) in out[tail..].iter_mut().zip(&x[tail..]).zip(&g[tail..]) {
            o.write(scalar(v, gv));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every 251st f32 bit pattern (all signs, exponents and NaNs), the values near the paths'
    /// thresholds, and a dense range around zero.
    fn inputs() -> Vec<f32> {
        let mut values: Vec<f32> = (0..=u32::MAX).step_by(251).map(f32::from_bits).collect();
        for bits in [0x42aeac50u32, 0x3f851592, 0x3eb17218, 0x39000000, 0x42b17218, 0x42cff1b5, 0x7f800000, 0] {
            for delta in -3i64..=3 {
                let b = (bits as i64 + delta).clamp(0, 0x7fff_ffff) as u32;
                values.push(f32::from_bits(b));
                values.push(-f32::from_bits(b));
            }
        }
        values.extend((-2_000_000..2_000_000).map(|i| i as f32 * 5e-5));
        values
    }

    /// # Safety
    /// Whatever is written through the view must be initialized f32 values.
    unsafe fn as_uninit(values: &mut [f32]) -> &mut [MaybeUninit<f32>] {
        std::slice::from_raw_parts_mut(values.as_mut_ptr().cast(), values.len())
    }

    fn bits(values: &[f32]) -> Vec<u32> {
        values.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn the_vector_functions_are_the_scalar_ones_bit_for_bit() {
        if !super::super::path::KernelPath::Avx512.runs_here() {
            println!("no AVX-512F on this CPU: the scalar functions run on every path");
            return;
        }
        let x = inputs();
        let g: Vec<f32> = (0..x.len()).map(|i| ((i * 7919) % 2001) as f32 * 1e-3 - 1.0).collect();
        for f in [Function::Sigmoid, Function::SoftplusNegAbs] {
            let want: Vec<f32> = x.iter().map(|&v| f.scalar(v)).collect();
            let mut got = vec![0.0f32; x.len()];
            // SAFETY: checked above that this CPU has AVX-512F; an f32 is a valid MaybeUninit<f32>.
            unsafe { avx512::apply(f, &x, as_uninit(&mut got)) };
            let (w, o) = (bits(&want), bits(&got));
            let first = w.iter().zip(&o).position(|(a, b)| a != b);
            assert!(first.is_none(), "{f:?}({:e}) = {:e}, the scalar function {:e}", x[first.unwrap()], got[first.unwrap()], want[first.unwrap()]);
        }
        let want: Vec<f32> = x.iter().zip(&g).map(|(&v, &gv)| gv * elementwise::softplus_neg_abs_derivative(v)).collect();
        let mut got = vec![0.0f32; x.len()];
        // SAFETY: as above.
        unsafe { avx512::softplus_neg_abs_gradient(&x, &g, as_uninit(&mut got)) };
        let first = bits(&want).iter().zip(&bits(&got)).position(|(a, b)| a != b);
        assert!(first.is_none(), "gradient at {:e}: {:e} against {:e}", x[first.unwrap()], got[first.unwrap()], want[first.unwrap()]);
    }
}
