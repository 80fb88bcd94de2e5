//! The error type of pdt-train: one line each, naming the file or setting at fault.

use std::path::PathBuf;

pub type Result<T, E = TrainError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] pdt_data::DataError),

    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },

    #[error("{}: invalid config: {detail}", path.display())]
    Config { path: PathBuf, detail: String },

    #[error("invalid setting {field}: {why}")]
    BadSetting { field: String, why: String },

    /// Reading a checkpoint, or one that does not fit the run.
    #[error(transparent)]
    Artifact(#[from] pdt_model::ArtifactError),

    #[error("epoch {epoch}: {detail} ({} holds the weights at the epoch's end; resume evaluates it again)", path.display())]
    Epoch {
        epoch: u64,
        detail: String,
        path: PathBuf,
    },

    #[error("training diverged at step {step}: the loss is {loss}")]
    Diverged { step: u64, loss: f32 },

    #[error("interrupted at step {step}: {} holds the weights so far; resume continues the run", path.display())]
    Interrupted { step: u64, path: PathBuf },

    #[error("{}: another pdt process is training into this run now; wait for it to end, or choose another --out", path.display())]
    Busy { path: PathBuf },
}

impl TrainError {
    /// A checkpoint that cannot be what it claims (corrupt state, a bad sampler position).
    pub fn not_a_checkpoint(path: &std::path::Path, detail: String) -> Self {
        pdt_model::ArtifactError::NotACheckpoint {
            path: path.to_path_buf(),
            detail,
        }
        .into()
    }

    /// A checkpoint that does not fit the run (another kind, config or dataset).
    pub fn mismatch(path: &std::path::Path, detail: String) -> Self {
        pdt_model::ArtifactError::Mismatch {
            path: path.to_path_buf(),
            detail,
        }
        .into()
    }

    pub fn io(path: impl Into<PathBuf>, err: std::io::Error) -> Self {
        TrainError::Io {
            path: path.into(),
            err,
        }
    }

    /// Writing `path` failed for a reason that is not an OS error (encoding, serialising).
    pub fn write(path: impl Into<PathBuf>, detail: impl std::fmt::Display) -> Self {
        TrainError::io(path, std::io::Error::other(detail.to_string()))
    }
}

/// A step count that does not read ([`crate::parse_steps`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("'{0}' is not a step count (e.g. 2500, 100k, 1m)")]
pub struct BadSteps(pub String);
