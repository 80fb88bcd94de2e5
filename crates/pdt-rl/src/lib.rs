//! # pdt-rl
//!
//! The TD-learning baselines of the paper's Table 1, on burn: CQL(H) in CORL's formulation and
//! CQL+BC ([`cql`]), on transitions drawn from a labelled subset and, for CQL+BC's behaviour
//! cloning, `(s, a)` pairs of the reward-free pool ([`replay`]).
//!
//! CQL+BC as pdt defines it (the paper: "CQL on the downstream dataset while regularizing the
//! policy to imitate the actions in the pre-training dataset"): each step draws a batch of
//! transitions from the labelled subset L and a batch of pairs from the whole reward-free pool
//! U; the critics train on L only; the actor minimises TD3+BC's objective, the CQL actor loss
//! scaled by `2.5 / mean|Q|` plus `bc_weight mean_U(-log pi(a|s))` (written with the scale
//! on the BC term: [`cql::actor_losses`] says why). The actor and critic
//! networks live in pdt-model (`pdt_model::mlp`), beside the transformer.
//!
//! [`sac`] is online soft actor-critic's update, the learner of the behaviour policies that
//! pdt-collect trains against the env to make datasets the way D4RL made its own.
//!
//! [`run`] is the training loop: `[cql]` and `[train]` config, checkpoints that are pdt-model
//! policy artifacts (the actor; pdt-eval evaluates them without this crate) plus the learner's
//! state, metrics, exact resume; pdt-train's one `Observer` watches it, as pdt-job's protocol does
//! to evaluate each epoch. It shares pdt-train's run options, errors and epoch log.

pub mod cql;
pub mod error;
pub mod replay;
pub mod run;
pub mod sac;

pub use cql::{
    BcTerm, CqlConfig, CqlLearner, CqlNets, CriticPass, CriticStats, Critics, Noise, Sampled,
    UpdateMetrics, actor_losses, conservative_weight, critic_grads_cpu, critic_loss, lagrange_loss,
    sample_targets,
};
pub use error::StateError;
pub use replay::{Batch, PairBatch, Pairs, Transitions};
pub use run::{RlCheckpoint, RlConfig, RlSummary, RlTrain, StepLine, train};
pub use sac::{SacConfig, SacLearner, SacMetrics, SacState, td_loss, td_target};
