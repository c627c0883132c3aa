//! The network's element-wise transcendental functions (the mask head's sigmoid, the
//! cross-entropy's softplus term) computed with the `libm` crate, forward and backward.
//!
//! Burn computes exp and log through the C library, whose x86-64 builds pick a different code
//! path on CPUs with FMA; the results may then differ in the last bit, and a model's training
//! with them. `libm`'s are plain Rust compiled into the binary, so they give the same bits on
//! every CPU.

use rayon::prelude::*;

/// Values per parallel chunk: element-wise work is cheap, so chunks are large.
const CHUNK: usize = 1 << 14;

/// The logistic function 1 / (1 + e^-x), in burn's form (no overflow for large |x|).
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + libm::expf(-x))
    } else {
        let e = libm::expf(x);
        e / (1.0 + e)
    }
}

/// log(1 + e^-|x|), the cross-entropy on logits' stable term.
#[inline]
pub fn softplus_neg_abs(x: f32) -> f32 {
    libm::logf(libm::expf(-x.abs()) + 1.0)
}

/// d/dx log(1 + e^-|x|) = -sign(x) e^-|x| / (1 + e^-|x|) (0 at x = 0, the mean of both sides).
#[inline]
pub fn softplus_neg_abs_derivative(x: f32) -> f32 {
    let e = libm::expf(-x.abs());
    let slope = e / (1.0 + e);
    if x > 0.0 {
        -slope
    } else if x < 0.0 {
        slope
    } else {
        0.0
    }
}

/// `f` of every value, in parallel chunks (each value on its own, so the split changes nothing).
pub fn map(values: &[f32], f: impl Fn(f32) -> f32 + Sync) -> Vec<f32> {
    let mut out = vec![0.0f32; values.len()];
    out.par_chunks_mut(CHUNK).zip(values.par_chunks(CHUNK)).for_each(|(out, values)| {
        out.iter_mut().zip(values).for_each(|(o, &v)| *o = f(v));
    });
    out
}

/// `f(a_i, b_i)` of every pair, in parallel chunks.
pub fn map2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    assert_eq!(a.len(), b.len(), "element-wise operands differ in length");
    let mut out = vec![0.0f32; a.len()];
    out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK))).for_each(|(out, (a, b))| {
        out.iter_mut().zip(a.iter().zip(b)).for_each(|(o, (&x, &y))| *o = f(x, y));
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_functions_match_their_definitions_in_f64() {
        for &x in &[-30.0f32, -5.5, -1.0, -1e-3, 0.0, 1e-3, 0.7, 3.0, 17.0, 60.0] {
            let x64 = x as f64;
            let sigmoid64 = 1.0 / (1.0 + (-x64).exp());
            assert!((sigmoid(x) as f64 - sigmoid64).abs() <= 1e-7 * sigmoid64.max(1e-30) + 1e-37, "sigmoid({x})");
            let softplus64 = (1.0 + (-x64.abs()).exp()).ln();
            // log(1 + e) in f32 loses e below half an ulp of 1 (as burn's form does): absolute error.
            assert!((softplus_neg_abs(x) as f64 - softplus64).abs() <= 1e-7, "softplus({x})");
            if x != 0.0 {
                let h = 1e-4 * x64.abs().max(1.0);
                let f = |t: f64| (1.0 + (-t.abs()).exp()).ln();
                let numeric = (f(x64 + h) - f(x64 - h)) / (2.0 * h);
                assert!((softplus_neg_abs_derivative(x) as f64 - numeric).abs() < 1e-5, "d softplus({x})");
            }
        }
        assert_eq!(softplus_neg_abs_derivative(0.0), 0.0);
    }

    #[test]
    fn map_is_the_same_for_any_thread_count() {
        let values: Vec<f32> = (0..40_000).map(|i| (i as f32 - 20_000.0) * 1e-3).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| map(&values, sigmoid))
        };
        let one: Vec<u32> = run(1).into_iter().map(f32::to_bits).collect();
        let three: Vec<u32> = run(3).into_iter().map(f32::to_bits).collect();
        assert_eq!(one, three);
    }
}
