//! # pdt-lab
//!
//! What joins training and evaluation; the only crate below the shells that drives both.
//! - [`protocol`]: the paper's fine-tuning protocol (4.1.2): evaluate the weights in MuJoCo
//!   after every epoch ([`EpochEval`], an observer of pdt-train's and pdt-rl's loops), report the mean of the
//!   last five epochs ([`Score`]); the run length from epochs ([`plan_epochs`]); and the JSON
//!   summaries the CLI prints and the Python package returns ([`train_json`], [`eval_json`]).
//! - [`Cancel`]: the one way every long operation (conversion, training, evaluation,
//!   collection) is stopped; it lives in pdt-data so every crate can take it.
//!
//! `pdt experiment` (grids of datasets, methods, label sizes and seeds) lands here too.

pub mod protocol;

pub use pdt_data::Cancel;
pub use protocol::{
    AsEpoch, EpochEval, EpochScore, Score, eval_json, plan_epochs, plan_steps, rl_json, score_of,
    train_json,
};
