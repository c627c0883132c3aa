//! The network's element-wise operations: the transcendental functions (the mask head's sigmoid,
//! the cross-entropy's softplus term) computed with the `libm` crate, forward and backward, and
//! the residual and skip additions and the losses' per-value terms, in parallel chunks (burn Flex adds on one thread, a serial
//! stretch between parallel kernels).
//!
//! Burn computes exp and log through the C library, whose x86-64 builds pick a different code
//! path on CPUs with FMA; the results may then differ in the last bit, and a model's training
//! with them. `libm`'s are plain Rust compiled into the binary, so they give the same bits on
//! every CPU. The slices of them ([`map_transcendental`], [`softplus_neg_abs_gradients`]) run 16
//! values at a time on the AVX-512 path ([`transcendental`]), with the same bits.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::transcendental;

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
    // SAFETY: each chunk writes a value into every one of its slots.
    unsafe {
        filled_in_chunks(values.len(), |range, out| {
            for (o, &v) in out.iter_mut().zip(&values[range]) {
                o.write(f(v));
            }
        })
    }
}

/// A new vector of `len` values, filled in parallel chunks of [`CHUNK`]: `fill(range, out)` gets
/// the chunk's slots `out`, the output's values at `range`.
///
/// # Safety
/// `fill` must write every slot of `out`.
unsafe fn filled_in_chunks(len: usize, fill: impl Fn(std::ops::Range<usize>, &mut [MaybeUninit<f32>]) + Sync) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len].par_chunks_mut(CHUNK).enumerate().for_each(|(i, chunk)| {
        let start = i * CHUNK;
        fill(start..start + chunk.len(), chunk);
    });
    // SAFETY: the chunks cover all `len` slots and `fill` wrote each (the caller's promise).
    unsafe { out.set_len(len) };
    out
}

/// [`sigmoid`] or [`softplus_neg_abs`] of every value ([`transcendental::Function`]), in
/// parallel chunks, 16 values at a time on the AVX-512 path (the same bits).
pub fn map_transcendental(values: &[f32], f: transcendental::Function) -> Vec<f32> {
    // SAFETY: `apply` writes every slot.
    unsafe { filled_in_chunks(values.len(), |range, out| transcendental::apply(f, &values[range], out)) }
}

/// g * softplus_neg_abs_derivative(x) of every pair ([`softplus_neg_abs_derivative`]), in
/// parallel chunks (see [`map_transcendental`]).
pub fn softplus_neg_abs_gradients(x: &[f32], g: &[f32]) -> Vec<f32> {
    assert_eq!(x.len(), g.len(), "element-wise operands differ in length");
    // SAFETY: `softplus_neg_abs_gradient` writes every slot.
    unsafe {
        filled_in_chunks(x.len(), |range, out| {
            transcendental::softplus_neg_abs_gradient(&x[range.clone()], &g[range], out)
        })
    }
}

/// `f(a_i, b_i)` of every pair, in parallel chunks.
pub fn map2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    assert_eq!(a.len(), b.len(), "element-wise operands differ in length");
    // SAFETY: each chunk writes a value into every one of its slots.
    unsafe {
        filled_in_chunks(a.len(), |range, out| {
            for (o, (&x, &y)) in out.iter_mut().zip(a[range.clone()].iter().zip(&b[range])) {
                o.write(f(x, y));
            }
        })
    }
}

/// a + b, value by value: one rounding each, so the same bits as burn's addition.
pub fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    map2(a, b, |x, y| x + y)
}

/// `f(a_i, b_i, c_i)` of every triple, in parallel chunks.
pub fn map3(a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32 + Sync) -> Vec<f32> {
    assert!(a.len() == b.len() && a.len() == c.len(), "element-wise operands differ in length");
    // SAFETY: each chunk writes a value into every one of its slots.
    unsafe {
        filled_in_chunks(a.len(), |range, out| {
            let (a, b, c) = (&a[range.clone()], &b[range.clone()], &c[range]);
            for (o, ((&x, &y), &z)) in out.iter_mut().zip(a.iter().zip(b).zip(c)) {
                o.write(f(x, y, z));
            }
        })
    }
}

/// The weighted squared error ((p - t)(p - t)) w of one value, rounded where burn's
/// `(p - t).powi_scalar(2) * w` rounds (its square is a product of the difference with itself).
#[inline]
pub fn weighted_square_error(p: f32, t: f32, w: f32) -> f32 {
    let d = p - t;
    (d * d) * w
}

/// [`weighted_square_error_gradient`] of every value, in parallel chunks.
pub fn weighted_square_error_gradients(p: &[f32], t: &[f32], w: &[f32], g: &[f32]) -> Vec<f32> {
    assert!(p.len() == t.len() && p.len() == w.len() && p.len() == g.len(), "element-wise operands differ in length");
    // SAFETY: each chunk writes a value into every one of its slots.
    unsafe {
        filled_in_chunks(p.len(), |range, out| {
            let (p, t, w, g) = (&p[range.clone()], &t[range.clone()], &w[range.clone()], &g[range]);
            for (i, o) in out.iter_mut().enumerate() {
                o.write(weighted_square_error_gradient(p[i], t[i], w[i], g[i]));
            }
        })
    }
}

/// d/dp of [`weighted_square_error`] times the output's gradient g, as burn's autodiff forms it:
/// the product's gradient g w, times the difference once for each factor of the square, the two
/// added.
#[inline]
pub fn weighted_square_error_gradient(p: f32, t: f32, w: f32, g: f32) -> f32 {
    let (d, gs) = (p - t, g * w);
    gs * d + gs * d
}

/// The weighted binary cross-entropy on the logit x of one value, ((max(x, 0) - x z) + sp) w, with
/// sp = [`softplus_neg_abs`]`(x)`: the stable form, rounded where burn's
/// `(x.clamp_min(0) - x * z + sp) * w` rounds (its clamp keeps x unless x < 0).
#[inline]
pub fn weighted_logistic_loss(x: f32, z: f32, w: f32, sp: f32) -> f32 {
    logistic_loss(x, z, sp) * w
}

/// (max(x, 0) - x z) + sp, the cross-entropy before its weight: the forward pass and the weight's
/// gradient both read it, so it is written once.
#[inline]
fn logistic_loss(x: f32, z: f32, sp: f32) -> f32 {
    let clamped = if x < 0.0 { 0.0 } else { x };
    (clamped - x * z) + sp
}

/// [`weighted_logistic_loss`] of every value, in parallel chunks; each chunk's softplus terms are
/// computed in place first ([`transcendental::apply`], the same bits as [`softplus_neg_abs`]).
pub fn weighted_logistic_losses(x: &[f32], z: &[f32], w: &[f32]) -> Vec<f32> {
    assert!(x.len() == z.len() && x.len() == w.len(), "element-wise operands differ in length");
    with_softplus(x, z, w, weighted_logistic_loss)
}

/// `f(x_i, z_i, v_i, softplus_neg_abs(x_i))` of every value, in parallel chunks: each chunk's
/// softplus terms are computed in place first ([`transcendental::apply`], the same bits as
/// [`softplus_neg_abs`]), then `f` replaces each. The caller checked the lengths.
fn with_softplus(x: &[f32], z: &[f32], v: &[f32], f: impl Fn(f32, f32, f32, f32) -> f32 + Sync) -> Vec<f32> {
    // SAFETY: `apply` writes every slot, and the loop rewrites each from the value it holds.
    unsafe {
        filled_in_chunks(x.len(), |range, out| {
            let (x, z, v) = (&x[range.clone()], &z[range.clone()], &v[range]);
            transcendental::apply(transcendental::Function::SoftplusNegAbs, x, out);
            for (i, o) in out.iter_mut().enumerate() {
                let sp = o.assume_init();
                o.write(f(x[i], z[i], v[i], sp));
            }
        })
    }
}

/// The gradients of [`weighted_logistic_losses`] for the output gradient g: of the logits x and,
/// when asked, of the targets z and of the weights w, each as burn's autodiff forms it from the
/// unfused operations (see [`logistic_loss_logit_gradient`]).
pub struct LogisticLossGradients {
    pub x: Vec<f32>,
    pub z: Option<Vec<f32>>,
    pub w: Option<Vec<f32>>,
}

/// [`LogisticLossGradients`] in parallel chunks.
pub fn weighted_logistic_loss_gradients(x: &[f32], z: &[f32], w: &[f32], g: &[f32], want_z: bool, want_w: bool) -> LogisticLossGradients {
    assert!(x.len() == z.len() && x.len() == w.len() && x.len() == g.len(), "element-wise operands differ in length");
    // SAFETY: the softplus gradient writes every slot, and the loop rewrites each from the value
    // it holds.
    let dx = unsafe {
        filled_in_chunks(x.len(), |range, out| {
            let (x, z, w, g) = (&x[range.clone()], &z[range.clone()], &w[range.clone()], &g[range]);
            // The gradient reaching the sum (clamp - x z) + sp: g w, from the weighting product.
            let gw: Vec<f32> = g.iter().zip(w).map(|(&g, &w)| g * w).collect();
            transcendental::softplus_neg_abs_gradient(x, &gw, out);
            for (i, o) in out.iter_mut().enumerate() {
                let from_softplus = o.assume_init();
                o.write(logistic_loss_logit_gradient(x[i], z[i], gw[i], from_softplus));
            }
        })
    };
    // burn's subtraction hands the product x z the negated gradient, whose product rule gives
    // the target -(g w) x; the weighting product gives the weight g times the unweighted loss.
    let dz = want_z.then(|| map3(x, w, g, |x, w, g| -(g * w) * x));
    let dw = want_w.then(|| with_softplus(x, z, g, |x, z, g, sp| g * logistic_loss(x, z, sp)));
    LogisticLossGradients { x: dx, z: dz, w: dw }
}

/// d/dx of [`weighted_logistic_loss`] from the gradient gw (g w) that reaches its unweighted sum
/// and the softplus term's share `from_softplus`: burn's autodiff adds the logit's three shares in
/// the order its backward pass reaches them: the product x z's (-(g w) z) and the softplus's
/// first, then the clamp's (g w where x is not below 0).
#[inline]
pub fn logistic_loss_logit_gradient(x: f32, z: f32, gw: f32, from_softplus: f32) -> f32 {
    let from_product = -gw * z;
    let from_clamp = if x < 0.0 { 0.0 } else { gw };
    (from_product + from_softplus) + from_clamp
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

    #[test]
    fn the_square_error_and_its_gradient_are_burns_expression() {
        use burn::tensor::{Tensor, TensorData};
        let device = burn::tensor::Device::flex().autodiff();
        let n = 257;
        let values = |seed: f32| -> Vec<f32> { (0..n).map(|i| ((i as f32 + seed) * 0.731).sin() * 3.0).collect() };
        let (p, t, w, g) = (values(0.0), values(1.0), values(2.0).iter().map(|v| v.abs()).collect::<Vec<_>>(), values(3.0));
        let tensor = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [n]), &device);
        let prediction = tensor(&p).require_grad();
        let e = (prediction.clone() - tensor(&t)).powi_scalar(2) * tensor(&w);
        let grads = (e.clone() * tensor(&g)).sum().backward();
        let burn_e: Vec<f32> = e.into_data().try_to_vec().unwrap();
        let burn_gp: Vec<f32> = prediction.grad(&grads).unwrap().into_data().try_to_vec().unwrap();
        for i in 0..n {
            assert_eq!(weighted_square_error(p[i], t[i], w[i]).to_bits(), burn_e[i].to_bits(), "value {i}");
            assert_eq!(weighted_square_error_gradient(p[i], t[i], w[i], g[i]).to_bits(), burn_gp[i].to_bits(), "gradient {i}");
        }
    }

    #[test]
    fn add_is_every_pair_summed_for_any_length_and_thread_count() {
        // Lengths below, at and around the chunk size, and one of several chunks with a tail.
        for len in [0, 1, 7, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK + 5] {
            let a: Vec<f32> = (0..len).map(|i| (i as f32 * 0.37).sin() * 1e3).collect();
            let b: Vec<f32> = (0..len).map(|i| (i as f32 * 1.91).cos() * 1e-2).collect();
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let sum = pool.install(|| add(&a, &b));
                assert_eq!(sum.len(), len);
                for i in 0..len {
                    assert_eq!(sum[i].to_bits(), (a[i] + b[i]).to_bits(), "len {len}, value {i}, {threads} threads");
                }
            }
        }
    }
}
