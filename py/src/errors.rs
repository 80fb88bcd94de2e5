//! The crates' errors, raised as the Python exception a user would catch: one line each, the
//! CLI's message.

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyFileExistsError, PyFileNotFoundError, PyValueError};
use pyo3::prelude::*;

use pdt_collect::CollectError;
use pdt_data::DataError;
use pdt_env::EnvError;
use pdt_eval::EvalError;
use pdt_job::JobError;
use pdt_model::ArtifactError;
use pdt_train::TrainError;

create_exception!(
    _pdt,
    PdtError,
    PyException,
    "An error from pdt: a corrupt file, a checkpoint that does not fit, unstable physics."
);

// ---------------------------------------------------------------------------------------------
// Errors: the crates' messages, raised as the Python exception a user would catch.

/// Which Python exception a crate error becomes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Class {
    Value,
    NotFound,
    Exists,
    Interrupted,
    Other,
}

/// A crate error on its way to Python.
pub(crate) struct Failure {
    pub(crate) class: Class,
    pub(crate) message: String,
}

pub(crate) fn io_class(err: &std::io::Error) -> Class {
    match err.kind() {
        std::io::ErrorKind::NotFound => Class::NotFound,
        _ => Class::Other,
    }
}

pub(crate) fn data_class(e: &DataError) -> Class {
    match e {
        DataError::Io { err, .. } => io_class(err),
        DataError::OutputExists { .. } => Class::Exists,
        DataError::SubsetTooLarge { .. }
        | DataError::BadSubset(_)
        | DataError::EnvNotGuessed { .. } => Class::Value,
        DataError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

pub(crate) fn artifact_class(e: &ArtifactError) -> Class {
    match e {
        ArtifactError::Io { err, .. } => io_class(err),
        _ => Class::Other,
    }
}

pub(crate) fn env_class(e: &EnvError) -> Class {
    match e {
        EnvError::AssetsMissing { .. } => Class::NotFound,
        EnvError::UnknownEnv { .. }
        | EnvError::Unsupported { .. }
        | EnvError::ActionLength { .. }
        | EnvError::NonFiniteAction { .. }
        | EnvError::StateLength { .. } => Class::Value,
        _ => Class::Other,
    }
}

pub(crate) fn train_class(e: &TrainError) -> Class {
    match e {
        TrainError::Data(d) => data_class(d),
        TrainError::Artifact(a) => artifact_class(a),
        TrainError::Io { err, .. } => io_class(err),
        TrainError::Config { .. } | TrainError::BadSetting { .. } => Class::Value,
        TrainError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

pub(crate) fn eval_class(e: &EvalError) -> Class {
    match e {
        EvalError::Data(d) => data_class(d),
        EvalError::Artifact(a) => artifact_class(a),
        EvalError::Env(e) => env_class(e),
        EvalError::Io { source, .. } => io_class(source),
        EvalError::Request(_) => Class::Value,
        EvalError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

pub(crate) fn job_class(e: &JobError) -> Class {
    match e {
        JobError::Protocol(_) | JobError::Request(_) | JobError::Device(_) => Class::Value,
        JobError::Spec { .. } => Class::Value,
        JobError::Train(t) => train_class(t),
        JobError::Data(d) => data_class(d),
        JobError::Eval(e) => eval_class(e),
        JobError::Collect(c) => collect_class(c),
    }
}

pub(crate) fn collect_class(e: &CollectError) -> Class {
    match e {
        CollectError::Env(e) => env_class(e),
        CollectError::Data(d) => data_class(d),
        CollectError::Interrupted { .. } | CollectError::SacInterrupted { .. } => {
            Class::Interrupted
        }
        // A name not in the registry, or not built yet: the argument cannot be used.
        CollectError::Registry { .. } => Class::Value,
        _ => Class::Other,
    }
}

impl From<CollectError> for Failure {
    fn from(e: CollectError) -> Self {
        Failure {
            class: collect_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<JobError> for Failure {
    fn from(e: JobError) -> Self {
        Failure {
            class: job_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<DataError> for Failure {
    fn from(e: DataError) -> Self {
        Failure {
            class: data_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<TrainError> for Failure {
    fn from(e: TrainError) -> Self {
        Failure {
            class: train_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<EnvError> for Failure {
    fn from(e: EnvError) -> Self {
        Failure {
            class: env_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<ArtifactError> for Failure {
    fn from(e: ArtifactError) -> Self {
        Failure {
            class: artifact_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<EvalError> for Failure {
    fn from(e: EvalError) -> Self {
        Failure {
            class: eval_class(&e),
            message: e.to_string(),
        }
    }
}

impl Failure {
    pub(crate) fn value(message: impl Into<String>) -> Self {
        Failure {
            class: Class::Value,
            message: message.into(),
        }
    }

    pub(crate) fn other(message: impl Into<String>) -> Self {
        Failure {
            class: Class::Other,
            message: message.into(),
        }
    }
}

impl From<Failure> for PyErr {
    fn from(f: Failure) -> PyErr {
        match f.class {
            Class::Value => PyValueError::new_err(f.message),
            Class::NotFound => PyFileNotFoundError::new_err(f.message),
            Class::Exists => PyFileExistsError::new_err(f.message),
            Class::Interrupted => pyo3::exceptions::PyKeyboardInterrupt::new_err(f.message),
            Class::Other => PdtError::new_err(f.message),
        }
    }
}

pub(crate) type Outcome<T> = std::result::Result<T, Failure>;

impl From<pdt_lab::LabError> for Failure {
    fn from(e: pdt_lab::LabError) -> Self {
        let class = match &e {
            pdt_lab::LabError::Experiment { .. } | pdt_lab::LabError::Invalid { .. } => {
                Class::Value
            }
            pdt_lab::LabError::NotARun(_) => Class::NotFound,
            _ => Class::Other,
        };
        Failure {
            class,
            message: e.to_string(),
        }
    }
}
