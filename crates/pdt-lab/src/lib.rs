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
//! - [`experiment`]: experiment files (datasets x methods x label sizes x seeds, budgets) and the
//!   job graph they make; [`local`] runs it as `pdt` processes on this machine; [`report`] turns
//!   the jobs' summaries into the paper's Table 1, [`figure`] into its Figure 2; [`rtg_map`] is
//!   Figure 3 (right), the RTG head's value of each maze cell.

pub mod error;
pub mod experiment;
pub mod figure;
pub mod local;
pub mod protocol;
pub mod report;
pub mod rtg_map;

pub use error::LabError;
pub use pdt_data::Cancel;
pub use pdt_eval::EvalRequest;
pub use protocol::{
    AsEpoch, EpochEval, EpochScore, MAX_EPOCH_EPISODES, Score, epoch_seed, eval_json, plan_epochs,
    plan_steps, rl_json, score_of, train_json,
};
