//! `*.mpk` checkpoints: pdt-model's policy [`Artifact`] (kind, config, dims, dataset identity,
//! state mean/std, `rtg_scale`, RTG bins, weights) plus the training state `--resume` needs
//! (step, the batch sampler's position, the optimizer), in one MessagePack map. Written to a
//! temporary name and renamed.

use std::path::Path;

use burn::prelude::*;
use pdt_model::artifact::{self, Artifact};
use pdt_model::{Pdt, PdtConfig};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// A checkpoint file's contents.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// What acting needs; its fields sit at the top level of the file.
    #[serde(flatten)]
    pub artifact: Artifact<TrainConfig>,
    /// Optimisation steps taken.
    pub step: u64,
    /// Position of the batch sampler's ChaCha8 stream, for `--resume`.
    pub sampler_word_pos: String,
    #[serde(with = "serde_bytes")]
    pub optimizer: Vec<u8>,
    /// The epoch whose evaluation stopped the run: the resumed run evaluates it first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pending_epoch: Option<u64>,
}

impl AsRef<Artifact<TrainConfig>> for Checkpoint {
    fn as_ref(&self) -> &Artifact<TrainConfig> {
        &self.artifact
    }
}

impl Checkpoint {
    /// A checkpoint of a run that has not started at step 0, from the artifact its saves fill
    /// in.
    pub fn fresh(artifact: Artifact<TrainConfig>) -> Checkpoint {
        Checkpoint {
            artifact,
            step: 0,
            sampler_word_pos: "0".into(),
            optimizer: Vec::new(),
            pending_epoch: None,
        }
    }

    pub fn config(&self) -> &TrainConfig {
        &self.artifact.config
    }

    /// The model's shape.
    pub fn model_config(&self) -> PdtConfig {
        self.artifact.model_config()
    }

    /// Builds the model and loads the weights into it.
    pub fn load_model(&self, device: &Device, path: &Path) -> Result<Pdt> {
        Ok(self.artifact.load_model(device, path)?)
    }

    /// Reads and checks a checkpoint file.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        Ok(artifact::decode(path, &artifact::read_bytes(path)?)?)
    }

    /// Writes atomically: a temporary sibling, then a rename.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = rmp_serde::to_vec_named(self).map_err(|e| TrainError::write(path, e))?;
        Ok(pdt_data::write_atomic(path, &bytes)?)
    }
}

/// The safetensors bytes of a model's weights, canonical ([`pdt_model::weights_bytes`]).
pub fn weights_bytes(model: &Pdt) -> Result<Vec<u8>> {
    pdt_model::weights_bytes(model).map_err(|e| TrainError::write("<weights>", e))
}
