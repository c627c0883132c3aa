//! Fast CPU kernels for the push network, plugged into burn as a backend extension with their
//! own backward pass (burn's `extension` feature), beside burn's plain ops as the reference.
//!
//! [`Kernels::Fast`] (the default) routes every convolution of the network through
//! [`conv::SameConv`] (the direct kernels of [`direct`], on the [`path::KernelPath`] this CPU
//! runs) and every training-mode batch norm (with the ReLU after it) through
//! [`norm::ChannelLayout`], and the pooling and upsampling through [`resample::Planes`];
//! [`Kernels::Burn`] keeps burn's own `Conv2d`, `BatchNorm`, `MaxPool2d`, `Interpolate2d`. Both
//! compute the same function; tests check values and gradients agree within float tolerance.

pub mod adam;
pub mod conv;
pub mod direct;
pub mod elementwise;
pub mod norm;
pub mod path;
pub mod profile;
pub mod resample;
pub mod transcendental;

/// Runs `body` (inlined) in a function compiled with AVX-512F enabled, so that the code it holds,
/// and the intrinsics that code inlines, are compiled for it.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn with_avx512<R>(body: impl FnOnce() -> R) -> R {
    body()
}

/// Runs `body` (inlined) in a function compiled with AVX2 and FMA enabled. Rust never fuses a
/// separate multiply and add on its own, so plain code compiled here rounds as it does anywhere.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn with_avx2<R>(body: impl FnOnce() -> R) -> R {
    body()
}

/// Runs `body` (inlined) in a function compiled for the instruction set of the kernel path this
/// CPU runs ([`path::kernel_path`]): AVX-512, AVX2 + FMA, or the portable build, so that its
/// loops become vectors of that width. Plain Rust never fuses a multiply and an add, so every
/// path rounds alike and the results are bit for bit equal.
#[inline(always)]
pub(crate) fn vectorized<R>(body: impl FnOnce() -> R) -> R {
    match path::kernel_path() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the path is selected only on a CPU that has its features.
        path::KernelPath::Avx512 => unsafe { with_avx512(body) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        path::KernelPath::Avx2 => unsafe { with_avx2(body) },
        _ => body(),
    }
}

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, AutodiffBackend, Backend, Dispatch, Flex};
use burn::nn::conv::Conv2d;
use burn::nn::interpolate::Interpolate2d;
use burn::nn::pool::MaxPool2d;
use burn::nn::{BatchNorm, PaddingConfig2d};
use burn::tensor::activation::relu as burn_relu;
use burn::tensor::{Tensor, TensorData};

use self::conv::SameConv;
use self::norm::ChannelLayout;
use self::resample::Planes;
use self::transcendental::Function;

pub use crate::config::Kernels;


/// The custom operations, dispatched to Flex and to autodiff over Flex.
#[backend_extension(Flex, Autodiff)]
pub trait FastOps: Backend {
    /// Stride-1 convolution with padding kernel/2: x [b, c_in, h, w], weight [c_out, c_in, k, k],
    /// bias [c_out].
    fn same_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self>;

    /// Training-mode batch norm over [b, c, h, w] with batch statistics, then ReLU when `relu`;
    /// returns (output, mean, biased variance).
    fn batch_norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// Training-mode batch norm over [b, c, h, w] without a ReLU, plus `residual` (the same
    /// shape): a residual block's last normalization and its shortcut's sum as one operation, with
    /// the bits of the two apart; returns (output, mean, biased variance).
    fn batch_norm_train_add(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        residual: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// Inference-mode batch norm over [b, c, h, w] with the given statistics, then ReLU when
    /// `relu` (burn's `batch_norm` and `relu`, bit for bit).
    fn batch_norm_infer(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> FloatTensor<Self>;

    /// 2x2 max pooling with stride 2 over [b, c, h, w].
    fn max_pool2x2(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// x2 bilinear upsampling with aligned corners over [b, c, h, w].
    fn upsample2x(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// a + b for two tensors of the same shape (see [`elementwise::add`]).
    fn add(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;

    /// a * b for two tensors of the same shape.
    fn mul(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;

    /// ((p - t)(p - t)) w for three tensors of the same shape (see
    /// [`elementwise::weighted_square_error`]).
    fn weighted_square_error(p: FloatTensor<Self>, t: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self>;

    /// ((max(x, 0) - x z) + log(1 + e^-|x|)) w for three tensors of the same shape: the weighted
    /// binary cross-entropy on logits (see [`elementwise::weighted_logistic_loss`]).
    fn weighted_logistic_loss(x: FloatTensor<Self>, z: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The logistic function of every value (see [`elementwise`]).
    fn sigmoid(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// log(1 + e^-|x|) of every value (see [`elementwise`]).
    fn softplus_neg_abs(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// The values of a Flex tensor in row-major order (a view when it is already contiguous).
fn contiguous_values(tensor: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match tensor.as_slice::<f32>() {
        Some(values) => std::borrow::Cow::Borrowed(values),
        None => std::borrow::Cow::Owned(tensor.to_contiguous().as_slice::<f32>().expect("fast kernels run on f32 tensors only").to_vec()),
    }
}

fn flex_tensor(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

fn dims4(tensor: &FlexTensor) -> [usize; 4] {
    let shape = tensor.layout().shape();
    assert_eq!(shape.len(), 4, "fast kernels: expected a rank-4 tensor, got shape {shape:?}");
    [shape[0], shape[1], shape[2], shape[3]]
}

fn conv_shape(x: &FlexTensor, weight: &FlexTensor) -> SameConv {
    let [batch, c_in, height, width] = dims4(x);
    let [c_out, weight_c_in, kernel, kernel_w] = dims4(weight);
    assert!(weight_c_in == c_in && kernel == kernel_w, "same_conv2d: weight {:?} does not fit input {:?}", dims4(weight), dims4(x));
    SameConv { batch, c_in, c_out, height, width, kernel }
}

fn flex_same_conv2d(x: &FlexTensor, weight: &FlexTensor, bias: &FlexTensor) -> FlexTensor {
    let shape = conv_shape(x, weight);
    let y = profile::timed(
        || format!("conv forward | {}", conv_name(&shape)),
        || shape.forward(&contiguous_values(x), &contiguous_values(weight), Some(&contiguous_values(bias))),
    );
    flex_tensor(y, vec![shape.batch, shape.c_out, shape.height, shape.width])
}

/// "k x k c_in>c_out on b x h x w", for the profile.
fn conv_name(shape: &SameConv) -> String {
    format!("{0}x{0} {1}>{2} on {3}x{4}x{5}", shape.kernel, shape.c_in, shape.c_out, shape.batch, shape.height, shape.width)
}

fn channel_layout(x: &FlexTensor) -> ChannelLayout {
    let [batch, channels, height, width] = dims4(x);
    ChannelLayout { batch, channels, plane: height * width }
}

fn flex_batch_norm_train(x: &FlexTensor, gamma: &FlexTensor, beta: &FlexTensor, epsilon: f64, relu: bool) -> [FlexTensor; 3] {
    let result = profile::timed(
        || format!("batch norm forward | {}", profile::shape(&dims4(x))),
        || channel_layout(x).forward(&contiguous_values(x), &contiguous_values(gamma), &contiguous_values(beta), epsilon, relu),
    );
    norm_outputs(x, result)
}

fn flex_batch_norm_train_add(x: &FlexTensor, gamma: &FlexTensor, beta: &FlexTensor, epsilon: f64, residual: &FlexTensor) -> [FlexTensor; 3] {
    assert_eq!(dims4(x), dims4(residual), "fast batch norm and add: operands of different shapes");
    let result = profile::timed(
        || format!("batch norm forward | {} + residual", profile::shape(&dims4(x))),
        || channel_layout(x).forward_add(&contiguous_values(x), &contiguous_values(gamma), &contiguous_values(beta), epsilon, &contiguous_values(residual)),
    );
    norm_outputs(x, result)
}

/// A training-mode normalization's output (shaped as its input `x`), mean and variance as
/// tensors.
fn norm_outputs(x: &FlexTensor, result: norm::NormForward) -> [FlexTensor; 3] {
    let channels = result.mean.len();
    [
        flex_tensor(result.y, dims4(x).to_vec()),
        flex_tensor(result.mean, vec![channels]),
        flex_tensor(result.variance, vec![channels]),
    ]
}

fn flex_batch_norm_infer(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    mean: &FlexTensor,
    variance: &FlexTensor,
    epsilon: f64,
    relu: bool,
) -> FlexTensor {
    let layout = channel_layout(x);
    let y = profile::timed(
        || format!("batch norm inference | {}", profile::shape(&dims4(x))),
        || {
            layout.inference(
                &contiguous_values(x),
                &contiguous_values(gamma),
                &contiguous_values(beta),
                &contiguous_values(mean),
                &contiguous_values(variance),
                epsilon,
                relu,
            )
        },
    );
    flex_tensor(y, dims4(x).to_vec())
}

fn planes(x: &FlexTensor) -> Planes {
    let [batch, channels, height, width] = dims4(x);
    Planes { planes: batch * channels, height, width }
}

fn flex_max_pool2x2(x: &FlexTensor) -> (FlexTensor, Vec<u8>) {
    let [batch, channels, height, width] = dims4(x);
    let (y, winner) = profile::timed(|| format!("max pool forward | {}", profile::shape(&dims4(x))), || planes(x).max_pool2x2(&contiguous_values(x)));
    (flex_tensor(y, vec![batch, channels, height / 2, width / 2]), winner)
}

fn shape_of(x: &FlexTensor) -> Vec<usize> {
    let shape = x.layout().shape();
    (0..shape.len()).map(|i| shape[i]).collect()
}

fn flex_map(x: &FlexTensor, f: impl Fn(f32) -> f32 + Sync) -> FlexTensor {
    flex_tensor(elementwise::map(&contiguous_values(x), f), shape_of(x))
}

fn flex_transcendental(x: &FlexTensor, f: Function) -> FlexTensor {
    flex_tensor(elementwise::map_transcendental(&contiguous_values(x), f), shape_of(x))
}

fn flex_map2(a: &FlexTensor, b: &FlexTensor, f: impl Fn(f32, f32) -> f32 + Sync) -> FlexTensor {
    flex_tensor(elementwise::map2(&contiguous_values(a), &contiguous_values(b), f), shape_of(a))
}

fn flex_add(a: &FlexTensor, b: &FlexTensor) -> FlexTensor {
    assert_eq!(shape_of(a), shape_of(b), "fast add: operands of different shapes");
    let sum = profile::timed(|| format!("add | {}", profile::shape(&shape_of(a))), || elementwise::add(&contiguous_values(a), &contiguous_values(b)));
    flex_tensor(sum, shape_of(a))
}

fn flex_mul(a: &FlexTensor, b: &FlexTensor) -> FlexTensor {
    assert_eq!(shape_of(a), shape_of(b), "fast mul: operands of different shapes");
    flex_map2(a, b, |x, y| x * y)
}

fn flex_map3(a: &FlexTensor, b: &FlexTensor, c: &FlexTensor, f: impl Fn(f32, f32, f32) -> f32 + Sync) -> FlexTensor {
    assert!(shape_of(a) == shape_of(b) && shape_of(a) == shape_of(c), "fast element-wise op: operands of different shapes");
    flex_tensor(elementwise::map3(&contiguous_values(a), &contiguous_values(b), &contiguous_values(c), f), shape_of(a))
}

fn flex_logistic_loss(x: &FlexTensor, z: &FlexTensor, w: &FlexTensor) -> FlexTensor {
    assert!(shape_of(x) == shape_of(z) && shape_of(x) == shape_of(w), "fast logistic loss: operands of different shapes");
    flex_tensor(elementwise::weighted_logistic_losses(&contiguous_values(x), &contiguous_values(z), &contiguous_values(w)), shape_of(x))
}

fn flex_upsample2x(x: &FlexTensor) -> FlexTensor {
    let [batch, channels, height, width] = dims4(x);
    let y = profile::timed(|| format!("upsample forward | {}", profile::shape(&dims4(x))), || planes(x).upsample2x(&contiguous_values(x)));
    flex_tensor(y, vec![batch, channels, 2 * height, 2 * width])
}

impl FastOps for Flex {
    fn batch_norm_infer(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        relu: bool,
    ) -> FlexTensor {
        flex_batch_norm_infer(&x, &gamma, &beta, &mean, &variance, epsilon, relu)
    }

    fn max_pool2x2(x: FlexTensor) -> FlexTensor {
        flex_max_pool2x2(&x).0
    }

    fn upsample2x(x: FlexTensor) -> FlexTensor {
        flex_upsample2x(&x)
    }

    fn same_conv2d(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        flex_same_conv2d(&x, &weight, &bias)
    }

    fn add(a: FlexTensor, b: FlexTensor) -> FlexTensor {
        flex_add(&a, &b)
    }

    fn mul(a: FlexTensor, b: FlexTensor) -> FlexTensor {
        flex_mul(&a, &b)
    }

    fn weighted_square_error(p: FlexTensor, t: FlexTensor, w: FlexTensor) -> FlexTensor {
        flex_map3(&p, &t, &w, elementwise::weighted_square_error)
    }

    fn weighted_logistic_loss(x: FlexTensor, z: FlexTensor, w: FlexTensor) -> FlexTensor {
        flex_logistic_loss(&x, &z, &w)
    }

    fn sigmoid(x: FlexTensor) -> FlexTensor {
        flex_transcendental(&x, Function::Sigmoid)
    }

    fn softplus_neg_abs(x: FlexTensor) -> FlexTensor {
        flex_transcendental(&x, Function::SoftplusNegAbs)
    }

    fn batch_norm_train(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
        relu: bool,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let [y, mean, variance] = flex_batch_norm_train(&x, &gamma, &beta, epsilon, relu);
        (y, mean, variance)
    }

    fn batch_norm_train_add(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
        residual: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let [y, mean, variance] = flex_batch_norm_train_add(&x, &gamma, &beta, epsilon, &residual);
        (y, mean, variance)
    }
}

/// The inference normalization's autodiff marker (it is never tracked; see its `FastOps` impl).
#[derive(Debug)]
struct BatchNormInferUntracked;

impl Backward<Flex, 3> for BatchNormInferUntracked {
    type State = ();

    fn backward(self, _ops: Ops<Self::State, 3>, _grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        unreachable!("batch_norm_infer is only run untracked")
    }
}

/// What a training-mode batch norm's backward pass keeps: the checkpointed input and gamma, then
/// beta, and the mean and variance as the forward pass computed them (with gamma and beta they
/// give back the ReLU's mask), epsilon and whether a ReLU followed.
type NormState = (NodeId, NodeId, FlexTensor, FlexTensor, FlexTensor, f64, bool);

/// A training-mode batch norm's gradients for the output gradient `grad_y`, registered for the
/// parents (input, gamma, beta) that take them.
fn register_norm_gradients(
    parents: [Option<NodeId>; 3],
    state: NormState,
    grad_y: &FlexTensor,
    grads: &mut Gradients,
    checkpointer: &mut Checkpointer,
) {
    let [node_x, node_gamma, node_beta] = parents;
    let (x_state, gamma_state, beta, mean, variance, epsilon, relu) = state;
    let x: FlexTensor = checkpointer.retrieve_node_output(x_state);
    let gamma: FlexTensor = checkpointer.retrieve_node_output(gamma_state);
    let layout = channel_layout(&x);
    let gradients = profile::timed(
        || format!("batch norm backward | {}", profile::shape(&dims4(&x))),
        || {
            layout.backward(
                &contiguous_values(&x),
                &contiguous_values(&gamma),
                &contiguous_values(&beta),
                &contiguous_values(&mean),
                &contiguous_values(&variance),
                epsilon,
                relu,
                &contiguous_values(grad_y),
            )
        },
    );
    if let Some(id) = node_x {
        grads.register::<Flex>(id, flex_tensor(gradients.x, dims4(&x).to_vec()));
    }
    if let Some(id) = node_gamma {
        grads.register::<Flex>(id, flex_tensor(gradients.gamma, vec![layout.channels]));
    }
    if let Some(id) = node_beta {
        grads.register::<Flex>(id, flex_tensor(gradients.beta, vec![layout.channels]));
    }
}

#[derive(Debug)]
struct BatchNormTrainBackward;

impl Backward<Flex, 3> for BatchNormTrainBackward {
    type State = NormState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        register_norm_gradients(ops.parents.map(|node| node.map(|node| node.id)), ops.state, &grad_y, grads, checkpointer);
    }
}

/// The batch norm plus residual: the normalization's gradients as [`BatchNormTrainBackward`]'s,
/// and the output gradient itself for the residual.
#[derive(Debug)]
struct BatchNormTrainAddBackward;

impl Backward<Flex, 4> for BatchNormTrainAddBackward {
    type State = NormState;

    fn backward(self, ops: Ops<Self::State, 4>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta, node_residual] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let ids = [node_x, node_gamma, node_beta].map(|node| node.map(|node| node.id));
        register_norm_gradients(ids, ops.state, &grad_y, grads, checkpointer);
        if let Some(node) = node_residual {
            grads.register::<Flex>(node.id, grad_y);
        }
    }
}

#[derive(Debug)]
struct SameConv2dBackward;

impl Backward<Flex, 3> for SameConv2dBackward {
    /// The checkpointed input and weight.
    type State = (NodeId, NodeId);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let (x_state, weight_state) = ops.state;
        let x: FlexTensor = checkpointer.retrieve_node_output(x_state);
        let weight: FlexTensor = checkpointer.retrieve_node_output(weight_state);
        let shape = conv_shape(&x, &weight);
        let want = [node_x.is_some(), node_weight.is_some(), node_bias.is_some()];
        let gradients = profile::timed(
            || format!("conv backward | {}", conv_name(&shape)),
            || shape.backward(&contiguous_values(&x), &contiguous_values(&weight), &contiguous_values(&grad_y), want),
        );
        if let (Some(node), Some(dx)) = (node_x, gradients.x) {
            grads.register::<Flex>(node.id, flex_tensor(dx, dims4(&x).to_vec()));
        }
        if let (Some(node), Some(dw)) = (node_weight, gradients.weight) {
            grads.register::<Flex>(node.id, flex_tensor(dw, dims4(&weight).to_vec()));
        }
        if let (Some(node), Some(db)) = (node_bias, gradients.bias) {
            grads.register::<Flex>(node.id, flex_tensor(db, vec![shape.c_out]));
        }
    }
}

#[derive(Debug)]
struct MaxPool2x2Backward;

impl Backward<Flex, 1> for MaxPool2x2Backward {
    /// The input's shape and each output's winning input.
    type State = ([usize; 4], std::sync::Arc<Vec<u8>>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let (dims, winner) = ops.state;
        if let Some(node) = node_x {
            let [batch, channels, height, width] = dims;
            let layout = Planes { planes: batch * channels, height, width };
            let dx = profile::timed(
                || format!("max pool backward | {}", profile::shape(&dims)),
                || layout.max_pool2x2_backward(&contiguous_values(&grad_y), &winner),
            );
            grads.register::<Flex>(node.id, flex_tensor(dx, dims.to_vec()));
        }
    }
}

#[derive(Debug)]
struct Upsample2xBackward;

impl Backward<Flex, 1> for Upsample2xBackward {
    /// The input's shape.
    type State = [usize; 4];

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        if let Some(node) = node_x {
            let [batch, channels, height, width] = ops.state;
            let layout = Planes { planes: batch * channels, height, width };
            let dx = profile::timed(
                || format!("upsample backward | {}", profile::shape(&ops.state)),
                || layout.upsample2x_backward(&contiguous_values(&grad_y)),
            );
            grads.register::<Flex>(node.id, flex_tensor(dx, ops.state.to_vec()));
        }
    }
}

#[derive(Debug)]
struct AddBackward;

impl Backward<Flex, 2> for AddBackward {
    type State = ();

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_a, node_b] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        // Both operands receive the output's gradient, as from burn's own addition.
        match (node_a, node_b) {
            (Some(a), Some(b)) => {
                grads.register::<Flex>(a.id, grad_y.clone());
                grads.register::<Flex>(b.id, grad_y);
            }
            (Some(node), None) | (None, Some(node)) => grads.register::<Flex>(node.id, grad_y),
            (None, None) => {}
        }
    }
}

#[derive(Debug)]
struct MulBackward;

impl Backward<Flex, 2> for MulBackward {
    /// Both operands.
    type State = (FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_a, node_b] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let (a, b) = ops.state;
        // In burn's order: the left operand's gradient first (g b), then the right's (g a).
        if let Some(node) = node_a {
            grads.register::<Flex>(node.id, flex_map2(&grad_y, &b, |g, b| g * b));
        }
        if let Some(node) = node_b {
            grads.register::<Flex>(node.id, flex_map2(&grad_y, &a, |g, a| g * a));
        }
    }
}

#[derive(Debug)]
struct WeightedSquareErrorBackward;

impl Backward<Flex, 3> for WeightedSquareErrorBackward {
    /// The prediction, target and weight.
    type State = (FlexTensor, FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_p, node_t, node_w] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let (p, t, w) = ops.state;
        if node_p.is_some() || node_t.is_some() {
            let grad_p = flex_tensor(
                elementwise::weighted_square_error_gradients(
                    &contiguous_values(&p),
                    &contiguous_values(&t),
                    &contiguous_values(&w),
                    &contiguous_values(&grad_y),
                ),
                shape_of(&p),
            );
            // The difference's gradient goes to the target negated, as from burn's subtraction.
            if let Some(node) = node_t {
                grads.register::<Flex>(node.id, flex_map(&grad_p, |g| -g));
            }
            if let Some(node) = node_p {
                grads.register::<Flex>(node.id, grad_p);
            }
        }
        if let Some(node) = node_w {
            // g times the square, as from burn's product.
            grads.register::<Flex>(node.id, flex_map3(&p, &t, &grad_y, |p, t, g| g * ((p - t) * (p - t))));
        }
    }
}

#[derive(Debug)]
struct LogisticLossBackward;

impl Backward<Flex, 3> for LogisticLossBackward {
    /// The logits, targets and weights.
    type State = (FlexTensor, FlexTensor, FlexTensor);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_z, node_w] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let (x, z, w) = ops.state;
        let gradients = elementwise::weighted_logistic_loss_gradients(
            &contiguous_values(&x),
            &contiguous_values(&z),
            &contiguous_values(&w),
            &contiguous_values(&grad_y),
            node_z.is_some(),
            node_w.is_some(),
        );
        let shape = shape_of(&x);
        if let (Some(node), Some(dw)) = (node_w, gradients.w) {
            grads.register::<Flex>(node.id, flex_tensor(dw, shape.clone()));
        }
        if let (Some(node), Some(dz)) = (node_z, gradients.z) {
            grads.register::<Flex>(node.id, flex_tensor(dz, shape.clone()));
        }
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex_tensor(gradients.x, shape));
        }
    }
}

#[derive(Debug)]
struct SigmoidBackward;

impl Backward<Flex, 1> for SigmoidBackward {
    /// The output s: the derivative is s (1 - s).
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex_map2(&ops.state, &grad_y, |s, g| g * s * (1.0 - s)));
        }
    }
}

#[derive(Debug)]
struct SoftplusNegAbsBackward;

impl Backward<Flex, 1> for SoftplusNegAbsBackward {
    /// The checkpointed input.
    type State = NodeId;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad_y: FlexTensor = grads.consume::<Flex>(&ops.node);
        let x: FlexTensor = checkpointer.retrieve_node_output(ops.state);
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex_tensor(elementwise::softplus_neg_abs_gradients(&contiguous_values(&x), &contiguous_values(&grad_y)), shape_of(&x)));
        }
    }
}

impl<C: CheckpointStrategy> FastOps for Autodiff<Flex, C> {
    fn add(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        let sum = flex_add(a.primitive(), b.primitive());
        AddBackward.prepare::<C>([a.node(), b.node()]).compute_bound().stateless(sum)
    }

    fn mul(a: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        match MulBackward.prepare::<C>([a.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = flex_mul(a.primitive(), b.primitive());
                prep.finish((a.primitive().clone(), b.primitive().clone()), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_mul(a.primitive(), b.primitive())),
        }
    }

    fn weighted_square_error(p: FloatTensor<Self>, t: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self> {
        let y = flex_map3(p.primitive(), t.primitive(), w.primitive(), elementwise::weighted_square_error);
        match WeightedSquareErrorBackward.prepare::<C>([p.node(), t.node(), w.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((p.primitive().clone(), t.primitive().clone(), w.primitive().clone()), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }

    fn weighted_logistic_loss(x: FloatTensor<Self>, z: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self> {
        let y = flex_logistic_loss(x.primitive(), z.primitive(), w.primitive());
        match LogisticLossBackward.prepare::<C>([x.node(), z.node(), w.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((x.primitive().clone(), z.primitive().clone(), w.primitive().clone()), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }

    fn sigmoid(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match SigmoidBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = flex_transcendental(x.primitive(), Function::Sigmoid);
                prep.finish(y.clone(), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_transcendental(x.primitive(), Function::Sigmoid)),
        }
    }

    fn softplus_neg_abs(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match SoftplusNegAbsBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let y = flex_transcendental(x.primitive(), Function::SoftplusNegAbs);
                prep.finish(x_state, y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_transcendental(x.primitive(), Function::SoftplusNegAbs)),
        }
    }

    /// [`batch_norm`] takes this path only off autodiff; on it the statistics are constants
    /// and only untracked inputs arrive here, so a tracked input is refused rather than given
    /// no gradient.
    fn batch_norm_infer(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> FloatTensor<Self> {
        match BatchNormInferUntracked.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::UnTracked(prep) => prep.finish(flex_batch_norm_infer(
                x.primitive(),
                gamma.primitive(),
                beta.primitive(),
                mean.primitive(),
                variance.primitive(),
                epsilon,
                relu,
            )),
            OpsKind::Tracked(_) => panic!("batch_norm_infer has no backward pass; batch_norm routes tracked inputs to burn's BatchNorm"),
        }
    }

    fn max_pool2x2(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match MaxPool2x2Backward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (y, winner) = flex_max_pool2x2(x.primitive());
                prep.finish((dims4(x.primitive()), std::sync::Arc::new(winner)), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_max_pool2x2(x.primitive()).0),
        }
    }

    fn upsample2x(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match Upsample2xBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = flex_upsample2x(x.primitive());
                prep.finish(dims4(x.primitive()), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_upsample2x(x.primitive())),
        }
    }

    fn same_conv2d(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self> {
        match SameConv2dBackward.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let y = flex_same_conv2d(x.primitive(), weight.primitive(), bias.primitive());
                prep.finish((x_state, weight_state), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(flex_same_conv2d(x.primitive(), weight.primitive(), bias.primitive())),
        }
    }

    fn batch_norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        match BatchNormTrainBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let gamma_state = prep.checkpoint(&gamma);
                let [y, mean, variance] = flex_batch_norm_train(x.primitive(), gamma.primitive(), beta.primitive(), epsilon, relu);
                let state = (x_state, gamma_state, beta.primitive().clone(), mean.clone(), variance.clone(), epsilon, relu);
                (prep.finish(state, y), Self::from_inner(mean), Self::from_inner(variance))
            }
            OpsKind::UnTracked(prep) => {
                let [y, mean, variance] = flex_batch_norm_train(x.primitive(), gamma.primitive(), beta.primitive(), epsilon, relu);
                (prep.finish(y), Self::from_inner(mean), Self::from_inner(variance))
            }
        }
    }

    fn batch_norm_train_add(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        residual: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let nodes = [x.node(), gamma.node(), beta.node(), residual.node()];
        let run = || flex_batch_norm_train_add(x.primitive(), gamma.primitive(), beta.primitive(), epsilon, residual.primitive());
        match BatchNormTrainAddBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let gamma_state = prep.checkpoint(&gamma);
                let [y, mean, variance] = run();
                let state = (x_state, gamma_state, beta.primitive().clone(), mean.clone(), variance.clone(), epsilon, false);
                (prep.finish(state, y), Self::from_inner(mean), Self::from_inner(variance))
            }
            OpsKind::UnTracked(prep) => {
                let [y, mean, variance] = run();
                (prep.finish(y), Self::from_inner(mean), Self::from_inner(variance))
            }
        }
    }
}

/// Whether the fast path can take `x`: the kernels exist for Flex (and autodiff over it) only, so
/// on any other device burn's own ops run.
fn fast_on(kernels: Kernels, x: &Tensor<4>) -> bool {
    kernels == Kernels::Fast && on_flex(x)
}

/// Whether `x` lives on burn's Flex CPU backend (device equality ignores autodiff).
fn on_flex(x: &Tensor<4>) -> bool {
    x.device() == burn::tensor::Device::flex()
}

/// Whether `conv` has the form the fast kernel computes.
fn is_same_conv(conv: &Conv2d) -> bool {
    let [kh, kw] = conv.kernel_size;
    let pad = kh / 2;
    kh == kw
        && kh % 2 == 1
        && conv.stride == [1, 1]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && conv.bias.is_some()
        && matches!(conv.padding, PaddingConfig2d::Explicit(a, b, c, d) if [a, b, c, d] == [pad; 4])
}

thread_local! {
    /// Multiply-adds of the forward convolutions this thread has run (see [`count_multiply_adds`]).
    static CONV_MULTIPLY_ADDS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// The forward multiply-adds of every convolution `run` performs on this thread, counted from
/// the layer shapes (c_out * c_in * k^2 per output pixel), beside `run`'s result.
pub fn count_multiply_adds<R>(run: impl FnOnce() -> R) -> (R, u64) {
    let before = CONV_MULTIPLY_ADDS.get();
    let result = run();
    (result, CONV_MULTIPLY_ADDS.get() - before)
}

/// Every convolution of the network is stride-1 "same", so it has one output pixel per input pixel.
fn record_multiply_adds(conv: &Conv2d, x: &Tensor<4>) {
    let [batch, _, height, width] = x.dims();
    let [c_out, c_in, kh, kw] = conv.weight.dims();
    let count = (batch * height * width * c_out * c_in * kh * kw) as u64;
    CONV_MULTIPLY_ADDS.set(CONV_MULTIPLY_ADDS.get() + count);
}

/// `conv.forward(x)` through the chosen kernels (burn's own when the layer is not a same
/// convolution).
pub fn conv2d(conv: &Conv2d, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    record_multiply_adds(conv, &x);
    if !fast_on(kernels, &x) || !is_same_conv(conv) {
        return conv.forward(x);
    }
    let bias = conv.bias.as_ref().expect("checked by is_same_conv").val();
    Tensor::from_dispatch(<Dispatch as FastOps>::same_conv2d(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        bias.into_dispatch(),
    ))
}

/// `bn.forward(x)`, then ReLU when `relu`, through the chosen kernels. In training (an autodiff
/// device and a trainable layer) the fast path also updates the running statistics exactly as
/// burn's `BatchNorm` does; in inference off autodiff it normalizes with the running statistics
/// in one fused pass (burn's values, bit for bit); on autodiff outside training burn's own
/// layer runs, so that gradients still flow.
pub fn batch_norm(bn: &BatchNorm, x: Tensor<4>, relu: bool, kernels: Kernels) -> Tensor<4> {
    let autodiff = x.device().is_autodiff();
    let training = autodiff && bn.training.is_enabled();
    if fast_on(kernels, &x) && !autodiff {
        let device = x.device();
        return Tensor::from_dispatch(<Dispatch as FastOps>::batch_norm_infer(
            x.into_dispatch(),
            bn.gamma.val().into_dispatch(),
            bn.beta.val().into_dispatch(),
            bn.running_mean.value().to_device(&device).into_dispatch(),
            bn.running_var.value().to_device(&device).into_dispatch(),
            bn.epsilon,
            relu,
        ));
    }
    if !fast_on(kernels, &x) || !training {
        let y = bn.forward(x);
        return if relu { burn_relu(y) } else { y };
    }
    let (y, mean, variance) = <Dispatch as FastOps>::batch_norm_train(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
        relu,
    );
    update_running_statistics(bn, mean, variance);
    Tensor::from_dispatch(y)
}

/// `batch_norm(bn, x, false) + residual` through the chosen kernels: in training on the fast
/// kernels one operation, whose write pass adds the residual (the same bits as the two apart).
pub fn batch_norm_add(bn: &BatchNorm, x: Tensor<4>, residual: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    if !(fast_on(kernels, &x) && training && on_flex(&residual) && x.dims() == residual.dims()) {
        return add(batch_norm(bn, x, false, kernels), residual, kernels);
    }
    let (y, mean, variance) = <Dispatch as FastOps>::batch_norm_train_add(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
        residual.into_dispatch(),
    );
    update_running_statistics(bn, mean, variance);
    Tensor::from_dispatch(y)
}

/// A training-mode batch norm's update of its running statistics from the batch's.
fn update_running_statistics(bn: &BatchNorm, mean: FloatTensor<Dispatch>, variance: FloatTensor<Dispatch>) {
    let (mean, variance) = (Tensor::<1>::from_dispatch(mean), Tensor::<1>::from_dispatch(variance));
    // The running statistics are buffers, never differentiated: kept off autodiff, the
    // operations burn's `RunningState` runs on them at every read (it averages the threads'
    // updates, a division by one here) skip the autodiff layer. `valid()` and `train()` take
    // tensors of either kind.
    let device = mean.device().without_autodiff();
    profile::timed(
        || format!("batch norm running statistics | {} channels", bn.gamma.dims()[0]),
        || {
            bn.running_mean.update(running_update(bn.running_mean.value_sync(), mean, bn.momentum, &device));
            bn.running_var.update(running_update(bn.running_var.value_sync(), variance, bn.momentum, &device));
        },
    );
}

/// burn's `BatchNorm` update of a running statistic, `running * (1 - momentum) + batch *
/// momentum`, on the host values: each product and the sum rounded once in f32, with the
/// momentum rounded to f32 as burn's scalar operations round it, so the bits are those of its
/// four tensor operations, without their dispatch through autodiff for a vector of a few dozen
/// values per layer and step.
fn running_update(running: Tensor<1>, batch: Tensor<1>, momentum: f64, device: &burn::tensor::Device) -> Tensor<1> {
    let values = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().expect("the network runs in f32");
    let (keep, take) = ((1.0 - momentum) as f32, momentum as f32);
    let updated: Vec<f32> = values(running).iter().zip(values(batch.detach())).map(|(&r, b)| r * keep + b * take).collect();
    let len = updated.len();
    Tensor::from_data(TensorData::new(updated, [len]), device)
}

/// `average * decay + live * (1 - decay)` of two Flex tensors of the same shape, each product
/// and the sum rounded once in f32 (with `1 - decay` formed in f32), which are the bits of burn's
/// `mul_scalar`, `mul_scalar` and `add` on them, in one pass and without the three operations'
/// dispatch and buffers; None off Flex or for tensors of different shapes.
pub fn blend_on_flex<const D: usize>(average: &Tensor<D>, live: &Tensor<D>, decay: f32) -> Option<Tensor<D>> {
    let flex = |t: &Tensor<D>| t.clone().try_into_primitive::<Flex>().ok();
    let (average, live) = (flex(average)?, flex(live)?);
    let shape = shape_of(&average);
    if shape != shape_of(&live) {
        return None;
    }
    let take = 1.0 - decay;
    let blended = vectorized(|| {
        contiguous_values(&average).iter().zip(contiguous_values(&live).iter()).map(|(&a, &l)| a * decay + l * take).collect()
    });
    Some(Tensor::from_primitive::<Flex>(flex_tensor(blended, shape)))
}

/// `a + b` through the chosen kernels: on the fast path in parallel chunks, with the same bits.
/// Operands of different shapes (burn broadcasts them) take burn's addition.
pub fn add(a: Tensor<4>, b: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &a) || !on_flex(&b) || a.dims() != b.dims() {
        return a + b;
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::add(a.into_dispatch(), b.into_dispatch()))
}

/// `a * b` through the chosen kernels, as [`add`].
pub fn mul(a: Tensor<4>, b: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &a) || !on_flex(&b) || a.dims() != b.dims() {
        return a * b;
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::mul(a.into_dispatch(), b.into_dispatch()))
}

/// `(p - t).powi_scalar(2) * w` through the chosen kernels, in one parallel pass forward and one
/// backward with burn's bits (operands of different shapes take burn's ops).
pub fn weighted_square_error(p: Tensor<4>, t: Tensor<4>, w: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &p) || !on_flex(&t) || !on_flex(&w) || p.dims() != t.dims() || p.dims() != w.dims() {
        return (p - t).powi_scalar(2) * w;
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::weighted_square_error(p.into_dispatch(), t.into_dispatch(), w.into_dispatch()))
}

/// The weighted binary cross-entropy on logits, `(x.clamp_min(0) - x * z + softplus) * w` with
/// softplus = [`softplus_neg_abs`]`(x)`, through the chosen kernels: on the fast path one parallel
/// pass forward and one backward, with the bits of those operations on that path (operands of
/// different shapes take them one by one).
pub fn weighted_logistic_loss(x: Tensor<4>, z: Tensor<4>, w: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &x) || !on_flex(&z) || !on_flex(&w) || x.dims() != z.dims() || x.dims() != w.dims() {
        let softplus = softplus_neg_abs(x.clone(), kernels);
        return (x.clone().clamp_min(0.0) - x * z + softplus) * w;
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::weighted_logistic_loss(x.into_dispatch(), z.into_dispatch(), w.into_dispatch()))
}

/// The logistic function through the chosen kernels (`libm`'s exp on the fast path).
pub fn sigmoid(x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &x) {
        return burn::tensor::activation::sigmoid(x);
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::sigmoid(x.into_dispatch()))
}

/// log(1 + e^-|x|) through the chosen kernels (`libm`'s exp and log on the fast path).
pub fn softplus_neg_abs(x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &x) {
        return (x.abs().neg().exp() + 1.0).log(); // burn tensor ops: the reference path
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::softplus_neg_abs(x.into_dispatch()))
}

/// `pool.forward(x)` through the chosen kernels; `pool` must be the network's 2x2, stride-2 pool.
pub fn max_pool2x2(pool: &MaxPool2d, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &x) {
        return pool.forward(x);
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::max_pool2x2(x.into_dispatch()))
}

/// `up.forward(x)` through the chosen kernels; `up` must be the network's x2 bilinear,
/// aligned-corner upsampling.
pub fn upsample2x(up: &Interpolate2d, x: Tensor<4>, kernels: Kernels) -> Tensor<4> {
    if !fast_on(kernels, &x) {
        if !on_flex(&x) {
            // burn 0.22's GPU (cubecl) backends have no backward pass for bilinear interpolation
            // ("not supported by JIT backend"), so there it runs as products with its matrices.
            return upsample2x_by_matmul(x);
        }
        return up.forward(x);
    }
    Tensor::from_dispatch(<Dispatch as FastOps>::upsample2x(x.into_dispatch()))
}

/// x2 bilinear, aligned-corner upsampling as Y = A X A^T, in plain 2-D matrix products (which
/// every backend differentiates).
fn upsample2x_by_matmul(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let along_w = interpolation_matrix(w, &device).transpose(); // [w, 2w]
    let along_h = interpolation_matrix(h, &device).transpose(); // [h, 2h]
    let y = x.reshape([b * c * h, w]).matmul(along_w); // [bch, 2w]
    let y = y.reshape([b * c, h, 2 * w]).swap_dims(1, 2).reshape([b * c * 2 * w, h]).matmul(along_h);
    y.reshape([b * c, 2 * w, 2 * h]).swap_dims(1, 2).reshape([b, c, 2 * h, 2 * w])
}

/// The (2n x n) matrix of aligned-corner linear interpolation from n samples to 2n.
fn interpolation_matrix(n: usize, device: &burn::tensor::Device) -> Tensor<2> {
    let out = 2 * n;
    let mut m = vec![0f32; out * n];
    for i in 0..out {
        let source = if n > 1 { i as f64 * (n - 1) as f64 / (out - 1) as f64 } else { 0.0 };
        let low = (source.floor() as usize).min(n - 1);
        let high = (low + 1).min(n - 1);
        let frac = (source - low as f64) as f32;
        m[i * n + low] += 1.0 - frac;
        m[i * n + high] += frac;
    }
    Tensor::from_data(burn::tensor::TensorData::new(m, [out, n]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampling_by_matmul_equals_burns_bilinear_interpolation() {
        use burn::nn::interpolate::{Interpolate2dConfig, InterpolateMode};
        let device = burn::tensor::Device::flex();
        let up = Interpolate2dConfig::new().with_scale_factor(Some([2.0, 2.0])).with_mode(InterpolateMode::Linear).init();
        for [h, w] in [[1, 1], [2, 3], [4, 4], [7, 5]] {
            let x = Tensor::<4>::random([2, 3, h, w], burn::tensor::Distribution::Default, &device);
            let reference: Vec<f32> = up.forward(x.clone()).into_data().try_to_vec::<f32>().unwrap();
            let by_matmul: Vec<f32> = upsample2x_by_matmul(x).into_data().try_to_vec::<f32>().unwrap();
            assert_eq!(reference.len(), by_matmul.len());
            for (a, b) in reference.iter().zip(&by_matmul) {
                assert!((a - b).abs() < 1e-5, "{h} x {w}: {a} vs {b}");
            }
        }
    }
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    fn layer(c_in: usize, c_out: usize, kernel: usize, device: &Device) -> Conv2d {
        Conv2dConfig::new([c_in, c_out], [kernel, kernel])
            .with_padding(PaddingConfig2d::Explicit(kernel / 2, kernel / 2, kernel / 2, kernel / 2))
            .init(device)
    }

    fn max_difference(a: Tensor<4>, b: Tensor<4>) -> f32 {
        (a - b).abs().max().into_scalar()
    }

    #[test]
    fn fast_convolution_matches_burn_in_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(7);
        for (batch, c_in, c_out, size, kernel) in [(2, 3, 5, 8, 3), (1, 8, 4, 16, 1), (3, 2, 16, 12, 7), (2, 16, 16, 4, 3), (2, 8, 16, 21, 7)] {
            let conv = layer(c_in, c_out, kernel, &device);
            assert!(is_same_conv(&conv), "the test layer must take the fast path");
            let x = Tensor::<4>::random([batch, c_in, size, size], Distribution::Default, &device).require_grad();
            let target = Tensor::<4>::random([batch, c_out, size, size], Distribution::Default, &device);
            let run = |kernels: Kernels| {
                let y = conv2d(&conv, x.clone(), kernels);
                let loss = (y.clone() * target.clone()).sum();
                let grads = loss.backward();
                let dx = x.grad(&grads).expect("dx");
                let dw = conv.weight.val().grad(&grads).expect("dW");
                let db = conv.bias.as_ref().unwrap().val().grad(&grads).expect("db");
                (y.inner(), dx, dw, db)
            };
            let (y_fast, dx_fast, dw_fast, db_fast) = run(Kernels::Fast);
            let (y_burn, dx_burn, dw_burn, db_burn) = run(Kernels::Burn);
            let what = format!("b{batch} {c_in}->{c_out} {size}px k{kernel}");
            assert!(max_difference(y_fast, y_burn) < 1e-4, "{what}: outputs differ");
            assert!(max_difference(dx_fast, dx_burn) < 1e-4, "{what}: input gradients differ");
            assert!(max_difference(dw_fast, dw_burn) < 1e-3, "{what}: weight gradients differ");
            let db: f32 = (db_fast - db_burn).abs().max().into_scalar();
            assert!(db < 1e-3, "{what}: bias gradients differ by {db}");
        }
    }

    #[test]
    fn fast_batch_norm_matches_burn_in_values_gradients_and_running_statistics() {
        use burn::module::Module;
        use burn::nn::BatchNormConfig;
        let device = Device::flex().autodiff();
        device.seed(11);
        for (batch, channels, size, relu) in [(2, 3, 8, false), (4, 16, 5, true), (1, 2, 33, true)] {
            // Inputs are drawn once and shared: the device RNG is shared with tests running in
            // parallel, so reseeding it between the two runs would not give them the same draws.
            let gamma_init = Tensor::<1>::random([channels], Distribution::Default, &device);
            let x = (Tensor::<4>::random([batch, channels, size, size], Distribution::Default, &device) * 3.0 - 1.0).require_grad();
            let target = Tensor::<4>::random([batch, channels, size, size], Distribution::Default, &device);
            let run = |kernels: Kernels| {
                // Two identical layers, each trained one step on the same input.
                let bn = BatchNormConfig::new(channels).init(&device);
                let bn = BatchNorm { gamma: burn::module::Param::from_tensor(gamma_init.clone()), ..bn };
                let y = batch_norm(&bn, x.clone(), relu, kernels);
                let grads = (y.clone() * target.clone()).sum().backward();
                let dx = x.grad(&grads).expect("dx");
                let dgamma = bn.gamma.val().grad(&grads).expect("dgamma");
                let dbeta = bn.beta.val().grad(&grads).expect("dbeta");
                let bn = bn.valid();
                (y.inner(), dx, dgamma, dbeta, bn.running_mean.value(), bn.running_var.value())
            };
            let fast = run(Kernels::Fast);
            let burn = run(Kernels::Burn);
            let what = format!("b{batch} c{channels} {size}px relu {relu}");
            assert!(max_difference(fast.0, burn.0) < 1e-4, "{what}: outputs differ");
            assert!(max_difference(fast.1, burn.1) < 1e-4, "{what}: input gradients differ");
            let d1 = |a: Tensor<1>, b: Tensor<1>| -> f32 { (a - b).abs().max().into_scalar() };
            assert!(d1(fast.2, burn.2) < 1e-3, "{what}: gamma gradients differ");
            assert!(d1(fast.3, burn.3) < 1e-3, "{what}: beta gradients differ");
            assert!(d1(fast.4, burn.4) < 1e-5, "{what}: running means differ");
            assert!(d1(fast.5, burn.5) < 1e-5, "{what}: running variances differ");
        }
    }

    /// Off autodiff the fused normalization gives burn's `BatchNorm` + `relu` values bit for bit,
    /// with running statistics away from their initial 0 / 1.
    #[test]
    fn fast_inference_batch_norm_equals_burns_bit_for_bit() {
        use burn::module::{Param, RunningState};
        use burn::nn::BatchNormConfig;
        let device = Device::flex();
        device.seed(17);
        for (batch, channels, size, relu) in [(2, 3, 8, false), (1, 16, 5, true), (3, 2, 33, true)] {
            let random = |shape: [usize; 1]| Tensor::<1>::random(shape, Distribution::Default, &device);
            let bn = BatchNormConfig::new(channels).init(&device);
            let bn = BatchNorm {
                gamma: Param::from_tensor(random([channels]) * 2.0 - 0.5),
                beta: Param::from_tensor(random([channels]) - 0.5),
                running_mean: RunningState::new(random([channels]) - 0.3),
                running_var: RunningState::new(random([channels]) * 3.0 + 0.01),
                ..bn
            };
            let x = Tensor::<4>::random([batch, channels, size, size], Distribution::Default, &device) * 3.0 - 1.0;
            let fast = batch_norm(&bn, x.clone(), relu, Kernels::Fast).into_data();
            let burn = batch_norm(&bn, x, relu, Kernels::Burn).into_data();
            let bits = |data: TensorData| data.try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(fast), bits(burn), "b{batch} c{channels} {size}px relu {relu}");
        }
    }

    /// The element-wise operations give burn's bits in values and in every operand's gradient,
    /// an operand shared by both sides (x * x, x + x) included.
    #[test]
    fn fast_elementwise_operations_equal_burns_bit_for_bit_in_values_and_gradients() {
        let device = Device::flex().autodiff();
        let bits = |t: Tensor<4>| -> Vec<u32> { t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
        // More values than one parallel chunk, so that the split is exercised.
        let shape = [3, 5, 37, 41];
        let draw = || Tensor::<4>::random(shape, Distribution::Default, &device) * 4.0 - 2.0;
        let (a0, b0, w0, g) = (draw(), draw(), draw().abs(), draw());
        type Op = fn(Tensor<4>, Tensor<4>, Tensor<4>, Kernels) -> Tensor<4>;
        let ops: [(&str, Op); 5] = [
            ("add", |a, b, _, k| add(a, b, k)),
            ("add shared", |a, _, _, k| add(a.clone(), a, k)),
            ("mul", |a, b, _, k| mul(a, b, k)),
            ("mul shared", |a, _, _, k| mul(a.clone(), a, k)),
            ("weighted square error", |a, b, w, k| weighted_square_error(a, b, w, k)),
        ];
        for (name, op) in ops {
            let run = |kernels: Kernels| {
                let (a, b, w) = (a0.clone().require_grad(), b0.clone().require_grad(), w0.clone().require_grad());
                let y = op(a.clone(), b.clone(), w.clone(), kernels);
                let grads = (y.clone() * g.clone()).sum().backward();
                let grad = |t: &Tensor<4>| t.grad(&grads).map(bits);
                (bits(y.inner()), grad(&a), grad(&b), grad(&w))
            };
            let (fast, burn) = (run(Kernels::Fast), run(Kernels::Burn));
            assert!(fast.0 == burn.0, "{name}: values differ");
            assert!(fast.1 == burn.1, "{name}: first operand's gradients differ");
            assert!(fast.2 == burn.2, "{name}: second operand's gradients differ");
            assert!(fast.3 == burn.3, "{name}: weight gradients differ");
        }
    }

    /// The fused logistic loss gives the bits of the operations it replaces (with the fast
    /// softplus, which the loss used) in values and in every operand's gradient, including values
    /// at and around the clamp's and the softplus's kinks.
    /// A residual block's last batch norm and its shortcut's sum as one operation give the two
    /// operations' bits: the output, the gradients of the input, gamma, beta and the residual,
    /// and the running statistics; with the residual tracked and not, on shapes with partial
    /// 16-value chunks. Fails if the write pass rounds the sum differently (the shift and the
    /// residual added first, tried) or the residual's gradient is not the output's.
    #[test]
    fn the_batch_norm_with_its_residual_equals_the_two_operations_bit_for_bit() {
        use burn::module::Module;
        use burn::nn::BatchNormConfig;
        let device = Device::flex().autodiff();
        let bits1 = |t: Tensor<1>| -> Vec<u32> { t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
        let bits = |t: Tensor<4>| -> Vec<u32> { t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
        for (batch, channels, size) in [(2, 3, 8), (4, 16, 5), (1, 2, 33)] {
            let shape = [batch, channels, size, size];
            let draw = || Tensor::<4>::random(shape, Distribution::Default, &device) * 3.0 - 1.0;
            let (x0, r0, g) = (draw(), draw(), draw());
            let gamma0 = Tensor::<1>::random([channels], Distribution::Default, &device) + 0.5;
            let beta0 = Tensor::<1>::random([channels], Distribution::Default, &device) - 0.5;
            for track_residual in [true, false] {
                let run = |fused: bool| {
                    let bn = BatchNormConfig::new(channels).init(&device);
                    let bn = BatchNorm {
                        gamma: burn::module::Param::from_tensor(gamma0.clone()),
                        beta: burn::module::Param::from_tensor(beta0.clone()),
                        ..bn
                    };
                    let x = x0.clone().require_grad();
                    let r = if track_residual { r0.clone().require_grad() } else { r0.clone() };
                    let y = if fused {
                        batch_norm_add(&bn, x.clone(), r.clone(), Kernels::Fast)
                    } else {
                        add(batch_norm(&bn, x.clone(), false, Kernels::Fast), r.clone(), Kernels::Fast)
                    };
                    let grads = (y.clone() * g.clone()).sum().backward();
                    let dx = x.grad(&grads).map(bits);
                    let dr = r.grad(&grads).map(bits);
                    let dgamma = bn.gamma.val().grad(&grads).map(bits1);
                    let dbeta = bn.beta.val().grad(&grads).map(bits1);
                    let bn = bn.valid();
                    (bits(y.inner()), dx, dr, dgamma, dbeta, bits1(bn.running_mean.value()), bits1(bn.running_var.value()))
                };
                let (fused, parts) = (run(true), run(false));
                let what = format!("b{batch} c{channels} {size}px, residual tracked {track_residual}");
                assert!(fused.0 == parts.0, "{what}: values differ");
                assert!(fused.1.is_some() && fused.1 == parts.1, "{what}: input gradients differ");
                assert!(fused.2.is_some() == track_residual && fused.2 == parts.2, "{what}: residual gradients differ");
                assert!(fused.3.is_some() && fused.3 == parts.3, "{what}: gamma gradients differ");
                assert!(fused.4.is_some() && fused.4 == parts.4, "{what}: beta gradients differ");
                assert!(fused.5 == parts.5 && fused.6 == parts.6, "{what}: running statistics differ");
            }
        }
    }

    #[test]
    fn the_fused_logistic_loss_equals_its_operations_bit_for_bit() {
        let device = Device::flex().autodiff();
        let bits = |t: Tensor<4>| -> Vec<u32> { t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits).collect() };
        let shape = [3, 5, 37, 41];
        let draw = || Tensor::<4>::random(shape, Distribution::Default, &device) * 12.0 - 6.0;
        let len = shape.iter().product::<usize>();
        // Every 7th logit exactly 0, -0 or tiny, where the clamp and the softplus's slope turn.
        let mut logits = draw().into_data().try_to_vec::<f32>().unwrap();
        for (i, v) in logits.iter_mut().enumerate().step_by(7) {
            *v = [0.0, -0.0, 1e-30, -1e-30, 95.0, -95.0][i / 7 % 6];
        }
        let x0 = Tensor::<4>::from_data(TensorData::new(logits, shape), &device);
        let z0 = draw().greater_elem(0.0).float();
        let (w0, g) = (draw().abs(), draw());
        assert_eq!(x0.dims().iter().product::<usize>(), len);
        for (track_z, track_w) in [(false, false), (true, true)] {
            let run = |fused: bool| {
                let x = x0.clone().require_grad();
                let z = if track_z { z0.clone().require_grad() } else { z0.clone() };
                let w = if track_w { w0.clone().require_grad() } else { w0.clone() };
                let y = if fused {
                    weighted_logistic_loss(x.clone(), z.clone(), w.clone(), Kernels::Fast)
                } else {
                    let softplus = softplus_neg_abs(x.clone(), Kernels::Fast);
                    (x.clone().clamp_min(0.0) - x.clone() * z.clone() + softplus) * w.clone()
                };
                let grads = (y.clone() * g.clone()).sum().backward();
                let grad = |t: &Tensor<4>| t.grad(&grads).map(bits);
                (bits(y.inner()), grad(&x), grad(&z), grad(&w))
            };
            let (fused, parts) = (run(true), run(false));
            let what = format!("targets tracked {track_z}, weights tracked {track_w}");
            assert!(fused.0 == parts.0, "{what}: values differ");
            assert!(fused.1.is_some() && fused.1 == parts.1, "{what}: logit gradients differ");
            assert!(fused.2 == parts.2, "{what}: target gradients differ");
            assert!(fused.3 == parts.3, "{what}: weight gradients differ");
        }
    }

    #[test]
    fn fast_pooling_and_upsampling_match_burn_in_values_and_gradients() {
        use burn::nn::interpolate::{Interpolate2dConfig, InterpolateMode};
        use burn::nn::pool::MaxPool2dConfig;
        let device = Device::flex().autodiff();
        device.seed(13);
        let pool = MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init();
        let up = Interpolate2dConfig::new()
            .with_scale_factor(Some([2.0, 2.0]))
            .with_mode(InterpolateMode::Linear)
            .with_align_corners(true)
            .init();
        for (batch, channels, size) in [(2, 3, 8), (1, 16, 4), (3, 2, 2), (1, 1, 16)] {
            let x = Tensor::<4>::random([batch, channels, size, size], Distribution::Default, &device).require_grad();
            let what = format!("b{batch} c{channels} {size}px");
            for (name, op) in [("max pool", 0), ("upsample", 1)] {
                let out_size = if op == 0 { size / 2 } else { size * 2 };
                // Drawn once and shared by both runs (the device RNG is shared between tests).
                let target = Tensor::<4>::random([batch, channels, out_size, out_size], Distribution::Default, &device);
                let run = |kernels: Kernels| {
                    let y = if op == 0 { max_pool2x2(&pool, x.clone(), kernels) } else { upsample2x(&up, x.clone(), kernels) };
                    let grads = (y.clone() * target.clone()).sum().backward();
                    (y.inner(), x.grad(&grads).expect("dx"))
                };
                let (y_fast, dx_fast) = run(Kernels::Fast);
                let (y_burn, dx_burn) = run(Kernels::Burn);
                assert_eq!(y_fast.dims(), y_burn.dims(), "{name} {what}: shapes differ");
                assert!(max_difference(y_fast, y_burn) < 1e-5, "{name} {what}: outputs differ");
                assert!(max_difference(dx_fast, dx_burn) < 1e-4, "{name} {what}: input gradients differ");
            }
        }
    }

    #[test]
    fn the_fast_path_is_taken_on_flex_with_and_without_autodiff() {
        let x = Tensor::<4>::zeros([1, 1, 2, 2], &Device::flex());
        assert!(fast_on(Kernels::Fast, &x));
        assert!(fast_on(Kernels::Fast, &Tensor::<4>::zeros([1, 1, 2, 2], &Device::flex().autodiff())));
        assert!(!fast_on(Kernels::Burn, &x));
    }
}
