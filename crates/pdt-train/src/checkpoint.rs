//! `*.mpk` checkpoints: one MessagePack file holding everything `pdt eval` and `--resume` need
//! (format version, kind, the full config, step, dataset identity, state mean/std, `rtg_scale`,
//! RTG bins, optimizer state) and the weights as safetensors bytes, which PyTorch users can
//! read with `safetensors.torch.load`. Written to a temporary name and renamed.

use std::path::Path;

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use pdt_data::EnvId;
use pdt_model::{Pdt, PdtConfig};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::batch::{Normalizer, RtgBins};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// The value of `format` in every checkpoint.
pub const FORMAT: &str = "pdt-checkpoint";
/// The layout version this crate writes and reads.
pub const VERSION: u32 = 1;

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
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Pretrain => "pretrain",
            Kind::Finetune => "finetune",
            Kind::Dt => "dt",
            Kind::Bc => "bc",
        }
    }
}

/// Which data the model was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIdentity {
    pub env: EnvId,
    /// sha256 of the HDF5 file the dataset was converted from.
    pub source_sha256: String,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    /// Indices of the labelled trajectories (fine-tuning and DT only).
    pub labelled: Option<Vec<usize>>,
    /// The best trajectory return of the whole dataset (fine-tuning and DT only; pre-training
    /// never reads returns), for the paper's dataset-normalized score.
    #[serde(default)]
    pub best_return: Option<f64>,
}

/// A checkpoint file's contents.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    pub format: String,
    pub version: u32,
    pub kind: Kind,
    pub config: TrainConfig,
    pub state_dim: usize,
    pub act_dim: usize,
    pub max_ep_len: usize,
    /// Optimisation steps taken.
    pub step: u64,
    pub dataset: DatasetIdentity,
    /// `weights_sha256` of the checkpoint this one was fine-tuned from.
    pub pretrained_from: Option<String>,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub rtg_scale: f32,
    /// `(lo, hi)` of the uniform RTG bins (`config.model.rtg_bins` of them); `None` before any
    /// reward was seen (pre-training, BC).
    pub rtg_range: Option<(f32, f32)>,
    /// Position of the batch sampler's ChaCha8 stream, for `--resume`.
    pub sampler_word_pos: String,
    #[serde(with = "serde_bytes")]
    pub optimizer: Vec<u8>,
    /// safetensors bytes of the weights.
    #[serde(with = "serde_bytes")]
    pub weights: Vec<u8>,
}

impl Checkpoint {
    /// A checkpoint of a run that has not started: no weights, no optimizer state, step 0.
    /// Callers fill in the dims and statistics of their data.
    pub fn fresh(kind: Kind, config: TrainConfig, dataset: DatasetIdentity) -> Checkpoint {
        Checkpoint {
            format: FORMAT.into(),
            version: VERSION,
            kind,
            config,
            state_dim: 0,
            act_dim: 0,
            max_ep_len: 0,
            step: 0,
            dataset,
            pretrained_from: None,
            state_mean: Vec::new(),
            state_std: Vec::new(),
            rtg_scale: 1.0,
            rtg_range: None,
            sampler_word_pos: "0".into(),
            optimizer: Vec::new(),
            weights: Vec::new(),
        }
    }

    /// The model's shape.
    pub fn model_config(&self) -> PdtConfig {
        model_config(&self.config, self.state_dim, self.act_dim, self.max_ep_len)
    }

    pub fn normalizer(&self) -> Normalizer {
        Normalizer {
            mean: self.state_mean.clone(),
            std: self.state_std.clone(),
        }
    }

    pub fn rtg_bins(&self) -> Option<RtgBins> {
        self.rtg_range.map(|(lo, hi)| RtgBins {
            lo,
            hi,
            n: self.config.model.rtg_bins,
        })
    }

    /// sha256 of the weights alone: two runs that learned the same weights share it.
    pub fn weights_sha256(&self) -> String {
        pdt_data::hex(&Sha256::digest(&self.weights))
    }

    /// Builds the model and loads the weights into it.
    pub fn load_model(&self, device: &Device, path: &Path) -> Result<Pdt> {
        let mut model = self.model_config().init(device);
        let mut store = SafetensorsStore::from_bytes(Some(self.weights.clone()));
        let result = model
            .load_from(&mut store)
            .map_err(|e| TrainError::NotACheckpoint {
                path: path.to_path_buf(),
                detail: format!("weights: {e}"),
            })?;
        if !result.missing.is_empty() || !result.errors.is_empty() || !result.unused.is_empty() {
            return Err(TrainError::Mismatch {
                path: path.to_path_buf(),
                detail: format!(
                    "weights do not fit the config (missing {:?}, unused {:?}, errors {})",
                    result.missing.iter().map(|m| &m.0).collect::<Vec<_>>(),
                    result.unused,
                    result.errors.len()
                ),
            });
        }
        Ok(model)
    }

    /// Reads and checks a checkpoint file.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
        let not = |detail: String| TrainError::NotACheckpoint {
            path: path.to_path_buf(),
            detail,
        };
        // Check the header fields first, so a file from another tool says so plainly.
        #[derive(Deserialize)]
        struct Head {
            format: String,
            version: u32,
        }
        let head: Head =
            rmp_serde::from_slice(&bytes).map_err(|e| not(format!("truncated or corrupt: {e}")))?;
        if head.format != FORMAT {
            return Err(not(format!("format '{}'", head.format)));
        }
        if head.version != VERSION {
            return Err(not(format!(
                "version {} (this pdt reads version {VERSION})",
                head.version
            )));
        }
        let ckpt: Checkpoint =
            rmp_serde::from_slice(&bytes).map_err(|e| not(format!("truncated or corrupt: {e}")))?;
        if ckpt.state_mean.len() != ckpt.state_dim || ckpt.state_std.len() != ckpt.state_dim {
            return Err(not("state mean/std do not match state_dim".into()));
        }
        Ok(ckpt)
    }

    /// Writes atomically: a temporary sibling, then a rename.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = rmp_serde::to_vec_named(self).map_err(|e| not_io(path, e.to_string()))?;
        Ok(pdt_data::write_atomic(path, &bytes)?)
    }
}

fn not_io(path: &Path, detail: String) -> TrainError {
    TrainError::io(path, std::io::Error::other(detail))
}

/// The model shape of a run: the config's section plus the dims the data fixes.
pub fn model_config(
    cfg: &TrainConfig,
    state_dim: usize,
    act_dim: usize,
    max_ep_len: usize,
) -> PdtConfig {
    let m = &cfg.model;
    PdtConfig::new(state_dim, act_dim)
        .with_max_ep_len(max_ep_len)
        .with_context(m.context)
        .with_embed_dim(m.embed_dim)
        .with_n_layer(m.n_layer)
        .with_n_head(m.n_head)
        .with_dropout(m.dropout)
        .with_rtg_bins(m.rtg_bins)
}

/// The safetensors bytes of a model's weights, in a canonical form: the same weights always
/// give the same bytes (so `weights_sha256` identifies what was learned).
pub fn weights_bytes(model: &Pdt) -> Result<Vec<u8>> {
    let err = |e: String| not_io(Path::new("<weights>"), e);
    let mut store = SafetensorsStore::from_bytes(None);
    model
        .save_into(&mut store)
        .map_err(|e| err(e.to_string()))?;
    let bytes = store.get_bytes().map_err(|e| err(e.to_string()))?;
    canonical_safetensors(&bytes)
        .ok_or_else(|| err("burn-store wrote malformed safetensors".into()))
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
