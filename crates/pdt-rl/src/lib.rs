//! # pdt-rl
//!
//! The TD-learning baselines of the paper's Table 1, on burn: CQL(H) in CORL's formulation
//! ([`cql`]), on transitions drawn from a labelled subset ([`replay`]). The actor and critic
//! networks live in pdt-model (`pdt_model::mlp`), beside the transformer.
//!
//! What exists today: the losses, one update (temperature, actor, critics, Polyak targets) and
//! the transitions it samples. The training loop with checkpoints, `pdt train cql`, CQL+BC and
//! evaluation in pdt-eval are still to come (issue 14).

pub mod cql;
pub mod replay;

pub use cql::{CqlConfig, CqlLearner, CqlNets, Critics, Noise, UpdateMetrics, critic_loss};
pub use replay::{Batch, Transitions};
