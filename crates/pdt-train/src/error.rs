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

    #[error("{}: not a pdt checkpoint ({detail})", path.display())]
    NotACheckpoint { path: PathBuf, detail: String },

    #[error("{}: {detail}", path.display())]
    Mismatch { path: PathBuf, detail: String },

    #[error("epoch {epoch}: {detail}")]
    Epoch { epoch: u64, detail: String },

    #[error("training diverged at step {step}: the loss is {loss}")]
    Diverged { step: u64, loss: f32 },

    #[error("interrupted at step {step}: {} holds the weights so far; resume continues the run", path.display())]
    Interrupted { step: u64, path: PathBuf },
}

impl TrainError {
    pub(crate) fn io(path: impl Into<PathBuf>, err: std::io::Error) -> Self {
        TrainError::Io {
            path: path.into(),
            err,
        }
    }
}
