//! Fused CPU kernels where the training profile pointed (bench/NOTES.md, change 7).
//!
//! burn records a training step op by op, and on the Flex backend each op is a pass over a
//! fresh tensor; every matmul output is zeroed and then copied once more to fix its alignment.
//! Here the model's pieces are single differentiable ops of one burn backend extension
//! ([`PdtOps`]), each with a handwritten backward:
//! - [`linear`] and [`linear_gelu`]: the output starts as the broadcast bias and faer's GEMM adds
//!   the product into it; GELU (and the derivative its backward needs) follows each block of rows
//!   while it is in cache;
//! - [`linear_residual`]: `residual + dropout(linear(h))`, the way back onto the residual stream;
//! - [`causal_attention`]: scores, masked softmax, dropout and the weighted sum per context and
//!   head, with q, k and v read in place from the fused projection;
//! - [`masked_softmax`] (the evaluation's cached attention) and [`layer_norm`].
//!
//! - [`relu_mlp`]: a whole ReLU MLP's forward and backward on plain buffers, outside autodiff
//!   (pdt-rl's CQL critics).
//!
//! Element loops are `pulp::WithSimd` kernels, vectorised for the CPU found at run time. Only
//! the CPU (Flex) device in float32 takes these paths; any other device runs burn's own ops, so
//! a GPU build is unaffected. Dropout masks are the same counter hash as `model.rs`'s dropout.

use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn::backend::{Backend, DispatchDevice, backend_extension};
use burn::nn::{Gelu, LayerNorm, Linear};
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::softmax;

use crate::model::DropoutKey;

mod autodiff;
mod flex;
mod kernels;
pub mod relu_mlp;
pub mod step;
#[cfg(test)]
mod tests;

pub(crate) use kernels::DropMask;

/// pdt's backend extension: the fused forward ops and the pieces of their backward passes.
#[backend_extension(Flex, Autodiff)]
pub trait PdtOps: Backend {
    /// `x @ w + b`, then GELU when `gelu`. `x`: `[..., k]`, `w`: `[k, n]`, `b`: `[n]` ->
    /// `[..., n]`.
    fn linear_act(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gelu: bool,
    ) -> FloatTensor<Self>;

    /// `GELU(x @ w + b)` and GELU's derivative at `x @ w + b`, both `[..., n]`.
    fn linear_gelu_train(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// `res + dropout(x @ w + b)`: a projection back onto the residual stream, with dropout
    /// masks keyed by `key` over the output's elements as `model.rs`'s dropout (`dropout` 0:
    /// none). `res`: `[..., n]`.
    fn linear_residual(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        res: FloatTensor<Self>,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self>;

    /// `dy` times [`PdtOps::linear_residual`]'s dropout multipliers.
    fn dropout_scale(dy: FloatTensor<Self>, dropout: f64, key: u64) -> FloatTensor<Self>;

    /// `dy @ w^T`: `[..., n]` -> `[..., k]`.
    fn linear_dx(w: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `x^T @ dy` over every leading dim: -> `[k, n]`.
    fn linear_dw(x: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `dy` summed over every leading dim: -> `[n]`.
    fn linear_db(dy: FloatTensor<Self>) -> FloatTensor<Self>;

    /// Softmax over the last dim of `scale * scores` where `blocked` is false; blocked entries
    /// get weight 0, and a row with every entry blocked is all zeros. Both `[..., Tk]`.
    fn masked_softmax(
        scores: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        scale: f64,
    ) -> FloatTensor<Self>;

    /// The gradient of [`PdtOps::masked_softmax`]'s scores from its output `y` and `dy`.
    fn masked_softmax_backward(
        y: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        scale: f64,
    ) -> FloatTensor<Self>;
    /// LayerNorm over the last dim: `(x - mean) / sqrt(var + eps) * gamma + beta`.
    fn ln_forward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> FloatTensor<Self>;

    /// `(dx, dgamma, dbeta)` of [`PdtOps::ln_forward`] for the output gradient `dy`.
    fn ln_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// Causal self-attention's core on the fused projection `qkv` (`[B, T, 3d]`: q, k, v, each
    /// split by head): softmax(q k^T / sqrt(hs)) with `blocked` (`[B, nh, T, T]`) weights zeroed
    /// as [`PdtOps::masked_softmax`], dropout on the weights (probability `dropout`, masks keyed
    /// by `key` as `model.rs`'s dropout), times v. -> `[B, T, d]`.
    fn causal_attention(
        qkv: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self>;

    /// [`PdtOps::causal_attention`] and its softmax weights before dropout (`[B, nh, T, T]`).
    fn causal_attention_train(
        qkv: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// The gradient of [`PdtOps::causal_attention`]'s `qkv` (`[B, T, 3d]`) for the output gradient `dy`.
    fn causal_attention_backward(
        qkv: FloatTensor<Self>,
        probs: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self>;
}

/// True when `device` is the CPU (Flex) backend, with or without autodiff.
fn on_flex(device: &Device) -> bool {
    matches!(
        device.as_dispatch().clone().inner(),
        DispatchDevice::Flex(_)
    )
}

fn fused<const D: usize>(lin: &Linear, x: Tensor<D>, gelu: bool) -> Tensor<D> {
    let Some(bias) = lin.bias.as_ref().filter(|_| D >= 2 && fusable(&x)) else {
        let y = lin.forward(x);
        return if gelu { Gelu::new().forward(y) } else { y };
    };
    let y = <burn::backend::Dispatch as PdtOps>::linear_act(
        x.into_dispatch(),
        lin.weight.val().into_dispatch(),
        bias.val().into_dispatch(),
        gelu,
    );
    Tensor::from_dispatch(y)
}

/// `lin.forward(x)`, one fused op on the CPU. `x`: `[..., d_in]` -> `[..., d_out]`.
pub fn linear<const D: usize>(lin: &Linear, x: Tensor<D>) -> Tensor<D> {
    fused(lin, x, false)
}

/// The extension's dropout arguments: probability and key, probability 0 without a key.
fn dropout_args(dropout: f64, key: Option<DropoutKey>) -> (f64, u64) {
    match key {
        Some(DropoutKey(key)) => (dropout, key),
        None => (0.0, 0),
    }
}

/// Whether `t` takes the fused CPU kernels: on the Flex device, in float32.
pub fn fusable<const D: usize>(t: &Tensor<D>) -> bool {
    on_flex(&t.device()) && t.dtype() == DType::F32
}

/// `res + dropout(lin.forward(h))` (dropout with masks keyed by `key`; none without one), one
/// fused op. Only where [`fusable`]; `lin` must have a bias.
pub fn linear_residual<const D: usize>(
    lin: &Linear,
    h: Tensor<D>,
    res: Tensor<D>,
    dropout: f64,
    key: Option<DropoutKey>,
) -> Tensor<D> {
    let (dropout, key) = dropout_args(dropout, key);
    let y = <burn::backend::Dispatch as PdtOps>::linear_residual(
        h.into_dispatch(),
        lin.weight.val().into_dispatch(),
        lin.bias
            .as_ref()
            .expect("pdt's linear layers have biases")
            .val()
            .into_dispatch(),
        res.into_dispatch(),
        dropout,
        key,
    );
    Tensor::from_dispatch(y)
}

/// `Gelu::new().forward(lin.forward(x))` (the exact, erf form), one fused op on the CPU.
pub fn linear_gelu<const D: usize>(lin: &Linear, x: Tensor<D>) -> Tensor<D> {
    fused(lin, x, true)
}

/// `burn::nn::LayerNormConfig`'s default epsilon, which every LayerNorm of the model uses (the
/// module keeps its own private; the tests check they agree).
pub(crate) const LN_EPS: f64 = 1e-5;

/// `ln.forward(x)`, one op with a one-pass backward on the CPU (burn's autodiff records
/// LayerNorm as about ten elementwise ops and walks twice as many back).
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let Some(beta) = ln.beta.as_ref().filter(|_| fusable(&x)) else {
        return ln.forward(x);
    };
    let y = <burn::backend::Dispatch as PdtOps>::ln_forward(
        x.into_dispatch(),
        ln.gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        LN_EPS,
    );
    Tensor::from_dispatch(y)
}

/// Causal self-attention's core, one fused op on the CPU: `qkv` `[B, T, 3d]` (c_attn's output),
/// `blocked` `[B, nh, T, T]` -> `[B, T, d]`, with dropout on the weights when `key` is given.
/// `None` on other devices, where the caller runs the composed form.
pub fn causal_attention(
    qkv: Tensor<3>,
    blocked: Tensor<4, Bool>,
    n_head: usize,
    dropout: f64,
    key: Option<DropoutKey>,
) -> Option<Tensor<3>> {
    if !fusable(&qkv) {
        return None;
    }
    let [b, t, _] = qkv.dims();
    assert_eq!(
        blocked.dims(),
        [b, n_head, t, t],
        "attention: the mask's shape"
    );
    let (dropout, key) = dropout_args(dropout, key);
    let y = <burn::backend::Dispatch as PdtOps>::causal_attention(
        qkv.into_dispatch(),
        blocked.into_dispatch(),
        n_head,
        dropout,
        key,
    );
    Some(Tensor::from_dispatch(y))
}

/// A score no softmax weight survives on the composed path: `exp(MASKED - max)` is exactly 0 in
/// f32.
const MASKED: f32 = -1.0e9;

/// Attention weights: softmax over the last dim of `scale * scores`, where `blocked` (same
/// shape) is true the weight is 0. A query with every key blocked (a padded step) gets all-zero
/// weights on the CPU path and uniform ones elsewhere; either way no real output depends on it.
pub fn masked_softmax<const D: usize>(
    scores: Tensor<D>,
    blocked: Tensor<D, Bool>,
    scale: f64,
) -> Tensor<D> {
    if !fusable(&scores) {
        return softmax((scores * scale).mask_fill(blocked, MASKED), D - 1);
    }
    let y = <burn::backend::Dispatch as PdtOps>::masked_softmax(
        scores.into_dispatch(),
        blocked.into_dispatch(),
        scale,
    );
    Tensor::from_dispatch(y)
}
