//! The rollout's forward on plain buffers: the same computation as [`crate::Pdt::forward`] at
//! evaluation (dropout off), for acting one step at a time on the CPU.
//!
//! A rollout step runs the model over a window of at most 3K tokens that slides by one timestep
//! per step, for a handful of episodes at once: small GEMMs, for which burn's per-op tensors
//! (each op's fresh buffer, the permutes and copies around attention) cost about as much as the
//! arithmetic (bench/NOTES.md, evaluation). Here every buffer is reused from step to step, and
//! the work that does not depend on the window is done once per token:
//! - a [`Window`] keeps, per episode, each token's embedding (after the embedding LayerNorm) and
//!   the first layer's queries, keys and values, which depend on that token alone; they are
//!   computed when the token arrives, not at each of the K steps it stays in the window. Every
//!   later layer sees the whole window, which changes every step, and is recomputed;
//! - [`StepModel::read`] runs the window's tokens through the layers, the last layer only at the
//!   newest token, and reads a head there: the RTG logits at `s_t` (PDT's first pass) or the
//!   action at `s_t` (return-first models). The last layer's one query needs no key or value
//!   projected: `q . (h_j W_k) = (W_k q) . h_j` and `sum_j p_j h_j W_v = (sum_j p_j h_j) W_v`, so
//!   it attends to the layer's normalised inputs `h_j` directly (d, not 2d^2, per token: about
//!   8% of a step's arithmetic at the default size);
//! - [`StepModel::extend`] runs the one token pushed since (`R_t`, PDT's second pass) against the
//!   keys and values (the last layer's inputs) `read` left in the [`Scratch`], and reads the
//!   action there.
//!
//! The model's tests hold both to [`crate::Pdt::forward`].

use std::collections::VecDeque;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::kernels::{gelu_in_place, lane_dot, lane_sum, softmax_rows};
use super::relu_mlp::Dense;
use crate::model::TokenOrder;

// The rollout's ways of applying a Linear's [`Dense`] weights into reused buffers.
impl Dense {
    /// `out` (`[rows, n]`) = `x` (`[rows, k]`) @ w + b.
    fn apply(&self, x: &[f32], rows: usize, out: &mut Vec<f32>) {
        out.clear();
        for _ in 0..rows {
            out.extend_from_slice(&self.b);
        }
        self.add_product(x, rows, out);
    }

    /// `acc` (`[rows, n]`) += `x` @ w + b: the way back onto the residual stream.
    fn add_to(&self, x: &[f32], rows: usize, acc: &mut [f32]) {
        for row in acc.chunks_exact_mut(self.n) {
            for (a, &b) in row.iter_mut().zip(&self.b) {
                *a += b;
            }
        }
        self.add_product(x, rows, acc);
    }

    fn add_product(&self, x: &[f32], rows: usize, acc: &mut [f32]) {
        matmul(
            MatMut::from_row_major_slice_mut(&mut acc[..rows * self.n], rows, self.n),
            Accum::Add,
            MatRef::from_row_major_slice(&x[..rows * self.k], rows, self.k),
            MatRef::from_row_major_slice(&self.w, self.k, self.n),
            1.0f32,
            Par::Seq,
        );
    }
}

/// The newest token's row of each `t`-token window in `src` (`[B * t, d]`) -> `out` `[B, d]`.
fn newest_rows(src: &[f32], t: usize, d: usize, out: &mut Vec<f32>) {
    out.clear();
    for window in src.chunks_exact(t * d) {
        out.extend_from_slice(&window[(t - 1) * d..]);
    }
}

/// A LayerNorm's scale and shift.
#[derive(Clone, Debug)]
pub struct Norm {
    pub(crate) gamma: Vec<f32>,
    pub(crate) beta: Vec<f32>,
    pub(crate) eps: f32,
}

impl Norm {
    /// `out` = LayerNorm of each `d`-wide row of `x`.
    fn apply(&self, x: &[f32], out: &mut Vec<f32>) {
        out.resize(x.len(), 0.0);
        pulp::Arch::new().dispatch(LayerNormKernel { x, out, norm: self });
    }
}

struct LayerNormKernel<'a> {
    x: &'a [f32],
    out: &'a mut [f32],
    norm: &'a Norm,
}

impl pulp::WithSimd for LayerNormKernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let Norm { gamma, beta, eps } = self.norm;
        let d = gamma.len();
        let n = d as f32;
        for (x, y) in self.x.chunks_exact(d).zip(self.out.chunks_exact_mut(d)) {
            let mean = lane_sum(x) / n;
            for (y, &x) in y.iter_mut().zip(x) {
                *y = x - mean;
            }
            let rstd = 1.0 / (lane_dot(y, y) / n + eps).sqrt();
            for ((y, &g), &b) in y.iter_mut().zip(gamma).zip(beta) {
                *y = *y * rstd * g + b;
            }
        }
    }
}

/// One pre-LN GPT-2 block's weights.
#[derive(Clone, Debug)]
pub struct Layer {
    pub(crate) ln_1: Norm,
    pub(crate) c_attn: Dense,
    pub(crate) attn_proj: Dense,
    pub(crate) ln_2: Norm,
    pub(crate) c_fc: Dense,
    pub(crate) mlp_proj: Dense,
}

/// The model's weights as plain buffers, made by [`crate::Pdt::step_model`].
#[derive(Clone, Debug)]
pub struct StepModel {
    pub(crate) d: usize,
    pub(crate) n_head: usize,
    pub(crate) context: usize,
    pub(crate) order: TokenOrder,
    /// Pre-training's view: RTG inputs zero, RTG keys blocked.
    pub(crate) masked: bool,
    /// `[max_ep_len, d]`.
    pub(crate) time: Vec<f32>,
    pub(crate) embed_state: Dense,
    pub(crate) embed_rtg: Dense,
    pub(crate) embed_action: Dense,
    pub(crate) embed_ln: Norm,
    pub(crate) layers: Vec<Layer>,
    pub(crate) ln_f: Norm,
    pub(crate) predict_action: Dense,
    pub(crate) predict_rtg: Dense,
}

/// What a token is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    State,
    Rtg,
    Action,
}

/// One episode's last 3K tokens: per token its embedding and the first layer's `q, k, v`.
#[derive(Clone, Debug, Default)]
pub struct Window {
    /// `[d]` each.
    x0: VecDeque<Vec<f32>>,
    /// `[3d]` each.
    qkv0: VecDeque<Vec<f32>>,
}

impl Window {
    /// Tokens held.
    pub fn len(&self) -> usize {
        self.x0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x0.is_empty()
    }
}

/// Which head [`StepModel::read`] reads at the newest token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// The RTG logits `[rtg_bins]`.
    Rtg,
    /// The action `[act_dim]`, tanh applied.
    Action,
}

/// The buffers of one group of windows, reused from step to step; [`StepModel::read`] leaves
/// every layer's keys and values in it for [`StepModel::extend`].
#[derive(Debug, Default)]
pub struct Scratch {
    /// Windows and tokens of the last `read`.
    b: usize,
    t: usize,
    /// Per layer `[B, T, 3d]`: the last `read`'s queries, keys and values (none for the last
    /// layer unless it is the first).
    qkv: Vec<Vec<f32>>,
    /// `[B, T, d]`: the last layer's normalised inputs, which stand in for its keys and values.
    last: Vec<f32>,
    /// `[d]`: a head's query turned into the inputs' space, `W_k q`.
    q_in: Vec<f32>,
    x: Vec<f32>,
    h: Vec<f32>,
    y: Vec<f32>,
    u: Vec<f32>,
    scores: Vec<f32>,
    mask: Vec<u8>,
    rows: Vec<f32>,
    out: Vec<f32>,
}

impl StepModel {
    pub fn order(&self) -> TokenOrder {
        self.order
    }

    /// The timestep embedding of step `t` (clamped to the last one trained).
    fn time(&self, t: usize) -> &[f32] {
        let rows = self.time.len() / self.d;
        let t = t.min(rows - 1);
        &self.time[t * self.d..(t + 1) * self.d]
    }

    /// The token whose `slot` is first in each timestep.
    fn first_slot(&self) -> Slot {
        match self.order {
            TokenOrder::StateFirst => Slot::State,
            TokenOrder::ReturnFirst => Slot::Rtg,
        }
    }

    /// Whether window position `j` (windows start at a timestep's first token) is an RTG token.
    fn is_rtg(&self, j: usize) -> bool {
        j % 3 == self.order.rtg_slot()
    }

    /// Appends step `t`'s `slot` token with `input` (a normalised state, `[R_t / rtg_scale]` or
    /// an action) to `w`, dropping the oldest timestep first when the window is full.
    pub fn push(&self, w: &mut Window, slot: Slot, input: &[f32], t: usize) {
        let d = self.d;
        if slot == self.first_slot() && w.len() >= 3 * self.context {
            for _ in 0..3 {
                w.x0.pop_front();
                w.qkv0.pop_front();
            }
        }
        let masked_rtg = [0.0];
        let (lin, input) = match slot {
            Slot::State => (&self.embed_state, input),
            Slot::Rtg if self.masked => (&self.embed_rtg, &masked_rtg[..]),
            Slot::Rtg => (&self.embed_rtg, input),
            Slot::Action => (&self.embed_action, input),
        };
        let mut e = Vec::with_capacity(d);
        lin.apply(input, 1, &mut e); // (1, d)
        for (e, &tm) in e.iter_mut().zip(self.time(t)) {
            *e += tm;
        }
        let mut x0 = Vec::with_capacity(d);
        self.embed_ln.apply(&e, &mut x0); // (1, d)
        let layer = &self.layers[0];
        layer.ln_1.apply(&x0, &mut e); // (1, d)
        let mut qkv = Vec::with_capacity(3 * d);
        layer.c_attn.apply(&e, 1, &mut qkv); // (1, 3d)
        w.x0.push_back(x0);
        w.qkv0.push_back(qkv);
    }

    /// `mask[i * tk + j]` = 1 where query `q0 + i` may not see key `j`: later keys, and in the
    /// masked view RTG keys.
    fn fill_mask(&self, mask: &mut Vec<u8>, q0: usize, tq: usize, tk: usize) {
        mask.clear();
        for i in q0..q0 + tq {
            mask.extend((0..tk).map(|j| u8::from(j > i || (self.masked && self.is_rtg(j)))));
        }
    }

    /// Runs every window (all of one length T) through the model and reads `head` at the newest
    /// token: `[B, rtg_bins]` or `[B, act_dim]`.
    pub fn read(&self, windows: &[&Window], s: &mut Scratch, head: Head) -> Vec<f32> {
        let (d, b) = (self.d, windows.len());
        let t = windows.first().map_or(0, |w| w.len());
        assert!(
            windows.iter().all(|w| w.len() == t) && t > 0,
            "StepModel::read: windows of one nonzero length"
        );
        let n = b * t;
        s.b = b;
        s.t = t;
        s.qkv.resize_with(self.layers.len(), Vec::new);
        s.x.clear();
        s.qkv[0].clear();
        for w in windows {
            w.x0.iter().for_each(|x| s.x.extend_from_slice(x)); // (B*T, d)
            w.qkv0.iter().for_each(|q| s.qkv[0].extend_from_slice(q)); // (B*T, 3d)
        }
        let last = self.layers.len() - 1;
        // Every layer's causal mask over the window; the last layer reads its last row.
        self.fill_mask(&mut s.mask, 0, t, t);
        for (l, layer) in self.layers.iter().enumerate() {
            if l < last {
                if l > 0 {
                    layer.ln_1.apply(&s.x, &mut s.h); // (B*T, d)
                    layer.c_attn.apply(&s.h, n, &mut s.qkv[l]); // (B*T, 3d)
                }
                // Every token's output: the next layer's keys and values need them all.
                s.y.resize(n * d, 0.0);
                for e in 0..b {
                    let qkv = &s.qkv[l][e * t * 3 * d..(e + 1) * t * 3 * d];
                    let y = &mut s.y[e * t * d..(e + 1) * t * d];
                    self.attend(qkv, t, 0, t, None, &s.mask, &mut s.scores, y);
                }
                layer.attn_proj.add_to(&s.y, n, &mut s.x); // (B*T, d)
                layer.ln_2.apply(&s.x, &mut s.h); // (B*T, d)
                layer.c_fc.apply(&s.h, n, &mut s.u); // (B*T, 4d)
                gelu_in_place(&mut s.u, None);
                layer.mlp_proj.add_to(&s.u, n, &mut s.x); // (B*T, d)
            } else {
                // The newest token only.
                let mask = &s.mask[(t - 1) * t..];
                newest_rows(&s.x, t, d, &mut s.rows); // (B, d)
                s.y.resize(b * d, 0.0);
                if l == 0 {
                    // A one-layer model: its keys and values came with the tokens.
                    for e in 0..b {
                        let qkv = &s.qkv[0][e * t * 3 * d..(e + 1) * t * 3 * d];
                        let y = &mut s.y[e * d..(e + 1) * d];
                        self.attend(qkv, t, t - 1, 1, None, mask, &mut s.scores, y);
                    }
                } else {
                    layer.ln_1.apply(&s.x, &mut s.last); // (B*T, d)
                    newest_rows(&s.last, t, d, &mut s.h); // (B, d)
                    layer.c_attn.apply(&s.h, b, &mut s.u); // (B, 3d) only q is read
                    for e in 0..b {
                        let q = &s.u[e * 3 * d..e * 3 * d + d];
                        let inputs = &s.last[e * t * d..(e + 1) * t * d];
                        let y = &mut s.y[e * d..(e + 1) * d];
                        self.attend_inputs(
                            layer,
                            inputs,
                            t,
                            q,
                            None,
                            mask,
                            &mut s.q_in,
                            &mut s.scores,
                            y,
                        );
                    }
                }
                self.finish_block(layer, b, s);
            }
        }
        self.read_head(head, b, s)
    }

    /// The action after the token pushed to each window since [`StepModel::read`] (PDT's
    /// `R_t`), which attends to the keys and values that `read` left in `s`: `[B, act_dim]`.
    pub fn extend(&self, windows: &[&Window], s: &mut Scratch) -> Vec<f32> {
        let (d, b, t) = (self.d, s.b, s.t);
        assert!(
            windows.len() == b && windows.iter().all(|w| w.len() == t + 1),
            "StepModel::extend: the windows of the last read, one token longer"
        );
        s.rows.clear();
        s.u.clear();
        for w in windows {
            s.rows.extend_from_slice(&w.x0[t]); // (B, d)
            s.u.extend_from_slice(&w.qkv0[t]); // (B, 3d) the new tokens' q, k, v
        }
        self.fill_mask(&mut s.mask, t, 1, t + 1);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            if l > 0 {
                layer.ln_1.apply(&s.rows, &mut s.h); // (B, d)
                layer.c_attn.apply(&s.h, b, &mut s.u); // (B, 3d)
            }
            s.y.resize(b * d, 0.0);
            for e in 0..b {
                let new = &s.u[e * 3 * d..(e + 1) * 3 * d];
                let y = &mut s.y[e * d..(e + 1) * d];
                if l > 0 && l == last {
                    let inputs = &s.last[e * t * d..(e + 1) * t * d];
                    let q = &new[..d];
                    self.attend_inputs(
                        layer,
                        inputs,
                        t,
                        q,
                        Some(new),
                        &s.mask,
                        &mut s.q_in,
                        &mut s.scores,
                        y,
                    );
                } else {
                    let past = &s.qkv[l][e * t * 3 * d..(e + 1) * t * 3 * d];
                    self.attend(past, t, t, 1, Some(new), &s.mask, &mut s.scores, y);
                }
            }
            self.finish_block(layer, b, s);
        }
        self.read_head(Head::Action, b, s)
    }

    /// A block after attention, for `rows` `[B, d]` with attention output `y`: the projection
    /// back onto the residual stream, then the MLP.
    fn finish_block(&self, layer: &Layer, b: usize, s: &mut Scratch) {
        layer.attn_proj.add_to(&s.y, b, &mut s.rows); // (B, d)
        layer.ln_2.apply(&s.rows, &mut s.h); // (B, d)
        layer.c_fc.apply(&s.h, b, &mut s.out); // (B, 4d)
        gelu_in_place(&mut s.out, None);
        layer.mlp_proj.add_to(&s.out, b, &mut s.rows); // (B, d)
    }

    fn read_head(&self, head: Head, b: usize, s: &mut Scratch) -> Vec<f32> {
        self.ln_f.apply(&s.rows, &mut s.h); // (B, d)
        let mut out = Vec::new();
        match head {
            Head::Rtg => self.predict_rtg.apply(&s.h, b, &mut out), // (B, rtg_bins)
            Head::Action => {
                self.predict_action.apply(&s.h, b, &mut out); // (B, act_dim)
                out.iter_mut().for_each(|a| *a = a.tanh());
            }
        }
        out
    }

    /// Attention of one query `q` (`[d]`, bias included) over a context whose keys and values
    /// are `layer`'s projections of `inputs` (`[tk, d]`, normalised), which are never formed:
    /// per head, the scores are `h_j . (W_k q) + q . b_k` and the output `(sum_j p_j h_j) W_v +
    /// (sum_j p_j) b_v`. `new` (`[3d]`) is one more token after the context, whose own key and
    /// value are given. `mask` is `[keys]`; -> `y` `[d]`.
    #[allow(clippy::too_many_arguments)]
    fn attend_inputs(
        &self,
        layer: &Layer,
        inputs: &[f32],
        tk: usize,
        q: &[f32],
        new: Option<&[f32]>,
        mask: &[u8],
        q_in: &mut Vec<f32>,
        scores: &mut Vec<f32>,
        y: &mut [f32],
    ) {
        let (d, nh) = (self.d, self.n_head);
        let hs = d / nh;
        let keys = tk + usize::from(new.is_some());
        let scale = 1.0 / (hs as f32).sqrt();
        let bias = &layer.c_attn.b; // [3d]
        let w = MatRef::from_row_major_slice(&layer.c_attn.w, d, 3 * d); // [d, 3d]
        let h_mat = MatRef::from_row_major_slice(&inputs[..tk * d], tk, d); // (Tk, d)
        scores.resize(keys, 0.0);
        q_in.resize(d, 0.0);
        for h in 0..nh {
            let qh = &q[h * hs..(h + 1) * hs]; // (hs)
            let (k_cols, v_cols) = (w.subcols(d + h * hs, hs), w.subcols(2 * d + h * hs, hs));
            let into_inputs = MatMut::from_column_major_slice_mut(q_in, d, 1);
            matmul(
                into_inputs,
                Accum::Replace,
                k_cols,
                MatRef::from_column_major_slice(qh, hs, 1),
                1.0f32,
                Par::Seq,
            ); // (d) = W_k q
            let at_bias = lane_dot(&bias[d + h * hs..d + (h + 1) * hs], qh);
            let sc = MatMut::from_column_major_slice_mut(&mut scores[..tk], tk, 1);
            matmul(
                sc,
                Accum::Replace,
                h_mat,
                MatRef::from_column_major_slice(q_in, d, 1),
                1.0f32,
                Par::Seq,
            ); // (Tk)
            scores[..tk].iter_mut().for_each(|sc| *sc += at_bias);
            if let Some(new) = new {
                scores[tk] = lane_dot(qh, &new[d + h * hs..d + (h + 1) * hs]);
            }
            softmax_rows(scores, mask, keys, scale);
            // z = sum_j p_j h_j, in q_in's buffer.
            let p = MatRef::from_row_major_slice(&scores[..tk], 1, tk);
            let z = MatMut::from_row_major_slice_mut(q_in, 1, d);
            matmul(z, Accum::Replace, p, h_mat, 1.0f32, Par::Seq); // (1, d)
            let p_context: f32 = scores[..tk].iter().sum();
            let out = &mut y[h * hs..(h + 1) * hs];
            for (o, &b) in out
                .iter_mut()
                .zip(&bias[2 * d + h * hs..2 * d + (h + 1) * hs])
            {
                *o = p_context * b;
            }
            let z = MatRef::from_row_major_slice(q_in, 1, d);
            let out_row = MatMut::from_row_major_slice_mut(out, 1, hs);
            matmul(out_row, Accum::Add, z, v_cols, 1.0f32, Par::Seq); // (1, hs) = z W_v
            if let Some(new) = new {
                let (p, vn) = (scores[tk], &new[2 * d + h * hs..2 * d + (h + 1) * hs]);
                for (o, &v) in out.iter_mut().zip(vn) {
                    *o += p * v;
                }
            }
        }
    }

    /// Attention of `tq` queries at positions `q0..` of one context over its keys: `qkv`
    /// `[tk, 3d]` holds the context's queries, keys and values, and `new` (`[3d]`, with
    /// `tq = 1`) one more token after them, which is then the query and the last key. `mask`
    /// is `[tq, keys]`; -> `y` `[tq, d]`.
    #[allow(clippy::too_many_arguments)]
    fn attend(
        &self,
        qkv: &[f32],
        tk: usize,
        q0: usize,
        tq: usize,
        new: Option<&[f32]>,
        mask: &[u8],
        scores: &mut Vec<f32>,
        y: &mut [f32],
    ) {
        let (d, nh) = (self.d, self.n_head);
        let hs = d / nh;
        let keys = tk + usize::from(new.is_some());
        let scale = 1.0 / (hs as f32).sqrt();
        let ctx = MatRef::from_row_major_slice(&qkv[..tk * 3 * d], tk, 3 * d);
        let q_rows = match new {
            Some(new) => MatRef::from_row_major_slice(new, 1, 3 * d),
            None => ctx.subrows(q0, tq),
        };
        scores.resize(tq * keys, 0.0);
        for h in 0..nh {
            let (q, k, v) = (
                q_rows.subcols(h * hs, hs),      // (Tq, hs)
                ctx.subcols(d + h * hs, hs),     // (Tk, hs)
                ctx.subcols(2 * d + h * hs, hs), // (Tk, hs)
            );
            let sc = MatMut::from_row_major_slice_mut(scores, tq, keys);
            matmul(
                sc.subcols_mut(0, tk),
                Accum::Replace,
                q,
                k.transpose(),
                1.0f32,
                Par::Seq,
            ); // (Tq, Tk)
            if let Some(new) = new {
                let (qn, kn) = (
                    &new[h * hs..(h + 1) * hs],
                    &new[d + h * hs..d + (h + 1) * hs],
                );
                scores[tk] = lane_dot(qn, kn);
            }
            softmax_rows(scores, mask, keys, scale);
            let p = MatRef::from_row_major_slice(scores, tq, keys);
            let out = MatMut::from_row_major_slice_mut(y, tq, d);
            matmul(
                out.subcols_mut(h * hs, hs),
                Accum::Replace,
                p.subcols(0, tk),
                v,
                1.0f32,
                Par::Seq,
            ); // (Tq, hs)
            if let Some(new) = new {
                let (w, vn) = (scores[tk], &new[2 * d + h * hs..2 * d + (h + 1) * hs]);
                for (y, &v) in y[h * hs..(h + 1) * hs].iter_mut().zip(vn) {
                    *y += w * v;
                }
            }
        }
    }
}
