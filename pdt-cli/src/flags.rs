//! The flags the training and evaluation commands share, and how they become the one
//! [`TrainRequest`] every front end fills (Python's keyword arguments fill the same): each flag
//! a setting by the config's field name, over the `--config` file.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use pdt_data::Subset;
use pdt_eval::{EvalRequest, ModeChoice};
use pdt_job::TrainRequest;
use pdt_model::{DeviceChoice, DtTarget};
use pdt_train::parse_steps;
use serde::Serialize;

/// Flags every training command shares; each overrides the `--config` file.
#[derive(Args, Debug)]
pub struct Common {
    /// A pdt dataset directory (from `pdt convert` or `pdt collect`), or a registry name
    /// (`pdt datasets list`).
    #[arg(long, value_parser = crate::dataset_arg)]
    pub data: PathBuf,
    #[command(flatten)]
    pub output: Output,
    /// Optimisation steps: 2500, 100k, 1m (default 100k; CQL's 1m, CORL's, which at a few
    /// updates per second on a laptop CPU takes days: docs/BASELINES.md).
    #[arg(long, value_parser = parse_steps)]
    pub steps: Option<u64>,
    /// A TOML file with any of the config's fields (the transformer's [model], [train],
    /// [finetune]; CQL's [cql], [train]).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the initialisation, the batches, the dropout masks and the policy's noise
    /// (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Samples per step (default: 64 contexts for the transformer, 256 transitions for CQL).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Compute threads (default: every core). Results are reproducible for a given count.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where to train: cpu, or cuda / wgpu in a pdt built with that cargo feature.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
}

/// The transformer's optimiser.
#[derive(Args, Debug)]
pub struct Optim {
    /// Peak learning rate, reached after warm-up (default 1e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Steps of linear learning-rate warm-up (default 10k).
    #[arg(long, value_parser = parse_steps)]
    pub warmup_steps: Option<u64>,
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
    /// Seed of the epochs' evaluations: epoch e's episodes start from their own seeds derived
    /// from it (default: --seed). Runs compared pairwise want the same one.
    #[arg(long)]
    pub eval_seed: Option<u64>,
    #[command(flatten)]
    pub eval: EvalFlags,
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

/// Evaluation flags, shared by `pdt eval` and the protocol of every scored run.
#[derive(Args, Debug, Clone)]
pub struct EvalFlags {
    /// The environment: hopper, Hopper-v5, halfcheetah, walker2d, maze2d-umaze, ... (default:
    /// the checkpoint's dataset env, gymnasium v4).
    #[arg(long)]
    pub env: Option<String>,
    /// How R_t is chosen: pdt (the largest of --rtg-samples bins drawn from the RTG head, paper
    /// Eq. 3) or dt (--target-return, decremented by each reward). Default: pdt when the
    /// checkpoint has a trained RTG head, else dt; a cql or cql-bc checkpoint's MLP actor
    /// takes no R_t and no mode.
    #[arg(long)]
    pub mode: Option<ModeChoice>,
    /// DT mode's target return: a number, labelled-best (the best return of the labelled
    /// trajectories: what a user with those labels knows) or chen (Chen et al.'s per-env
    /// target: hopper 3600, halfcheetah 6000, walker2d 5000). Default: the run's dt_target,
    /// labelled-best unless its config said otherwise. The whole dataset's best return is never
    /// a target: it is read from rewards a semi-supervised run does not have.
    #[arg(long)]
    pub target_return: Option<DtTarget>,
    /// PDT mode: bins drawn from the RTG head each step; the largest is used (the paper's
    /// example is 250; docs/SCIENCE.md measured the default).
    #[arg(long, default_value_t = pdt_eval::DEFAULT_RTG_SAMPLES)]
    pub rtg_samples: usize,
    /// Stop each episode after this many steps (default: the env's limit).
    #[arg(long)]
    pub max_steps: Option<usize>,
}

impl EvalFlags {
    /// The request these flags make, for `episodes` episodes.
    pub fn request(&self, episodes: usize) -> EvalRequest {
        EvalRequest {
            env: self.env.clone(),
            mode: self.mode,
            target_return: self.target_return,
            rtg_samples: self.rtg_samples,
            max_steps: self.max_steps,
            episodes,
        }
    }
}

/// Sets `key` when the flag was given.
pub fn set(r: &mut TrainRequest, key: &str, value: Option<impl Serialize>) {
    if let Some(v) = value.and_then(|v| serde_json::to_value(v).ok()) {
        r.settings.insert(key.into(), v);
    }
}

impl Common {
    /// The request of these flags: the data, the output, the file, and each flag given as the
    /// setting of its name.
    pub fn request(&self) -> TrainRequest {
        let o = &self.output;
        let mut r = TrainRequest {
            data: self.data.clone(),
            out: o.out.clone(),
            config: self.config.clone(),
            run_dir: o.run_dir.clone(),
            resume: o.resume,
            force: o.force,
            device: self.device,
            ..TrainRequest::default()
        };
        set(&mut r, "steps", self.steps);
        set(&mut r, "seed", self.seed);
        set(&mut r, "batch_size", self.batch_size);
        set(&mut r, "threads", self.threads);
        r
    }
}

impl Optim {
    pub fn apply(&self, r: &mut TrainRequest) {
        set(r, "lr", self.lr);
        set(r, "warmup_steps", self.warmup_steps);
    }
}

impl Labelled {
    pub fn apply(&self, r: &mut TrainRequest) {
        set(r, "trajectories", self.trajectories);
        set(r, "subset_seed", self.subset_seed);
    }
}

impl Protocol {
    pub fn apply(&self, r: &mut TrainRequest) {
        let e = &self.eval;
        r.eval_episodes = self.eval_episodes;
        r.epochs = self.epochs;
        r.steps_per_epoch = self.steps_per_epoch;
        r.env = e.env.clone();
        r.mode = e.mode;
        r.target_return = e.target_return;
        r.rtg_samples = Some(e.rtg_samples);
        r.max_steps = e.max_steps;
        r.eval_seed = self.eval_seed;
    }
}

/// Sizes rayon's global pool (0 = every core) and returns the count.
pub fn size_pool(threads: usize) -> Result<usize> {
    let n = pdt_train::thread_count(threads);
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .context("cannot size the thread pool")?;
    Ok(n)
}
