//! `pdt train cql`, `pdt train cql-bc`, and `pdt checkpoint` for their checkpoints.

use std::path::{Path, PathBuf};

use anyhow::Result;
use burn::module::Module;
use burn::prelude::*;
use clap::Args;
use pdt_job::TrainRequest;
use pdt_model::Kind;
use pdt_rl::{RlCheckpoint, RlConfig};
use serde::Serialize;

use crate::flags::{Common, Labelled, Protocol, set};
use crate::out;

/// Flags of both TD-learning baselines; each overrides the `--config` file ([cql]: cql_alpha,
/// n_actions, lrs, batch_size, hidden, layers, gamma, tau, bc_weight, lagrange,
/// target_action_gap; [train]: steps, seed, threads, log_every, save_every, trajectories,
/// subset_seed).
#[derive(Args, Debug)]
pub struct RlArgs {
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub labelled: Labelled,
    /// CQL-Lagrange: learn the conservative weight so that the gap (logsumexp of the sampled
    /// actions' Q minus the data's) tends to GAP (off by default, as CORL's locomotion runs).
    #[arg(long, value_name = "GAP")]
    pub lagrange_gap: Option<f64>,
    #[command(flatten)]
    pub protocol: Protocol,
}

#[derive(Args, Debug)]
pub struct CqlBcArgs {
    #[command(flatten)]
    pub rl: RlArgs,
    /// The reward-free pool the actor imitates (default: --data's own reward-free view, as
    /// PDT's pre-training). Another dataset of the same env is read without its rewards.
    #[arg(long, value_parser = crate::dataset_arg)]
    pub pool: Option<PathBuf>,
    /// Weight of the pool's behaviour-cloning term (default 1).
    #[arg(long)]
    pub bc_weight: Option<f64>,
}

impl RlArgs {
    pub fn request(&self) -> TrainRequest {
        let mut r = self.common.request();
        self.labelled.apply(&mut r);
        self.protocol.apply(&mut r);
        if let Some(gap) = self.lagrange_gap {
            set(&mut r, "lagrange", Some(true));
            set(&mut r, "target_action_gap", Some(gap));
        }
        r
    }
}

impl CqlBcArgs {
    pub fn request(&self) -> TrainRequest {
        let mut r = self.rl.request();
        r.pool = self.pool.clone();
        set(&mut r, "bc_weight", self.bc_weight);
        r
    }
}

#[derive(Serialize)]
struct RlCheckpointInfo<'a> {
    kind: Kind,
    step: u64,
    env: &'a str,
    state_dim: usize,
    act_dim: usize,
    actor: Option<pdt_model::ActorShape>,
    n_params: usize,
    weights_sha256: String,
    weights_bytes: usize,
    critics_bytes: usize,
    dataset: &'a pdt_model::DatasetIdentity,
    state_mean: &'a [f32],
    state_std: &'a [f32],
    config: &'a RlConfig,
}

/// `pdt checkpoint` of a CQL or CQL+BC checkpoint.
pub fn checkpoint(file: &Path, json: bool) -> Result<()> {
    let c = RlCheckpoint::read(file)?;
    let a = &c.artifact;
    let actor = a.load_actor(&Device::flex(), file)?;
    let info = RlCheckpointInfo {
        kind: a.kind,
        step: c.step,
        env: &a.dataset.env,
        state_dim: a.state_dim,
        act_dim: a.act_dim,
        actor: a.actor,
        n_params: actor.num_params(),
        weights_sha256: a.weights_sha256(),
        weights_bytes: a.weights.len(),
        critics_bytes: c.critics.len(),
        dataset: &a.dataset,
        state_mean: &a.state_mean,
        state_std: &a.state_std,
        config: &a.config,
    };
    if json {
        return out(&serde_json::to_string_pretty(&info)?);
    }
    let q = &a.config.cql;
    let labelled = a.dataset.labelled.as_ref().map_or(0, Vec::len);
    out(&format!(
        "checkpoint   {}\nkind         {} at step {}\nnets         actor {} x {} ({} params); two critics {} x {}\n\
         cql          alpha {}, {} sampled actions, batch {}, lr actor {} critic {}{}\n\
         data         {} obs {} act {}, {labelled} labelled of {} trajectories; source sha256 {}\n\
         weights      sha256 {} ({} bytes safetensors, the actor)",
        file.display(),
        a.kind.name(),
        c.step,
        q.layers,
        q.hidden,
        info.n_params,
        q.layers,
        q.hidden,
        q.cql_alpha,
        q.n_actions,
        q.batch_size,
        q.actor_lr,
        q.critic_lr,
        match a.kind {
            Kind::CqlBc => format!(", bc weight {}", q.bc_weight),
            _ => String::new(),
        },
        a.dataset.env,
        a.state_dim,
        a.act_dim,
        a.dataset.n_trajectories,
        &a.dataset.source_sha256[..16.min(a.dataset.source_sha256.len())],
        info.weights_sha256,
        a.weights.len()
    ))
}
