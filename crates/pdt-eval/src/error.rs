use std::path::PathBuf;

/// Everything pdt-eval can fail at, each with what and where.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Request(String),
    #[error("evaluation interrupted at step {step}")]
    Interrupted { step: usize },
    #[error("checkpoint {path}: {detail}")]
    Checkpoint { path: PathBuf, detail: String },
    #[error("checkpoint {path}: reading the model's {what}: {detail}")]
    Output {
        path: PathBuf,
        what: &'static str,
        detail: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: writing the recording: {detail}")]
    Record { path: PathBuf, detail: String },
    #[error(transparent)]
    Env(#[from] pdt_env::EnvError),
    #[error(transparent)]
    Artifact(#[from] pdt_model::ArtifactError),
    #[error(transparent)]
    Data(#[from] pdt_data::DataError),
}

pub type Result<T> = std::result::Result<T, EvalError>;
