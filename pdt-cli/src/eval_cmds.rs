//! `pdt eval`: roll a checkpoint out in MuJoCo and score it (SPEC.md §2).

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use pdt_eval::{EnvName, EvalOptions, EvalSummary, Mode, Policy};
use pdt_train::Checkpoint;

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
    /// How R_t is chosen (default: pdt when the checkpoint has a trained RTG head, else dt).
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// DT mode's target return (default: the best trajectory return of the fine-tuning data).
    #[arg(long)]
    pub target_return: Option<f64>,
    /// PDT mode: bins drawn from the RTG head each step; the largest is used.
    #[arg(long, default_value_t = 250)]
    pub rtg_samples: usize,
    /// Stop each episode after this many steps (default: the env's limit).
    #[arg(long)]
    pub max_steps: Option<usize>,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint from pdt finetune, pdt train dt|bc or pdt pretrain.
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[command(flatten)]
    pub flags: EvalFlags,
    /// Episodes, run side by side.
    #[arg(long, default_value_t = 10)]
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
    /// The env and mode for `policy`, from the flags and the checkpoint.
    pub fn resolve(&self, policy: &Policy) -> Result<(EnvName, Mode)> {
        let env = match &self.env {
            Some(name) => EnvName::parse(name)?,
            None => EnvName::parse(policy.env.name())?,
        };
        let mode = match self.mode {
            None => match self.target_return {
                Some(target) => Mode::Dt { target },
                None => policy.default_mode(self.rtg_samples),
            },
            Some(ModeArg::Pdt) => Mode::Pdt {
                samples: self.rtg_samples,
            },
            Some(ModeArg::Dt) => match self.target_return.or(policy.best_return) {
                Some(target) => Mode::Dt { target },
                None => bail!(
                    "--mode dt needs --target-return (the checkpoint does not know its data's best return)"
                ),
            },
        };
        Ok((env, mode))
    }
}

/// Runs an evaluation and scores it.
pub fn evaluate(
    policy: &Policy,
    flags: &EvalFlags,
    episodes: usize,
    seed: u64,
    record: bool,
    path: &Path,
) -> Result<(EvalSummary, pdt_eval::Evaluation)> {
    let (env, mode) = flags.resolve(policy)?;
    let opts = EvalOptions {
        env,
        episodes,
        seed,
        mode,
        max_steps: flags.max_steps,
        record,
    };
    let bar = crate::progress::EvalBar::new(episodes);
    let ev = policy.evaluate_with(&opts, path, &|t, live| bar.update(t, live))?;
    drop(bar);
    Ok((ev.summary(env.id, policy.best_return, mode), ev))
}

pub fn eval(args: EvalArgs) -> Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    size_pool(args.threads)?;
    let ckpt = Checkpoint::read(&args.checkpoint)?;
    let policy = Policy::from_checkpoint(&ckpt, &args.checkpoint)?;
    let (summary, ev) = evaluate(
        &policy,
        &args.flags,
        args.episodes,
        args.seed,
        args.record.is_some(),
        &args.checkpoint,
    )?;
    if let Some(path) = &args.record {
        pdt_eval::write_recording(path, &summary.env, &ev.steps)?;
    }
    if args.json {
        let mut v = serde_json::to_value(&summary)?;
        v["checkpoint"] = args.checkpoint.display().to_string().into();
        v["seed"] = args.seed.into();
        if let Some(p) = &args.record {
            v["record"] = p.display().to_string().into();
        }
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
