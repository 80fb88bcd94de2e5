//! pdt-lab's errors: one line each, naming the file.

use std::path::{Path, PathBuf};

use pdt_data::Subset;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LabError {
    /// An experiment file that does not parse.
    #[error("{}: {detail}", path.display())]
    Experiment { path: PathBuf, detail: String },
    /// An experiment file that parses but no run can use.
    #[error("{}: {why}", path.display())]
    Invalid { path: PathBuf, why: Box<Invalid> },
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

/// What makes a parsed experiment file one no run can use.
#[derive(Debug, Error)]
pub enum Invalid {
    #[error("name `{0}`: letters, digits, `-`, `_` and `.` only (it names runs/NAME)")]
    Name(String),
    #[error("`{0}` is empty")]
    Empty(&'static str),
    #[error("datasets `{0}` and `{1}` are both named `{2}` (rename a directory)")]
    SameName(String, String, String),
    #[error("budget: pretrain_steps, epochs, steps per epoch and eval_episodes must be at least 1")]
    Budget,
    #[error("budget.for_labels.{0}: {0} is not one of the experiment's labels")]
    BudgetLabels(Subset),
    #[error("seeds: {0} is above {max}, the largest seed whose streams stay distinct", max = crate::experiment::MAX_SEED)]
    Seed(u64),
    #[error("threads: at least 1 (leave it out to share the cores among jobs)")]
    Threads,
    /// A `[model]`, `[train]` or `[cql]` the jobs could not read.
    #[error("{section}: {detail}")]
    Section {
        section: &'static str,
        detail: String,
    },
    #[error(transparent)]
    Setting(#[from] pdt_train::TrainError),
    #[error(
        "dataset `{arg}` is neither a registry name ({names}) nor a pdt dataset directory (no manifest.json)"
    )]
    UnknownDataset { arg: String, names: String },
    #[error(transparent)]
    Registry(#[from] pdt_collect::CollectError),
}
