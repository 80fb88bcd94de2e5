//! The policy artifact: the part of a `.mpk` checkpoint that acting needs, and the one reader
//! of the file format every consumer shares.
//!
//! A checkpoint is one MessagePack map (written by pdt-train): the artifact's fields below, plus
//! the training state (`step`, the sampler's position, the optimizer) that only `--resume`
//! reads. [`Artifact::read`] skips that state, so evaluation never needs the trainer. The
//! weights are safetensors bytes, which PyTorch users can read with `safetensors.torch.load`.
//!
//! The artifact is generic over the run's config `C`: pdt-train reads and writes its whole
//! training config; a policy reads [`ConfigView`], just what acting depends on
//! ([`PolicyConfig`]).

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::mlp::{Actor, ActorConfig};
use crate::model::{Pdt, PdtConfig, QkvInit, RtgMode, TokenOrder};

/// The value of `format` in every checkpoint.
pub const FORMAT: &str = "pdt-checkpoint";
/// The layout version pdt writes and reads.
pub const VERSION: u32 = 1;

/// Added to the state std before dividing, as the DT reference code does.
pub const STATE_STD_EPS: f32 = 1e-6;

/// Reading an artifact: one line naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },

    #[error("{}: not a pdt checkpoint ({detail})", path.display())]
    NotACheckpoint { path: PathBuf, detail: String },

    #[error("{}: {detail}", path.display())]
    Mismatch { path: PathBuf, detail: String },
}

pub type Result<T, E = ArtifactError> = std::result::Result<T, E>;

/// Writing a model's weights as safetensors ([`weights_bytes`]).
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// burn-store's own message; the caller names the file.
    #[error("{0}")]
    Store(burn::store::SafetensorsStoreError),
    #[error("burn-store wrote malformed safetensors")]
    Malformed,
}

/// What produced the weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Reward-free pre-training (PDT stage 1).
    Pretrain,
    /// Fine-tuning a pre-trained model on labelled trajectories (PDT stage 2).
    Finetune,
    /// The Decision Transformer baseline: from scratch on the labelled trajectories.
    Dt,
    /// Behavioural cloning baseline: action-only on the whole reward-free data.
    Bc,
    /// Conservative Q-learning on the labelled trajectories (an MLP actor, pdt-rl).
    Cql,
    /// CQL on the labelled trajectories with behaviour cloning on the reward-free pool.
    #[serde(rename = "cql-bc")]
    CqlBc,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Pretrain => "pretrain",
            Kind::Finetune => "finetune",
            Kind::Dt => "dt",
            Kind::Bc => "bc",
            Kind::Cql => "cql",
            Kind::CqlBc => "cql-bc",
        }
    }

    /// Whether the weights are an MLP actor ([`ActorShape`]) rather than the transformer.
    pub fn is_actor(self) -> bool {
        matches!(self, Kind::Cql | Kind::CqlBc)
    }

    /// Whether the model was trained on returns-to-go. Pre-training and BC never saw one: their
    /// RTG inputs are zeros, whether masked or (`rtg_mask` false) visible.
    pub fn reads_returns(self) -> bool {
        matches!(self, Kind::Finetune | Kind::Dt)
    }

    /// How a model of this kind reads return-to-go tokens, in training and in every rollout.
    /// BC is a reward-free model read as a policy; only pre-training may ablate the mask
    /// (`rtg_mask` false, paper Table 2). An MLP actor reads no tokens: masked, as "no RTG".
    pub fn rtg_mode(self, rtg_mask: bool) -> RtgMode {
        match self {
            Kind::Pretrain if !rtg_mask => RtgMode::Visible,
            Kind::Pretrain | Kind::Bc | Kind::Cql | Kind::CqlBc => RtgMode::Masked,
            Kind::Finetune | Kind::Dt => RtgMode::Visible,
        }
    }
}

/// Which data the model was trained on. The model does not interpret it; pdt-data's names
/// (`env`) and hashes are strings here.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIdentity {
    /// The env family's name (`hopper`, `maze2d-umaze`, ...).
    pub env: String,
    /// sha256 of the HDF5 file the dataset was converted from.
    pub source_sha256: String,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    /// Indices of the labelled trajectories (fine-tuning and DT only).
    pub labelled: Option<Vec<usize>>,
    /// The best trajectory return of the whole dataset (labelled runs only; pre-training
    /// never reads returns). Only the paper's dataset-normalized score divides by it: it is
    /// read from trajectories a semi-supervised user has no rewards for, so no policy aims at it.
    #[serde(default)]
    pub best_return: Option<f64>,
    /// The best trajectory return of the labelled subset: what a user with those labels knows,
    /// and DT's default target ([`DtTarget::LabelledBest`]). `None` for reward-free runs and
    /// for checkpoints written before pdt recorded it.
    #[serde(default)]
    pub labelled_best_return: Option<f64>,
    /// Kitchen: the rule the dataset's rewards were labelled by (`ordered`, `once`, `count`),
    /// which evaluation rewards episodes by. Absent elsewhere, so other checkpoints' bytes are
    /// as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitchen_reward: Option<String>,
}

/// The fixed target return a DT-mode evaluation (the DT baseline, the no-RTG-head ablation)
/// aims at when none is asked for. Written `"labelled-best"`, `"chen"` or a number.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum DtTarget {
    /// The best trajectory return of the labelled subset ([`DatasetIdentity::labelled_best_return`]):
    /// the same information PDT's RTG bins come from.
    #[default]
    LabelledBest,
    /// Chen et al.'s fixed per-env target (hopper 3600, halfcheetah 6000, walker2d 5000).
    Chen,
    /// This return.
    Return(f64),
}

impl DtTarget {
    pub const NAMES: &str = "labelled-best, chen, or a return";

    /// The target as a number: `chen` is the env's Chen et al. target, when it has one.
    pub fn resolve(self, chen: Option<f64>, labelled_best: Option<f64>) -> Option<f64> {
        match self {
            DtTarget::LabelledBest => labelled_best,
            DtTarget::Chen => chen,
            DtTarget::Return(r) => Some(r),
        }
    }
}

impl std::fmt::Display for DtTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DtTarget::LabelledBest => f.write_str("labelled-best"),
            DtTarget::Chen => f.write_str("chen"),
            DtTarget::Return(r) => write!(f, "{r}"),
        }
    }
}

/// A target that is neither `labelled-best`, `chen` nor a finite number.
#[derive(Debug, thiserror::Error)]
#[error("target return `{0}`: {names}", names = DtTarget::NAMES)]
pub struct BadTarget(String);

impl std::str::FromStr for DtTarget {
    type Err = BadTarget;

    fn from_str(s: &str) -> Result<Self, BadTarget> {
        match s {
            "labelled-best" => Ok(DtTarget::LabelledBest),
            "chen" => Ok(DtTarget::Chen),
            _ => match s.parse::<f64>() {
                Ok(r) if r.is_finite() => Ok(DtTarget::Return(r)),
                _ => Err(BadTarget(s.to_string())),
            },
        }
    }
}

impl Serialize for DtTarget {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            DtTarget::Return(r) => s.serialize_f64(*r),
            other => s.serialize_str(&other.to_string()),
        }
    }
}

impl<'de> Deserialize<'de> for DtTarget {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(f64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(r) => r.to_string().parse(),
            Raw::S(s) => s.parse(),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// `(s - mean) / (std + eps)`, per dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    pub fn apply(&self, s: &[f32], out: &mut [f32]) {
        for (((o, &x), &m), &sd) in out.iter_mut().zip(s).zip(&self.mean).zip(&self.std) {
            *o = (x - m) / (sd + STATE_STD_EPS);
        }
    }
}

/// `B` uniform bins over `[lo, hi]` of the fine-tuning data's returns-to-go (raw, unscaled).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtgBins {
    pub lo: f32,
    pub hi: f32,
    pub n: usize,
}

impl RtgBins {
    fn width(&self) -> f32 {
        ((self.hi - self.lo) / self.n as f32).max(f32::MIN_POSITIVE)
    }

    /// The bin whose centre is nearest to `r`.
    pub fn bin_of(&self, r: f32) -> usize {
        let i = ((r - self.lo) / self.width()).floor();
        (i.max(0.0) as usize).min(self.n - 1)
    }

    /// A bin's value: its centre.
    pub fn centre(&self, i: usize) -> f32 {
        self.lo + (i as f32 + 0.5) * self.width()
    }

    pub fn centres(&self) -> Vec<f32> {
        (0..self.n).map(|i| self.centre(i)).collect()
    }
}

/// The transformer's shape as a config file writes it: [`PdtConfig`] minus the dims the data
/// fixes. Its defaults are [`PdtConfig`]'s.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelSection {
    /// K: timesteps of context.
    pub context: usize,
    pub embed_dim: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub dropout: f64,
    /// B: return-to-go bins of the RTG head.
    pub rtg_bins: usize,
    /// `"state-first"` (PDT's, SPEC.md §1) or `"return-first"` (Chen et al.'s DT). Unset, a run
    /// takes its kind's default (return-first for the DT baseline) and saves it; a checkpoint
    /// saved without one is state-first, as every model was before the choice existed.
    /// (Serialised even when unset, so that Python's `token_order=` finds it by name.)
    pub token_order: Option<TokenOrder>,
    /// `"gpt2"` (N(0, 0.02), the default) or `"xavier"` (PyTorch's `MultiheadAttention`'s)
    /// for the attention's query, key and value weights; a checkpoint saved without one is gpt2.
    pub qkv_init: QkvInit,
}

impl Default for ModelSection {
    fn default() -> Self {
        let PdtConfig {
            context,
            embed_dim,
            n_layer,
            n_head,
            dropout,
            rtg_bins,
            qkv_init,
            ..
        } = PdtConfig::new(0, 0);
        ModelSection {
            context,
            embed_dim,
            n_layer,
            n_head,
            dropout,
            rtg_bins,
            token_order: None,
            qkv_init,
        }
    }
}

impl ModelSection {
    /// One line naming the shape, as errors quote it.
    pub fn shape(&self) -> String {
        format!(
            "{} layers x {}, {} heads, K {}, {} RTG bins, dropout {}, {} tokens, {} q/k/v start",
            self.n_layer,
            self.embed_dim,
            self.n_head,
            self.context,
            self.rtg_bins,
            self.dropout,
            self.token_order.map_or("unset", |t| t.name()),
            format!("{:?}", self.qkv_init).to_lowercase()
        )
    }

    /// The model for data of these dims.
    pub fn pdt_config(&self, state_dim: usize, act_dim: usize, max_ep_len: usize) -> PdtConfig {
        PdtConfig::new(state_dim, act_dim)
            .with_max_ep_len(max_ep_len)
            .with_context(self.context)
            .with_embed_dim(self.embed_dim)
            .with_n_layer(self.n_layer)
            .with_n_head(self.n_head)
            .with_dropout(self.dropout)
            .with_rtg_bins(self.rtg_bins)
            .with_token_order(self.token_order.unwrap_or_default())
            .with_qkv_init(self.qkv_init)
    }
}

/// The MLP actor's shape (CQL, CQL+BC checkpoints): the hidden layers of [`ActorConfig`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorShape {
    pub hidden: usize,
    pub layers: usize,
}

/// What acting depends on in a run's config.
pub trait PolicyConfig {
    fn model(&self) -> &ModelSection;
    /// Pre-training masked RTG keys in attention (`train.rtg_mask`).
    fn rtg_mask(&self) -> bool;
    /// Fine-tuning trained the RTG head (`finetune.rtg_head`).
    fn rtg_head(&self) -> bool;
    /// DT mode's default target (`finetune.dt_target`).
    fn dt_target(&self) -> DtTarget;
}

/// The part of a checkpoint's config a policy reads; every other field is skipped.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ConfigView {
    pub model: ModelSection,
    pub train: TrainView,
    pub finetune: FinetuneView,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainView {
    pub rtg_mask: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FinetuneView {
    pub rtg_head: bool,
    pub dt_target: DtTarget,
}

// A config written without these fields is one from before the switches: both were on.
impl Default for TrainView {
    fn default() -> Self {
        TrainView { rtg_mask: true }
    }
}

impl Default for FinetuneView {
    fn default() -> Self {
        FinetuneView {
            rtg_head: true,
            dt_target: DtTarget::LabelledBest,
        }
    }
}

impl PolicyConfig for ConfigView {
    fn model(&self) -> &ModelSection {
        &self.model
    }

    fn rtg_mask(&self) -> bool {
        self.train.rtg_mask
    }

    fn rtg_head(&self) -> bool {
        self.finetune.rtg_head
    }

    fn dt_target(&self) -> DtTarget {
        self.finetune.dt_target
    }
}

/// A checkpoint's weights and everything that turns observations into the model's inputs.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Artifact<C = ConfigView> {
    pub format: String,
    pub version: u32,
    pub kind: Kind,
    /// The run's config (pdt-train's whole config; a policy reads [`ConfigView`]).
    pub config: C,
    pub state_dim: usize,
    pub act_dim: usize,
    pub max_ep_len: usize,
    pub dataset: DatasetIdentity,
    /// `weights_sha256` of the checkpoint this one was fine-tuned from.
    pub pretrained_from: Option<String>,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    /// Returns-to-go are divided by this before they enter the model.
    pub rtg_scale: f32,
    /// `(lo, hi)` of the uniform RTG bins (`config.model.rtg_bins` of them); `None` before any
    /// reward was seen (pre-training, BC).
    pub rtg_range: Option<(f32, f32)>,
    /// The actor's shape when the weights are an MLP actor (CQL, CQL+BC); absent for the
    /// transformer, whose shape is `config.model`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor: Option<ActorShape>,
    /// safetensors bytes of the weights.
    #[serde(with = "serde_bytes")]
    pub weights: Vec<u8>,
}

impl ConfigView {
    /// What a policy reads of `config`.
    pub fn of(config: &impl PolicyConfig) -> ConfigView {
        ConfigView {
            model: config.model().clone(),
            train: TrainView {
                rtg_mask: config.rtg_mask(),
            },
            finetune: FinetuneView {
                rtg_head: config.rtg_head(),
                dt_target: config.dt_target(),
            },
        }
    }
}

impl<C: PolicyConfig> Artifact<C> {
    /// The same artifact with only the config a policy reads: what every run's epoch snapshot
    /// is, whichever trainer made it.
    pub fn view(&self) -> Artifact<ConfigView> {
        Artifact {
            format: self.format.clone(),
            version: self.version,
            kind: self.kind,
            config: ConfigView::of(&self.config),
            state_dim: self.state_dim,
            act_dim: self.act_dim,
            max_ep_len: self.max_ep_len,
            dataset: self.dataset.clone(),
            pretrained_from: self.pretrained_from.clone(),
            state_mean: self.state_mean.clone(),
            state_std: self.state_std.clone(),
            rtg_scale: self.rtg_scale,
            rtg_range: self.rtg_range,
            actor: self.actor,
            weights: self.weights.clone(),
        }
    }
}

impl<C> Artifact<C> {
    /// An artifact of a run that has not started: no weights, no dims, no statistics.
    pub fn fresh(kind: Kind, config: C, dataset: DatasetIdentity) -> Self {
        Artifact {
            format: FORMAT.into(),
            version: VERSION,
            kind,
            config,
            state_dim: 0,
            act_dim: 0,
            max_ep_len: 0,
            dataset,
            pretrained_from: None,
            state_mean: Vec::new(),
            state_std: Vec::new(),
            rtg_scale: 1.0,
            rtg_range: None,
            actor: None,
            weights: Vec::new(),
        }
    }

    pub fn normalizer(&self) -> Normalizer {
        Normalizer {
            mean: self.state_mean.clone(),
            std: self.state_std.clone(),
        }
    }

    /// sha256 of the weights alone: two runs that learned the same weights share it.
    pub fn weights_sha256(&self) -> String {
        Sha256::digest(&self.weights)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }
}

impl<C: PolicyConfig> Artifact<C> {
    /// The model's shape.
    pub fn model_config(&self) -> PdtConfig {
        self.config
            .model()
            .pdt_config(self.state_dim, self.act_dim, self.max_ep_len)
    }

    /// How the model reads return-to-go tokens: the mode it was trained in.
    pub fn rtg_mode(&self) -> RtgMode {
        self.kind.rtg_mode(self.config.rtg_mask())
    }

    /// The RTG bins of the data (whenever rewards were seen).
    pub fn rtg_bins(&self) -> Option<RtgBins> {
        self.rtg_range.map(|(lo, hi)| RtgBins {
            lo,
            hi,
            n: self.config.model().rtg_bins,
        })
    }

    /// The bins of a *trained* RTG head: only PDT fine-tuning trains it; the DT baseline and
    /// the `rtg_head = false` ablation take a fixed target instead.
    pub fn trained_rtg_head(&self) -> Option<RtgBins> {
        (self.kind == Kind::Finetune && self.config.rtg_head())
            .then(|| self.rtg_bins())
            .flatten()
    }

    /// Builds the model and loads the weights into it; `path` names the file in errors.
    pub fn load_model(&self, device: &Device, path: &Path) -> Result<Pdt> {
        if let Some(shape) = self.actor {
            return Err(ArtifactError::Mismatch {
                path: path.to_path_buf(),
                detail: format!(
                    "a {} checkpoint holds an MLP actor ({} x {}), not a transformer",
                    self.kind.name(),
                    shape.layers,
                    shape.hidden
                ),
            });
        }
        load_weights(self.model_config().init(device), &self.weights, path)
    }
}

impl<C> Artifact<C> {
    /// The MLP actor of a CQL or CQL+BC checkpoint, with its weights.
    pub fn load_actor(&self, device: &Device, path: &Path) -> Result<Actor> {
        let shape = self.actor.ok_or_else(|| ArtifactError::Mismatch {
            path: path.to_path_buf(),
            detail: format!(
                "a {} checkpoint holds a transformer, not an MLP actor",
                self.kind.name()
            ),
        })?;
        let actor = ActorConfig::new(self.state_dim, self.act_dim)
            .with_hidden(shape.hidden)
            .with_layers(shape.layers)
            .init(device);
        load_weights(actor, &self.weights, path)
    }
}

/// `module` with the safetensors `weights` loaded into it; every tensor must fit.
pub fn load_weights<M: ModuleSnapshot>(mut module: M, weights: &[u8], path: &Path) -> Result<M> {
    let mut store = SafetensorsStore::from_bytes(Some(weights.to_vec()));
    let result = module
        .load_from(&mut store)
        .map_err(|e| ArtifactError::NotACheckpoint {
            path: path.to_path_buf(),
            detail: format!("weights: {e}"),
        })?;
    if !result.missing.is_empty() || !result.errors.is_empty() || !result.unused.is_empty() {
        return Err(ArtifactError::Mismatch {
            path: path.to_path_buf(),
            detail: format!(
                "weights do not fit the config (missing {:?}, unused {:?}, errors {})",
                result.missing.iter().map(|m| &m.0).collect::<Vec<_>>(),
                result.unused,
                result.errors.len()
            ),
        });
    }
    Ok(module)
}

impl Artifact {
    /// Reads a checkpoint's policy part (the training state is skipped).
    pub fn read(path: &Path) -> Result<Artifact> {
        decode(path, &read_bytes(path)?)
    }
}

/// A checkpoint file's bytes.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| ArtifactError::Io {
        path: path.to_path_buf(),
        err: e,
    })
}

/// Decodes checkpoint bytes as `T` (an [`Artifact`], or pdt-train's checkpoint that embeds
/// one), checking the format and version first, so a file from another tool says so plainly.
pub fn decode<T: serde::de::DeserializeOwned + AsRef<Artifact<C>>, C: PolicyConfig>(
    path: &Path,
    bytes: &[u8],
) -> Result<T> {
    let not = |detail: String| ArtifactError::NotACheckpoint {
        path: path.to_path_buf(),
        detail,
    };
    #[derive(Deserialize)]
    struct Head {
        format: String,
        version: u32,
    }
    let head: Head =
        rmp_serde::from_slice(bytes).map_err(|e| not(format!("truncated or corrupt: {e}")))?;
    if head.format != FORMAT {
        return Err(not(format!("format '{}'", head.format)));
    }
    if head.version != VERSION {
        return Err(not(format!(
            "version {} (this pdt reads version {VERSION})",
            head.version
        )));
    }
    let t: T =
        rmp_serde::from_slice(bytes).map_err(|e| not(format!("truncated or corrupt: {e}")))?;
    let a = t.as_ref();
    if a.state_mean.len() != a.state_dim || a.state_std.len() != a.state_dim {
        return Err(not("state mean/std do not match state_dim".into()));
    }
    // A shape no model can have would panic later, far from the file that holds it.
    let m = a.config.model();
    let bad = [
        (
            a.state_dim == 0 || a.act_dim == 0,
            "zero state or action dims",
        ),
        (a.max_ep_len == 0, "max_ep_len 0"),
        (m.context == 0 || m.n_layer == 0, "context or n_layer 0"),
        (
            m.n_head == 0 || !m.embed_dim.is_multiple_of(m.n_head),
            "n_head does not divide embed_dim",
        ),
        (m.rtg_bins < 2, "fewer than 2 RTG bins"),
        (
            a.kind.is_actor() != a.actor.is_some(),
            "the kind and the weights' net disagree",
        ),
        (
            a.actor.is_some_and(|s| s.hidden == 0),
            "an actor with 0 hidden units",
        ),
    ];
    if let Some((_, why)) = bad.iter().find(|(b, _)| *b) {
        return Err(not(format!("model config: {why}")));
    }
    Ok(t)
}

impl<C> AsRef<Artifact<C>> for Artifact<C> {
    fn as_ref(&self) -> &Artifact<C> {
        self
    }
}

/// The safetensors bytes of a model's weights, in a canonical form: the same weights always
/// give the same bytes (so `weights_sha256` identifies what was learned).
pub fn weights_bytes<M: ModuleSnapshot>(model: &M) -> Result<Vec<u8>, WeightsError> {
    let mut store = SafetensorsStore::from_bytes(None);
    model.save_into(&mut store).map_err(WeightsError::Store)?;
    let bytes = store.get_bytes().map_err(WeightsError::Store)?;
    canonical_safetensors(&bytes).ok_or(WeightsError::Malformed)
}

/// Rewrites a safetensors header with sorted keys (burn-store fills `__metadata__` from a
/// HashMap, whose order changes from run to run). The data section is untouched: its offsets
/// are relative to the end of the header.
fn canonical_safetensors(bytes: &[u8]) -> Option<Vec<u8>> {
    let n = usize::try_from(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?)).ok()?;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..8 + n)?).ok()?;
    // serde_json's map is a BTreeMap: keys come out sorted at every level.
    let mut json = serde_json::to_vec(&header).ok()?;
    // The format pads the header with spaces to keep the data 8-byte aligned.
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + json.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + n..]);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_section_defaults_are_the_models() {
        let m = ModelSection::default();
        assert_eq!(m.pdt_config(11, 3, 1000), PdtConfig::new(11, 3));
    }

    #[test]
    fn the_rtg_mode_follows_the_kind_and_the_mask() {
        assert_eq!(Kind::Pretrain.rtg_mode(true), RtgMode::Masked);
        assert_eq!(Kind::Pretrain.rtg_mode(false), RtgMode::Visible);
        assert_eq!(Kind::Bc.rtg_mode(false), RtgMode::Masked);
        assert_eq!(Kind::Finetune.rtg_mode(true), RtgMode::Visible);
        assert_eq!(Kind::Dt.rtg_mode(true), RtgMode::Visible);
    }
}
