//! `pdt eval`: roll a checkpoint out in MuJoCo and score it (SPEC.md §2).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use pdt_job::{EvalJob, Job};

use crate::flags::EvalFlags;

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

pub fn eval(args: EvalArgs) -> Result<(Job, bool)> {
    let job = Job::Eval(EvalJob {
        checkpoint: args.checkpoint,
        request: args.flags.request(args.episodes),
        seed: args.seed,
        threads: args.threads,
        record: args.record,
    });
    Ok((job, args.json))
}
