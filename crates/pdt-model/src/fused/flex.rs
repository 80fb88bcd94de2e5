//! [`PdtOps`] on Flex: row-major float32 buffers, faer's GEMM and the kernels of [`super::kernels`].

use burn::backend::flex::FlexTensor;
use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn::backend::{Flex, TensorMetadata};
use burn::prelude::*;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::PdtOps;
use super::kernels::{
    DropMask, Heads, LayerNormBackwardKernel, ResidualKernel, gelu_in_place, softmax_backward_rows,
    softmax_rows,
};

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

fn last_dim(shape: &Shape) -> usize {
    shape[shape.num_dims() - 1]
}

/// GEMMs run sequentially: training and evaluation of the transformer already run one slice of
/// the batch per thread (pdt-train's data parallelism), as whole passes scale better than one
/// small op split across threads.
const GEMM_PAR: Par = Par::Seq;

/// `lhs @ rhs` into a new row-major buffer.
fn product(lhs: MatRef<f32>, rhs: MatRef<f32>) -> Vec<f32> {
    let (m, n) = (lhs.nrows(), rhs.ncols());
    let mut out = vec![0f32; m * n];
    let dst = MatMut::from_row_major_slice_mut(&mut out, m, n);
    matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, GEMM_PAR);
    out
}

/// `[k, n]` of a weight.
fn weight_dims(w: &FlexTensor) -> (usize, usize) {
    let s = w.shape();
    (s[0], s[1])
}

/// Rows per GEMM when an epilogue follows: the block's output (512 x 4d floats, 1 MiB at
/// d = 128) is still in L2 when GELU reads it back.
const EPILOGUE_ROWS: usize = 512;

/// What runs on each block of an affine's output rows (GELU, the residual add).
type Epilogue<'a> = &'a mut dyn FnMut(&mut [f32]);

/// `x @ w + b` as a row-major `[m, n]` vector: the bias broadcast first, the product added, then
/// `epilogue` on each block of rows while it is in cache (one block without an epilogue).
fn affine(
    x: &FlexTensor,
    w: &FlexTensor,
    b: &FlexTensor,
    mut epilogue: Option<Epilogue>,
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
                    matmul(
                        MatMut::from_row_major_slice_mut(y, rows, n),
                        Accum::Add,
                        MatRef::from_row_major_slice(&xs[r0 * k..(r0 + rows) * k], rows, k),
                        MatRef::from_row_major_slice(ws, k, n),
                        1.0f32,
                        GEMM_PAR,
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
        let y = affine(&x, &w, &b, gelu.then_some(&mut act as Epilogue));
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
        // Without dropout the gradient passes through: no copy.
        let Some(drop) = DropMask::new(key, dropout) else {
            return dy;
        };
        let shape = dy.shape();
        let mut v = with_f32(&dy, <[f32]>::to_vec);
        drop.scale_in_place(&mut v, 0);
        tensor(v, shape)
    }

    fn linear_dx(w: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let (k, n) = weight_dims(&w);
        let shape = with_last(&dy.shape(), k);
        let dx = with_f32(&w, |ws| {
            with_f32(&dy, |dys| {
                let dy = MatRef::from_row_major_slice(dys, dys.len() / n, n); // (m, n)
                product(dy, MatRef::from_row_major_slice(ws, k, n).transpose()) // (m, k)
            })
        });
        tensor(dx, shape)
    }

    fn linear_dw(x: FloatTensor<Self>, dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let (k, n) = (last_dim(&x.shape()), last_dim(&dy.shape()));
        let dw = with_f32(&x, |xs| {
            with_f32(&dy, |dys| {
                let x = MatRef::from_row_major_slice(xs, xs.len() / k, k); // (m, k)
                product(
                    x.transpose(),
                    MatRef::from_row_major_slice(dys, dys.len() / n, n),
                ) // (k, n)
            })
        });
        tensor(dw, Shape::new([k, n]))
    }

    fn linear_db(dy: FloatTensor<Self>) -> FloatTensor<Self> {
        let n = last_dim(&dy.shape());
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
        let tk = last_dim(&shape);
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
        let tk = last_dim(&shape);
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
        let heads = Heads::of(&qkv.shape().to_vec(), n_head);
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
        let heads = Heads::of(&qkv.shape().to_vec(), n_head);
        let drop = DropMask::new(key, dropout);
        let dqkv = with_f32(&qkv, |qkv| {
            with_f32(&probs, |probs| {
                with_f32(&dy, |dy| heads.backward(qkv, probs, dy, drop))
            })
        });
        tensor(dqkv, Shape::new([heads.b, heads.t, 3 * heads.d()]))
    }
}
