//! `pdt pretrain`, `pdt finetune`, `pdt train dt|bc|cql|cql-bc`, `pdt checkpoint`: each
//! training command's flags made into a typed job ([`pdt_job::TrainRequest`]) and run.

use std::path::PathBuf;

use anyhow::Result;
use burn::prelude::*;
use clap::{Args, Subcommand};
use pdt_job::{Job, TrainKind};
use pdt_train::{Checkpoint, Freeze, Kind, RtgGradient, TrainConfig};
use serde::Serialize;

use crate::flags::{Common, Labelled, Optim, Protocol, set};
use crate::out;

#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  pdt pretrain --data data/hopper-mr --steps 100k --out pre.mpk --seed 0"
)]
pub struct PretrainArgs {
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub optim: Optim,
    /// Ablation (paper Table 2): let queries attend to the (zeroed) RTG tokens.
    #[arg(long)]
    pub no_rtg_mask: bool,
}

pub fn pretrain(args: PretrainArgs) -> Result<(Job, bool)> {
    let mut r = args.common.request();
    args.optim.apply(&mut r);
    if args.no_rtg_mask {
        set(&mut r, "rtg_mask", Some(false));
    }
    Ok((r.job(TrainKind::Pretrain)?, args.common.output.json))
}

#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  pdt finetune --checkpoint pre.mpk --data data/hopper-mr --trajectories 10 --steps 5k --out ft.mpk"
)]
pub struct FinetuneArgs {
    /// A pre-trained checkpoint (`pdt pretrain`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[command(flatten)]
    pub labelled: Labelled,
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub optim: Optim,
    /// Parameters left unchanged: none, attention, attention-mlp (paper Figure 4).
    #[arg(long)]
    pub freeze: Option<Freeze>,
    /// Ablation: train actions only and evaluate with a fixed target return.
    #[arg(long)]
    pub no_rtg_head: bool,
    /// Weight of the RTG cross-entropy in the loss (paper Eq. 2; default 1; docs/SCIENCE.md).
    #[arg(long)]
    pub rtg_weight: Option<f64>,
    /// How the RTG loss's gradient reaches the weights: joint (Eq. 2 as written, one clipped
    /// sum), clip-each (each loss clipped on its own), normalized (the RTG gradient rescaled to
    /// the action gradient's norm x --rtg-weight), detached (the RTG head alone learns from
    /// it; the trunk from the actions; the default). docs/SCIENCE.md has the study behind it.
    #[arg(long)]
    pub rtg_gradient: Option<RtgGradient>,
    #[command(flatten)]
    pub protocol: Protocol,
}

pub fn finetune(args: FinetuneArgs) -> Result<(Job, bool)> {
    let mut r = args.common.request();
    args.optim.apply(&mut r);
    args.labelled.apply(&mut r);
    args.protocol.apply(&mut r);
    r.checkpoint = Some(args.checkpoint.clone());
    set(&mut r, "freeze", args.freeze);
    if args.no_rtg_head {
        set(&mut r, "rtg_head", Some(false));
    }
    set(&mut r, "rtg_weight", args.rtg_weight);
    set(&mut r, "rtg_gradient", args.rtg_gradient);
    Ok((r.job(TrainKind::Finetune)?, args.common.output.json))
}

#[derive(Subcommand, Debug)]
pub enum Baseline {
    /// The Decision Transformer (Chen et al.) from scratch on the labelled subset only: pdt's
    /// transformer with DT's return-first tokens (R_t, s_t, a_t; `[model] token_order =
    /// "state-first"` trains PDT's order instead).
    #[command(
        after_help = "Example:\n  pdt train dt --data data/hopper-mr --trajectories 10 --steps 5k --out dt.mpk"
    )]
    Dt {
        /// return-first (Chen et al.'s R_t, s_t, a_t; the default) or state-first (PDT's s_t,
        /// R_t, a_t, the action read at R_t; learns more slowly, docs/BASELINES.md).
        #[arg(long)]
        token_order: Option<pdt_model::TokenOrder>,
        #[command(flatten)]
        labelled: Labelled,
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        optim: Optim,
        #[command(flatten)]
        protocol: Protocol,
    },
    /// Behavioural cloning: actions only, on the whole reward-free data.
    #[command(
        after_help = "Example:\n  pdt train bc --data data/hopper-mr --out bc.mpk --eval-episodes 10 --epochs 10 --steps-per-epoch 10k"
    )]
    Bc {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        optim: Optim,
        #[command(flatten)]
        protocol: Protocol,
    },
    /// Conservative Q-learning (CORL's CQL(H)): an MLP actor and two critics trained on the
    /// labelled trajectories only.
    #[command(
        after_help = "Example:\n  pdt train cql --data data/hopper-medium --trajectories 10 --steps 20k --out cql.mpk \\\n      --eval-episodes 10 --epochs 10 --steps-per-epoch 2k"
    )]
    Cql(crate::rl_cmds::RlArgs),
    /// CQL on the labelled trajectories while the actor imitates the whole reward-free pool
    /// (the paper's CQL+BC): critics on the labels, behaviour cloning on every (s, a).
    #[command(
        name = "cql-bc",
        after_help = "Example:\n  pdt train cql-bc --data data/hopper-medium --trajectories 10 --steps 20k --out cqlbc.mpk"
    )]
    CqlBc(crate::rl_cmds::CqlBcArgs),
}

pub fn baseline(which: Baseline) -> Result<(Job, bool)> {
    let (r, json, kind) = match which {
        Baseline::Dt {
            token_order,
            labelled,
            common,
            optim,
            protocol,
        } => {
            let mut r = common.request();
            optim.apply(&mut r);
            labelled.apply(&mut r);
            protocol.apply(&mut r);
            set(&mut r, "token_order", token_order);
            (r, common.output.json, TrainKind::Dt)
        }
        Baseline::Bc {
            common,
            optim,
            protocol,
        } => {
            let mut r = common.request();
            optim.apply(&mut r);
            protocol.apply(&mut r);
            (r, common.output.json, TrainKind::Bc)
        }
        Baseline::Cql(args) => (args.request(), args.common.output.json, TrainKind::Cql),
        Baseline::CqlBc(args) => (args.request(), args.rl.common.output.json, TrainKind::CqlBc),
    };
    Ok((r.job(kind)?, json))
}

#[derive(Args, Debug)]
#[command(after_help = "Example:\n  pdt checkpoint ft.mpk --json")]
pub struct CheckpointArgs {
    /// A `.mpk` checkpoint.
    pub file: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct CheckpointInfo<'a> {
    kind: Kind,
    step: u64,
    env: &'a str,
    state_dim: usize,
    act_dim: usize,
    max_ep_len: usize,
    n_params: usize,
    weights_sha256: String,
    weights_bytes: usize,
    optimizer_bytes: usize,
    dataset: &'a pdt_train::DatasetIdentity,
    pretrained_from: &'a Option<String>,
    rtg_scale: f32,
    rtg_range: Option<(f32, f32)>,
    state_mean: &'a [f32],
    state_std: &'a [f32],
    config: &'a TrainConfig,
}

pub fn checkpoint(args: CheckpointArgs) -> Result<()> {
    if pdt_model::Artifact::read(&args.file)?.kind.is_actor() {
        return crate::rl_cmds::checkpoint(&args.file, args.json);
    }
    let c = Checkpoint::read(&args.file)?;
    let model = c.load_model(&Device::flex(), &args.file)?;
    let info = CheckpointInfo {
        kind: c.artifact.kind,
        step: c.step,
        env: &c.artifact.dataset.env,
        state_dim: c.artifact.state_dim,
        act_dim: c.artifact.act_dim,
        max_ep_len: c.artifact.max_ep_len,
        n_params: model.num_params(),
        weights_sha256: c.artifact.weights_sha256(),
        weights_bytes: c.artifact.weights.len(),
        optimizer_bytes: c.optimizer.len(),
        dataset: &c.artifact.dataset,
        pretrained_from: &c.artifact.pretrained_from,
        rtg_scale: c.artifact.rtg_scale,
        rtg_range: c.artifact.rtg_range,
        state_mean: &c.artifact.state_mean,
        state_std: &c.artifact.state_std,
        config: c.config(),
    };
    if args.json {
        return out(&serde_json::to_string_pretty(&info)?);
    }
    let m = &c.config().model;
    let labelled = c
        .artifact
        .dataset
        .labelled
        .as_ref()
        .map(|l| format!("{} labelled trajectories", l.len()))
        .unwrap_or_else(|| "reward-free".into());
    out(&format!(
        "checkpoint   {}\nkind         {} at step {}\nmodel        {} layers x {} dims, {} heads, K {}, {} RTG bins, {} tokens ({} params)\n\
         data         {} obs {} act {}, {} trajectories ({labelled}); source sha256 {}\n\
         rtg          scale {}{}\nweights      sha256 {} ({} bytes safetensors)",
        args.file.display(),
        c.artifact.kind.name(),
        c.step,
        m.n_layer,
        m.embed_dim,
        m.n_head,
        m.context,
        m.rtg_bins,
        m.token_order.unwrap_or_default().name(),
        info.n_params,
        c.artifact.dataset.env,
        c.artifact.state_dim,
        c.artifact.act_dim,
        c.artifact.dataset.n_trajectories,
        &c.artifact.dataset.source_sha256[..16.min(c.artifact.dataset.source_sha256.len())],
        c.artifact.rtg_scale,
        c.artifact
            .rtg_range
            .map(|(lo, hi)| format!(", bins over [{lo:.1}, {hi:.1}]"))
            .unwrap_or_default(),
        info.weights_sha256,
        c.artifact.weights.len()
    ))
}
