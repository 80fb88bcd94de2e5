//! pdt-lab's errors: one line each, naming the file.

use std::path::{Path, PathBuf};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum LabError {
    #[error("{}: {detail}", path.display())]
    Experiment { path: PathBuf, detail: String },
    #[error("{}: {detail}", path.display())]
    Io { path: PathBuf, detail: String },
    #[error("{}: not an experiment's run directory (no plan.json: `pdt experiment FILE` writes one)", .0.display())]
    NotARun(PathBuf),
    #[error("{}: another `pdt experiment` is running this experiment (its lock is held)", .0.display())]
    Locked(PathBuf),
    #[error(transparent)]
    Data(#[from] pdt_data::DataError),
    #[error(transparent)]
    Eval(#[from] pdt_eval::EvalError),
    #[error(transparent)]
    Job(#[from] pdt_job::JobError),
}

impl LabError {
    pub fn io(path: &Path, e: impl std::fmt::Display) -> LabError {
        LabError::Io {
            path: path.to_path_buf(),
            detail: e.to_string(),
        }
    }
}

pub type Result<T, E = LabError> = std::result::Result<T, E>;
