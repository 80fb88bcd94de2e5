//! Fused CPU kernels where the training profile pointed (bench/NOTES.md, change 7).
//!
//! A `Linear` layer, optionally followed by GELU, as one differentiable op: [`linear`] and
//! [`linear_gelu`]. On burn's Flex backend a matmul writes into a zeroed buffer that is then
//! copied once more to fix its alignment, and the bias is a further pass over a fresh tensor;
//! together with GELU's scalar `erf` that was about a third of a training step. Here the output
//! buffer starts as the broadcast bias, faer's GEMM accumulates into it, GELU and its derivative
//! are one vectorised pass (kept for the backward, so the backward multiplies once), and the
//! backward runs three GEMM-shaped products straight into their buffers.
//!
//! Only the CPU (Flex) device in float32 takes this path; any other device or dtype runs
//! burn's `Linear` and `Gelu`, so a GPU build is unaffected.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn::backend::{Backend, DispatchDevice, Flex, TensorMetadata, backend_extension};
use burn::nn::{Gelu, LayerNorm, Linear};
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::softmax;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::model::{DropoutKey, splitmix64};

/// pdt's backend extension: `Linear` (+ GELU) forward and its backward pieces.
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

/// A tensor's float32 elements in row-major order (copied only when it is a strided view).
fn values(t: &FlexTensor) -> (FlexTensor, usize) {
    let t = t.to_contiguous();
    let start = t.layout().start_offset();
    (t, start)
}

/// Runs `f` on the contiguous elements of `t`.
fn with_f32<R>(t: &FlexTensor, f: impl FnOnce(&[f32]) -> R) -> R {
    let (t, start) = values(t);
    let n = t.shape().num_elements();
    f(&t.storage::<f32>()[start..start + n])
}

fn tensor(v: Vec<f32>, shape: Shape) -> FlexTensor {
    // `TensorData` keeps the vector's allocation: no copy, unlike `FlexTensor::empty`.
    FlexTensor::from_data(TensorData::new(v, shape))
}

/// `shape` with its last dim replaced by `n`.
fn with_last(shape: &Shape, n: usize) -> Shape {
    let mut dims = shape.to_vec();
    if let Some(last) = dims.last_mut() {
        *last = n;
    }
    Shape::from(dims)
}

/// `[k, n]` of a weight.
fn weight_dims(w: &FlexTensor) -> (usize, usize) {
    let s = w.shape();
    (s[0], s[1])
}

/// Rows per GEMM when an epilogue follows: the block's output (512 x 4d floats, 1 MiB at
/// d = 128) is still in L2 when GELU reads it back.
const EPILOGUE_ROWS: usize = 512;

/// `x @ w + b` as a row-major `[m, n]` vector: the bias broadcast first, the product added, then
/// `epilogue` on each block of rows while it is in cache (one block without an epilogue).
fn affine(
    x: &FlexTensor,
    w: &FlexTensor,
    b: &FlexTensor,
    mut epilogue: Option<&mut dyn FnMut(&mut [f32])>,
) -> Vec<f32> {
    let (k, n) = weight_dims(w);
    with_f32(x, |xs| {
        with_f32(w, |ws| {
            with_f32(b, |bs| {
                let m = xs.len() / k;
                let block = if epilogue.is_some() {
                    EPILOGUE_ROWS
                } else {
                    m.max(1)
                };
                let mut out = Vec::with_capacity(m * n);
                for r0 in (0..m).step_by(block) {
                    let rows = block.min(m - r0);
                    for _ in 0..rows {
                        out.extend_from_slice(bs);
                    }
                    let y = &mut out[r0 * n..];
                    // Sequential on purpose: training and evaluation already run one slice of the
                    // batch per thread (pdt-train's data parallelism), as whole passes scale
                    // better than one small op split across threads.
                    matmul(
                        MatMut::from_row_major_slice_mut(y, rows, n),
                        Accum::Add,
                        MatRef::from_row_major_slice(&xs[r0 * k..(r0 + rows) * k], rows, k),
                        MatRef::from_row_major_slice(ws, k, n),
                        1.0f32,
                        Par::Seq,
                    );
                    if let Some(f) = epilogue.as_mut() {
                        f(y);
                    }
                }
                out
            })
        })
    })
}

impl PdtOps for Flex {
    fn linear_act(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gelu: bool,
    ) -> FloatTensor<Self> {
        let mut act = |y: &mut [f32]| gelu_in_place(y, None);
        let y = affine(
            &x,
            &w,
            &b,
            gelu.then_some(&mut act as &mut dyn FnMut(&mut [f32])),
        );
        tensor(y, with_last(&x.shape(), weight_dims(&w).1))
    }

    fn linear_gelu_train(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let shape = with_last(&x.shape(), weight_dims(&w).1);
        let mut dgelu = Vec::with_capacity(shape.num_elements());
        let mut act = |y: &mut [f32]| gelu_in_place(y, Some(&mut dgelu));
        let y = affine(&x, &w, &b, Some(&mut act));
        (tensor(y, shape.clone()), tensor(dgelu, shape))
    }

    fn linear_residual(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        res: FloatTensor<Self>,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self> {
        let shape = with_last(&x.shape(), weight_dims(&w).1);
        assert_eq!(shape, res.shape(), "linear_residual: the residual's shape");
        let drop = DropMask::new(key, dropout);
        let y = with_f32(&res, |res| {
            let mut first = 0;
            let mut add = |y: &mut [f32]| {
                let (start, len) = (first, y.len());
                first += len;
                let res = &res[start..start + len];
                let kernel = ResidualKernel {
                    y,
                    res,
                    drop,
                    first: start as u64,
                };
                pulp::Arch::new().dispatch(kernel);
            };
            affine(&x, &w, &b, Some(&mut add))
        });
        tensor(y, shape)
    }

    fn dropout_scale(dy: FloatTensor<Self>, dropout: f64, key: u64) -> FloatTensor<Self> {
        let shape = dy.shape();
        let mut v = with_f32(&dy, <[f32]>::to_vec);
        if let Some(drop) = DropMask::new(key, dropout) {
            drop.scale_in_place(&mut v, 0);
        }
        tensor(v, shape)
    }

    fn linear_dx(w: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let (k, n) = weight_dims(&w);
        let shape = with_last(&dy.shape(), k);
        let dx = with_f32(&w, |ws| {
            with_f32(&dy, |dys| {
                let m = dys.len() / n;
                let mut dx = vec![0f32; m * k];
                matmul(
                    MatMut::from_row_major_slice_mut(&mut dx, m, k),
                    Accum::Replace,
                    MatRef::from_row_major_slice(dys, m, n),
                    MatRef::from_row_major_slice(ws, k, n).transpose(),
                    1.0f32,
                    Par::Seq,
                );
                dx
            })
        });
        tensor(dx, shape)
    }

    fn linear_dw(x: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let shape = dy.shape();
        let n = shape[shape.num_dims() - 1];
        let k = {
            let s = x.shape();
            s[s.num_dims() - 1]
        };
        let dw = with_f32(&x, |xs| {
            with_f32(&dy, |dys| {
                let m = dys.len() / n;
                let mut dw = vec![0f32; k * n];
                matmul(
                    MatMut::from_row_major_slice_mut(&mut dw, k, n),
                    Accum::Replace,
                    MatRef::from_row_major_slice(xs, m, k).transpose(),
                    MatRef::from_row_major_slice(dys, m, n),
                    1.0f32,
                    Par::Seq,
                );
                dw
            })
        });
        tensor(dw, Shape::new([k, n]))
    }

    fn linear_db(dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let shape = dy.shape();
        let n = shape[shape.num_dims() - 1];
        let db = with_f32(&dy, |dys| {
            let mut db = vec![0f32; n];
            for row in dys.chunks_exact(n) {
                for (acc, &g) in db.iter_mut().zip(row) {
                    *acc += g;
                }
            }
            db
        });
        tensor(db, Shape::new([n]))
    }

    fn masked_softmax(
        scores: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        scale: f64,
    ) -> FloatTensor<Self> {
        let shape = scores.shape();
        assert_eq!(
            shape,
            blocked.shape(),
            "masked_softmax: scores and mask differ in shape"
        );
        let tk = shape[shape.num_dims() - 1];
        let (blocked, start) = values(&blocked);
        let mask = &blocked.storage::<u8>()[start..start + shape.num_elements()];
        let mut y = with_f32(&scores, <[f32]>::to_vec);
        softmax_rows(&mut y, mask, tk, scale as f32);
        tensor(y, shape)
    }

    fn masked_softmax_backward(
        y: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        scale: f64,
    ) -> FloatTensor<Self> {
        let shape = y.shape();
        let tk = shape[shape.num_dims() - 1];
        let mut dx = with_f32(&dy, <[f32]>::to_vec);
        with_f32(&y, |ys| {
            softmax_backward_rows(ys, &mut dx, tk, scale as f32)
        });
        tensor(dx, shape)
    }

    fn ln_forward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> FloatTensor<Self> {
        <Self as burn::backend::ops::ModuleOps<Self>>::layer_norm(x, gamma, Some(beta), eps)
    }

    fn ln_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let shape = x.shape();
        let d = gamma.shape().num_elements();
        let (dx, dgamma, dbeta) = with_f32(&x, |xs| {
            with_f32(&gamma, |gs| {
                with_f32(&dy, |dys| {
                    let mut out = (vec![0f32; xs.len()], vec![0f32; d], vec![0f32; d]);
                    let kernel = LayerNormBackwardKernel {
                        x: xs,
                        gamma: gs,
                        dy: dys,
                        eps: eps as f32,
                        dx: &mut out.0,
                        dgamma: &mut out.1,
                        dbeta: &mut out.2,
                    };
                    pulp::Arch::new().dispatch(kernel);
                    out
                })
            })
        });
        (
            tensor(dx, shape),
            tensor(dgamma, Shape::new([d])),
            tensor(dbeta, Shape::new([d])),
        )
    }

    fn causal_attention(
        qkv: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self> {
        Self::causal_attention_train(qkv, blocked, n_head, dropout, key).0
    }

    fn causal_attention_train(
        qkv: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let heads = Heads::of(&qkv, n_head);
        let (blocked, start) = values(&blocked);
        let mask = &blocked.storage::<u8>()[start..start + heads.probs_len()];
        let drop = DropMask::new(key, dropout);
        let (y, probs) = with_f32(&qkv, |qkv| heads.forward(qkv, mask, drop));
        (
            tensor(y, Shape::new([heads.b, heads.t, heads.d()])),
            tensor(probs, Shape::new([heads.b, n_head, heads.t, heads.t])),
        )
    }

    fn causal_attention_backward(
        qkv: FloatTensor<Self>,
        probs: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self> {
        let heads = Heads::of(&qkv, n_head);
        let drop = DropMask::new(key, dropout);
        let dqkv = with_f32(&qkv, |qkv| {
            with_f32(&probs, |probs| {
                with_f32(&dy, |dy| heads.backward(qkv, probs, dy, drop))
            })
        });
        tensor(dqkv, Shape::new([heads.b, heads.t, 3 * heads.d()]))
    }
}

impl<B: Backend + PdtOps, C: CheckpointStrategy> PdtOps for Autodiff<B, C> {
    fn linear_act(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gelu: bool,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct LinearBackward;

        impl<B: Backend + PdtOps> Backward<B, 3> for LinearBackward {
            /// The checkpointed `x` (for `dw`) and `w` (for `dx`), and GELU's derivative.
            type State = (
                Option<NodeId>,
                Option<NodeId>,
                Option<B::FloatTensorPrimitive>,
            );

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_w, node_b] = ops.parents;
                let (x, w, dgelu) = ops.state;
                let mut dy = grads.consume::<B>(&ops.node); // (..., n)
                if let Some(dgelu) = dgelu {
                    dy = B::float_mul(dy, dgelu); // (..., n), gradient before GELU
                }
                let x =
                    x.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
                let w =
                    w.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
                if let (Some(node), Some(w)) = (node_x, w) {
                    grads.register::<B>(node.id, B::linear_dx(w, dy.clone())); // (..., k)
                }
                if let (Some(node), Some(x)) = (node_w, x) {
                    grads.register::<B>(node.id, B::linear_dw(x, dy.clone())); // (k, n)
                }
                if let Some(node) = node_b {
                    grads.register::<B>(node.id, B::linear_db(dy)); // (n)
                }
            }
        }

        let (x_tracked, w_tracked) = (x.is_tracked(), w.is_tracked());
        match LinearBackward
            .prepare::<C>([x.node(), w.node(), b.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                // x is only needed for the weight's gradient, and w only for the input's.
                let x_state = w_tracked.then(|| prep.checkpoint(&x));
                let w_state = x_tracked.then(|| prep.checkpoint(&w));
                let (x, w, b) = (x.into_primitive(), w.into_primitive(), b.into_primitive());
                let (y, dgelu) = match gelu {
                    true => {
                        let (y, dgelu) = B::linear_gelu_train(x, w, b);
                        (y, Some(dgelu))
                    }
                    false => (B::linear_act(x, w, b, false), None),
                };
                prep.finish((x_state, w_state, dgelu), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::linear_act(
                x.into_primitive(),
                w.into_primitive(),
                b.into_primitive(),
                gelu,
            )),
        }
    }

    fn masked_softmax(
        scores: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        scale: f64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct SoftmaxBackward;

        impl<B: Backend + PdtOps> Backward<B, 1> for SoftmaxBackward {
            /// The softmax's output and the scale.
            type State = (B::FloatTensorPrimitive, f64);

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node] = ops.parents;
                let (y, scale) = ops.state;
                let dy = grads.consume::<B>(&ops.node); // (..., Tk)
                if let Some(node) = node {
                    grads.register::<B>(node.id, B::masked_softmax_backward(y, dy, scale));
                }
            }
        }

        match SoftmaxBackward
            .prepare::<C>([scores.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let y = B::masked_softmax(scores.into_primitive(), blocked, scale);
                prep.finish((y.clone(), scale), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::masked_softmax(scores.into_primitive(), blocked, scale))
            }
        }
    }

    fn causal_attention(
        qkv: FloatTensor<Self>,
        blocked: BoolTensor<Self>,
        n_head: usize,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct AttentionBackward;

        impl<B: Backend + PdtOps> Backward<B, 1> for AttentionBackward {
            /// The checkpointed `qkv`, the softmax weights (before dropout), and the settings.
            type State = (NodeId, B::FloatTensorPrimitive, usize, f64, u64);

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node] = ops.parents;
                let (qkv, probs, n_head, dropout, key) = ops.state;
                let dy = grads.consume::<B>(&ops.node); // (B, T, d)
                let qkv = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(qkv);
                if let Some(node) = node {
                    let dqkv = B::causal_attention_backward(qkv, probs, dy, n_head, dropout, key);
                    grads.register::<B>(node.id, dqkv); // (B, T, 3d)
                }
            }
        }

        match AttentionBackward
            .prepare::<C>([qkv.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let qkv_state = prep.checkpoint(&qkv);
                let (y, probs) =
                    B::causal_attention_train(qkv.into_primitive(), blocked, n_head, dropout, key);
                prep.finish((qkv_state, probs, n_head, dropout, key), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::causal_attention(
                qkv.into_primitive(),
                blocked,
                n_head,
                dropout,
                key,
            )),
        }
    }

    fn ln_forward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct LayerNormBackward;

        impl<B: Backend + PdtOps> Backward<B, 3> for LayerNormBackward {
            /// The checkpointed `x` and `gamma`, and epsilon.
            type State = (NodeId, NodeId, f64);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_gamma, node_beta] = ops.parents;
                let dy = grads.consume::<B>(&ops.node); // (..., d)
                let (x, gamma, eps) = ops.state;
                let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x);
                let gamma = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(gamma);
                let (dx, dgamma, dbeta) = B::ln_backward(x, gamma, dy, eps);
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, dx); // (..., d)
                }
                if let Some(node) = node_gamma {
                    grads.register::<B>(node.id, dgamma); // (d)
                }
                if let Some(node) = node_beta {
                    grads.register::<B>(node.id, dbeta); // (d)
                }
            }
        }

        match LayerNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let (x_state, gamma_state) = (prep.checkpoint(&x), prep.checkpoint(&gamma));
                let (x, gamma, beta) = (
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                );
                prep.finish(
                    (x_state, gamma_state, eps),
                    B::ln_forward(x, gamma, beta, eps),
                )
            }
            OpsKind::UnTracked(prep) => prep.finish(B::ln_forward(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                eps,
            )),
        }
    }

    fn ln_backward(
        _x: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _dy: FloatTensor<Self>,
        _eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the LayerNorm backward runs on the inner backend, never recorded")
    }

    fn causal_attention_train(
        _qkv: FloatTensor<Self>,
        _blocked: BoolTensor<Self>,
        _n_head: usize,
        _dropout: f64,
        _key: u64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the fused attention's pieces run on the inner backend, never recorded")
    }

    fn causal_attention_backward(
        _qkv: FloatTensor<Self>,
        _probs: FloatTensor<Self>,
        _dy: FloatTensor<Self>,
        _n_head: usize,
        _dropout: f64,
        _key: u64,
    ) -> FloatTensor<Self> {
        unreachable!("the fused attention's pieces run on the inner backend, never recorded")
    }

    fn masked_softmax_backward(
        _y: FloatTensor<Self>,
        _dy: FloatTensor<Self>,
        _scale: f64,
    ) -> FloatTensor<Self> {
        unreachable!("the fused softmax's backward runs on the inner backend, never recorded")
    }

    fn linear_residual(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        res: FloatTensor<Self>,
        dropout: f64,
        key: u64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct LinearResidualBackward;

        impl<B: Backend + PdtOps> Backward<B, 4> for LinearResidualBackward {
            /// The checkpointed `x` (for `dw`) and `w` (for `dx`), and the dropout's settings.
            type State = (Option<NodeId>, Option<NodeId>, f64, u64);

            fn backward(
                self,
                ops: Ops<Self::State, 4>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_w, node_b, node_res] = ops.parents;
                let (x, w, dropout, key) = ops.state;
                let dy = grads.consume::<B>(&ops.node); // (..., n)
                let dpre = B::dropout_scale(dy.clone(), dropout, key); // (..., n), before dropout
                let x =
                    x.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
                let w =
                    w.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
                if let (Some(node), Some(w)) = (node_x, w) {
                    grads.register::<B>(node.id, B::linear_dx(w, dpre.clone())); // (..., k)
                }
                if let (Some(node), Some(x)) = (node_w, x) {
                    grads.register::<B>(node.id, B::linear_dw(x, dpre.clone())); // (k, n)
                }
                if let Some(node) = node_b {
                    grads.register::<B>(node.id, B::linear_db(dpre)); // (n)
                }
                if let Some(node) = node_res {
                    grads.register::<B>(node.id, dy); // (..., n)
                }
            }
        }

        let (x_tracked, w_tracked) = (x.is_tracked(), w.is_tracked());
        match LinearResidualBackward
            .prepare::<C>([x.node(), w.node(), b.node(), res.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = w_tracked.then(|| prep.checkpoint(&x));
                let w_state = x_tracked.then(|| prep.checkpoint(&w));
                let y = B::linear_residual(
                    x.into_primitive(),
                    w.into_primitive(),
                    b.into_primitive(),
                    res.into_primitive(),
                    dropout,
                    key,
                );
                prep.finish((x_state, w_state, dropout, key), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::linear_residual(
                x.into_primitive(),
                w.into_primitive(),
                b.into_primitive(),
                res.into_primitive(),
                dropout,
                key,
            )),
        }
    }

    fn dropout_scale(_dy: FloatTensor<Self>, _dropout: f64, _key: u64) -> FloatTensor<Self> {
        unreachable!("the fused linear's pieces run on the inner backend, never recorded")
    }

    fn linear_gelu_train(
        _x: FloatTensor<Self>,
        _w: FloatTensor<Self>,
        _b: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the fused linear's pieces run on the inner backend, never recorded")
    }

    fn linear_dx(_w: FloatTensor<Self>, _dy: FloatTensor<Self>) -> FloatTensor<Self> {
        unreachable!("the fused linear's pieces run on the inner backend, never recorded")
    }

    fn linear_dw(_x: FloatTensor<Self>, _dy: FloatTensor<Self>) -> FloatTensor<Self> {
        unreachable!("the fused linear's pieces run on the inner backend, never recorded")
    }

    fn linear_db(_dy: FloatTensor<Self>) -> FloatTensor<Self> {
        unreachable!("the fused linear's pieces run on the inner backend, never recorded")
    }
}

/// True when `device` is the CPU (Flex) backend, with or without autodiff.
fn on_flex(device: &Device) -> bool {
    matches!(
        device.as_dispatch().clone().inner(),
        DispatchDevice::Flex(_)
    )
}

fn fused<const D: usize>(lin: &Linear, x: Tensor<D>, gelu: bool) -> Tensor<D> {
    let fusable = on_flex(&x.device()) && x.dtype() == DType::F32 && D >= 2;
    let Some(bias) = lin.bias.as_ref().filter(|_| fusable) else {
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
    let (dropout, key) = match key {
        Some(DropoutKey(key)) => (dropout, key),
        None => (0.0, 0),
    };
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
const LN_EPS: f64 = 1e-5;

/// `ln.forward(x)`, one op with a one-pass backward on the CPU (burn's autodiff records
/// LayerNorm as about ten elementwise ops and walks twice as many back).
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let fusable = on_flex(&x.device()) && x.dtype() == DType::F32;
    let Some(beta) = ln.beta.as_ref().filter(|_| fusable) else {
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
    if !(on_flex(&qkv.device()) && qkv.dtype() == DType::F32) {
        return None;
    }
    let [b, t, _] = qkv.dims();
    assert_eq!(
        blocked.dims(),
        [b, n_head, t, t],
        "attention: the mask's shape"
    );
    let (dropout, key) = match key {
        Some(DropoutKey(key)) => (dropout, key),
        None => (0.0, 0),
    };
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
    if !(on_flex(&scores.device()) && scores.dtype() == DType::F32) {
        return softmax((scores * scale).mask_fill(blocked, MASKED), D - 1);
    }
    let y = <burn::backend::Dispatch as PdtOps>::masked_softmax(
        scores.into_dispatch(),
        blocked.into_dispatch(),
        scale,
    );
    Tensor::from_dispatch(y)
}

// ---------------------------------------------------------------------------------------------
// GELU, vectorised. libm's scalar `erff` and `expf` made GELU and its backward cost as much as
// the MLP's matmuls; these are branch-free polynomials the compiler vectorises, compiled for the
// CPU found at run time (pulp's dispatch: AVX-512 here, AVX2 or SSE elsewhere).

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi).
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// erf(x) to a few ulp: the rational approximation on [-4, 4] of Eigen's `generic_fast_erf`
/// (erf(4) rounds to 1 in float32).
#[inline(always)]
fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
    p = x2 * p + -2.101_024e-6;
    p = x2 * p + -5.692_506_4e-5;
    p = x2 * p + -7.349_906_3e-4;
    p = x2 * p + -2.954_600_0e-3;
    p = x2 * p + -1.609_603_3e-2;
    p *= x;
    let mut q = x2 * -1.456_607_2e-5 + -2.133_740_6e-4;
    q = x2 * q + -1.682_827e-3;
    q = x2 * q + -7.373_329_3e-3;
    q = x2 * q + -1.426_474e-2;
    p / q
}

/// e^x for x <= 0, to about 2 ulp (Cephes' `expf` reduction and polynomial); e^x underflows to 0
/// below -87.
///
/// No float-to-int `as` casts: Rust's saturating conversion does not vectorise (it became sixteen
/// scalar `cvttss2si` per vector). Adding 1.5 * 2^23 rounds x / ln 2 to an integer n held in
/// the low mantissa bits instead, and 2^n is built from those bits.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0; // 1.5 * 2^23
    let x = x.max(-87.0);
    let shifted = x * std::f32::consts::LOG2_E + SHIFT;
    let nf = shifted - SHIFT; // round(x / ln 2)
    let r = x - nf * 0.693_359_4 - nf * -2.121_944_4e-4; // x - n ln 2 in two parts
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    let n = shifted.to_bits().wrapping_sub(SHIFT.to_bits()); // n, two's complement
    e * f32::from_bits(n.wrapping_add(127) << 23)
}

/// Replaces `v` by GELU(v); with `dgelu`, also appends GELU's derivative at the old `v` to it.
fn gelu_in_place(v: &mut [f32], dgelu: Option<&mut Vec<f32>>) {
    pulp::Arch::new().dispatch(GeluKernel { v, dgelu });
}

// The kernels are `pulp::WithSimd` impls with `#[inline(always)]` bodies: pulp inlines those into
// its AVX-512 / AVX2 entry points, so the loops are vectorised for the CPU found at run time. A
// closure handed to `dispatch` is not inlined there and stays baseline SSE2 code (GELU took 6.7%
// of a training step that way, bench/NOTES.md change 7).

struct GeluKernel<'a> {
    v: &'a mut [f32],
    dgelu: Option<&'a mut Vec<f32>>,
}

impl pulp::WithSimd for GeluKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        match self.dgelu {
            None => {
                for x in self.v.iter_mut() {
                    *x *= 0.5 * (1.0 + erf(*x * FRAC_1_SQRT_2));
                }
            }
            Some(d) => d.extend(self.v.iter_mut().map(|x| {
                let cdf = 0.5 * (1.0 + erf(*x * FRAC_1_SQRT_2));
                let pdf = INV_SQRT_2PI * exp_nonpositive(-0.5 * *x * *x);
                let derivative = cdf + *x * pdf;
                *x *= cdf;
                derivative
            })),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Attention, per context and head: the T x T weights stay in one small buffer, q, k and v are
// read in place from the fused projection, and nothing is permuted or sliced.

/// Dropout's keep-or-zero multiplier for element `i` of a tensor, from the step's key: the
/// element is kept when its hash, read as a fraction of 2^64, is at least `p`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct DropMask {
    key: u64,
    threshold: u64,
    scale: f32,
}

impl DropMask {
    /// `None` when nothing is dropped (`p == 0`).
    pub(crate) fn new(key: u64, p: f64) -> Option<DropMask> {
        (p > 0.0).then(|| DropMask {
            key,
            threshold: (p * 18_446_744_073_709_551_616.0) as u64,
            scale: (1.0 / (1.0 - p)) as f32,
        })
    }

    #[inline(always)]
    pub(crate) fn at(&self, i: u64) -> f32 {
        if splitmix64(self.key.wrapping_add(i)) >= self.threshold {
            self.scale
        } else {
            0.0
        }
    }

    /// `w * mask` for the `w.len()` elements from index `first`, into `out`.
    fn apply(&self, w: &[f32], first: usize, out: &mut [f32]) {
        out.copy_from_slice(w);
        self.scale_in_place(out, first);
    }

    fn scale_in_place(&self, w: &mut [f32], first: usize) {
        pulp::Arch::new().dispatch(DropKernel {
            mask: *self,
            w,
            first: first as u64,
            scale: true,
        });
    }

    /// The multipliers of elements `0..n`.
    pub(crate) fn values(&self, n: usize) -> Vec<f32> {
        let mut w = vec![0f32; n];
        pulp::Arch::new().dispatch(DropKernel {
            mask: *self,
            w: &mut w,
            first: 0,
            scale: false,
        });
        w
    }
}

/// Writes (or, with `scale`, multiplies by) the dropout multipliers of `first..first + w.len()`.
/// Vectorised, the 64-bit hash runs 8 lanes at a time (AVX-512) instead of one.
struct DropKernel<'a> {
    mask: DropMask,
    w: &'a mut [f32],
    first: u64,
    scale: bool,
}

impl pulp::WithSimd for DropKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let (mask, first) = (self.mask, self.first);
        if self.scale {
            for (j, w) in self.w.iter_mut().enumerate() {
                *w *= mask.at(first + j as u64);
            }
        } else {
            for (j, w) in self.w.iter_mut().enumerate() {
                *w = mask.at(first + j as u64);
            }
        }
    }
}

/// `y = res + mask * y` for elements `first..first + y.len()` of the output (`y + res` without
/// dropout).
struct ResidualKernel<'a> {
    y: &'a mut [f32],
    res: &'a [f32],
    drop: Option<DropMask>,
    first: u64,
}

impl pulp::WithSimd for ResidualKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        match self.drop {
            Some(mask) => {
                for (j, (y, &r)) in self.y.iter_mut().zip(self.res).enumerate() {
                    *y = r + mask.at(self.first + j as u64) * *y;
                }
            }
            None => {
                for (y, &r) in self.y.iter_mut().zip(self.res) {
                    *y += r;
                }
            }
        }
    }
}

/// The shape of one attention call.
#[derive(Clone, Copy, Debug)]
struct Heads {
    b: usize,
    t: usize,
    nh: usize,
    hs: usize,
}

impl Heads {
    fn of(qkv: &FlexTensor, nh: usize) -> Heads {
        let s = qkv.shape();
        Heads {
            b: s[0],
            t: s[1],
            nh,
            hs: s[2] / 3 / nh,
        }
    }

    fn d(&self) -> usize {
        self.nh * self.hs
    }

    fn probs_len(&self) -> usize {
        self.b * self.nh * self.t * self.t
    }

    /// `(y, probs)`: `y` `[B, T, d]`, the softmax weights `[B, nh, T, T]` before dropout.
    fn forward(&self, qkv: &[f32], mask: &[u8], drop: Option<DropMask>) -> (Vec<f32>, Vec<f32>) {
        let Heads { b, t, nh, hs } = *self;
        let (d, tt) = (self.d(), t * t);
        let scale = 1.0 / (hs as f32).sqrt();
        let mut y = vec![0f32; b * t * d];
        let mut probs = vec![0f32; self.probs_len()];
        let mut dropped = vec![0f32; tt];
        for bi in 0..b {
            let ctx =
                MatRef::from_row_major_slice(&qkv[bi * t * 3 * d..(bi + 1) * t * 3 * d], t, 3 * d);
            let mut out =
                MatMut::from_row_major_slice_mut(&mut y[bi * t * d..(bi + 1) * t * d], t, d);
            for h in 0..nh {
                let (q, k, v) = (
                    ctx.subcols(h * hs, hs),         // (T, hs)
                    ctx.subcols(d + h * hs, hs),     // (T, hs)
                    ctx.subcols(2 * d + h * hs, hs), // (T, hs)
                );
                let first = (bi * nh + h) * tt;
                let p = &mut probs[first..first + tt];
                let scores = MatMut::from_row_major_slice_mut(p, t, t); // (T, T)
                matmul(scores, Accum::Replace, q, k.transpose(), 1.0f32, Par::Seq);
                softmax_rows(p, &mask[first..first + tt], t, scale);
                let weights: &[f32] = match drop {
                    Some(drop) => {
                        drop.apply(p, first, &mut dropped);
                        &dropped
                    }
                    None => p,
                };
                let w = MatRef::from_row_major_slice(weights, t, t); // (T, T)
                matmul(
                    out.as_mut().subcols_mut(h * hs, hs),
                    Accum::Replace,
                    w,
                    v,
                    1.0f32,
                    Par::Seq,
                );
            }
        }
        (y, probs)
    }

    /// `dqkv` `[B, T, 3d]` from the output gradient `dy` `[B, T, d]`.
    fn backward(&self, qkv: &[f32], probs: &[f32], dy: &[f32], drop: Option<DropMask>) -> Vec<f32> {
        let Heads { b, t, nh, hs } = *self;
        let (d, tt) = (self.d(), t * t);
        let scale = 1.0 / (hs as f32).sqrt();
        let mut dqkv = vec![0f32; b * t * 3 * d];
        let (mut dropped, mut dw) = (vec![0f32; tt], vec![0f32; tt]);
        for bi in 0..b {
            let ctx =
                MatRef::from_row_major_slice(&qkv[bi * t * 3 * d..(bi + 1) * t * 3 * d], t, 3 * d);
            let dctx = &mut dqkv[bi * t * 3 * d..(bi + 1) * t * 3 * d];
            let mut dctx = MatMut::from_row_major_slice_mut(dctx, t, 3 * d);
            let dout = MatRef::from_row_major_slice(&dy[bi * t * d..(bi + 1) * t * d], t, d);
            for h in 0..nh {
                let (q, k, v) = (
                    ctx.subcols(h * hs, hs),
                    ctx.subcols(d + h * hs, hs),
                    ctx.subcols(2 * d + h * hs, hs),
                );
                let dyh = dout.subcols(h * hs, hs); // (T, hs)
                let first = (bi * nh + h) * tt;
                let p = &probs[first..first + tt];
                let weights: &[f32] = match drop {
                    Some(drop) => {
                        drop.apply(p, first, &mut dropped);
                        &dropped
                    }
                    None => p,
                };
                let w = MatRef::from_row_major_slice(weights, t, t);
                // dv = w^T dy; dw = dy v^T.
                let dv = dctx.as_mut().subcols_mut(2 * d + h * hs, hs);
                matmul(dv, Accum::Replace, w.transpose(), dyh, 1.0f32, Par::Seq);
                let dwm = MatMut::from_row_major_slice_mut(&mut dw, t, t);
                matmul(dwm, Accum::Replace, dyh, v.transpose(), 1.0f32, Par::Seq);
                if let Some(drop) = drop {
                    drop.scale_in_place(&mut dw, first);
                }
                softmax_backward_rows(p, &mut dw, t, scale); // dw is now d scores
                let ds = MatRef::from_row_major_slice(&dw, t, t);
                // dq = ds k; dk = ds^T q.
                matmul(
                    dctx.as_mut().subcols_mut(h * hs, hs),
                    Accum::Replace,
                    ds,
                    k,
                    1.0f32,
                    Par::Seq,
                );
                let dk = dctx.as_mut().subcols_mut(d + h * hs, hs);
                matmul(dk, Accum::Replace, ds.transpose(), q, 1.0f32, Par::Seq);
            }
        }
        dqkv
    }
}

/// In place, each row of `s` (`tk` wide) becomes softmax(scale * s) over its unblocked entries
/// (`mask` 0); blocked entries become 0, and a fully blocked row all zeros.
fn softmax_rows(s: &mut [f32], mask: &[u8], tk: usize, scale: f32) {
    pulp::Arch::new().dispatch(SoftmaxKernel { s, mask, tk, scale });
}

struct SoftmaxKernel<'a> {
    s: &'a mut [f32],
    mask: &'a [u8],
    tk: usize,
    scale: f32,
}

impl pulp::WithSimd for SoftmaxKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let (tk, scale) = (self.tk, self.scale);
        for (s, m) in self.s.chunks_exact_mut(tk).zip(self.mask.chunks_exact(tk)) {
            for (s, &m) in s.iter_mut().zip(m) {
                *s = if m == 0 {
                    *s * scale
                } else {
                    f32::NEG_INFINITY
                };
            }
            let max = lane_max(s);
            if max == f32::NEG_INFINITY {
                s.fill(0.0); // every key blocked
                continue;
            }
            for (s, &m) in s.iter_mut().zip(m) {
                // The exponent is <= 0 by construction; blocked keys get exactly 0.
                let e = exp_nonpositive((*s - max).min(0.0));
                *s = if m == 0 { e } else { 0.0 };
            }
            let inv = 1.0 / lane_sum(s);
            for s in s.iter_mut() {
                *s *= inv;
            }
        }
    }
}

/// In place, `dy` becomes the gradient of the scores of [`softmax_rows`] with output `y`:
/// scale * y (dy - sum(dy y)) per row.
fn softmax_backward_rows(y: &[f32], dy: &mut [f32], tk: usize, scale: f32) {
    pulp::Arch::new().dispatch(SoftmaxBackwardKernel { y, dy, tk, scale });
}

struct SoftmaxBackwardKernel<'a> {
    y: &'a [f32],
    dy: &'a mut [f32],
    tk: usize,
    scale: f32,
}

impl pulp::WithSimd for SoftmaxBackwardKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let (tk, scale) = (self.tk, self.scale);
        for (y, dy) in self.y.chunks_exact(tk).zip(self.dy.chunks_exact_mut(tk)) {
            let dot = lane_dot(y, dy);
            for (dy, &y) in dy.iter_mut().zip(y) {
                *dy = scale * y * (*dy - dot);
            }
        }
    }
}

/// LayerNorm's backward, one pass per row: with `g = dy * gamma` and `xhat` the normalised
/// row, `dx = rstd (g - mean(g) - xhat mean(g xhat))`; `dgamma` and `dbeta` sum `dy xhat` and
/// `dy` over rows.
struct LayerNormBackwardKernel<'a> {
    x: &'a [f32],
    gamma: &'a [f32],
    dy: &'a [f32],
    eps: f32,
    dx: &'a mut [f32],
    dgamma: &'a mut [f32],
    dbeta: &'a mut [f32],
}

// Reductions the compiler vectorises: 16 lanes accumulate, then fold. (Float addition is not
// associative, so a plain `.sum()` or `fold` stays one scalar chain.)

#[inline(always)]
fn lane_sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = v.chunks_exact(16);
    for c in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

#[inline(always)]
fn lane_dot(u: &[f32], v: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (mut cu, mut cv) = (u.chunks_exact(16), v.chunks_exact(16));
    for (a, b) in (&mut cu).zip(&mut cv) {
        for ((acc, &a), &b) in acc.iter_mut().zip(a).zip(b) {
            *acc += a * b;
        }
    }
    let rest: f32 = cu
        .remainder()
        .iter()
        .zip(cv.remainder())
        .map(|(a, b)| a * b)
        .sum();
    acc.iter().sum::<f32>() + rest
}

#[inline(always)]
fn lane_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let mut chunks = v.chunks_exact(16);
    for c in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = a.max(x);
        }
    }
    let m = acc.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    chunks.remainder().iter().fold(m, |m, &x| m.max(x))
}

impl pulp::WithSimd for LayerNormBackwardKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let d = self.gamma.len();
        let n = d as f32;
        let mut xhat = vec![0f32; d];
        let mut g = vec![0f32; d];
        let rows = self
            .x
            .chunks_exact(d)
            .zip(self.dy.chunks_exact(d))
            .zip(self.dx.chunks_exact_mut(d));
        for ((x, dy), dx) in rows {
            let mean = lane_sum(x) / n;
            for (c, &x) in xhat.iter_mut().zip(x) {
                *c = x - mean;
            }
            let rstd = 1.0 / (lane_dot(&xhat, &xhat) / n + self.eps).sqrt();
            for (((xh, g), &dy), &gamma) in
                xhat.iter_mut().zip(g.iter_mut()).zip(dy).zip(self.gamma)
            {
                *xh *= rstd;
                *g = dy * gamma;
            }
            for (((dg, db), &dy), &xh) in self
                .dgamma
                .iter_mut()
                .zip(self.dbeta.iter_mut())
                .zip(dy)
                .zip(&xhat)
            {
                *dg += dy * xh;
                *db += dy;
            }
            let (mean_g, mean_gx) = (lane_sum(&g) / n, lane_dot(&g, &xhat) / n);
            for ((dx, &g), &xh) in dx.iter_mut().zip(&g).zip(&xhat) {
                *dx = rstd * (g - mean_g - xh * mean_gx);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::nn::LinearConfig;

    use super::*;

    fn wave(n: usize, k: f32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as f32 + k) * 0.37).sin() * 2.0 + 0.3)
            .collect()
    }

    fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().expect("float32 data")
    }

    fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    #[test]
    fn erf_and_exp_match_f64_references() {
        let mut worst = (0f64, 0f64);
        for i in -20_000..=20_000 {
            let x = i as f32 * 5e-4; // [-10, 10]
            let exact_exp = (-(x as f64).abs()).exp();
            let e = exp_nonpositive(-x.abs()) as f64;
            worst.0 = worst.0.max((e - exact_exp).abs() / exact_exp.max(1e-30));
            // erf from the f64 complementary series is overkill; its derivative is the exp.
            let erf_ref = erf_f64(x as f64 * std::f64::consts::FRAC_1_SQRT_2);
            worst.1 = worst.1.max((erf(x * FRAC_1_SQRT_2) as f64 - erf_ref).abs());
        }
        assert!(worst.0 < 1e-6, "exp relative error {}", worst.0);
        assert!(worst.1 < 1e-6, "erf absolute error {}", worst.1);
    }

    /// erf by its Taylor series (|x| < 3) or its asymptotic continued fraction, in f64.
    fn erf_f64(x: f64) -> f64 {
        if x.abs() > 3.0 {
            // erfc(x) ~ e^-x^2 / (x sqrt(pi)) (1 - 1/(2x^2) + 3/(4x^4) ...): ample beyond 3.
            let z = x.abs();
            let t = 1.0 - 1.0 / (2.0 * z * z) + 3.0 / (4.0 * z.powi(4)) - 15.0 / (8.0 * z.powi(6));
            let erfc = (-z * z).exp() / (z * std::f64::consts::PI.sqrt()) * t;
            return x.signum() * (1.0 - erfc);
        }
        let (mut term, mut sum) = (x, x);
        for n in 1..200 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    fn layer(d_in: usize, d_out: usize, device: &Device) -> Linear {
        let mut lin = LinearConfig::new(d_in, d_out).init(device);
        lin.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(wave(d_in * d_out, 1.0), [d_in, d_out]),
            device,
        ));
        lin.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(wave(d_out, 4.0), [d_out]),
            device,
        )));
        lin
    }

    #[test]
    fn fused_linear_and_gelu_match_burns_outputs_and_gradients() {
        let device = Device::flex().autodiff();
        // 600 rows: two blocks of the GELU epilogue (EPILOGUE_ROWS), the second one partial.
        let (b, t, d_in, d_out) = (2, 300, 6, 7);
        for gelu in [false, true] {
            let lin = layer(d_in, d_out, &device);
            let x = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * d_in, 0.0), [b, t, d_in]),
                &device,
            )
            .require_grad();
            let w = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * d_out, 9.0), [b, t, d_out]),
                &device,
            );

            let (fused, reference) = match gelu {
                true => (
                    linear_gelu(&lin, x.clone()),
                    Gelu::new().forward(lin.forward(x.clone())),
                ),
                false => (linear(&lin, x.clone()), lin.forward(x.clone())),
            };
            let what = if gelu { "linear+gelu" } else { "linear" };
            close(
                &vec_of(fused.clone()),
                &vec_of(reference.clone()),
                1e-5,
                what,
            );

            let gf = (fused * w.clone()).sum().backward();
            let gr = (reference * w).sum().backward();
            let grad = |t: Tensor<3>, g| vec_of(t.grad(g).expect("x has a gradient"));
            close(&grad(x.clone(), &gf), &grad(x.clone(), &gr), 1e-4, "dx");
            let weight = lin.weight.val();
            let dw = |g| vec_of(weight.grad(g).expect("w has a gradient"));
            close(&dw(&gf), &dw(&gr), 1e-4, "dw");
            let bias = lin.bias.as_ref().expect("bias").val();
            let db = |g| vec_of(bias.grad(g).expect("b has a gradient"));
            close(&db(&gf), &db(&gr), 1e-4, "db");
        }
    }

    #[test]
    fn without_autodiff_and_on_strided_inputs_it_is_the_same_linear() {
        let device = Device::flex();
        let lin = layer(4, 3, &device);
        // A transposed view: the fused op reads it in its logical order.
        let x = Tensor::<2>::from_data(TensorData::new(wave(20, 2.0), [4, 5]), &device).transpose(); // (5, 4)
        close(
            &vec_of(linear(&lin, x.clone())),
            &vec_of(lin.forward(x.clone())),
            1e-6,
            "eval",
        );
        let g = Gelu::new().forward(lin.forward(x.clone()));
        close(&vec_of(linear_gelu(&lin, x)), &vec_of(g), 1e-5, "eval gelu");
    }

    #[test]
    fn frozen_weights_get_no_gradient_and_inputs_still_do() {
        let device = Device::flex().autodiff();
        let lin = layer(3, 2, &device).no_grad();
        let x =
            Tensor::<2>::from_data(TensorData::new(wave(6, 0.5), [2, 3]), &device).require_grad();
        let g = linear_gelu(&lin, x.clone()).sum().backward();
        assert!(lin.weight.val().grad(&g).is_none());
        let reference = Gelu::new().forward(lin.forward(x.clone())).sum().backward();
        close(
            &vec_of(x.grad(&g).expect("dx")),
            &vec_of(x.grad(&reference).expect("dx")),
            1e-4,
            "dx",
        );
    }

    #[test]
    fn masked_softmax_matches_the_composed_softmax_and_its_gradient() {
        let device = Device::flex().autodiff();
        let (rows, tk) = (4, 7);
        // Row 0 sees one key, row 3 none (a padded query), the others a causal prefix.
        let blocked: Vec<bool> = (0..rows * tk)
            .map(|i| {
                let (r, c) = (i / tk, i % tk);
                r == 3 || c > r + 2 * (r > 0) as usize
            })
            .collect();
        let blocked =
            Tensor::<3, Bool>::from_data(TensorData::new(blocked, [1, rows, tk]), &device);
        let scores = Tensor::<3>::from_data(
            TensorData::new(wave(rows * tk, 3.0), [1, rows, tk]),
            &device,
        )
        .require_grad();
        let w = Tensor::<3>::from_data(
            TensorData::new(wave(rows * tk, 7.0), [1, rows, tk]),
            &device,
        );
        let scale = 0.7;

        let fused = masked_softmax(scores.clone(), blocked.clone(), scale);
        let reference = softmax(
            (scores.clone() * scale).mask_fill(blocked.clone(), MASKED),
            2,
        );
        let (f, r) = (vec_of(fused.clone()), vec_of(reference.clone()));
        close(&f[..3 * tk], &r[..3 * tk], 1e-6, "weights");
        assert!(
            f[3 * tk..].iter().all(|&v| v == 0.0),
            "a fully blocked row is zero"
        );
        let blocked_weights = f
            .iter()
            .zip(vec_of(blocked.clone().float()))
            .filter(|(_, b)| *b == 1.0);
        assert!(
            blocked_weights.into_iter().all(|(&v, _)| v == 0.0),
            "blocked keys get no weight"
        );

        let gf = vec_of(
            scores
                .grad(&(fused * w.clone()).sum().backward())
                .expect("grad"),
        );
        let gr = vec_of(
            scores
                .grad(&(reference * w).sum().backward())
                .expect("grad"),
        );
        close(&gf[..3 * tk], &gr[..3 * tk], 1e-5, "d scores");
        assert!(
            gf[3 * tk..].iter().all(|&v| v == 0.0),
            "nothing flows into a padded query"
        );
    }

    /// The composed form of [`causal_attention`]: split, scores, masked softmax, dropout, sum.
    fn composed_attention(
        qkv: Tensor<3>,
        blocked: Tensor<4, Bool>,
        nh: usize,
        drop: Option<DropMask>,
    ) -> Tensor<3> {
        let [b, t, d3] = qkv.dims();
        let (d, hs) = (d3 / 3, d3 / 3 / nh);
        let qkv = qkv.reshape([b, t, 3, nh, hs]).permute([2, 0, 3, 1, 4]); // (3, B, nh, T, hs)
        let part = |i: usize| qkv.clone().slice(s![i..i + 1]).squeeze_dim::<4>(0); // (B, nh, T, hs)
        let scores = part(0).matmul(part(1).transpose()) * (1.0 / (hs as f64).sqrt()); // (B, nh, T, T)
        let mut w = softmax(scores.mask_fill(blocked, MASKED), 3); // (B, nh, T, T)
        if let Some(drop) = drop {
            let mask: Vec<f32> = (0..(b * nh * t * t) as u64).map(|i| drop.at(i)).collect();
            w = w * Tensor::<4>::from_data(TensorData::new(mask, [b, nh, t, t]), &part(0).device());
        }
        w.matmul(part(2)).swap_dims(1, 2).reshape([b, t, d]) // (B, T, d)
    }

    #[test]
    fn fused_attention_matches_the_composed_form_and_its_gradient() {
        let device = Device::flex().autodiff();
        let (b, t) = (2, 5);
        for (nh, hs, p) in [(1, 4, 0.0), (2, 3, 0.0), (2, 3, 0.3)] {
            let d = nh * hs;
            // Causal, and context 1 cannot see key 1 (a blocked column, as the RTG mask's).
            let blocked: Vec<bool> = (0..b * nh * t * t)
                .map(|i| {
                    let (bi, r, c) = (i / (nh * t * t), (i / t) % t, i % t);
                    c > r || (bi == 1 && c == 1 && r > 1)
                })
                .collect();
            let blocked =
                Tensor::<4, Bool>::from_data(TensorData::new(blocked, [b, nh, t, t]), &device);
            let qkv = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * 3 * d, 0.5), [b, t, 3 * d]),
                &device,
            )
            .require_grad();
            let w =
                Tensor::<3>::from_data(TensorData::new(wave(b * t * d, 2.0), [b, t, d]), &device);
            let key = (p > 0.0).then_some(DropoutKey(42));

            let fused =
                causal_attention(qkv.clone(), blocked.clone(), nh, p, key).expect("on the CPU");
            let drop = key.and_then(|DropoutKey(k)| DropMask::new(k, p));
            let reference = composed_attention(qkv.clone(), blocked, nh, drop);
            let what = format!("nh {nh}, p {p}");
            close(
                &vec_of(fused.clone()),
                &vec_of(reference.clone()),
                1e-5,
                &what,
            );

            let gf = vec_of(
                qkv.grad(&(fused * w.clone()).sum().backward())
                    .expect("grad"),
            );
            let gr = vec_of(qkv.grad(&(reference * w).sum().backward()).expect("grad"));
            close(&gf, &gr, 1e-4, &format!("d qkv, {what}"));
        }
    }

    #[test]
    fn dropout_changes_the_fused_attention_and_the_key_decides_how() {
        let device = Device::flex();
        let (b, t, d) = (1, 4, 2);
        let blocked = Tensor::<2, Bool>::tril_mask([t, t], 0, &device).reshape([b, 1, t, t]);
        let qkv = Tensor::<3>::from_data(
            TensorData::new(wave(b * t * 3 * d, 0.1), [b, t, 3 * d]),
            &device,
        );
        let run =
            |key| vec_of(causal_attention(qkv.clone(), blocked.clone(), 1, 0.5, key).expect("cpu"));
        assert_eq!(run(Some(DropoutKey(1))), run(Some(DropoutKey(1))));
        assert_ne!(run(Some(DropoutKey(1))), run(Some(DropoutKey(2))));
        assert_ne!(run(Some(DropoutKey(1))), run(None));
    }

    #[test]
    fn fused_layer_norm_matches_burns_outputs_and_gradients() {
        let device = Device::flex().autodiff();
        let d = 20; // more than one 16-lane chunk
        let mut ln = burn::nn::LayerNormConfig::new(d).init(&device);
        ln.gamma = Param::from_tensor(Tensor::from_data(
            TensorData::new(wave(d, 1.0), [d]),
            &device,
        ));
        ln.beta = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(wave(d, 4.0), [d]),
            &device,
        )));
        let x = Tensor::<3>::from_data(TensorData::new(wave(2 * 4 * d, 0.0), [2, 4, d]), &device)
            .require_grad();
        let w = Tensor::<3>::from_data(TensorData::new(wave(2 * 4 * d, 9.0), [2, 4, d]), &device);

        let fused = layer_norm(&ln, x.clone()); // (2, 4, d)
        let reference = ln.forward(x.clone()); // (2, 4, d)
        close(
            &vec_of(fused.clone()),
            &vec_of(reference.clone()),
            1e-5,
            "y",
        );

        let gf = (fused * w.clone()).sum().backward();
        let gr = (reference * w).sum().backward();
        let grad = |g| vec_of(x.grad(g).expect("dx"));
        close(&grad(&gf), &grad(&gr), 1e-4, "dx");
        let gamma = ln.gamma.val();
        close(
            &vec_of(gamma.grad(&gf).expect("dg")),
            &vec_of(gamma.grad(&gr).expect("dg")),
            1e-4,
            "dgamma",
        );
        let beta = ln.beta.as_ref().expect("beta").val();
        close(
            &vec_of(beta.grad(&gf).expect("db")),
            &vec_of(beta.grad(&gr).expect("db")),
            1e-4,
            "dbeta",
        );
    }

    #[test]
    fn linear_residual_matches_the_composed_form_and_its_gradients() {
        let device = Device::flex().autodiff();
        // 600 rows: the residual is added per block of the epilogue, the second one partial.
        let (b, t, d_in, d_out) = (2, 300, 5, 3);
        for key in [None, Some(DropoutKey(7))] {
            let lin = layer(d_in, d_out, &device);
            let h = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * d_in, 0.0), [b, t, d_in]),
                &device,
            )
            .require_grad();
            let res = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * d_out, 3.0), [b, t, d_out]),
                &device,
            )
            .require_grad();
            let w = Tensor::<3>::from_data(
                TensorData::new(wave(b * t * d_out, 9.0), [b, t, d_out]),
                &device,
            );
            let p = 0.25;

            let fused = linear_residual(&lin, h.clone(), res.clone(), p, key);
            let projected = lin.forward(h.clone());
            let reference = match key.and_then(|DropoutKey(k)| DropMask::new(k, p)) {
                Some(mask) => {
                    let m = Tensor::<3>::from_data(
                        TensorData::new(mask.values(b * t * d_out), [b, t, d_out]),
                        &device,
                    );
                    res.clone() + projected * m
                }
                None => res.clone() + projected,
            };
            let what = format!("dropout {key:?}");
            close(
                &vec_of(fused.clone()),
                &vec_of(reference.clone()),
                1e-5,
                &what,
            );

            let gf = (fused * w.clone()).sum().backward();
            let gr = (reference * w).sum().backward();
            close(
                &vec_of(h.grad(&gf).expect("dh")),
                &vec_of(h.grad(&gr).expect("dh")),
                1e-4,
                "dh",
            );
            close(
                &vec_of(res.grad(&gf).expect("dres")),
                &vec_of(res.grad(&gr).expect("dres")),
                1e-6,
                "dres",
            );
            let weight = lin.weight.val();
            close(
                &vec_of(weight.grad(&gf).expect("dw")),
                &vec_of(weight.grad(&gr).expect("dw")),
                1e-4,
                "dw",
            );
            let bias = lin.bias.as_ref().expect("bias").val();
            close(
                &vec_of(bias.grad(&gf).expect("db")),
                &vec_of(bias.grad(&gr).expect("db")),
                1e-4,
                "db",
            );
        }
    }
}
