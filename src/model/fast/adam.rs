//! burn's Adam with each parameter's update as one parallel pass on Flex.
//!
//! burn's `Adam` updates a parameter through about a dozen tensor operations (the two moments,
//! the bias correction, the step), each a serial pass of Flex's and a dispatch of its own; the
//! push network has some sixty parameter tensors, most of a few dozen values, so a training step
//! spends more time in those operations' overhead than in their arithmetic, on the one thread
//! that runs the step. [`FastAdam`] computes the same values, each rounded where burn's
//! operations round it (the scalars formed as burn forms them, each product, sum, square root
//! and quotient in f32 in the same order), so the weights and the moments are burn's bit for
//! bit; its state is burn's `AdamState`, so checkpoints read and write as before. Off Flex (a GPU
//! device) it is burn's `Adam`.

use burn::optim::{AdaptiveMomentumState, Adam, AdamConfig, AdamState, LearningRate, Optimizer};
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

use burn::backend::flex::FlexTensor;
use burn::backend::Flex;

/// Values per parallel chunk (the update is a handful of operations per value).
const CHUNK: usize = 1 << 13;

/// The scalars of one Adam update, as burn's `AdaptiveMomentum::transform` forms them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamScalars {
    pub beta_1: f32,
    pub one_minus_beta_1: f32,
    pub beta_2: f32,
    pub one_minus_beta_2: f32,
    /// sqrt(1 - beta_2^t) / (1 - beta_1^t).
    pub combined_factor: f32,
    /// epsilon sqrt(1 - beta_2^t).
    pub epsilon_term: f32,
    /// The step size, rounded to f32 as a scalar operation on f32 tensors rounds it.
    pub learning_rate: f32,
}

impl AdamScalars {
    /// The scalars of update number `time` (1 for the first).
    pub fn new(beta_1: f32, beta_2: f32, epsilon: f32, time: usize, learning_rate: LearningRate) -> Self {
        let time = time as i32;
        let bias_correction2_sqrt = (1.0 - beta_2.powi(time)).sqrt();
        Self {
            beta_1,
            one_minus_beta_1: 1.0 - beta_1,
            beta_2,
            one_minus_beta_2: 1.0 - beta_2,
            combined_factor: bias_correction2_sqrt / (1.0 - beta_1.powi(time)),
            epsilon_term: epsilon * bias_correction2_sqrt,
            learning_rate: learning_rate as f32,
        }
    }
}

/// One value's update: (parameter, first moment, second moment) after the gradient `g`, from the
/// moments before it (`None` at the first update), in burn's order of operations.
#[inline]
pub fn update_value(p: f32, g: f32, moments: Option<(f32, f32)>, s: &AdamScalars) -> (f32, f32, f32) {
    let (m, v) = match moments {
        Some((m, v)) => (m * s.beta_1 + g * s.one_minus_beta_1, v * s.beta_2 + (g * g) * s.one_minus_beta_2),
        None => (g * s.one_minus_beta_1, (g * g) * s.one_minus_beta_2),
    };
    let step = (m * s.combined_factor) / (v.sqrt() + s.epsilon_term);
    (p - step * s.learning_rate, m, v)
}

/// [`update_value`] of every value, in parallel chunks (each value on its own, so the split
/// changes nothing): the new parameter, first and second moments.
pub fn update(param: &[f32], grad: &[f32], moments: Option<(&[f32], &[f32])>, s: &AdamScalars) -> [Vec<f32>; 3] {
    let n = param.len();
    assert!(grad.len() == n && moments.is_none_or(|(m, v)| m.len() == n && v.len() == n), "Adam: operands differ in length");
    let (mut p_out, mut m_out, mut v_out) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    p_out
        .par_chunks_mut(CHUNK)
        .zip(m_out.par_chunks_mut(CHUNK).zip(v_out.par_chunks_mut(CHUNK)))
        .enumerate()
        .for_each(|(chunk, (p_out, (m_out, v_out)))| {
            let start = chunk * CHUNK;
            for i in 0..p_out.len() {
                let at = start + i;
                let before = moments.map(|(m, v)| (m[at], v[at]));
                (p_out[i], m_out[i], v_out[i]) = update_value(param[at], grad[at], before, s);
            }
        });
    [p_out, m_out, v_out]
}

/// Adam with burn's `AdamConfig::new()` settings (beta 0.9 / 0.999, epsilon 1e-5, no AMSGrad, no
/// weight decay, no clipping), the update fused on Flex. (A test compares it with burn's.)
#[derive(Clone)]
pub struct FastAdam {
    /// burn's own, for tensors off Flex.
    reference: Adam,
}

impl Default for FastAdam {
    fn default() -> Self {
        Self { reference: AdamConfig::new().build() }
    }
}

/// `AdamConfig::new()`'s betas and epsilon (its fields are private).
const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;
const EPSILON: f32 = 1e-5;

impl Optimizer for FastAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        // Flex's own tensors (an autodiff tensor, or one of another backend, is not one).
        let flex = |t: &Tensor<D>| t.clone().try_into_primitive::<Flex>().ok();
        let moments = match &state {
            None => Some(None),
            Some(s) if s.momentum.max_moment_2.is_none() => flex(&s.momentum.moment_1).zip(flex(&s.momentum.moment_2)).map(Some),
            Some(_) => None,
        };
        let (Some(param), Some(gradient), Some(moments)) = (flex(&tensor), flex(&grad), moments) else {
            return self.reference.step(lr, tensor, grad, state);
        };
        let time = state.as_ref().map_or(1, |s| s.momentum.time + 1);
        let scalars = AdamScalars::new(BETA_1, BETA_2, EPSILON, time, lr);
        let [param, moment_1, moment_2] = flex_update(&param, &gradient, moments.as_ref().map(|(m, v)| (m, v)), &scalars);
        let momentum = AdaptiveMomentumState::new(time, Tensor::from_primitive::<Flex>(moment_1), Tensor::from_primitive::<Flex>(moment_2));
        (Tensor::from_primitive::<Flex>(param), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

/// [`update`] on Flex tensors of the same shape.
fn flex_update(
    param: &FlexTensor,
    grad: &FlexTensor,
    moments: Option<(&FlexTensor, &FlexTensor)>,
    scalars: &AdamScalars,
) -> [FlexTensor; 3] {
    let shape = super::shape_of(param);
    assert_eq!(shape, super::shape_of(grad), "Adam: the gradient's shape is not the parameter's");
    let values = super::contiguous_values;
    let before = moments.map(|(m, v)| (values(m), values(v)));
    let [p, m, v] = update(&values(param), &values(grad), before.as_ref().map(|(m, v)| (&m[..], &v[..])), scalars);
    [super::flex_tensor(p, shape.clone()), super::flex_tensor(m, shape.clone()), super::flex_tensor(v, shape)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Module, Param};
    use burn::optim::{GradientsParams, ModuleOptimizer};

    #[derive(Module, Debug)]
    struct Toy {
        weight: Param<Tensor<2>>,
        bias: Param<Tensor<1>>,
    }

    /// Five steps of burn's Adam and of FastAdam from the same start give the same parameters
    /// and moments bit for bit, and a record written by one resumes in the other.
    #[test]
    fn fast_adam_equals_burns_adam_bit_for_bit_and_shares_its_records() {
        let device = Device::flex().autodiff();
        let draw = |shape: [usize; 2]| Tensor::<2>::random(shape, burn::tensor::Distribution::Default, &device) * 2.0 - 1.0;
        // More values than one parallel chunk in the weight.
        let start = Toy { weight: Param::from_tensor(draw([97, 131])), bias: Param::from_tensor(draw([1, 97]).reshape([97])) };
        let input = draw([5, 131]);
        let run = |optim: ModuleOptimizer, steps: usize, toy: Toy| run_from(optim, 0, steps, toy, &input);
        let bits = |toy: &Toy| -> Vec<u32> {
            let mut all: Vec<u32> = toy.weight.val().into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect();
            all.extend(toy.bias.val().into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits));
            all
        };
        let (burn_toy, burn_optim) = run(AdamConfig::new().init(), 5, start.clone());
        let (fast_toy, fast_optim) = run(ModuleOptimizer::from(FastAdam::default()), 5, start.clone());
        assert_eq!(bits(&burn_toy), bits(&fast_toy), "parameters differ");
        // The moments too: one more step of burn's Adam from each record gives the same weights.
        let (after_burn, _) = run_from(AdamConfig::new().init().load_record(burn_optim.to_record()), 5, 1, burn_toy, &input);
        let (after_fast, _) = run_from(AdamConfig::new().init().load_record(fast_optim.to_record()), 5, 1, fast_toy, &input);
        assert_eq!(bits(&after_burn), bits(&after_fast), "the optimizers' states differ");
        // Resuming across the two: three steps of burn's, then two of FastAdam's from its record.
        let (half_toy, half_optim) = run(AdamConfig::new().init(), 3, start.clone());
        let resumed = ModuleOptimizer::from(FastAdam::default()).load_record(half_optim.to_record());
        let (rest_toy, _) = run_from(resumed, 3, 2, half_toy, &input);
        let (whole_toy, _) = run_from(ModuleOptimizer::from(FastAdam::default()), 0, 5, start, &input);
        assert_eq!(bits(&rest_toy), bits(&whole_toy), "a resumed run differs");
    }

    /// `steps` steps from step number `first` (the step size falls with it, as in the test).
    fn run_from(mut optim: ModuleOptimizer, first: usize, steps: usize, mut toy: Toy, input: &Tensor<2>) -> (Toy, ModuleOptimizer) {
        for step in first..first + steps {
            let y = input.clone().matmul(toy.weight.val().transpose()) + toy.bias.val().unsqueeze::<2>();
            let loss = (y.clone() * y).sum().sqrt();
            let grads = GradientsParams::from_grads(loss.backward(), &toy);
            toy = optim.step(0.01 / (1.0 + step as f64), toy, grads);
        }
        (toy, optim)
    }
}
