//! pdt-job's errors: one line each, naming the setting or the file.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum JobError {
    /// A protocol the rules refuse (episodes, epochs, their product against `steps`).
    #[error("{0}")]
    Protocol(String),
    /// A request no job of its kind can run (a pool for CQL, a checkpoint for DT, ...).
    #[error("{0}")]
    Request(String),
    /// A job file that does not read as a job.
    #[error("{}: not a pdt job ({detail})", path.display())]
    Spec { path: PathBuf, detail: String },
    #[error(transparent)]
    Train(#[from] pdt_train::TrainError),
    #[error(transparent)]
    Data(#[from] pdt_data::DataError),
    #[error(transparent)]
    Eval(#[from] pdt_eval::EvalError),
    #[error(transparent)]
    Collect(#[from] pdt_collect::CollectError),
    #[error(transparent)]
    Device(#[from] pdt_model::DeviceError),
}

pub type Result<T, E = JobError> = std::result::Result<T, E>;
