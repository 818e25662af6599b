//! Fused operations with backward passes of their own, for burn's `flex` CPU backend.
//!
//! burn 0.22's autodiff has no layer norm op (ten small ops with ten backward steps), its
//! GELU calls libm's scalar `erf`, its softmax is five ops, and cutting images into patches
//! is a reshape, a permute and a strided copy. [`layer_norm`], [`scaled_softmax`] (attention's
//! division by `sqrt(dh)` inside it) and [`patches`] are one op each forward and backward, and
//! [`gelu`] computes `erf` without a library call, vectorised ([`math`]); see
//! docs/training_speed.md for what each gives a `tiny` training step. [`attention`] can also
//! run as one op over every row and head in the linear layers' `[B, n, H * dh]` layout; it
//! keeps a quarter of the floats a score that the decomposed form keeps, but is slower than
//! it in a whole step, so it runs only when `G2A_FUSED` names it. On any other backend each
//! is burn's own form, as its modules compute it.

pub mod kernels;
pub mod math;
pub mod norm;
pub mod patches;
pub mod simd;
pub mod softmax;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, ExtensionType, Flex, backend_extension};
use burn::nn::LayerNorm;
use burn::tensor::activation;
use burn::tensor::{Device, Tensor, TensorData};

use kernels::Dims;
use rayon::prelude::*;

/// Queries, keys and values of one attention call, `[B, nq, H dh]`, `[B, nk, H dh]` twice.
#[derive(ExtensionType)]
pub struct Qkv<B: Backend> {
    /// Queries.
    pub q: FloatTensor<B>,
    /// Keys.
    pub k: FloatTensor<B>,
    /// Values.
    pub v: FloatTensor<B>,
}

/// A layer norm's input `[.., d]` and its scale and shift `[d]`.
#[derive(ExtensionType)]
pub struct NormInput<B: Backend> {
    /// The input.
    pub x: FloatTensor<B>,
    /// The scale.
    pub gamma: FloatTensor<B>,
    /// The shift.
    pub beta: FloatTensor<B>,
}

/// The fused operations, on `flex` and on `flex` with autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// Multi-head attention of `heads` heads: `[B, nq, H dh]` out.
    fn fused_attention(#[extension_type] qkv: Qkv<Self>, heads: usize) -> FloatTensor<Self>;
    /// Layer norm over the last dimension.
    fn fused_layer_norm(#[extension_type] input: NormInput<Self>, epsilon: f32) -> FloatTensor<Self>;
    /// GELU, elementwise.
    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `softmax(x * scale)` over the last dimension, `scale` > 0.
    fn fused_softmax(x: FloatTensor<Self>, scale: f32) -> FloatTensor<Self>;
    /// Images `[B, C, H, W]` cut into patches of `patch` pixels a side: `[B, P, C patch^2]`.
    fn fused_patches(x: FloatTensor<Self>, patch: usize) -> FloatTensor<Self>;
}

/// The epsilon of every layer norm of the model (burn's default, set explicitly where each
/// norm is made so that [`layer_norm`] uses the one the module has).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// `norm.forward(x)`, fused on `flex`. `norm` must have been made with [`LAYER_NORM_EPS`]
/// (burn keeps a norm's epsilon private) and a shift.
pub fn layer_norm<const D: usize>(norm: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    if !fused("norm", &x.device()) {
        return norm.forward(x);
    }
    layer_norm_op(norm, x)
}

fn layer_norm_op<const D: usize>(norm: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let beta = norm.beta.as_ref().expect("the model's layer norms have a shift");
    let input =
        NormInput { x: x.into_dispatch(), gamma: norm.gamma.val().into_dispatch(), beta: beta.val().into_dispatch() };
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_layer_norm(input, LAYER_NORM_EPS as f32))
}

/// GELU (burn's exact form), fused on `flex`.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !fused("gelu", &x.device()) {
        return activation::gelu(x);
    }
    gelu_op(x)
}

fn gelu_op<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_gelu(x.into_dispatch()))
}

/// `softmax(x / divisor)` over the last dimension (`divisor` > 0: attention's `sqrt(dh)`),
/// fused on `flex`.
pub fn scaled_softmax<const D: usize>(x: Tensor<D>, divisor: f32) -> Tensor<D> {
    if !fused("softmax", &x.device()) {
        return activation::softmax(x.div_scalar(divisor), D - 1);
    }
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_softmax(x.into_dispatch(), 1.0 / divisor))
}

/// Images `[B, C, H, W]` cut into `[B, (H/p)(W/p), C p p]` patches of `p` pixels a side, in
/// row-major order of patches, each patch channel-major; fused on `flex`.
pub fn patches(x: Tensor<4>, p: usize) -> Tensor<3> {
    if !fused("patches", &x.device()) {
        return decomposed_patches(x, p);
    }
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_patches(x.into_dispatch(), p))
}

/// [`patches`] in burn's tensor operations: a reshape, a permute and a reshape.
fn decomposed_patches(x: Tensor<4>, p: usize) -> Tensor<3> {
    let [b, c, h, w] = x.dims();
    let (gh, gw) = (h / p, w / p);
    x.reshape([b, c, gh, p, gw, p]).permute([0, 2, 4, 1, 3, 5]).reshape([b, gh * gw, c * p * p])
}

/// Whether `device` computes with `flex`, where the fused operations run.
pub fn is_flex(device: &Device) -> bool {
    matches!(device.as_dispatch().clone().inner(), DispatchDevice::Flex(_))
}

/// The fused operations a build runs by default: all but the attention. The fused attention
/// is measured slower in a whole step than burn's decomposed form with the fused softmax (its
/// matrix products are loops of its own where the decomposed form's are the `gemm` crate's;
/// docs/training_speed.md), so it runs only when named.
const DEFAULT_FUSED: [&str; 4] = ["norm", "gelu", "softmax", "patches"];

/// Whether the fused operation `name` (`attention`, `norm`, `gelu`, `softmax`, `patches`)
/// runs on `device`: on `flex`, when `G2A_FUSED` (a comma-separated list of names, `0` for
/// none) names it, or by [`DEFAULT_FUSED`] when it is unset.
fn fused(name: &str, device: &Device) -> bool {
    static ON: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    let on = ON.get_or_init(|| match std::env::var("G2A_FUSED") {
        Ok(list) => list.split(',').map(|s| s.trim().to_string()).collect(),
        Err(_) => DEFAULT_FUSED.map(String::from).to_vec(),
    });
    on.iter().any(|n| n == name) && is_flex(device)
}

/// `softmax(q k^T / sqrt(dh)) v` over `heads` heads of `q: [B, nq, d]`, `k, v: [B, nk, d]`,
/// the heads side by side in `d` (as `MultiHeadAttention`'s linear layers give them):
/// `[B, nq, d]`, ready for the output layer.
pub fn attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize) -> Tensor<3> {
    if fused("attention", &q.device()) {
        return attention_op(q, k, v, heads);
    }
    decomposed_attention(q, k, v, heads)
}

/// [`attention`] in burn's tensor operations, as `MultiHeadAttention` computes it.
fn decomposed_attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize) -> Tensor<3> {
    let ([b, nq, d], [_, nk, _]) = (q.dims(), k.dims());
    let dh = d / heads;
    let split = |x: Tensor<3>, n: usize| x.reshape([b, n, heads, dh]).swap_dims(1, 2);
    let scores = split(q, nq).matmul(split(k, nk).transpose());
    scaled_softmax(scores, (dh as f32).sqrt()).matmul(split(v, nk)).swap_dims(1, 2).reshape([b, nq, d])
}

fn attention_op(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize) -> Tensor<3> {
    let qkv = Qkv { q: q.into_dispatch(), k: k.into_dispatch(), v: v.into_dispatch() };
    Tensor::from_dispatch(<Dispatch as FusedOps>::fused_attention(qkv, heads))
}

/// The sizes of a call, checked: the three tensors' shapes agree and `heads` divides `d`.
fn dims(q: &FlexTensor, k: &FlexTensor, v: &FlexTensor, heads: usize) -> Dims {
    let (qs, ks, vs) = (q.layout().shape(), k.layout().shape(), v.layout().shape());
    assert!(qs.num_dims() == 3 && ks.num_dims() == 3, "fused attention takes [B, n, d] tensors");
    assert!(ks == vs && qs[0] == ks[0] && qs[2] == ks[2], "fused attention: q {qs:?}, k {ks:?}, v {vs:?}");
    assert!(heads > 0 && qs[2] % heads == 0, "fused attention: {heads} heads do not divide {}", qs[2]);
    Dims { batch: qs[0], nq: qs[1], nk: ks[1], heads, dh: qs[2] / heads }
}

/// A tensor's floats, in its logical order.
fn floats(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec()),
    }
}

fn tensor<S: Into<burn::tensor::Shape>>(data: Vec<f32>, shape: S) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape))
}

fn shape_of(t: &FlexTensor) -> burn::tensor::Shape {
    t.layout().shape().clone()
}

/// The layer norm's output, and each row's mean and reciprocal standard deviation.
fn norm_forward(input: &NormInput<Flex>, eps: f32) -> (FlexTensor, Vec<f32>, Vec<f32>) {
    let (gamma, beta) = (floats(&input.gamma), floats(&input.beta));
    let shape = shape_of(&input.x);
    assert!(
        shape.num_dims() >= 1 && shape[shape.num_dims() - 1] == gamma.len() && beta.len() == gamma.len(),
        "fused layer norm: input {shape:?}, {} scales, {} shifts",
        gamma.len(),
        beta.len()
    );
    let (y, mean, rstd) = norm::forward(&floats(&input.x), &gamma, &beta, eps);
    (tensor(y, shape), mean, rstd)
}

/// GELU of every element of `x`.
fn gelu_forward(x: &FlexTensor) -> FlexTensor {
    let xs = floats(x);
    let mut out = vec![0.0f32; xs.len()];
    out.par_chunks_mut(4096).zip(xs.par_chunks(4096)).for_each(|(o, x)| gelu_values_wide(o, x));
    tensor(out, shape_of(x))
}

/// GELU's input gradient: `grad` times its slope at each element of `x`.
fn gelu_backward(x: &FlexTensor, grad: &FlexTensor) -> FlexTensor {
    let (xs, gs) = (floats(x), floats(grad));
    let mut out = vec![0.0f32; xs.len()];
    out.par_chunks_mut(4096)
        .zip(xs.par_chunks(4096))
        .zip(gs.par_chunks(4096))
        .for_each(|((o, x), g)| gelu_gradients_wide(o, x, g));
    tensor(out, shape_of(x))
}

simd::kernel! {
    /// GELU of each of `x` into `out`.
    fn gelu_values / gelu_values_wide(out: &mut [f32], x: &[f32]) {
        for (o, &x) in out.iter_mut().zip(x) {
            *o = math::gelu(x);
        }
    }
}

simd::kernel! {
    /// `grad` times GELU's slope at each of `x`, into `out`.
    fn gelu_gradients / gelu_gradients_wide(out: &mut [f32], x: &[f32], grad: &[f32]) {
        for ((o, &x), &g) in out.iter_mut().zip(x).zip(grad) {
            *o = g * math::gelu_slope(x);
        }
    }
}

/// The softmax's rows: the last dimension's length.
fn last_len(x: &FlexTensor) -> usize {
    let shape = shape_of(x);
    assert!(shape.num_dims() >= 1 && shape[shape.num_dims() - 1] > 0, "fused softmax: input {shape:?}");
    shape[shape.num_dims() - 1]
}

fn softmax_forward(x: &FlexTensor, scale: f32) -> FlexTensor {
    tensor(softmax::forward(&floats(x), last_len(x), scale), shape_of(x))
}

/// The sizes of a [`patches`] call on images of `shape`.
fn patch_dims(shape: &burn::tensor::Shape, patch: usize) -> patches::Dims {
    assert!(shape.num_dims() == 4, "fused patches take [B, C, H, W] images, not {shape:?}");
    patches::Dims { batch: shape[0], channels: shape[1], height: shape[2], width: shape[3], patch }
}

/// The shape of the patches of images of `d`'s sizes.
fn patches_shape(d: patches::Dims) -> [usize; 3] {
    let p = d.patch;
    [d.batch, (d.height / p) * (d.width / p), d.channels * p * p]
}

/// The patches of `x`, and the sizes the backward step keeps.
fn patches_forward(x: &FlexTensor, patch: usize) -> (FlexTensor, patches::Dims) {
    let d = patch_dims(&shape_of(x), patch);
    (tensor(patches::forward(&floats(x), d), patches_shape(d)), d)
}

fn flex_forward(q: &FlexTensor, k: &FlexTensor, v: &FlexTensor, heads: usize, probs: Option<&mut [f32]>) -> FlexTensor {
    let d = dims(q, k, v, heads);
    let out = kernels::forward(&floats(q), &floats(k), &floats(v), d, probs);
    tensor(out, [d.batch, d.nq, d.width()])
}

impl FusedOps for Flex {
    fn fused_attention(qkv: Qkv<Self>, heads: usize) -> FloatTensor<Self> {
        flex_forward(&qkv.q, &qkv.k, &qkv.v, heads, None)
    }

    fn fused_layer_norm(input: NormInput<Self>, epsilon: f32) -> FloatTensor<Self> {
        norm_forward(&input, epsilon).0
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        gelu_forward(&x)
    }

    fn fused_softmax(x: FloatTensor<Self>, scale: f32) -> FloatTensor<Self> {
        softmax_forward(&x, scale)
    }

    fn fused_patches(x: FloatTensor<Self>, patch: usize) -> FloatTensor<Self> {
        patches_forward(&x, patch).0
    }
}

/// The backward step of [`layer_norm`]: the input, the scale, and each row's mean and
/// reciprocal standard deviation kept.
#[derive(Debug)]
struct NormBackward;

impl Backward<Flex, 3> for NormBackward {
    type State = (FlexTensor, FlexTensor, Vec<f32>, Vec<f32>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x, gamma, mean, rstd) = ops.state;
        let (dx, dgamma, dbeta) = norm::backward(&floats(&x), &floats(&gamma), &mean, &rstd, &floats(&grad));
        let d = dgamma.len();
        for (node, g, shape) in
            [(node_x, dx, shape_of(&x)), (node_gamma, dgamma, [d].into()), (node_beta, dbeta, [d].into())]
        {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, tensor(g, shape));
            }
        }
    }
}

/// The backward step of [`gelu`]: its input kept.
#[derive(Debug)]
struct GeluBackward;

impl Backward<Flex, 1> for GeluBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        one_input_backward(ops, grads, gelu_backward);
    }
}

/// The backward step of an op of one input: the input's gradient, when it is tracked, from
/// the state the op kept and the output's gradient.
fn one_input_backward<S: Clone + Send + std::fmt::Debug + 'static>(
    ops: Ops<S, 1>,
    grads: &mut Gradients,
    input_grad: impl FnOnce(&S, &FlexTensor) -> FlexTensor,
) {
    let [node] = ops.parents;
    let grad = grads.consume::<Flex>(&ops.node);
    if let Some(node) = node {
        grads.register::<Flex>(node.id, input_grad(&ops.state, &grad));
    }
}

/// The backward step of [`scaled_softmax`]: its output and scale kept.
#[derive(Debug)]
struct SoftmaxBackward {
    scale: f32,
}

impl Backward<Flex, 1> for SoftmaxBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        one_input_backward(ops, grads, |y, grad| {
            tensor(softmax::backward(&floats(y), &floats(grad), last_len(y), self.scale), shape_of(y))
        });
    }
}

/// The backward step of [`patches`]: the images' sizes kept.
#[derive(Debug)]
struct PatchesBackward;

impl Backward<Flex, 1> for PatchesBackward {
    type State = patches::Dims;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        one_input_backward(ops, grads, |d, grad| {
            tensor(patches::backward(&floats(grad), *d), [d.batch, d.channels, d.height, d.width])
        });
    }
}

/// The backward step of [`attention`]: the forward's inputs and softmax probabilities kept.
#[derive(Debug)]
struct AttentionBackward {
    heads: usize,
}

impl Backward<Flex, 3> for AttentionBackward {
    type State = (FlexTensor, FlexTensor, FlexTensor, Vec<f32>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_q, node_k, node_v] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (q, k, v, probs) = ops.state;
        let d = dims(&q, &k, &v, self.heads);
        let (dq, dk, dv) = kernels::backward(&floats(&q), &floats(&k), &floats(&v), &probs, &floats(&grad), d);
        let kv = [d.batch, d.nk, d.width()];
        for (node, g, shape) in [(node_q, dq, [d.batch, d.nq, d.width()]), (node_k, dk, kv), (node_v, dv, kv)] {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, tensor(g, shape));
            }
        }
    }
}

impl<C: CheckpointStrategy> FusedOps for Autodiff<Flex, C> {
    fn fused_attention(qkv: Qkv<Self>, heads: usize) -> FloatTensor<Self> {
        let Qkv { q, k, v } = qkv;
        let step = AttentionBackward { heads };
        match step.prepare::<C>([q.node(), k.node(), v.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (q, k, v) = (q.primitive().clone(), k.primitive().clone(), v.primitive().clone());
                let mut probs = vec![0.0f32; dims(&q, &k, &v, heads).probs_len()];
                let out = flex_forward(&q, &k, &v, heads, Some(&mut probs));
                prep.finish((q, k, v, probs), out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(flex_forward(q.primitive(), k.primitive(), v.primitive(), heads, None))
            }
        }
    }

    fn fused_layer_norm(input: NormInput<Self>, epsilon: f32) -> FloatTensor<Self> {
        let NormInput { x, gamma, beta } = input;
        let nodes = [x.node(), gamma.node(), beta.node()];
        let flex =
            NormInput { x: x.primitive().clone(), gamma: gamma.primitive().clone(), beta: beta.primitive().clone() };
        let (out, mean, rstd) = norm_forward(&flex, epsilon);
        match NormBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((flex.x, flex.gamma, mean, rstd), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let out = gelu_forward(x.primitive());
        match GeluBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(x.primitive().clone(), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_patches(x: FloatTensor<Self>, patch: usize) -> FloatTensor<Self> {
        let (out, d) = patches_forward(x.primitive(), patch);
        match PatchesBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(d, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_softmax(x: FloatTensor<Self>, scale: f32) -> FloatTensor<Self> {
        let out = softmax_forward(x.primitive(), scale);
        match (SoftmaxBackward { scale }).prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(out.clone(), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LayerNormConfig;
    use burn::tensor::Distribution;

    fn random<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
        Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().expect("f32")
    }

    fn close(a: &[f32], b: &[f32], tolerance: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < tolerance, "{what}: {x} against {y}");
        }
    }

    /// Runs `op` on fresh leaves made from `inputs` and returns its output and the inputs'
    /// gradients of `sum(output * weights)`.
    fn run<const D: usize, const E: usize>(
        inputs: &[Tensor<D>],
        weights: &Tensor<E>,
        op: impl Fn(&[Tensor<D>]) -> Tensor<E>,
    ) -> Vec<Vec<f32>> {
        let device = weights.device();
        let leaves: Vec<Tensor<D>> =
            inputs.iter().map(|t| Tensor::<D>::from_data(t.clone().into_data(), &device).require_grad()).collect();
        let out = op(&leaves);
        let grads = (out.clone() * weights.clone()).sum().backward();
        let mut all = vec![values(out)];
        all.extend(leaves.iter().map(|t| values(t.grad(&grads).expect("a gradient"))));
        all
    }

    fn flex() -> Device {
        let device = Device::flex().autodiff();
        assert!(is_flex(&device), "the fused path is the one under test");
        device
    }

    /// The fused op against burn's decomposed attention, forward and gradients, on `flex`.
    #[test]
    fn fused_attention_gives_the_decomposed_forms_values_and_gradients() {
        let device = flex();
        let inputs = [random([3, 5, 8], &device), random([3, 7, 8], &device), random([3, 7, 8], &device)];
        let weights = random([3, 5, 8], &device);
        let fused = run(&inputs, &weights, |t| attention_op(t[0].clone(), t[1].clone(), t[2].clone(), 2));
        let plain = run(&inputs, &weights, |t| decomposed_attention(t[0].clone(), t[1].clone(), t[2].clone(), 2));
        for (i, what) in ["output", "query gradient", "key gradient", "value gradient"].iter().enumerate() {
            close(&fused[i], &plain[i], 1e-5, what);
        }
    }

    /// The fused layer norm against burn's `LayerNorm`, forward and gradients of the input,
    /// the scale and the shift, over more rows than one parallel block.
    #[test]
    fn fused_layer_norm_gives_burns_values_and_gradients() {
        let device = flex();
        let d = 24;
        let norm = LayerNormConfig::new(d).with_epsilon(LAYER_NORM_EPS).init(&device);
        let x = random([150, d], &device) * 2.0 + 0.5;
        let (gamma, beta) = (random([d], &device) * 0.3 + 1.0, random([d], &device));
        let weights = random([150, d], &device);
        let run = |fused: bool| {
            let leaf = |t: &Tensor<1>| Tensor::<1>::from_data(t.clone().into_data(), &device).require_grad();
            let (g, b) = (leaf(&gamma), leaf(&beta));
            let mut n = norm.clone();
            n.gamma = burn::module::Param::from_tensor(g.clone());
            n.beta = Some(burn::module::Param::from_tensor(b.clone()));
            let xl = Tensor::<2>::from_data(x.clone().into_data(), &device).require_grad();
            let out = if fused { layer_norm_op(&n, xl.clone()) } else { n.forward(xl.clone()) };
            let grads = (out.clone() * weights.clone()).sum().backward();
            let grad = |t: &Tensor<1>| values(t.grad(&grads).expect("a gradient"));
            vec![values(out), values(xl.grad(&grads).expect("a gradient")), grad(&g), grad(&b)]
        };
        let (fused, plain) = (run(true), run(false));
        for (i, what) in ["output", "input gradient", "scale gradient", "shift gradient"].iter().enumerate() {
            close(&fused[i], &plain[i], 2e-4, what);
        }
    }

    /// The fused softmax against burn's of the divided scores, forward and gradient, over more
    /// rows than one parallel block.
    #[test]
    fn fused_softmax_gives_burns_values_and_gradients() {
        let device = flex();
        let inputs = [random([3, 4, 30, 17], &device) * 4.0];
        let weights = random([3, 4, 30, 17], &device);
        let fused = run(&inputs, &weights, |t| scaled_softmax(t[0].clone(), 4.0));
        let plain = run(&inputs, &weights, |t| activation::softmax(t[0].clone().div_scalar(4.0), 3));
        close(&fused[0], &plain[0], 1e-6, "output");
        close(&fused[1], &plain[1], 1e-6, "gradient");
    }

    /// The fused patches against burn's reshape and permute, forward and gradient, for one
    /// channel and three, square and not.
    #[test]
    fn fused_patches_give_burns_values_and_gradients() {
        let device = flex();
        for (shape, p) in [([2, 3, 8, 12], 4), ([3, 1, 6, 6], 3), ([1, 3, 16, 16], 16)] {
            let [b, c, h, w] = shape;
            let inputs = [random(shape, &device)];
            let weights = random([b, (h / p) * (w / p), c * p * p], &device);
            let fused = run(&inputs, &weights, |t| patches(t[0].clone(), p));
            let plain = run(&inputs, &weights, |t| decomposed_patches(t[0].clone(), p));
            assert_eq!(fused, plain, "{shape:?} by {p}: the same floats, moved");
        }
    }

    /// The fused GELU against burn's, forward and gradient.
    #[test]
    fn fused_gelu_gives_burns_values_and_gradients() {
        let device = flex();
        let inputs = [random([7, 300], &device) * 3.0];
        let weights = random([7, 300], &device);
        let fused = run(&inputs, &weights, |t| gelu_op(t[0].clone()));
        let plain = run(&inputs, &weights, |t| activation::gelu(t[0].clone()));
        close(&fused[0], &plain[0], 2e-6, "output");
        close(&fused[1], &plain[1], 2e-6, "gradient");
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use burn::tensor::Distribution;
    use std::time::Instant;

    fn time(label: &str, mut f: impl FnMut()) {
        f();
        let mut best = f64::MAX;
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..10 {
                f();
            }
            best = best.min(t.elapsed().as_secs_f64() / 10.0);
        }
        println!("{label}: {:.3} ms", best * 1e3);
    }

    #[test]
    #[ignore = "a timing, run by hand in release"]
    fn fused_against_burn() {
        let device = Device::flex().autodiff();
        let r = |s: [usize; 3]| Tensor::<3>::random(s, Distribution::Normal(0.0, 1.0), &device).require_grad();
        let (q, k, v) = (r([192, 16, 64]), r([192, 16, 64]), r([192, 16, 64]));
        time("attention fused fwd+bwd", || {
            let _ = attention_op(q.clone(), k.clone(), v.clone(), 4).sum().backward();
        });
        time("attention burn fwd+bwd", || {
            let _ = decomposed_attention(q.clone(), k.clone(), v.clone(), 4).sum().backward();
        });
        let norm = burn::nn::LayerNormConfig::new(64).with_epsilon(LAYER_NORM_EPS).init(&device);
        time("layer norm fused fwd+bwd", || {
            let _ = layer_norm_op(&norm, q.clone()).sum().backward();
        });
        time("layer norm burn fwd+bwd", || {
            let _ = norm.forward(q.clone()).sum().backward();
        });
        let h = r([192, 16, 128]);
        time("gelu fused fwd+bwd", || {
            let _ = gelu_op(h.clone()).sum().backward();
        });
        time("gelu burn fwd+bwd", || {
            let _ = activation::gelu(h.clone()).sum().backward();
        });
        time("sum only fwd+bwd", || {
            let _ = h.clone().sum().backward();
        });
    }
}
