//! # pdt-collect
//!
//! D4RL-style datasets regenerated in real MuJoCo (`pdt collect`, SPEC.md §6), written in the
//! D4RL HDF5 layout so `pdt convert` takes them exactly like downloaded files:
//! - [`ars`]: Augmented Random Search, the locomotion behaviour policies;
//! - [`collect`]: rollouts of those policies, random actions and maze2d's waypoint controller,
//!   as D4RL files with their metadata;
//! - [`dataset`]: one request (env, quality, sizes, seed) -> a dataset: the behaviour policy chosen
//!   by quality, the cache of trained ARS runs, medium-expert mixing, replay subsampling, and the
//!   summary `pdt collect` prints.
//!
//! - [`kitchen`]: FrankaKitchen's scripted controller (damped-least-squares IK, per-task
//!   scripts) and its complete, partial and mixed datasets;
//! - [`registry`]: the paper's datasets by name (`datasets/registry.toml`), built into a cache
//!   (`pdt datasets`), and names resolved where a dataset directory is expected;
//! - [`sac`]: online SAC against the env (pdt-rl's learner), D4RL's own behaviour policies,
//!   in a resumable run directory.
//!
//! Depends on pdt-env and pdt-data, and on pdt-rl and pdt-model for SAC's learner and actor.

pub mod ars;
pub mod collect;
pub mod dataset;
pub mod error;
pub mod kitchen;
pub mod registry;
pub mod sac;

pub use collect::Quality;
pub use dataset::{
    Behaviour, CollectObserver, CollectRequest, CollectSummary, Collected, default_cache_dir,
};
pub use error::{CollectError, RegistryError, Result};
