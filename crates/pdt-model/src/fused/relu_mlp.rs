//! A ReLU MLP's whole training pass on the CPU, outside burn's autodiff: pdt-rl's CQL critics,
//! where one pass scores 7,936 rows per critic and burn's op-by-op recording (a fresh tensor per
//! op, ReLU and its mask as separate passes, the first touch of every new page) cost as much as
//! the GEMMs themselves.
//!
//! [`ReluMlp::train_pass`] takes the rows a block at a time (about [`BLOCK_ROWS`]), for a loss
//! that splits over blocks (CQL's: every state's rows together): the block's forward (faer's GEMM,
//! then bias and ReLU in one pass while the block is in cache), the caller's loss gradient in
//! the block's output, and the block's backward, whose weight and bias gradients accumulate over
//! the blocks. No activation outlives its block, so nothing but the block's buffers (a reused
//! [`Workspace`], in L2) is ever written. The gradient passed down is masked by the ReLU below
//! in the same pass that sums that layer's bias gradient; the input's own gradient is never
//! formed (the critics' inputs are data and sampled actions). A first layer of few inputs and an
//! output layer of few units run as element loops instead of GEMMs (up to 16 inputs, up to 4 units).
//!
//! GEMMs are sequential: a caller runs independent passes on separate threads (CQL: each
//! critic's states in four parts), and a pass is then a function of its inputs alone, whatever
//! the thread count.

use burn::nn::Linear;
use burn::prelude::*;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// Rows per block a caller should aim for: a block's three activations and the backward's two
/// scratch buffers (512 x 256 floats each, half a MiB) stay in L2 from the forward through the
/// backward.
pub const BLOCK_ROWS: usize = 512;

/// Layers this narrow in their input (the critics' first, `[s, a]`) or output (their last, Q)
/// run as element loops, not GEMMs: a GEMM with k = 14 or n = 1 ran at a third of the speed of
/// the 256 x 256 ones, and the output layer's backward folds into the ReLU mask's pass below it.
const THIN: usize = 16;
const NARROW: usize = 4;

/// One dense layer, row-major: `w` is `[k, n]` (burn's `Linear` layout, `y = x w + b`), `b` `[n]`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Dense {
    pub k: usize,
    pub n: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// An MLP with ReLU after every layer but the last, as plain f32 buffers.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReluMlp {
    pub layers: Vec<Dense>,
}

/// The gradients of one [`Dense`]: `dw` `[k, n]`, `db` `[n]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseGrad {
    pub dw: Vec<f32>,
    pub db: Vec<f32>,
}

/// One block's buffers: each layer's output (after ReLU for the hidden ones) and two scratch
/// buffers for the backward. Kept from pass to pass, so a training loop allocates (and the
/// kernel zeroes) its pages once.
#[derive(Debug, Default)]
pub struct Workspace {
    outputs: Vec<Vec<f32>>,
    scratch: [Vec<f32>; 2],
}

/// A narrow layer's `w^T` and its gradient `dw^T`, both `[n, k]`.
type Narrow = (Vec<f32>, Vec<f32>);

/// `[rows, cols]` row-major -> `[cols, rows]`.
fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; v.len()];
    for (i, &x) in v.iter().enumerate() {
        t[(i % cols) * rows + i / cols] = x;
    }
    t
}

/// `len` floats of `v`, growing it (once) when it is too short.
fn sized(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

fn mat(v: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(v, rows, cols)
}

fn mat_mut(v: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(v, rows, cols)
}

/// A burn tensor's f32 values, row-major; `None` when it does not read as f32.
pub(crate) fn values<const D: usize>(t: Tensor<D>) -> Option<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().ok()
}

impl Dense {
    /// `lin`'s weights; `None` without a bias or when they do not read as f32.
    pub fn of(lin: &Linear) -> Option<Dense> {
        let [k, n] = lin.weight.dims();
        Some(Dense {
            k,
            n,
            w: values(lin.weight.val())?,
            b: values(lin.bias.as_ref()?.val())?,
        })
    }

    /// `y = x w + b` over a block of `rows` rows (`x` `[rows, k]`, `y` `[rows, n]`), then ReLU
    /// when `relu`: the bias and the ReLU in one pass after the GEMM.
    fn forward(&self, x: &[f32], y: &mut [f32], rows: usize, relu: bool) {
        if self.k <= THIN {
            let (w, b) = (&self.w, &self.b);
            pulp::Arch::new().dispatch(ThinForward { x, w, b, y, relu });
            return;
        }
        matmul(
            mat_mut(y, rows, self.n),
            Accum::Replace,
            mat(x, rows, self.k),
            mat(&self.w, self.k, self.n),
            1.0f32,
            Par::Seq,
        );
        pulp::Arch::new().dispatch(BiasRelu {
            y,
            b: &self.b,
            relu,
        });
    }
}

impl ReluMlp {
    /// The output width.
    pub fn d_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.n)
    }

    /// The forward alone over `x` (`[rows, d_in]`) -> `[rows, d_out]`: a policy acting one
    /// state at a time (a SAC agent's every env step) without burn's per-op cost.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut h = x.to_vec();
        for (i, layer) in self.layers.iter().enumerate() {
            let mut y = vec![0f32; rows * layer.n];
            layer.forward(&h, &mut y, rows, i + 1 < self.layers.len());
            h = y;
        }
        h
    }

    /// One training pass over `x` (`[rows, d_in]`) for a loss that splits over blocks of
    /// `block_rows` rows (the last may be shorter): for each block the forward, then
    /// `loss(first_row, out, d_out)` (the block's output `[mb, d_out]`; it writes the loss's
    /// gradient in that output), then the backward while the block's activations are still in
    /// cache. Returns every layer's gradients, summed over the blocks.
    pub fn train_pass(
        &self,
        x: &[f32],
        rows: usize,
        block_rows: usize,
        ws: &mut Workspace,
        mut loss: impl FnMut(usize, &[f32], &mut [f32]),
    ) -> Vec<DenseGrad> {
        let depth = self.layers.len();
        assert!(depth > 0, "an MLP has at least its output layer");
        assert!(block_rows > 0, "train_pass: blocks of at least one row");
        assert_eq!(
            x.len(),
            rows * self.layers[0].k,
            "train_pass: the input's shape"
        );
        let block = block_rows.min(rows.max(1));
        ws.outputs.resize_with(depth, Vec::new);
        for (out, layer) in ws.outputs.iter_mut().zip(&self.layers) {
            sized(out, block * layer.n);
        }
        let widest = self.layers.iter().map(|l| l.k.max(l.n)).max().unwrap_or(0);
        for buf in &mut ws.scratch {
            sized(buf, block * widest);
        }
        let mut grads: Vec<DenseGrad> = self
            .layers
            .iter()
            .map(|l| DenseGrad {
                dw: vec![0.0; l.k * l.n],
                db: vec![0.0; l.n],
            })
            .collect();
        // Narrow layers (above the first) keep w^T and accumulate dw^T over the blocks.
        let mut narrow: Vec<Option<Narrow>> = self
            .layers
            .iter()
            .enumerate()
            .map(|(l, layer)| {
                (l > 0 && layer.n <= NARROW).then(|| {
                    let wt = transpose(&layer.w, layer.k, layer.n);
                    (wt, vec![0.0; layer.k * layer.n])
                })
            })
            .collect();
        for r0 in (0..rows).step_by(block) {
            let mb = block.min(rows - r0);
            let x = &x[r0 * self.layers[0].k..(r0 + mb) * self.layers[0].k];
            self.forward_block(x, mb, &mut ws.outputs);
            let d_out = &mut ws.scratch[0][..mb * self.d_out()];
            loss(r0, &ws.outputs[depth - 1][..mb * self.d_out()], d_out);
            self.backward_block(x, mb, ws, &mut grads, &mut narrow);
        }
        for ((grad, layer), narrow) in grads.iter_mut().zip(&self.layers).zip(narrow) {
            if let Some((_, dwt)) = narrow {
                grad.dw = transpose(&dwt, layer.n, layer.k);
            }
        }
        grads
    }

    /// A block's forward: layer l reads layer l - 1's output (`x` for l = 0) and writes its own.
    fn forward_block(&self, x: &[f32], mb: usize, outputs: &mut [Vec<f32>]) {
        let depth = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let (below, rest) = outputs.split_at_mut(l);
            let input = match l {
                0 => x,
                _ => &below[l - 1][..mb * layer.k],
            };
            layer.forward(input, &mut rest[0][..mb * layer.n], mb, l + 1 < depth);
        }
    }

    /// A block's backward from the output gradient in `ws.scratch[0]`: each layer's weight and
    /// bias gradients accumulate into `grads`; the gradient passed down is masked by the ReLU
    /// below in the pass that sums that layer's bias gradient. The input's is never formed.
    fn backward_block(
        &self,
        x: &[f32],
        mb: usize,
        ws: &mut Workspace,
        grads: &mut [DenseGrad],
        narrow: &mut [Option<Narrow>],
    ) {
        let depth = self.layers.len();
        let [g, below] = &mut ws.scratch;
        // g: the gradient at the current layer's pre-activation, for this block.
        let top = &g[..mb * self.d_out()];
        pulp::Arch::new().dispatch(ColumnSums {
            v: top,
            sums: &mut grads[depth - 1].db,
        });
        for l in (0..depth).rev() {
            let layer = &self.layers[l];
            let input = match l {
                0 => x,
                _ => &ws.outputs[l - 1][..mb * layer.k],
            };
            let g_l = &g[..mb * layer.n];
            if let Some((wt, dwt)) = &mut narrow[l] {
                // The weight gradient, the gradient below and its ReLU mask in one pass.
                pulp::Arch::new().dispatch(NarrowBackward {
                    g: g_l,
                    h: input,
                    wt,
                    dx: &mut below[..mb * layer.k],
                    dwt,
                    db: &mut grads[l - 1].db,
                });
                std::mem::swap(g, below);
                continue;
            }
            if layer.k <= THIN {
                let (k, n, dw) = (layer.k, layer.n, &mut grads[l].dw);
                pulp::Arch::new().dispatch(ThinWeightGrad {
                    x: input,
                    g: g_l,
                    dw,
                    k,
                    n,
                });
            } else {
                matmul(
                    mat_mut(&mut grads[l].dw, layer.k, layer.n),
                    Accum::Add,
                    mat(input, mb, layer.k).transpose(),
                    mat(g_l, mb, layer.n),
                    1.0f32,
                    Par::Seq,
                ); // (k, n) += input^T g
            }
            if l == 0 {
                break;
            }
            let dx = &mut below[..mb * layer.k];
            matmul(
                mat_mut(dx, mb, layer.k),
                Accum::Replace,
                mat(g_l, mb, layer.n),
                mat(&layer.w, layer.k, layer.n).transpose(),
                1.0f32,
                Par::Seq,
            ); // (mb, k) = g w^T
            // Through the ReLU below: zero where its output was, and sum its bias gradient.
            pulp::Arch::new().dispatch(MaskColumnSums {
                g: dx,
                h: input,
                n: layer.k,
                db: &mut grads[l - 1].db,
            });
            std::mem::swap(g, below);
        }
    }
}

/// `y = y + b` row by row over `[rows, n]`, then `max(y, 0)` when `relu`.
struct BiasRelu<'a> {
    y: &'a mut [f32],
    b: &'a [f32],
    relu: bool,
}

impl pulp::WithSimd for BiasRelu<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let n = self.b.len();
        for row in self.y.chunks_exact_mut(n) {
            for (y, &b) in row.iter_mut().zip(self.b) {
                *y += b;
                if self.relu {
                    *y = y.max(0.0);
                }
            }
        }
    }
}

/// `y = x w + b` (then ReLU) for a thin `w` (`[k, n]`, k small): each output row is the bias
/// plus k scaled rows of `w`.
struct ThinForward<'a> {
    x: &'a [f32],
    w: &'a [f32],
    b: &'a [f32],
    y: &'a mut [f32],
    relu: bool,
}

impl pulp::WithSimd for ThinForward<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let (n, k) = (self.b.len(), self.w.len() / self.b.len());
        for (y, x) in self.y.chunks_exact_mut(n).zip(self.x.chunks_exact(k)) {
            y.copy_from_slice(self.b);
            for (&xk, w) in x.iter().zip(self.w.chunks_exact(n)) {
                for (y, &w) in y.iter_mut().zip(w) {
                    *y += xk * w;
                }
            }
            if self.relu {
                for y in y.iter_mut() {
                    *y = y.max(0.0);
                }
            }
        }
    }
}

/// `dw += x^T g` for a thin `dw` (`[k, n]`, k small): each row adds k scaled copies of its `g`.
struct ThinWeightGrad<'a> {
    x: &'a [f32],
    g: &'a [f32],
    dw: &'a mut [f32],
    k: usize,
    n: usize,
}

impl pulp::WithSimd for ThinWeightGrad<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        for (x, g) in self.x.chunks_exact(self.k).zip(self.g.chunks_exact(self.n)) {
            for (&xk, dw) in x.iter().zip(self.dw.chunks_exact_mut(self.n)) {
                for (dw, &g) in dw.iter_mut().zip(g) {
                    *dw += xk * g;
                }
            }
        }
    }
}

/// For an output layer of few units (`n`, Q's 1): `dx = (g w^T) * (h > 0)`, `db += ` its row
/// sums, `dw^T += g^T h`, row by row, `h` (`[rows, k]`) read once.
struct NarrowBackward<'a> {
    g: &'a [f32],
    h: &'a [f32],
    /// `w^T`, `[n, k]`.
    wt: &'a [f32],
    dx: &'a mut [f32],
    /// `dw^T`, `[n, k]`.
    dwt: &'a mut [f32],
    db: &'a mut [f32],
}

impl pulp::WithSimd for NarrowBackward<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let k = self.db.len();
        let n = self.wt.len() / k;
        let rows = self.h.chunks_exact(k).zip(self.dx.chunks_exact_mut(k));
        for ((h, dx), g) in rows.zip(self.g.chunks_exact(n)) {
            dx.fill(0.0);
            for ((&gj, wt), dwt) in g
                .iter()
                .zip(self.wt.chunks_exact(k))
                .zip(self.dwt.chunks_exact_mut(k))
            {
                for (((dx, &w), dw), &h) in dx.iter_mut().zip(wt).zip(dwt.iter_mut()).zip(h) {
                    *dx += gj * w;
                    *dw += gj * h;
                }
            }
            for ((dx, &h), db) in dx.iter_mut().zip(h).zip(self.db.iter_mut()) {
                *dx = if h > 0.0 { *dx } else { 0.0 };
                *db += *dx;
            }
        }
    }
}

/// `sums += ` the rows of `v` (`[rows, sums.len()]`).
struct ColumnSums<'a> {
    v: &'a [f32],
    sums: &'a mut [f32],
}

impl pulp::WithSimd for ColumnSums<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        for row in self.v.chunks_exact(self.sums.len()) {
            for (s, &x) in self.sums.iter_mut().zip(row) {
                *s += x;
            }
        }
    }
}

/// `g = g * (h > 0)` row by row over `[rows, n]`, and `db += ` the masked rows' sum.
struct MaskColumnSums<'a> {
    g: &'a mut [f32],
    h: &'a [f32],
    n: usize,
    db: &'a mut [f32],
}

impl pulp::WithSimd for MaskColumnSums<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        for (g_row, h_row) in self
            .g
            .chunks_exact_mut(self.n)
            .zip(self.h.chunks_exact(self.n))
        {
            for ((g, &h), db) in g_row.iter_mut().zip(h_row).zip(self.db.iter_mut()) {
                *g = if h > 0.0 { *g } else { 0.0 };
                *db += *g;
            }
        }
    }
}
