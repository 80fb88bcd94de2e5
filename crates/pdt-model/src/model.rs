//! The Pre-trained Decision Transformer of "Semi-supervised offline reinforcement learning with
//! pre-trained decision transformers" (paper §3.2), on a Decision Transformer (Chen et al. 2021)
//! body. Read top-down like nanoGPT: dropout, attention, MLP, block, config, model, masks.
//!
//! Tokens per timestep t, in PDT's order: `s_t`, `R_t`, `a_t` (SPEC.md §1). The action head
//! reads the output at `R_t` (it has seen `s_<=t`, `R_<=t`, `a_<t`); the RTG head reads the
//! output at `s_t` (it has seen everything before `R_t`). In pre-training every RTG input is
//! zero and no query may attend to an RTG key, so the model cannot see rewards at all.
//!
//! The Decision Transformer baseline may take Chen et al.'s order instead, `R_t`, `s_t`, `a_t`
//! ([`TokenOrder::ReturnFirst`]): the action head then reads the output at `s_t`, which has
//! seen the same tokens, and there is no RTG head. Either way the action is read at the second
//! token of its timestep. The orders see the same information but do not learn alike: read at
//! `R_t`, the action must be fetched from `s_t` through attention, and a small model learns
//! that several times slower (docs/BASELINES.md).

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::nn::{
    Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::fused::{self, DropMask};

/// GPT-2's initialisation: N(0, 0.02) weights (burn applies it to biases too; `PathIds`
/// zeroes them afterwards, as GPT-2 does).
fn gpt2_init() -> Initializer {
    Initializer::Normal {
        mean: 0.0,
        std: 0.02,
    }
}

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out)
        .with_initializer(gpt2_init())
        .init(device)
}

/// Where dropout masks come from: one key per training step, `None` at evaluation.
///
/// Masks are a counter-based hash of (key, call site, element index) rather than draws from
/// the backend's sequential RNG: the same key gives the same masks whatever the thread count,
/// and hashing in parallel is an order of magnitude cheaper than burn's per-element sampler.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DropoutKey(pub u64);

impl DropoutKey {
    /// The key of one slice of a data-parallel batch (slice 0 keeps the step's key).
    pub fn at_part(self, part: u64) -> DropoutKey {
        if part == 0 {
            self
        } else {
            self.at(0x5A5A_0000 + part)
        }
    }

    /// The key of one call site (an embedding, a block's attention, ...).
    fn at(self, site: u64) -> DropoutKey {
        DropoutKey(splitmix64(
            self.0 ^ site.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        ))
    }
}

/// SplitMix64's finaliser: a fast, well-mixed 64-bit hash.
pub(crate) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Inverted dropout: zero each element with probability `p`, scale the rest by `1 / (1 - p)`.
fn dropout<const D: usize>(x: Tensor<D>, p: f64, key: Option<DropoutKey>) -> Tensor<D> {
    let Some(mask) = key.and_then(|DropoutKey(key)| DropMask::new(key, p)) else {
        return x;
    };
    let shape = x.shape();
    let mask = mask.values(shape.num_elements());
    let mask = Tensor::<D>::from_data(TensorData::new(mask, shape), &x.device()); // same shape as x
    x * mask
}

/// Causal self-attention with attention dropout (minGPT's `CausalSelfAttention`).
#[derive(Module, Debug)]
pub struct CausalSelfAttention {
    c_attn: Linear,
    c_proj: Linear,
    dropout: f64,
    n_head: usize,
}

impl CausalSelfAttention {
    fn new(cfg: &PdtConfig, device: &Device) -> Self {
        let d = cfg.embed_dim;
        let c_attn = match cfg.qkv_init {
            QkvInit::Gpt2 => linear(d, 3 * d, device),
            QkvInit::Xavier => LinearConfig::new(d, 3 * d)
                .with_initializer(Initializer::XavierUniform { gain: 1.0 })
                .init(device),
        };
        CausalSelfAttention {
            c_attn,
            c_proj: linear(d, d, device),
            dropout: cfg.dropout,
            n_head: cfg.n_head,
        }
    }

    /// `qkv`: `[B, T, 3d]` -> three `[B, nh, T, hs]`.
    fn split(&self, qkv: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, t, d3] = qkv.dims();
        let hs = d3 / 3 / self.n_head;
        let qkv = qkv.reshape([b, t, 3, self.n_head, hs]); // (B, T, 3, nh, hs)
        let qkv = qkv.permute([2, 0, 3, 1, 4]); // (3, B, nh, T, hs)
        let q = qkv.clone().slice(s![0..1]).squeeze_dim::<4>(0); // (B, nh, T, hs)
        let k = qkv.clone().slice(s![1..2]).squeeze_dim::<4>(0); // (B, nh, T, hs)
        let v = qkv.slice(s![2..3]).squeeze_dim::<4>(0); // (B, nh, T, hs)
        (q, k, v)
    }

    /// Attention of `Tq` queries over `Tk` keys: the heads' outputs, before the projection.
    ///
    /// # Shapes
    /// - `q`: `[B, nh, Tq, hs]`; `k`, `v`: `[B, nh, Tk, hs]`;
    /// - `blocked`: `[B, nh, Tq, Tk]`, true where a query may not see a key; -> `[B, Tq, d]`.
    fn attend(
        &self,
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        blocked: Tensor<4, Bool>,
        key: Option<DropoutKey>,
    ) -> Tensor<3> {
        let [b, nh, tq, hs] = q.dims();
        let att = q.matmul(k.transpose()); // (B, nh, Tq, Tk)
        let att = fused::masked_softmax(att, blocked, 1.0 / (hs as f64).sqrt()); // (B, nh, Tq, Tk)
        let att = dropout(att, self.dropout, key); // (B, nh, Tq, Tk)
        let y = att.matmul(v); // (B, nh, Tq, hs)
        y.swap_dims(1, 2).reshape([b, tq, nh * hs]) // (B, Tq, d)
    }

    /// `residual + attention(x)`, with dropout on the attention weights and on the projection.
    ///
    /// # Shapes
    /// - `x`, `residual`: `[B, T, d]`; `blocked`: `[B, n_head, T, T]`, true where a query may not
    ///   see a key; -> `[B, T, d]`.
    fn forward(
        &self,
        x: Tensor<3>,
        residual: Tensor<3>,
        blocked: Tensor<4, Bool>,
        key: Option<DropoutKey>,
    ) -> Tensor<3> {
        let qkv = fused::linear(&self.c_attn, x); // (B, T, 3d)
        let (n_head, p, weights_key) = (self.n_head, self.dropout, key.map(|k| k.at(0)));
        // On the CPU: split, scores, softmax, dropout and the weighted sum as one op.
        let y = match fused::causal_attention(qkv.clone(), blocked.clone(), n_head, p, weights_key)
        {
            Some(y) => y, // (B, T, d)
            None => {
                let (q, k, v) = self.split(qkv); // (B, nh, T, hs) each
                self.attend(q, k, v, blocked, weights_key) // (B, T, d)
            }
        };
        project(&self.c_proj, y, residual, p, key.map(|k| k.at(1))) // (B, T, d)
    }
}

/// `residual + dropout(lin(h))`, the way back onto the residual stream: one fused op on the CPU.
///
/// `h`: `[B, T, d_in]`, `residual`: `[B, T, d]` -> `[B, T, d]`.
fn project(
    lin: &Linear,
    h: Tensor<3>,
    residual: Tensor<3>,
    p: f64,
    key: Option<DropoutKey>,
) -> Tensor<3> {
    if fused::fusable(&h) && lin.bias.is_some() {
        return fused::linear_residual(lin, h, residual, p, key); // (B, T, d)
    }
    residual + dropout(lin.forward(h), p, key) // (B, T, d)
}

/// The 4x MLP with GELU (the exact erf form, as PyTorch's default; on the CPU it is fused into
/// `c_fc`'s output).
#[derive(Module, Debug)]
pub struct Mlp {
    c_fc: Linear,
    c_proj: Linear,
    dropout: f64,
}

impl Mlp {
    fn new(cfg: &PdtConfig, device: &Device) -> Self {
        let d = cfg.embed_dim;
        Mlp {
            c_fc: linear(d, 4 * d, device),
            c_proj: linear(4 * d, d, device),
            dropout: cfg.dropout,
        }
    }

    /// `residual + mlp(x)`; `x`, `residual`: `[B, T, d]` -> `[B, T, d]`.
    fn forward(&self, x: Tensor<3>, residual: Tensor<3>, key: Option<DropoutKey>) -> Tensor<3> {
        let h = fused::linear_gelu(&self.c_fc, x); // (B, T, 4d)
        project(&self.c_proj, h, residual, self.dropout, key) // (B, T, d)
    }
}

/// A pre-LN GPT-2 block.
#[derive(Module, Debug)]
pub struct Block {
    ln_1: LayerNorm,
    attn: CausalSelfAttention,
    ln_2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn new(cfg: &PdtConfig, device: &Device) -> Self {
        Block {
            ln_1: LayerNormConfig::new(cfg.embed_dim).init(device),
            attn: CausalSelfAttention::new(cfg, device),
            ln_2: LayerNormConfig::new(cfg.embed_dim).init(device),
            mlp: Mlp::new(cfg, device),
        }
    }

    /// `x`: `[B, T, d]` -> `[B, T, d]`.
    fn forward(
        &self,
        x: Tensor<3>,
        blocked: Tensor<4, Bool>,
        key: Option<DropoutKey>,
    ) -> Tensor<3> {
        let ln_1 = fused::layer_norm(&self.ln_1, x.clone()); // (B, T, d)
        let x = self.attn.forward(ln_1, x, blocked, key.map(|k| k.at(0))); // (B, T, d)
        let ln_2 = fused::layer_norm(&self.ln_2, x.clone()); // (B, T, d)
        self.mlp.forward(ln_2, x, key.map(|k| k.at(1))) // (B, T, d)
    }
}

/// Where the return-to-go token sits among a timestep's three tokens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TokenOrder {
    /// `s_t, R_t, a_t`, PDT's: `R_t` is predicted at `s_t`, then `a_t` is read at `R_t`.
    #[default]
    StateFirst,
    /// `R_t, s_t, a_t`, Chen et al.'s Decision Transformer: `a_t` is read at `s_t`. No RTG
    /// head: every token from `s_t` on has seen `R_t`.
    ReturnFirst,
}

impl TokenOrder {
    /// The name config files and flags use.
    pub fn name(self) -> &'static str {
        match self {
            TokenOrder::StateFirst => "state-first",
            TokenOrder::ReturnFirst => "return-first",
        }
    }

    /// The slot (0, 1 or 2) of the `R_t` token within a timestep.
    pub fn rtg_slot(self) -> usize {
        match self {
            TokenOrder::StateFirst => 1,
            TokenOrder::ReturnFirst => 0,
        }
    }

    /// Whether an RTG head can read a prediction of `R_t` from tokens that have not seen it.
    pub fn has_rtg_head(self) -> bool {
        self == TokenOrder::StateFirst
    }
}

impl std::str::FromStr for TokenOrder {
    type Err = crate::NameError;

    fn from_str(s: &str) -> Result<Self, crate::NameError> {
        crate::parse_name("token order", s)
    }
}

/// How the attention's query, key and value projections start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QkvInit {
    /// N(0, 0.02), as every other weight (GPT-2's, the original DT's).
    #[default]
    Gpt2,
    /// Glorot's uniform, what PyTorch's `nn.MultiheadAttention` (and so CORL's DT) starts
    /// from: about 4x the scale at 64 dims, so attention is sharper from the first step.
    Xavier,
}

impl std::str::FromStr for QkvInit {
    type Err = crate::NameError;

    fn from_str(s: &str) -> Result<Self, crate::NameError> {
        crate::parse_name("qkv init", s)
    }
}

/// The model's shape. Training settings live in pdt-train's config; this is what the weights
/// depend on, saved in every checkpoint.
#[derive(Config, Debug, PartialEq)]
pub struct PdtConfig {
    /// Observation size.
    pub state_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Timesteps the timestep embedding covers (the longest trajectory of the data).
    #[config(default = 1000)]
    pub max_ep_len: usize,
    /// K: timesteps of context (3K tokens).
    #[config(default = 20)]
    pub context: usize,
    #[config(default = 128)]
    pub embed_dim: usize,
    #[config(default = 3)]
    pub n_layer: usize,
    #[config(default = 1)]
    pub n_head: usize,
    #[config(default = 0.1)]
    pub dropout: f64,
    /// B: return-to-go bins the RTG head predicts over.
    #[config(default = 64)]
    pub rtg_bins: usize,
    #[config(default = "TokenOrder::StateFirst")]
    pub token_order: TokenOrder,
    #[config(default = "QkvInit::Gpt2")]
    pub qkv_init: QkvInit,
}

impl PdtConfig {
    /// Builds the model with every parameter initialised (in a fixed order, so a seeded device
    /// gives the same weights every time) and ids derived from parameter paths (so optimizer
    /// state saved by one process applies to the model built by another).
    pub fn init(&self, device: &Device) -> Pdt {
        let d = self.embed_dim;
        let model = Pdt {
            embed_timestep: EmbeddingConfig::new(self.max_ep_len, d)
                .with_initializer(gpt2_init())
                .init(device),
            embed_state: linear(self.state_dim, d, device),
            embed_rtg: linear(1, d, device),
            embed_action: linear(self.act_dim, d, device),
            embed_ln: LayerNormConfig::new(d).init(device),
            dropout: self.dropout,
            blocks: (0..self.n_layer)
                .map(|_| Block::new(self, device))
                .collect(),
            ln_f: LayerNormConfig::new(d).init(device),
            predict_action: linear(d, self.act_dim, device),
            predict_rtg: linear(d, self.rtg_bins, device),
            context: self.context,
            rtg_slot: self.token_order.rtg_slot(),
        };
        model.map(&mut PathIds::default())
    }
}

/// `m` with every parameter's id hashed from its path inside `m` (see [`PathIds`]): modules
/// built apart (two critics) get distinct ids once joined and renamed as one.
pub fn with_path_ids<M: Module>(m: M) -> M {
    m.map(&mut PathIds::default())
}

/// Replaces random `ParamId`s by ids hashed from each parameter's path (`blocks.0.attn.c_attn.weight`),
/// materialising the lazily initialised tensors in traversal order, and zeroes Linear biases.
#[derive(Default)]
pub(crate) struct PathIds {
    path: Vec<String>,
}

impl ModuleMapper for PathIds {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, value, mapper) = param.consume();
        // burn's Linear draws its bias from the weight initializer; GPT-2 starts biases at zero.
        // The fresh tensor must stay a trainable leaf like the one it replaces.
        let value = match self.path.last().map(String::as_str) {
            Some("bias") => {
                let trainable = value.is_require_grad();
                value.zeros_like().set_require_grad(trainable)
            }
            _ => value,
        };
        // FNV-1a: stable across runs and platforms, unlike std's hasher.
        let key = self.path.join(".");
        let id = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
        });
        Param::from_mapped_value(ParamId::from(id), value, mapper)
    }
}

/// Whether RTG tokens take part (SPEC.md §1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RtgMode {
    /// Pre-training: RTG inputs are replaced by zeros and every RTG key is masked.
    Masked,
    /// Fine-tuning and evaluation: RTG inputs are used and visible.
    Visible,
}

/// One batch of left-padded contexts.
#[derive(Clone, Debug)]
pub struct Inputs {
    /// `[B, K, state_dim]`, normalised.
    pub states: Tensor<3>,
    /// `[B, K, act_dim]`.
    pub actions: Tensor<3>,
    /// `[B, K, 1]`, returns-to-go divided by `rtg_scale`.
    pub rtg: Tensor<3>,
    /// `[B, K]`, each step's index in its episode.
    pub timesteps: Tensor<2, Int>,
    /// `[B, K]`, true for real steps, false for padding.
    pub real: Tensor<2, Bool>,
    /// Dropout masks for this step (training); `None` turns dropout off (evaluation).
    pub dropout: Option<DropoutKey>,
}

/// What the heads say at every timestep of the context.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// `[B, K, act_dim]`: `a_t`, read at the second token (`R_t`, or `s_t` return-first), in
    /// (-1, 1).
    pub action: Tensor<3>,
    /// `[B, K, rtg_bins]`: logits of `R_t`'s bin, read at `s_t`; `None` in the return-first
    /// order, which has no RTG head.
    pub rtg_logits: Option<Tensor<3>>,
}

/// The Pre-trained Decision Transformer.
#[derive(Module, Debug)]
pub struct Pdt {
    embed_timestep: Embedding,
    embed_state: Linear,
    embed_rtg: Linear,
    embed_action: Linear,
    embed_ln: LayerNorm,
    dropout: f64,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear,
    predict_rtg: Linear,
    context: usize,
    /// [`TokenOrder::rtg_slot`] of the model's order (a plain number: burn modules hold no enums).
    rtg_slot: usize,
}

impl Pdt {
    /// K, the context length the model was built for.
    pub fn context(&self) -> usize {
        self.context
    }

    pub fn token_order(&self) -> TokenOrder {
        match self.rtg_slot {
            0 => TokenOrder::ReturnFirst,
            _ => TokenOrder::StateFirst,
        }
    }

    /// Stops gradients to the attention layers and, with `mlp`, the MLPs of every block
    /// (fine-tuning ablations, paper Figure 4). Embeddings, LayerNorms and heads keep training.
    pub fn freeze(mut self, attention: bool, mlp: bool) -> Self {
        self.blocks = self
            .blocks
            .into_iter()
            .map(|mut block| {
                if attention {
                    block.attn = block.attn.no_grad();
                }
                if mlp {
                    block.mlp = block.mlp.no_grad();
                }
                block
            })
            .collect();
        self
    }

    /// The token sequence `s_0 R_0 a_0 s_1 ...` (`R_0 s_0 a_0 R_1 ...` return-first) after
    /// embedding, LayerNorm and dropout, and the timestep embedding (which the evaluation's
    /// second pass adds to its `R_t` token).
    ///
    /// Inputs `[B, K, ...]` -> `[B, 3K, d]` and `[B, K, d]`.
    fn embed(&self, inputs: &Inputs, mode: RtgMode) -> (Tensor<3>, Tensor<3>) {
        let [b, k, _] = inputs.states.dims();
        let d = self.embed_ln.gamma.dims()[0];
        // Pre-training never looks at the RTG values it was given.
        let rtg = match mode {
            RtgMode::Masked => Tensor::<3>::zeros([b, k, 1], &inputs.states.device()),
            RtgMode::Visible => inputs.rtg.clone(),
        };
        let time = self.embed_timestep.forward(inputs.timesteps.clone()); // (B, K, d)
        let s = fused::linear(&self.embed_state, inputs.states.clone()) + time.clone(); // (B, K, d)
        let r = fused::linear(&self.embed_rtg, rtg) + time.clone(); // (B, K, d)
        let a = fused::linear(&self.embed_action, inputs.actions.clone()) + time.clone(); // (B, K, d)
        let slots = match self.token_order() {
            TokenOrder::StateFirst => vec![s, r, a],
            TokenOrder::ReturnFirst => vec![r, s, a],
        };
        let x = Tensor::stack::<4>(slots, 2).reshape([b, 3 * k, d]); // (B, 3K, d): s_0 R_0 a_0 s_1 ... (or R_0 s_0 a_0 ...)
        let key = inputs.dropout.map(|k| k.at(0));
        (
            dropout(fused::layer_norm(&self.embed_ln, x), self.dropout, key),
            time,
        ) // (B, 3K, d), (B, K, d)
    }

    fn n_head(&self) -> usize {
        self.blocks.first().map_or(1, |bl| bl.attn.n_head)
    }

    /// # Shapes
    /// Every input is `[B, K, ...]` with `K <= context`; see [`Inputs`] and [`Outputs`].
    pub fn forward(&self, inputs: Inputs, mode: RtgMode) -> Outputs {
        self.forward_with(inputs, mode, false)
    }

    /// [`Pdt::forward`], with `detach_rtg`: the RTG head reads the trunk's output through a
    /// stop-gradient, so the RTG loss trains the head alone and the trunk learns from the
    /// actions only (fine-tuning's `rtg_gradient = "detached"`, docs/SCIENCE.md).
    pub fn forward_with(&self, inputs: Inputs, mode: RtgMode, detach_rtg: bool) -> Outputs {
        let [b, k, _] = inputs.states.dims();
        let d = self.embed_ln.gamma.dims()[0];
        let (mut x, _) = self.embed(&inputs, mode); // (B, 3K, d)
        let key = inputs.dropout;
        let blocked = attention_mask(inputs.real, mode, self.token_order(), self.n_head()); // (B, nh, 3K, 3K)
        for (l, block) in self.blocks.iter().enumerate() {
            x = block.forward(x, blocked.clone(), key.map(|k| k.at(1 + l as u64))); // (B, 3K, d)
        }
        let x = fused::layer_norm(&self.ln_f, x).reshape([b, k, 3, d]); // (B, K, 3, d)

        // The second slot: R_t state-first, s_t return-first.
        let at_second = x.clone().slice(s![.., .., 1..2, ..]).reshape([b, k, d]); // (B, K, d)
        let rtg_logits = self.token_order().has_rtg_head().then(|| {
            let at_s = x.slice(s![.., .., 0..1, ..]).reshape([b, k, d]); // (B, K, d) outputs at s_t
            let at_s = if detach_rtg { at_s.detach() } else { at_s };
            fused::linear(&self.predict_rtg, at_s) // (B, K, rtg_bins)
        });
        Outputs {
            action: fused::linear(&self.predict_action, at_second).tanh(), // (B, K, act_dim)
            rtg_logits,
        }
    }

    /// The RTG head's parameters (weight, bias): the only ones the RTG loss reaches when it
    /// is detached from the trunk.
    pub fn rtg_head_ids(&self) -> Vec<ParamId> {
        let head = &self.predict_rtg;
        std::iter::once(head.weight.id)
            .chain(head.bias.as_ref().map(|b| b.id))
            .collect()
    }
}

impl Pdt {
    /// The model as plain buffers for rollouts on the CPU ([`fused::step`]), in `mode`'s view
    /// of returns; `None` when its weights do not read as float32.
    pub fn step_model(&self, mode: RtgMode) -> Option<fused::step::StepModel> {
        use fused::relu_mlp::{Dense, values};
        let norm = |ln: &LayerNorm| {
            Some(fused::step::Norm {
                gamma: values(ln.gamma.val())?,
                beta: values(ln.beta.as_ref()?.val())?,
                eps: fused::LN_EPS as f32,
            })
        };
        let layers = self.blocks.iter().map(|bl| {
            Some(fused::step::Layer {
                ln_1: norm(&bl.ln_1)?,
                c_attn: Dense::of(&bl.attn.c_attn)?,
                attn_proj: Dense::of(&bl.attn.c_proj)?,
                ln_2: norm(&bl.ln_2)?,
                c_fc: Dense::of(&bl.mlp.c_fc)?,
                mlp_proj: Dense::of(&bl.mlp.c_proj)?,
            })
        });
        Some(fused::step::StepModel {
            d: self.embed_ln.gamma.dims()[0],
            n_head: self.n_head(),
            context: self.context,
            order: self.token_order(),
            masked: mode == RtgMode::Masked,
            time: values(self.embed_timestep.weight.val())?,
            embed_state: Dense::of(&self.embed_state)?,
            embed_rtg: Dense::of(&self.embed_rtg)?,
            embed_action: Dense::of(&self.embed_action)?,
            embed_ln: norm(&self.embed_ln)?,
            layers: layers.collect::<Option<_>>()?,
            ln_f: norm(&self.ln_f)?,
            predict_action: Dense::of(&self.predict_action)?,
            predict_rtg: Dense::of(&self.predict_rtg)?,
        })
    }
}

/// True where query i may not attend to key j: j > i (causal), j is a padded step, or, in
/// pre-training, j is an RTG token (an extra mask on the RTG key columns, placed by `order`).
///
/// `real`: `[B, K]` -> `[B, n_head, 3K, 3K]`.
pub fn attention_mask(
    real: Tensor<2, Bool>,
    mode: RtgMode,
    order: TokenOrder,
    n_head: usize,
) -> Tensor<4, Bool> {
    let [b, k] = real.dims();
    let t = 3 * k;
    let device = real.device();
    let causal = Tensor::<2, Bool>::tril_mask([t, t], 0, &device); // (3K, 3K) true above the diagonal
    let padded_key = real
        .bool_not()
        .unsqueeze_dim::<3>(2)
        .expand([b, k, 3])
        .reshape([b, 1, t]); // (B, 1, 3K) true for every token of a padded step
    let mut blocked = causal
        .unsqueeze::<3>()
        .expand([b, t, t])
        .bool_or(padded_key.expand([b, t, t])); // (B, 3K, 3K)
    if mode == RtgMode::Masked {
        let is_rtg: Vec<bool> = (0..t).map(|j| j % 3 == order.rtg_slot()).collect();
        let rtg_key = Tensor::<1, Bool>::from_data(TensorData::new(is_rtg, [t]), &device)
            .reshape([1, 1, t])
            .expand([b, t, t]); // (B, 3K, 3K) true in RTG key columns
        blocked = blocked.bool_or(rtg_key);
    }
    blocked.unsqueeze_dim::<4>(1).expand([b, n_head, t, t]) // (B, nh, 3K, 3K)
}

#[cfg(test)]
#[path = "tests.rs"]
pub(crate) mod tests;
