//! # pdt-job
//!
//! A pdt run as a typed value, and the one way to run it; with pdt-lab (experiments) and
//! pdt-report (tables and figures) what the old all-in-one lab crate was.
//! - [`job`]: the [`Job`] (build, pre-train, fine-tune, DT, BC, CQL, CQL+BC, eval), each
//!   holding its data, whole config, output and protocol; [`TrainRequest`], the one rule that
//!   makes a training job of what a user said (flags or keyword arguments); [`execute`], which
//!   runs a job in this process behind a front end's [`Front`] (bars, stop request); and the
//!   [`JobResult`] that comes back, whose JSON is the CLI's `--json`.
//! - [`protocol`]: the paper's fine-tuning protocol (4.1.2): evaluate the weights in MuJoCo
//!   after every epoch ([`EpochEval`], an observer of every trainer's loop), report the mean of
//!   the last five epochs ([`Score`]), the run length from epochs ([`plan_epochs`]).
//!
//! The only crate below the shells that drives training and evaluation together.

pub mod error;
pub mod job;
pub mod protocol;

pub use error::{JobError, Result};
pub use job::{
    BuildJob, Epochs, EvalJob, Front, Job, JobResult, Output, Protocol, Quiet, RlJob, RlReport,
    Silent, TrainJob, TrainKind, TrainReport, TrainRequest, Watch, execute,
};
pub use protocol::{
    AsEpoch, EpochEval, EpochScore, MAX_EPOCH_EPISODES, Score, epoch_seed, plan_epochs, plan_steps,
    score_of,
};
