//! # pdt-eval
//!
//! Evaluation in real MuJoCo (3.17, stepped through mujoco-rs), SPEC.md §2-§3:
//! - [`env`]: HalfCheetah, Hopper, Walker2d (gymnasium v4/v5 semantics, bit-exact) and
//!   [`maze`]: D4RL's maze2d, behind one gymnasium-shaped [`Environment`] trait;
//! - [`rollout`]: PDT (RTG sampled from the RTG head, paper Eq. 3) and DT (fixed target) rollouts,
//!   all episodes side by side with one batched model call per step and cached keys/values;
//! - [`protocol`]: what a user asks of an evaluation, fine-tuning's per-epoch evaluation and
//!   the paper's last-five-epochs score, shared by the CLI and the Python package;
//! - [`record`]: every step of a rollout as MCAP with Foxglove-friendly topics;
//! - [`ars`] and [`collect`]: behaviour policies and D4RL-style datasets (`pdt collect`).
//!
//! This is the only crate with `unsafe`, at its FFI boundary (MuJoCo's log handler); the
//! physics goes through mujoco-rs's safe wrappers. The MuJoCo library and gymnasium's robot XMLs
//! come from the Python wheels `just setup` installs; nothing is downloaded.

pub mod ars;
pub mod collect;
pub mod env;
pub mod error;
pub mod maze;
pub mod protocol;
pub mod record;
pub mod rollout;

pub use env::{
    EnvName, Environment, Robot, Step, Version, assets_dir, make, make_env, set_assets_dir,
};
pub use error::{EvalError, Result};
pub use maze::{Maze, MazeLayout};
pub use protocol::{
    EpochEval, EvalRequest, ModeChoice, eval_json, last_five, plan_epochs, train_json,
};
pub use record::write_recording;
pub use rollout::{
    DEFAULT_RTG_SAMPLES, Episode, EpisodeResult, EvalOptions, EvalSummary, Evaluation, Mode,
    Policy, StepRecord, rollout_reference,
};
