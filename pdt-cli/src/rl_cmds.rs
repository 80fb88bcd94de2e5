//! `pdt train cql`, `pdt train cql-bc`, and `pdt checkpoint` for their checkpoints.

use std::path::{Path, PathBuf};

use anyhow::Result;
use burn::module::Module;
use burn::prelude::*;
use clap::Args;
use pdt_data::{Dataset, RewardFreeDataset};
use pdt_lab::{plan_steps, rl_json, score_of};
use pdt_model::{DeviceChoice, Kind};
use pdt_rl::{RlCheckpoint, RlConfig, RlSummary};
use pdt_train::parse_steps;
use serde::Serialize;

use crate::out;
use crate::train_cmds::{Labelled, Output, Protocol, print_score, size_pool};

/// Flags of both TD-learning baselines; each overrides the `--config` file.
#[derive(Args, Debug)]
pub struct RlArgs {
    /// A pdt dataset directory (from `pdt convert` or `pdt collect`): the labelled trajectories
    /// come from it. A registry name (`pdt datasets list`) works too.
    #[arg(long, value_parser = crate::dataset_arg)]
    pub data: PathBuf,
    #[command(flatten)]
    pub labelled: Labelled,
    #[command(flatten)]
    pub output: Output,
    /// Updates: 20k, 100k, 1m (default 1m, CORL's; at a few updates per second on a laptop
    /// CPU, docs/BASELINES.md says what a budget costs).
    #[arg(long, value_parser = parse_steps)]
    pub steps: Option<u64>,
    /// A TOML file with [cql] (the algorithm: cql_alpha, n_actions, lrs, batch_size, hidden,
    /// layers, gamma, tau, bc_weight, lagrange, target_action_gap) and [train] (steps, seed, threads, log_every, save_every,
    /// trajectories, subset_seed).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the initialisation, the batches and the policy's noise (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Transitions per update (default 256).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Compute threads (default: every core). Results are reproducible for a given count.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where to train: cpu, or cuda / wgpu in a pdt built with that cargo feature.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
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
    /// Default -> `--config` -> flags.
    fn config(&self) -> Result<RlConfig> {
        let mut cfg = match &self.config {
            Some(path) => RlConfig::from_toml_file(path)?,
            None => RlConfig::default(),
        };
        let t = &mut cfg.train;
        if let Some(v) = self.steps {
            t.steps = v;
        }
        if let Some(v) = self.seed {
            t.seed = v;
        }
        if let Some(v) = self.threads {
            t.threads = v;
        }
        if let Some(v) = self.labelled.trajectories {
            t.trajectories = v;
        }
        if let Some(v) = self.labelled.subset_seed {
            t.subset_seed = v;
        }
        if let Some(v) = self.batch_size {
            cfg.cql.batch_size = v;
        }
        if let Some(gap) = self.lagrange_gap {
            cfg.cql.lagrange = true;
            cfg.cql.target_action_gap = gap;
        }
        Ok(cfg)
    }
}

pub fn cql(args: RlArgs) -> Result<()> {
    let cfg = args.config()?;
    run(&args, cfg, None)
}

pub fn cql_bc(args: CqlBcArgs) -> Result<()> {
    let mut cfg = args.rl.config()?;
    if let Some(w) = args.bc_weight {
        cfg.cql.bc_weight = w;
    }
    let pool = args.pool.as_ref().unwrap_or(&args.rl.data);
    run(&args.rl, cfg, Some(pool))
}

fn run(args: &RlArgs, mut cfg: RlConfig, pool: Option<&PathBuf>) -> Result<()> {
    let mut opts = args.output.run_options();
    let p = &args.protocol;
    plan_steps(
        &mut cfg.train.steps,
        &mut opts,
        p.eval_episodes,
        p.epochs.zip(p.steps_per_epoch),
        args.steps,
    )
    .map_err(anyhow::Error::msg)?;
    cfg.train.threads = size_pool(cfg.train.threads)?;
    let data = Dataset::open(&args.data)?;
    // The pool is opened reward-free: no reward of it is ever decoded.
    let pool = pool.map(RewardFreeDataset::open).transpose()?;
    let kind = if pool.is_some() {
        Kind::CqlBc
    } else {
        Kind::Cql
    };
    let device = args.device.device(true).map_err(anyhow::Error::msg)?;
    let summary = p.observe(kind, &args.output.out, cfg.train.seed, |observer| {
        Ok(pdt_rl::train(
            &data,
            pool.as_ref(),
            &cfg,
            &opts,
            &device,
            observer,
        )?)
    })?;
    report(&summary, args.output.json)
}

fn report(s: &RlSummary<pdt_lab::EpochScore>, json: bool) -> Result<()> {
    if json {
        return out(&serde_json::to_string_pretty(&rl_json(s))?);
    }
    let last = s
        .last
        .map(|m| {
            let bc = m
                .bc_nll
                .map(|l| format!(", pool NLL {l:.3}"))
                .unwrap_or_default();
            format!(
                ", TD loss {:.4}, CQL gap {:.3}, Q(s, a) {:.2}, alpha {:.4}{bc}",
                m.td_loss, m.cql_gap, m.q_data, m.alpha
            )
        })
        .unwrap_or_default();
    out(&format!(
        "{} done: {} updates in {:.1} s ({:.2} updates/s){last}\ncheckpoint   {} (weights sha256 {})\nrun dir      {}",
        s.kind.name(),
        s.steps,
        s.wall_time,
        s.steps_per_s,
        s.checkpoint.display(),
        &s.weights_sha256[..16],
        s.run_dir.display()
    ))?;
    match score_of(&s.epochs) {
        Some(score) => print_score(&score),
        None => Ok(()),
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
