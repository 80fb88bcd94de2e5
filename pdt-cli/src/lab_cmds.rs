//! `pdt experiment FILE` and `pdt report runs/NAME`.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::Args;
use pdt_lab::experiment::{Experiment, Plan};
use pdt_lab::local::{RunSummary, command_of, is_done, run_local};
use pdt_report::report;

use crate::out;

#[derive(Args, Debug)]
#[command(after_help = AFTER_HELP, after_long_help = after_long_help())]
pub struct ExperimentArgs {
    /// An experiment file (TOML: datasets, methods, labels, seeds, [budget], [model], [cql]).
    pub file: PathBuf,
    /// Jobs at once; each gets the cores shared out (`threads` in the file overrides; a later
    /// run of the same experiment keeps the first run's count, so results stay reproducible).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Compute threads per job, over the file's `threads` and an earlier run's count (results
    /// depend on it: a run that should match another uses the same).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where experiments keep their jobs: DIR/NAME/ (default runs/).
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    /// Print the jobs (id, waits for, command line; with --json the typed jobs) and run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

const AFTER_HELP: &str = "Example:\n  pdt experiment experiments/smoke.toml --jobs 2\n\n\
Each job writes runs/NAME/JOB-ID/ (ckpt.mpk, metrics.jsonl, summary.json, command.txt,\n\
stderr.log). Running the same file again skips finished jobs and resumes interrupted ones.\n\
On a Ray cluster: python -m pdt.experiment FILE --ray ADDRESS (pip install \"pdt-py[ray]\").\n\
--help shows a complete experiment file.";

fn after_long_help() -> String {
    format!(
        "{AFTER_HELP}\n\nA complete experiment file (presets in experiments/):\n\n{}",
        pdt_lab::experiment::EXAMPLE
    )
}

#[derive(Args, Debug)]
#[command(after_help = "Example:\n  pdt report runs/smoke")]
pub struct ReportArgs {
    /// An experiment's directory (`pdt experiment` made it: runs/NAME).
    pub dir: PathBuf,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn experiment(args: ExperimentArgs, launcher: &[String]) -> Result<()> {
    let launcher = job_launcher(launcher);
    if args.dry_run {
        let plan = plan(&args.file, &args.runs, args.jobs, args.threads)?;
        return dry_run(&plan, &launcher, args.json);
    }
    let ran = run_experiment(
        &args.file,
        &args.runs,
        args.jobs,
        args.threads,
        &launcher,
        &crate::stop(),
    )?;
    match args.json {
        true => out(&serde_json::to_string_pretty(&ran.json)?)?,
        false => out(&ran.line)?,
    }
    ran.failure.map_or(Ok(()), Err)
}

/// Each job is `pdt job SPEC.json`, started as this same program.
pub fn job_launcher(launcher: &[String]) -> Vec<String> {
    [launcher, &["job".to_string()]].concat()
}

fn plan(file: &Path, runs: &Path, jobs: usize, threads: Option<usize>) -> Result<Plan> {
    let x = Experiment::load(file)?;
    if jobs == 0 || threads == Some(0) {
        bail!("--jobs and --threads: at least 1");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Ok(x.plan_under(runs, threads, (cores / jobs).max(1))?)
}

/// A finished `pdt experiment`: its `--json` object, its line, and the error it ends with
/// when jobs failed or it was stopped (the report is written either way).
pub struct Ran {
    pub json: serde_json::Value,
    pub line: String,
    pub failure: Option<anyhow::Error>,
}

/// `pdt experiment FILE` on this machine, `jobs` at a time, each job started by `launcher`
/// (how this program runs `pdt job`) until `cancel` asks them to stop; pdt-py's local executor
/// is this too.
pub fn run_experiment(
    file: &Path,
    runs: &Path,
    jobs: usize,
    threads: Option<usize>,
    launcher: &[String],
    cancel: &pdt_data::Cancel,
) -> Result<Ran> {
    let plan = plan(file, runs, jobs, threads)?;
    let (root, name) = (plan.root.clone(), plan.experiment.name.clone());
    let pending = plan.jobs.iter().filter(|j| !is_done(&plan, j)).count();
    if pending == 0 {
        // Jobs restored from a published run (scripts/restore_results.py) come without it.
        plan.write_inputs()?;
        let (files, _) = report::write(&root)?;
        let line = format!(
            "{name}: all {} jobs finished earlier; nothing to do (table: {})",
            plan.jobs.len(),
            files.table_md.display()
        );
        return Ok(Ran {
            json: serde_json::json!({ "run": null, "report": files, "message": line }),
            line,
            failure: None,
        });
    }
    let bar = pdt_progress::JobsBar::new();
    let summary = run_local(&plan, launcher, jobs, &bar, cancel)?;
    drop(bar);
    let (files, _) = report::write(&root)?;
    let line = summary_line(&name, &summary, &files);
    let failure = match summary.failed.first() {
        Some((id, e)) => Some(anyhow::anyhow!(
            "{} of {} jobs failed (first: {id}: {e}); see {}/JOB-ID/stderr.log",
            summary.failed.len(),
            summary.total,
            root.display()
        )),
        // Ctrl-C or SIGTERM: the jobs saved their checkpoints; say so and exit as a stop.
        None if summary.stopped => Some(anyhow::anyhow!(
            "stopped with {} of {} jobs finished; the same command resumes the rest",
            summary.already_done + summary.done,
            summary.total
        )),
        None => None,
    };
    Ok(Ran {
        json: serde_json::json!({ "run": summary, "report": files, "message": line }),
        line,
        failure,
    })
}

fn summary_line(name: &str, s: &RunSummary, files: &report::ReportFiles) -> String {
    format!(
        "{name}: {} jobs run, {} finished earlier, {} failed, {} blocked, in {:.0} s; table: {} ({} of {} scores)",
        s.done,
        s.already_done,
        s.failed.len(),
        s.blocked.len(),
        s.seconds,
        files.table_md.display(),
        files.jobs_scored,
        files.jobs_with_a_score
    )
}

fn dry_run(plan: &Plan, launcher: &[String], json: bool) -> Result<()> {
    if json {
        return out(&serde_json::to_string_pretty(&plan.jobs)?);
    }
    for j in &plan.jobs {
        let state = if is_done(plan, j) { "done" } else { "to run" };
        let waits = match j.deps.is_empty() {
            true => String::new(),
            false => format!(" (after {})", j.deps.join(", ")),
        };
        out(&format!(
            "{} [{state}]{waits}\n  {}",
            j.id,
            command_of(plan, launcher, j)
        ))?;
    }
    out(&format!("{} jobs", plan.jobs.len()))
}

pub fn report(args: ReportArgs) -> Result<()> {
    let (files, _) = report::write(&args.dir)?;
    if args.json {
        return out(&serde_json::to_string_pretty(&files)?);
    }
    out(&std::fs::read_to_string(&files.table_md)?)?;
    out(&format!(
        "wrote {} and {} ({} of {} scores); plateaus: {}{}; paired tests: {}",
        files.table_md.display(),
        files.table_csv.display(),
        files.jobs_scored,
        files.jobs_with_a_score,
        files.plateau_md.display(),
        match files.still_rising.len() {
            0 => String::new(),
            n => format!(" ({n} curves still rising)"),
        },
        files.paired_md.display(),
    ))
}

#[derive(Args, Debug)]
#[command(
    after_help = "Example:\n  pdt rtg-map --checkpoint ft.mpk --env maze2d-large -o map.png\n\n\
Each free cell is one first step, the particle at rest there; its value is the expected largest\n\
of --samples draws from the RTG head (what PDT's policy targets), darker is better. The line it\n\
prints (and --json) gives Spearman's rho between the values and nearness to the goal."
)]
pub struct RtgMapArgs {
    /// A fine-tuned checkpoint with its RTG head (`pdt finetune` on a maze2d dataset).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The maze: maze2d-umaze, maze2d-medium or maze2d-large (default: the checkpoint's).
    #[arg(long)]
    pub env: Option<String>,
    /// The figure: a .png or .svg file; must not exist unless --force.
    #[arg(short, long)]
    pub out: PathBuf,
    /// RTG draws per step, as `pdt eval --rtg-samples`.
    #[arg(long, default_value_t = pdt_eval::DEFAULT_RTG_SAMPLES)]
    pub samples: usize,
    #[arg(long)]
    pub force: bool,
    /// Print the map (every cell's value, the goal, rho) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn rtg_map(args: RtgMapArgs) -> Result<()> {
    if args.out.exists() && !args.force {
        bail!(
            "{} already exists (pass --force to replace it)",
            args.out.display()
        );
    }
    if args.samples == 0 {
        bail!("--samples: at least 1");
    }
    if !matches!(
        args.out.extension().and_then(|e| e.to_str()),
        Some("png" | "svg")
    ) {
        bail!("{}: the map is written as .png or .svg", args.out.display());
    }
    let policy = pdt_eval::Policy::read(&args.checkpoint)?;
    let env = match &args.env {
        Some(e) => e
            .parse::<pdt_data::EnvId>()
            .map_err(|e| anyhow::anyhow!("--env: {e}"))?,
        None => policy.env,
    };
    let Some(layout) = pdt_env::MazeLayout::of(env) else {
        bail!(
            "{}: an RTG map is drawn over a maze, and {} is not one (maze2d-umaze, maze2d-medium, maze2d-large)",
            args.checkpoint.display(),
            env.name()
        );
    };
    let map = pdt_report::rtg_map::RtgMap::of(&policy, layout, args.samples, &args.checkpoint)?;
    pdt_report::figure::write_rtg_map(&map, layout.rows(), &args.out)?;
    if args.json {
        let mut v = serde_json::to_value(&map)?;
        v["out"] = serde_json::json!(args.out);
        return out(&serde_json::to_string_pretty(&v)?);
    }
    let (lo, hi) = map
        .cells
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| {
            (a.min(c.best), b.max(c.best))
        });
    let rho = map.spearman.map_or("—".into(), |r| format!("{r:.2}"));
    out(&format!(
        "wrote {}: {} cells of {}, best return-to-go {lo:.1} to {hi:.1}; Spearman rho with nearness to the goal {rho}",
        args.out.display(),
        map.cells.len(),
        map.env
    ))
}
