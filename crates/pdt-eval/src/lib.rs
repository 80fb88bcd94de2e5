//! # pdt-eval
//!
//! Checkpoints acting in pdt-env's MuJoCo environments, and their scores (SPEC.md §2):
//! - [`rollout`]: a [`Policy`] read from pdt-model's artifact; PDT (RTG sampled from the RTG
//!   head, paper Eq. 3) and DT (fixed target) rollouts, all episodes side by side with one batched
//!   model call per step and cached keys/values; the MLP actors of CQL and CQL+BC (`tanh` of the
//!   mean, [`Mode::Actor`]), batched the same way; the D4RL- and dataset-normalized scores;
//! - [`request`]: what a user asks of an evaluation, resolved against the checkpoint, shared by
//!   the CLI, fine-tuning's per-epoch evaluation (pdt-lab) and the Python package;
//! - [`record`]: every step of a rollout as MCAP with Foxglove-friendly topics.
//!
//! Depends on pdt-env, pdt-model and pdt-data; never on the trainer: a checkpoint is read as a
//! policy artifact, whatever trained it.

pub mod error;
pub mod record;
pub mod request;
pub mod rollout;

pub use error::{EvalError, Result};
pub use record::write_recording;
pub use request::{EvalReport, EvalRequest, ModeChoice};
pub use rollout::{
    DEFAULT_EPISODES, DEFAULT_RTG_SAMPLES, Episode, EpisodeResult, EvalOptions, EvalSummary,
    Evaluation, Mode, Policy, StepRecord, rollout_reference,
};
