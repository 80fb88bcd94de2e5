//! # pdt-lab
//!
//! Experiments: a file of datasets x methods x label sizes x seeds and budgets, the graph of
//! typed jobs (pdt-job's [`Job`](pdt_job::Job)) it makes, and the executors that run it.
//! - [`experiment`]: experiment files and [`Experiment::plan`](experiment::Experiment::plan),
//!   which builds each method's jobs through pdt-job's one rule, as a user's flags would.
//! - [`local`]: the plan on this machine, each job a `pdt job SPEC.json` process (pdt-py's Ray
//!   executor ships the same values to a cluster).
//!
//! pdt-report turns the jobs' results into the paper's tables and figures.

pub mod error;
pub mod experiment;
pub mod local;

pub use error::LabError;
pub use pdt_data::Cancel;
