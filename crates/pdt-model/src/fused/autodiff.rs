//! [`PdtOps`] under burn's autodiff: each forward records one node, whose backward calls the
//! inner backend's gradient ops.

use burn::backend::Backend;
use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::tensor::{BoolTensor, FloatTensor};

use super::PdtOps;

/// The gradients of `x @ w + b` for `dy`, the output's gradient before any epilogue: `dx`, `dw`
/// and `db` for those of `[x, w, b]` that are tracked (their node ids), from the checkpointed
/// `(x, w)`.
fn register_linear<B: Backend + PdtOps>(
    grads: &mut Gradients,
    checkpointer: &mut Checkpointer,
    [node_x, node_w, node_b]: [Option<NodeId>; 3],
    (x, w): (Option<NodeId>, Option<NodeId>),
    dy: B::FloatTensorPrimitive,
) {
    let x = x.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
    let w = w.map(|id| checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(id));
    if let (Some(node), Some(w)) = (node_x, w) {
        grads.register::<B>(node, B::linear_dx(w, dy.clone())); // (..., k)
    }
    if let (Some(node), Some(x)) = (node_w, x) {
        grads.register::<B>(node, B::linear_dw(x, dy.clone())); // (k, n)
    }
    if let Some(node) = node_b {
        grads.register::<B>(node, B::linear_db(dy)); // (n)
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
                let parents = [node_x, node_w, node_b].map(|n| n.map(|n| n.id));
                register_linear::<B>(grads, checkpointer, parents, (x, w), dy);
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
                if let Some(node) = node_res {
                    grads.register::<B>(node.id, dy); // (..., n)
                }
                let parents = [node_x, node_w, node_b].map(|n| n.map(|n| n.id));
                register_linear::<B>(grads, checkpointer, parents, (x, w), dpre);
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
