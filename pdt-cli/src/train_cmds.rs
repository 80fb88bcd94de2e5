//! `pdt pretrain`, `pdt finetune`, `pdt train dt|bc` (`cql|cql-bc` are in rl_cmds), `pdt checkpoint`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::prelude::*;
use clap::{Args, Subcommand};
use pdt_data::{Dataset, RewardFreeDataset, Subset};
use pdt_lab::{AsEpoch, EpochEval, Score, plan_epochs, train_json};
use pdt_model::DeviceChoice;
use pdt_train::{
    Checkpoint, Freeze, Kind, RtgGradient, RunOptions, Summary, TrainConfig, parse_steps,
};
use serde::Serialize;

use crate::eval_cmds::EvalFlags;
use crate::out;
use pdt_progress::TrainBar;

/// Flags every training command shares; each overrides the `--config` file.
#[derive(Args, Debug)]
pub struct Common {
    /// A pdt dataset directory (from `pdt convert`), or a registry name (`pdt datasets list`).
    #[arg(long, value_parser = crate::dataset_arg)]
    pub data: PathBuf,
    #[command(flatten)]
    pub output: Output,
    /// Optimisation steps: 2500, 100k, 1m (default 100k).
    #[arg(long, value_parser = parse_steps)]
    pub steps: Option<u64>,
    /// A TOML file with any of the config's fields ([model], [train], [finetune]).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the initialisation, the batches and the dropout masks (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Contexts per step (default 64).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate, reached after warm-up (default 1e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Steps of linear learning-rate warm-up (default 10k).
    #[arg(long, value_parser = parse_steps)]
    pub warmup_steps: Option<u64>,
    /// Compute threads (default: every core). Results are reproducible for a given count.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where to train: cpu, or cuda / wgpu in a pdt built with that cargo feature.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
}

/// Where a run writes and whether it continues: every training command's.
#[derive(Args, Debug)]
pub struct Output {
    /// Where to write the checkpoint (`.mpk`); its run directory (`metrics.jsonl`,
    /// `config.toml`) goes beside it as `NAME.run/` unless --run-dir says otherwise.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from --out if it exists (same config; --steps may grow).
    #[arg(long)]
    pub resume: bool,
    /// Replace an existing --out.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Directory for metrics.jsonl and config.toml.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Output {
    pub fn run_options(&self) -> RunOptions {
        let mut opts = RunOptions::new(&self.out);
        if let Some(dir) = &self.run_dir {
            opts.run_dir = dir.clone();
        }
        opts.resume = self.resume;
        opts.force = self.force;
        opts.cancel = crate::stop();
        opts
    }
}

impl Common {
    /// Default -> `--config` -> flags.
    fn config(&self) -> Result<TrainConfig> {
        let mut cfg = match &self.config {
            Some(path) => TrainConfig::from_toml_file(path)?,
            None => TrainConfig::default(),
        };
        let t = &mut cfg.train;
        if let Some(v) = self.steps {
            t.steps = v;
        }
        if let Some(v) = self.seed {
            t.seed = v;
        }
        if let Some(v) = self.batch_size {
            t.batch_size = v;
        }
        if let Some(v) = self.lr {
            t.lr = v;
        }
        if let Some(v) = self.warmup_steps {
            t.warmup_steps = v;
        }
        if let Some(v) = self.threads {
            t.threads = v;
        }
        Ok(cfg)
    }

    fn run_options(&self) -> RunOptions {
        self.output.run_options()
    }
}

/// Sizes the global thread pool before any parallel work, and records the count in the config.
fn set_threads(cfg: &mut TrainConfig) -> Result<()> {
    cfg.train.threads = size_pool(cfg.train.threads)?;
    Ok(())
}

/// Sizes rayon's global pool (0 = every core) and returns the count.
pub(crate) fn size_pool(threads: usize) -> Result<usize> {
    let n = pdt_train::thread_count(threads);
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .context("cannot size the thread pool")?;
    Ok(n)
}

impl Common {
    fn device(&self) -> Result<Device> {
        self.device.device(true).map_err(anyhow::Error::msg)
    }
}

#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  pdt pretrain --data data/hopper-mr --steps 100k --out pre.mpk --seed 0"
)]
pub struct PretrainArgs {
    #[command(flatten)]
    pub common: Common,
    /// Ablation (paper Table 2): let queries attend to the (zeroed) RTG tokens.
    #[arg(long)]
    pub no_rtg_mask: bool,
}

pub fn pretrain(args: PretrainArgs) -> Result<()> {
    let mut cfg = args.common.config()?;
    if args.no_rtg_mask {
        cfg.train.rtg_mask = false;
    }
    set_threads(&mut cfg)?;
    let data = RewardFreeDataset::open(&args.common.data)?;
    let bar = TrainBar::new(Kind::Pretrain.name());
    let summary = pdt_train::pretrain(
        &data,
        &cfg,
        Kind::Pretrain,
        &args.common.run_options(),
        &args.common.device()?,
        &bar,
    )?;
    drop(bar);
    report(&summary, args.common.output.json)
}

/// BC: trained on the whole pool, opened reward-free so no reward is ever decoded, and scored
/// by the paper's protocol as every other method is.
fn bc(common: &Common, mut cfg: TrainConfig, p: &Protocol) -> Result<()> {
    let mut opts = common.run_options();
    let epochs = p.epochs.zip(p.steps_per_epoch);
    plan_epochs(&mut cfg, &mut opts, p.eval_episodes, epochs, common.steps)
        .map_err(anyhow::Error::msg)?;
    set_threads(&mut cfg)?;
    let data = RewardFreeDataset::open(&common.data)?;
    let device = common.device()?;
    let summary = p.observe(Kind::Bc, &common.output.out, cfg.train.seed, |observer| {
        Ok(pdt_train::pretrain(
            &data,
            &cfg,
            Kind::Bc,
            &opts,
            &device,
            observer,
        )?)
    })?;
    scored(&summary, common.output.json)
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

/// The paper's protocol (4.1.2): evaluate after every epoch, report the mean of the last five.
#[derive(Args, Debug)]
pub struct Protocol {
    /// Rollouts in MuJoCo after each epoch (0: no evaluation).
    #[arg(long, default_value_t = 0)]
    pub eval_episodes: usize,
    /// Epochs; with --steps-per-epoch this sets the run length (epochs x steps per epoch).
    #[arg(long, requires = "steps_per_epoch")]
    pub epochs: Option<u64>,
    /// Optimisation steps per epoch.
    #[arg(long, value_parser = parse_steps, requires = "epochs")]
    pub steps_per_epoch: Option<u64>,
    #[command(flatten)]
    pub eval: EvalFlags,
}

impl Protocol {
    /// Runs `train` with a progress bar for `kind` as its observer, each epoch scored by the
    /// protocol from the run's `seed` (`out` names the run in errors).
    pub fn observe<T>(
        &self,
        kind: Kind,
        out: &std::path::Path,
        seed: u64,
        train: impl FnOnce(&EpochEval<'_, TrainBar>) -> Result<T>,
    ) -> Result<T> {
        let request = self.eval.request(self.eval_episodes);
        TrainBar::scored(kind.name(), &request, out, seed, |_, observer| {
            train(observer)
        })
    }
}

/// Which trajectories carry rewards.
#[derive(Args, Debug)]
pub struct Labelled {
    /// Labelled trajectories to train on: a number (10, 25) or all.
    #[arg(long)]
    pub trajectories: Option<Subset>,
    /// Seed of the labelled subset's sample.
    #[arg(long)]
    pub subset_seed: Option<u64>,
}

impl Labelled {
    fn apply(&self, cfg: &mut TrainConfig) {
        if let Some(t) = self.trajectories {
            cfg.finetune.trajectories = t;
        }
        if let Some(s) = self.subset_seed {
            cfg.finetune.subset_seed = s;
        }
    }
}

pub fn finetune(args: FinetuneArgs) -> Result<()> {
    let mut cfg = args.common.config()?;
    args.labelled.apply(&mut cfg);
    if let Some(f) = args.freeze {
        cfg.finetune.freeze = f;
    }
    if args.no_rtg_head {
        cfg.finetune.rtg_head = false;
    }
    if let Some(w) = args.rtg_weight {
        cfg.finetune.rtg_weight = w;
    }
    if let Some(g) = args.rtg_gradient {
        cfg.finetune.rtg_gradient = g;
    }
    let pre = Checkpoint::read(&args.checkpoint)?;
    // Only a config that has a [model] table asks for a shape (the rest is defaults).
    let asks_for_shape = args.common.config.as_ref().is_some_and(|p| {
        std::fs::read_to_string(p).is_ok_and(|t| t.lines().any(|l| l.trim() == "[model]"))
    });
    let pre_model = &pre.config().model;
    // A config silent on the order asks for none.
    let asked = pdt_train::ModelSection {
        token_order: cfg.model.token_order.or(pre_model.token_order),
        ..cfg.model.clone()
    };
    if asks_for_shape && asked != *pre_model {
        // The weights fix the shape; say so rather than silently train another model.
        eprintln!(
            "warning: ignoring [model] from {}: fine-tuning keeps {}'s model ({} layers x {}, K {}, {} RTG bins)",
            args.common
                .config
                .as_ref()
                .map_or(String::new(), |p| p.display().to_string()),
            args.checkpoint.display(),
            pre_model.n_layer,
            pre_model.embed_dim,
            pre_model.context,
            pre_model.rtg_bins
        );
    }
    labelled(
        &args.common,
        cfg,
        Some((&pre, args.checkpoint.as_path())),
        &args.protocol,
    )
}

/// Fine-tuning and DT: trained on the labelled subset under the paper's protocol (evaluated
/// after every epoch when --eval-episodes asks for it), the score under the summary.
fn labelled(
    common: &Common,
    mut cfg: TrainConfig,
    init: Option<(&Checkpoint, &std::path::Path)>,
    p: &Protocol,
) -> Result<()> {
    let mut opts = common.run_options();
    plan_epochs(
        &mut cfg,
        &mut opts,
        p.eval_episodes,
        p.epochs.zip(p.steps_per_epoch),
        common.steps,
    )
    .map_err(anyhow::Error::msg)?;
    let kind = if init.is_some() {
        Kind::Finetune
    } else {
        Kind::Dt
    };
    set_threads(&mut cfg)?;
    let data = Dataset::open(&common.data)?;
    let device = common.device()?;
    let summary = p.observe(kind, &common.output.out, cfg.train.seed, |observer| {
        Ok(pdt_train::finetune(
            &data, init, &cfg, &opts, &device, observer,
        )?)
    })?;
    // Fine-tuning that unlearns its actions says so: the pre-trained skill is being lost.
    if let Some(w) = summary.action_loss_warning() {
        eprintln!("warning: {w}");
    }
    scored(&summary, common.output.json)
}

/// A protocol run's summary, with the score line under it when epochs were evaluated.
fn scored(summary: &Summary<pdt_lab::EpochScore>, json: bool) -> Result<()> {
    report(summary, json)?;
    match Score::last_five(&summary.epochs).filter(|_| !json) {
        Some(score) => print_score(&score),
        None => Ok(()),
    }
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

pub fn baseline(which: Baseline) -> Result<()> {
    match which {
        Baseline::Dt {
            token_order,
            labelled: l,
            common,
            protocol,
        } => {
            let mut cfg = common.config()?;
            l.apply(&mut cfg);
            cfg.model.token_order = token_order.or(cfg.model.token_order);
            labelled(&common, cfg, None, &protocol)
        }
        Baseline::Bc { common, protocol } => {
            let cfg = common.config()?;
            bc(&common, cfg, &protocol)
        }
        Baseline::Cql(args) => crate::rl_cmds::cql(args),
        Baseline::CqlBc(args) => crate::rl_cmds::cql_bc(args),
    }
}

/// The protocol's score line under a run's summary.
pub(crate) fn print_score(score: &Score) -> Result<()> {
    out(&format!(
        "score (mean of the last {} epochs): return {:.2}, D4RL-normalized {:.2}",
        score.epochs_averaged, score.return_mean, score.d4rl_normalized_mean
    ))
}

fn report<E: Serialize + AsEpoch>(s: &Summary<E>, json: bool) -> Result<()> {
    if json {
        return out(&serde_json::to_string_pretty(&train_json(s))?);
    }
    let rtg = s
        .loss_rtg
        .map(|l| format!(", RTG cross-entropy {l:.4}"))
        .unwrap_or_default();
    out(&format!(
        "{} done: {} steps in {:.1} s ({:.2} steps/s), action MSE {:.4}{rtg}\ncheckpoint   {} (weights sha256 {})\nrun dir      {}",
        s.kind.name(),
        s.steps,
        s.wall_time,
        s.steps_per_s,
        s.loss_action,
        s.checkpoint.display(),
        &s.weights_sha256[..16],
        s.run_dir.display()
    ))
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
