//! Running a typed job from the terminal: the bars on stderr ([`Terminal`]), the pool sized by
//! the job, and its result printed on stdout, as one JSON document or for a person. Every
//! training and evaluation command, and `pdt job SPEC.json`, ends here.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use pdt_collect::registry::{BuildObserver, Entry};
use pdt_data::Cancel;
use pdt_eval::EvalSummary;
use pdt_job::{Front, Job, JobResult, RlReport, Score, TrainReport, Watch};
use pdt_model::Kind;
use pdt_progress::{EvalBar, TrainBar};

use crate::datasets_cmds::BuildBars;
use crate::flags::size_pool;
use crate::out;

/// Bars on stderr, and this process's stop request.
pub struct Terminal;

impl Front for Terminal {
    fn training(&self, kind: Kind) -> Box<dyn Watch + '_> {
        Box::new(TrainBar::new(kind.name()))
    }

    fn evaluating(&self, episodes: usize) -> Box<dyn Fn(usize, usize) + Sync + '_> {
        let bar = EvalBar::new(episodes);
        Box::new(move |t, live| bar.update(t, live))
    }

    fn building(&self, entry: &Entry) -> Box<dyn BuildObserver + '_> {
        Box::new(BuildBars::one(entry, None))
    }

    fn cancel(&self) -> Cancel {
        crate::stop()
    }
}

/// Runs `job` in this process with the pool it asks for, and prints its result.
pub fn run(job: &Job, json: bool) -> Result<()> {
    let result = execute(job)?;
    show(&result, json)
}

/// Runs `job` with the pool it asks for; a fine-tuning whose action loss grew says so.
pub fn execute(job: &Job) -> Result<JobResult> {
    size_pool(job.threads())?;
    let result = pdt_job::execute(job, &Terminal)?;
    if let JobResult::Train(t) = &result
        && let Some(w) = &t.action_loss_warning
    {
        eprintln!("warning: {w}");
    }
    Ok(result)
}

/// `pdt job SPEC.json`: the job an experiment's executor wrote, its result on stdout as JSON.
#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  cd runs/smoke && pdt job pdt-hopper-medium-replay-l10-s0/job.json"
)]
pub struct JobArgs {
    /// A job file (`job.json` in an experiment's job directory); its relative paths are taken
    /// from the working directory.
    pub spec: PathBuf,
}

pub fn job(args: JobArgs) -> Result<(Job, bool)> {
    Ok((Job::read(&args.spec)?, true))
}

/// A result as one JSON document, or for a person.
pub fn show(result: &JobResult, json: bool) -> Result<()> {
    if json {
        return out(&serde_json::to_string_pretty(result)?);
    }
    match result {
        JobResult::Train(t) => show_train(t),
        JobResult::Rl(r) => show_rl(r),
        JobResult::Eval(e) => out(&table(&e.summary)),
        JobResult::Build(b) => out(&format!("built {} in {}", b.name, b.path.display())),
    }
}

fn show_train(t: &TrainReport) -> Result<()> {
    let s = &t.summary;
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
    ))?;
    t.score.as_ref().map_or(Ok(()), print_score)
}

fn show_rl(r: &RlReport) -> Result<()> {
    let s = &r.summary;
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
    r.score.as_ref().map_or(Ok(()), print_score)
}

/// The protocol's score line under a run's summary.
fn print_score(score: &Score) -> Result<()> {
    out(&format!(
        "score (mean of the last {} epochs): return {:.2}, D4RL-normalized {:.2}",
        score.epochs_averaged, score.return_mean, score.d4rl_normalized_mean
    ))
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
