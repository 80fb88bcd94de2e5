//! The element loops and the per-head attention, on plain slices.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::model::splitmix64;

// ---------------------------------------------------------------------------------------------
// GELU, vectorised. libm's scalar `erff` and `expf` made GELU and its backward cost as much as
// the MLP's matmuls; these are branch-free polynomials the compiler vectorises, compiled for the
// CPU found at run time (pulp's dispatch: AVX-512 here, AVX2 or SSE elsewhere).

pub(super) const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi).
pub(super) const INV_SQRT_2PI: f32 = 0.398_942_3;

/// erf(x) to a few ulp: the rational approximation on [-4, 4] of Eigen's `generic_fast_erf`
/// (erf(4) rounds to 1 in float32).
#[inline(always)]
pub(super) fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
    p = x2 * p + -2.101_024e-6;
    p = x2 * p + -5.692_506_4e-5;
    p = x2 * p + -7.349_906_3e-4;
    p = x2 * p + -2.9546e-3;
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
pub(super) fn exp_nonpositive(x: f32) -> f32 {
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
    p = p * r + 5e-1;
    let e = p * r * r + r + 1.0;
    let n = shifted.to_bits().wrapping_sub(SHIFT.to_bits()); // n, two's complement
    e * f32::from_bits(n.wrapping_add(127) << 23)
}

/// Replaces `v` by GELU(v); with `dgelu`, also appends GELU's derivative at the old `v` to it.
pub(super) fn gelu_in_place(v: &mut [f32], dgelu: Option<&mut Vec<f32>>) {
    pulp::Arch::new().dispatch(GeluKernel { v, dgelu });
}

// The kernels are `pulp::WithSimd` impls with `#[inline(always)]` bodies: pulp inlines those into
// its AVX-512 / AVX2 entry points, so the loops are vectorised for the CPU found at run time. A
// closure handed to `dispatch` is not inlined there and stays baseline SSE2 code (GELU took 6.7%
// of a training step that way, bench/NOTES.md change 7).

pub(super) struct GeluKernel<'a> {
    pub(super) v: &'a mut [f32],
    pub(super) dgelu: Option<&'a mut Vec<f32>>,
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

    pub(super) fn scale_in_place(&self, w: &mut [f32], first: usize) {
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
pub(super) struct DropKernel<'a> {
    pub(super) mask: DropMask,
    pub(super) w: &'a mut [f32],
    pub(super) first: u64,
    pub(super) scale: bool,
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
pub(super) struct ResidualKernel<'a> {
    pub(super) y: &'a mut [f32],
    pub(super) res: &'a [f32],
    pub(super) drop: Option<DropMask>,
    pub(super) first: u64,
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
pub(super) struct Heads {
    pub(super) b: usize,
    pub(super) t: usize,
    pub(super) nh: usize,
    pub(super) hs: usize,
}

impl Heads {
    /// The heads of a `[B, T, 3d]` projection.
    pub(super) fn of(dims: &[usize], nh: usize) -> Heads {
        Heads {
            b: dims[0],
            t: dims[1],
            nh,
            hs: dims[2] / 3 / nh,
        }
    }

    pub(super) fn d(&self) -> usize {
        self.nh * self.hs
    }

    pub(super) fn probs_len(&self) -> usize {
        self.b * self.nh * self.t * self.t
    }

    /// `(y, probs)`: `y` `[B, T, d]`, the softmax weights `[B, nh, T, T]` before dropout.
    pub(super) fn forward(
        &self,
        qkv: &[f32],
        mask: &[u8],
        drop: Option<DropMask>,
    ) -> (Vec<f32>, Vec<f32>) {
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
    pub(super) fn backward(
        &self,
        qkv: &[f32],
        probs: &[f32],
        dy: &[f32],
        drop: Option<DropMask>,
    ) -> Vec<f32> {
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
pub(super) fn softmax_rows(s: &mut [f32], mask: &[u8], tk: usize, scale: f32) {
    pulp::Arch::new().dispatch(SoftmaxKernel { s, mask, tk, scale });
}

pub(super) struct SoftmaxKernel<'a> {
    pub(super) s: &'a mut [f32],
    pub(super) mask: &'a [u8],
    pub(super) tk: usize,
    pub(super) scale: f32,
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
pub(super) fn softmax_backward_rows(y: &[f32], dy: &mut [f32], tk: usize, scale: f32) {
    pulp::Arch::new().dispatch(SoftmaxBackwardKernel { y, dy, tk, scale });
}

pub(super) struct SoftmaxBackwardKernel<'a> {
    pub(super) y: &'a [f32],
    pub(super) dy: &'a mut [f32],
    pub(super) tk: usize,
    pub(super) scale: f32,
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
pub(super) struct LayerNormBackwardKernel<'a> {
    pub(super) x: &'a [f32],
    pub(super) gamma: &'a [f32],
    pub(super) dy: &'a [f32],
    pub(super) eps: f32,
    pub(super) dx: &'a mut [f32],
    pub(super) dgamma: &'a mut [f32],
    pub(super) dbeta: &'a mut [f32],
}

// Reductions the compiler vectorises: 16 lanes accumulate, then fold. (Float addition is not
// associative, so a plain `.sum()` or `fold` stays one scalar chain.)

#[inline(always)]
pub(super) fn lane_sum(v: &[f32]) -> f32 {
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
pub(super) fn lane_dot(u: &[f32], v: &[f32]) -> f32 {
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
pub(super) fn lane_max(v: &[f32]) -> f32 {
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
