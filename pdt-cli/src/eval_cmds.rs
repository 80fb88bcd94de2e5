//! `pdt eval`: roll a checkpoint out in MuJoCo and score it (SPEC.md §2).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use pdt_eval::{EvalRequest, EvalSummary, ModeChoice, Policy};
use pdt_lab::eval_json;

use crate::out;
use crate::train_cmds::size_pool;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ModeArg {
    /// R_t = the largest of --rtg-samples bins drawn from the RTG head (paper Eq. 3).
    Pdt,
    /// R_t = --target-return, decremented by each reward (the Decision Transformer).
    Dt,
}

/// Evaluation flags, shared by `pdt eval` and `pdt finetune --eval-episodes`.
#[derive(Args, Debug, Clone)]
pub struct EvalFlags {
    /// The environment: hopper, Hopper-v5, halfcheetah, walker2d, maze2d-umaze, ... (default:
    /// the checkpoint's dataset env, gymnasium v4).
    #[arg(long)]
    pub env: Option<String>,
    /// How R_t is chosen (default: pdt when the checkpoint has a trained RTG head, else dt;
    /// a cql or cql-bc checkpoint's MLP actor takes no R_t and no mode).
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// DT mode's target return: a number, labelled-best (the best return of the labelled
    /// trajectories: what a user with those labels knows) or chen (Chen et al.'s per-env
    /// target: hopper 3600, halfcheetah 6000, walker2d 5000). Default: the run's dt_target,
    /// labelled-best unless its config said otherwise. The whole dataset's best return is never
    /// a target: it is read from rewards a semi-supervised run does not have.
    #[arg(long)]
    pub target_return: Option<pdt_model::DtTarget>,
    /// PDT mode: bins drawn from the RTG head each step; the largest is used (the paper's
    /// example is 250; docs/SCIENCE.md measured the default).
    #[arg(long, default_value_t = pdt_eval::DEFAULT_RTG_SAMPLES)]
    pub rtg_samples: usize,
    /// Stop each episode after this many steps (default: the env's limit).
    #[arg(long)]
    pub max_steps: Option<usize>,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint from pdt finetune, pdt train dt|bc|cql|cql-bc or pdt pretrain.
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[command(flatten)]
    pub flags: EvalFlags,
    /// Episodes, run side by side.
    #[arg(long, default_value_t = pdt_eval::DEFAULT_EPISODES)]
    pub episodes: usize,
    /// Episode i resets with seed + i; the RTG sampling streams derive from it too.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads for the environments and the model (default: every core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Write every step to this MCAP file (topics /joint_states, /observation, /action,
    /// /reward, /return_to_go; JSON messages Foxglove opens).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

impl EvalFlags {
    /// The request these flags make, for `episodes` episodes.
    pub fn request(&self, episodes: usize) -> EvalRequest {
        EvalRequest {
            env: self.env.clone(),
            mode: self.mode.map(|m| match m {
                ModeArg::Pdt => ModeChoice::Pdt,
                ModeArg::Dt => ModeChoice::Dt,
            }),
            target_return: self.target_return,
            rtg_samples: self.rtg_samples,
            max_steps: self.max_steps,
            episodes,
        }
    }
}

pub fn eval(args: EvalArgs) -> Result<()> {
    size_pool(args.threads)?;
    let policy = Policy::read(&args.checkpoint)?;
    let bar = pdt_progress::EvalBar::new(args.episodes);
    let (summary, ev) = args.flags.request(args.episodes).run(
        &policy,
        args.seed,
        args.record.is_some(),
        &args.checkpoint,
        &|t, live| bar.update(t, live),
        &crate::stop(),
    )?;
    drop(bar);
    if let Some(path) = &args.record {
        pdt_eval::write_recording(path, &summary.env, &ev.steps)?;
    }
    if args.json {
        let v = eval_json(
            &summary,
            &args.checkpoint,
            args.seed,
            args.record.as_deref(),
        );
        return out(&serde_json::to_string_pretty(&v)?);
    }
    out(&table(&summary))
}

/// The human-readable report: per-episode rows, then mean, std and the two normalized scores.
pub fn table(s: &EvalSummary) -> String {
    let mut t = format!(
        "{} -- {}\n{:>8} {:>12} {:>8}\n",
        s.env, s.mode, "episode", "return", "length"
    );
    for (i, e) in s.episodes.iter().enumerate() {
        let note = e
            .failure
            .as_deref()
            .map(|f| format!("  FAILED: {f}"))
            .unwrap_or_default();
        t += &format!("{i:>8} {:>12.2} {:>8}{note}\n", e.ret, e.length);
    }
    t += &format!(
        "return {:.2} +- {:.2} | D4RL-normalized {:.2} | dataset-normalized {} | {:.0} env-steps/s\n",
        s.return_mean,
        s.return_std,
        s.d4rl_normalized_mean,
        s.dataset_normalized_mean
            .map_or("n/a".to_string(), |d| format!("{d:.3}")),
        s.env_steps_per_s
    );
    t
}
