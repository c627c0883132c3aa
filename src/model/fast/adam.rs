//! burn's Adam with each parameter's update as one parallel pass on Flex.
//!
//! burn's `Adam` updates a parameter through about a dozen tensor operations (the two moments,
//! the bias correction, the step), each a serial pass of Flex's and a dispatch of its own; the
//! push network has hundreds of parameter tensors, most of a few dozen values, so a training step
//! spends more time in those operations' overhead than in their arithmetic, on the one thread
//! that runs the step. [`FastAdam`] computes the same values, each rounded where burn's
//! operations round it (the scalars formed as burn forms them, each product, sum, square root
//! and quotient in f32 in the same order), so the weights and the moments are burn's bit for
//! bit; its state is burn's `AdamState`, so checkpoints read and write as before. Off Flex (a GPU
//! device) it is burn's `Adam`. [`ModuleAdam`] runs the same update over a whole module in one
//! walk of its own instead of through burn's `ModuleOptimizer`, and reads and writes that
//! optimizer's records; training uses it.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdaptiveMomentumState, Adam, AdamConfig, AdamState, GradientsParams, LearningRate, ModuleOptimizer, Optimizer};
use burn::store::RecordError;
use burn::tensor::{Bytes, Device, Gradients, Tensor, TensorData};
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

/// One parameter's moments, as [`FastAdam`]'s `AdamState` holds them.
#[derive(Debug, Clone)]
struct Moments {
    /// Updates so far.
    time: usize,
    first: Vec<f32>,
    second: Vec<f32>,
}

/// Adam over a whole module in one walk of it: [`FastAdam`] under burn's `ModuleOptimizer`, the
/// same bits and the same records, without that optimizer's bookkeeping per parameter tensor (a
/// joined path string, a type-erased state and its device move, a gradient container filled by
/// a walk of its own), which the push network's hundreds of small tensors pay at every step on
/// the one thread that runs it. The moments are plain vectors updated in place. Off Flex (a
/// GPU device) it is burn's `ModuleOptimizer` with [`FastAdam`], which is burn's `Adam` there.
pub struct ModuleAdam {
    moments: HashMap<ParamId, Moments>,
    /// burn's, off Flex.
    reference: Option<ModuleOptimizer>,
}

impl ModuleAdam {
    /// A fresh optimizer for a module on `device`.
    pub fn new(device: &Device) -> Self {
        let reference = (*device != Device::flex()).then(|| ModuleOptimizer::from(FastAdam::default()));
        Self { moments: HashMap::new(), reference }
    }

    /// One update of `module` with step size `learning_rate` from the gradients of a backward
    /// pass, as `ModuleOptimizer::step` with `GradientsParams::from_grads` makes it.
    pub fn step<M: Module>(&mut self, learning_rate: LearningRate, module: M, mut gradients: Gradients) -> M {
        if let Some(reference) = &mut self.reference {
            let gradients = GradientsParams::from_grads(gradients, &module);
            return reference.step(learning_rate, module, gradients);
        }
        module.map(&mut AdamMapper { gradients: &mut gradients, moments: &mut self.moments, learning_rate })
    }

    /// The state as burn's `ModuleOptimizer` over [`FastAdam`] serializes it, for `module` (the
    /// module it updates).
    pub fn to_bytes<M: Module>(&self, module: &M) -> Result<Bytes, RecordError> {
        if let Some(reference) = &self.reference {
            return reference.into_bytes();
        }
        // burn's optimizer takes each state from a step of a handover optimizer that returns the
        // parameter unchanged with its state; the states go in the order its walk meets them.
        let stand_ins = StandIns::of(module, |id| self.moments.contains_key(&id));
        let queue = stand_ins.order.iter().map(|(id, _)| self.moments[id].clone()).collect();
        let gradients = stand_ins.gradients;
        let handover = Handover { moments: Arc::new(Mutex::new(HandoverMoments::Give(queue))) };
        let mut optimizer = ModuleOptimizer::from(handover);
        let _ = optimizer.step(0.0, module.clone(), gradients);
        optimizer.into_bytes()
    }

    /// This optimizer with the state of the burn optimizer record at `path` (written by
    /// [`Self::to_bytes`] or by burn's `ModuleOptimizer` over [`FastAdam`] or `Adam`), for
    /// `module`.
    pub fn load<M: Module>(mut self, path: &std::path::Path, module: &M) -> Result<Self, RecordError> {
        if let Some(reference) = self.reference.take() {
            self.reference = Some(reference.load(path)?);
            return Ok(self);
        }
        let taken = Arc::new(Mutex::new(HandoverMoments::Take(Vec::new())));
        let mut optimizer = ModuleOptimizer::from(Handover { moments: taken.clone() }).load(path)?;
        let StandIns { gradients, order, .. } = StandIns::of(module, |_| true);
        let _ = optimizer.step(0.0, module.clone(), gradients);
        let HandoverMoments::Take(states) = std::mem::replace(&mut *lock(&taken), HandoverMoments::Take(Vec::new())) else {
            unreachable!("a taking handover stays one")
        };
        let mut moments = HashMap::new();
        for ((id, len), state) in order.into_iter().zip(states) {
            match state {
                None => {}
                Some(Err(problem)) => return Err(RecordError::Validation(format!("parameter {id}: {problem}"))),
                Some(Ok(state)) if state.first.len() != len => {
                    return Err(RecordError::Validation(format!(
                        "parameter {id}: Adam moments of {} values for a parameter of {len}",
                        state.first.len()
                    )))
                }
                Some(Ok(state)) => {
                    moments.insert(id, state);
                }
            }
        }
        self.moments = moments;
        Ok(self)
    }
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// [`ModuleAdam`]'s walk: each trainable tensor with a gradient updated in place of burn's
/// `ModuleOptimizer` step (the parameter keeps its autodiff settings, as there).
struct AdamMapper<'a> {
    gradients: &'a mut Gradients,
    moments: &'a mut HashMap<ParamId, Moments>,
    learning_rate: LearningRate,
}

impl ModuleMapper for AdamMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        // Buffers (batch norm's running statistics) have no gradient; `grad_remove` needs autodiff.
        let gradient = if tensor.is_require_grad() { tensor.grad_remove(self.gradients) } else { None };
        let Some(gradient) = gradient else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let (strategy, distributed) = (tensor.gradient_checkpointing_strategy(), tensor.is_distributed());
        let (Ok(value), Ok(gradient)) = (tensor.inner().try_into_primitive::<Flex>(), gradient.try_into_primitive::<Flex>()) else {
            panic!("ModuleAdam: a parameter or its gradient is not on Flex, which the optimizer was made for");
        };
        let shape = super::shape_of(&value);
        assert_eq!(shape, super::shape_of(&gradient), "Adam: the gradient's shape is not the parameter's");
        let (value, gradient) = (super::contiguous_values(&value), super::contiguous_values(&gradient));
        let moments = self.moments.entry(id).or_insert_with(|| Moments { time: 0, first: vec![0.0; value.len()], second: vec![0.0; value.len()] });
        moments.time += 1;
        let scalars = AdamScalars::new(BETA_1, BETA_2, EPSILON, moments.time, self.learning_rate);
        let updated = update_in_place(&value, &gradient, moments.time > 1, &mut moments.first, &mut moments.second, &scalars);
        let updated = Tensor::<D>::from_primitive::<Flex>(super::flex_tensor(updated, shape));
        // What burn's `ModuleOptimizer` restores on an updated parameter.
        let mut updated = Tensor::from_inner(updated);
        if let Some(strategy) = strategy {
            updated = updated.with_gradient_checkpointing_strategy(strategy);
        }
        updated = updated.require_grad();
        if distributed {
            updated = updated.set_distributed(id);
        }
        Param::from_mapped_value(id, updated, mapper)
    }
}

/// [`update_value`] of every value, the moments in place (`with_moments` false at the first
/// update): the new parameter. In parallel chunks where a tensor has more than one.
fn update_in_place(param: &[f32], grad: &[f32], with_moments: bool, first: &mut [f32], second: &mut [f32], s: &AdamScalars) -> Vec<f32> {
    let n = param.len();
    assert!(grad.len() == n && first.len() == n && second.len() == n, "Adam: operands differ in length");
    let mut out = vec![0.0f32; n];
    let chunk = |start: usize, out: &mut [f32], first: &mut [f32], second: &mut [f32]| {
        for i in 0..out.len() {
            let before = with_moments.then(|| (first[i], second[i]));
            (out[i], first[i], second[i]) = update_value(param[start + i], grad[start + i], before, s);
        }
    };
    if n <= CHUNK {
        chunk(0, &mut out, first, second);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(first.par_chunks_mut(CHUNK).zip(second.par_chunks_mut(CHUNK)))
            .enumerate()
            .for_each(|(index, (out, (first, second)))| chunk(index * CHUNK, out, first, second));
    }
    out
}

/// Zero stand-in gradients for a module's trainable float tensors that `keep` picks, and those
/// tensors' ids and numbers of values in the order a walk (burn's optimizer's too) meets them.
struct StandIns<F> {
    keep: F,
    gradients: GradientsParams,
    order: Vec<(ParamId, usize)>,
}

impl<F: Fn(ParamId) -> bool> StandIns<F> {
    fn of<M: Module>(module: &M, keep: F) -> Self {
        let mut stand_ins = Self { keep, gradients: GradientsParams::new(), order: Vec::new() };
        module.visit(&mut stand_ins);
        stand_ins
    }
}

impl<F: Fn(ParamId) -> bool> ModuleVisitor for StandIns<F> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        if value.is_require_grad() && (self.keep)(param.id) {
            self.order.push((param.id, value.shape().num_elements()));
            self.gradients.register(param.id, value.inner().zeros_like());
        }
    }
}

/// The moments handed to or taken from burn's optimizer (see [`ModuleAdam::to_bytes`]).
enum HandoverMoments {
    /// Given to each step in turn.
    Give(std::collections::VecDeque<Moments>),
    /// Taken from each step in turn (None for a parameter without a state; what is wrong with a
    /// state that [`ModuleAdam`] cannot take).
    Take(Vec<Option<Result<Moments, String>>>),
}

/// An optimizer whose step leaves the parameter as it is and gives it the next queued state, or
/// takes the state it is given.
#[derive(Clone)]
struct Handover {
    moments: Arc<Mutex<HandoverMoments>>,
}

impl Optimizer for Handover {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        _lr: LearningRate,
        tensor: Tensor<D>,
        _grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let values = |t: Tensor<D>| t.into_data().try_to_vec::<f32>().map_err(|_| "Adam moments that are not f32".to_string());
        match &mut *lock(&self.moments) {
            HandoverMoments::Give(queue) => {
                let moments = queue.pop_front().expect("a state for every parameter given a gradient");
                let (device, shape) = (tensor.device(), tensor.shape());
                let moment = |values: Vec<f32>| Tensor::<D>::from_data(TensorData::new(values, shape.clone()), &device);
                let momentum = AdaptiveMomentumState::new(moments.time, moment(moments.first), moment(moments.second));
                (tensor, Some(AdamState::new(momentum)))
            }
            HandoverMoments::Take(taken) => {
                let moments = state.map(|state| {
                    let momentum = state.momentum;
                    if momentum.max_moment_2.is_some() {
                        return Err("an AMSGrad state, which this Adam does not keep".to_string());
                    }
                    let (first, second) = (values(momentum.moment_1)?, values(momentum.moment_2)?);
                    if first.len() != second.len() {
                        return Err(format!("Adam moments of {} and {} values", first.len(), second.len()));
                    }
                    Ok(Moments { time: momentum.time, first, second })
                });
                taken.push(moments);
                (tensor, None)
            }
        }
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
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

    /// ModuleAdam gives FastAdam's (burn's) parameters bit for bit, and its records and burn's
    /// resume in each other.
    #[test]
    fn module_adam_equals_burns_optimizer_bit_for_bit_and_shares_its_records() {
        let device = Device::flex().autodiff();
        let draw = |shape: [usize; 2]| Tensor::<2>::random(shape, burn::tensor::Distribution::Default, &device) * 2.0 - 1.0;
        let start = Toy { weight: Param::from_tensor(draw([97, 131])), bias: Param::from_tensor(draw([1, 97]).reshape([97])) };
        let input = draw([5, 131]);
        let bits = |toy: &Toy| -> Vec<u32> {
            let mut all: Vec<u32> = toy.weight.val().into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect();
            all.extend(toy.bias.val().into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits));
            all
        };
        let lean = |mut optim: ModuleAdam, first: usize, steps: usize, mut toy: Toy| {
            for step in first..first + steps {
                let y = input.clone().matmul(toy.weight.val().transpose()) + toy.bias.val().unsqueeze::<2>();
                let loss = (y.clone() * y).sum().sqrt();
                toy = optim.step(0.01 / (1.0 + step as f64), toy, loss.backward());
            }
            (toy, optim)
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("optimizer.bpk");
        let (burn_toy, burn_optim) = run_from(ModuleOptimizer::from(FastAdam::default()), 0, 5, start.clone(), &input);
        let (lean_toy, lean_optim) = lean(ModuleAdam::new(&device), 0, 5, start.clone());
        assert_eq!(bits(&burn_toy), bits(&lean_toy), "parameters differ");
        // Its record resumes burn's optimizer, and burn's resumes it, where each would have gone on.
        std::fs::write(&path, &*lean_optim.to_bytes(&lean_toy).unwrap()).unwrap();
        let (from_lean, _) = run_from(AdamConfig::new().init().load(&path).unwrap(), 5, 2, lean_toy.clone(), &input);
        let (lean_on, _) = lean(lean_optim, 5, 2, lean_toy);
        assert_eq!(bits(&from_lean), bits(&lean_on), "burn's optimizer resumed from ModuleAdam's record differs");
        burn_optim.save(&path).unwrap();
        let resumed = ModuleAdam::new(&device).load(&path, &burn_toy).unwrap();
        let (from_burn, _) = lean(resumed, 5, 2, burn_toy.clone());
        let (burn_on, _) = run_from(burn_optim, 5, 2, burn_toy, &input);
        assert_eq!(bits(&from_burn), bits(&burn_on), "ModuleAdam resumed from burn's record differs");
        assert_eq!(bits(&from_burn), bits(&lean_on));
        // A record whose moments do not fit the module's parameters is refused, not used.
        let other = Toy {
            weight: Param::initialized(from_burn.weight.id, draw([3, 4]).require_grad()),
            bias: Param::initialized(from_burn.bias.id, draw([1, 3]).reshape([3]).require_grad()),
        };
        let refused = ModuleAdam::new(&device).load(&path, &other).err().expect("moments of another shape");
        assert!(refused.to_string().contains("Adam moments of"), "{refused}");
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
