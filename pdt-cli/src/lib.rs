//! `pdt`: semi-supervised offline RL with Pre-trained Decision Transformers.
//!
//! A thin shell over the crates: it parses flags, draws progress bars on stderr, prints
//! summaries (or `--json`) on stdout, and turns every error into one line and a non-zero exit.
//! [`run`] is the whole command line; the `pdt` binary and pdt-py's `python -m pdt` both call
//! it, so the two are one program.

mod collect_cmds;
mod data_cmds;
mod datasets_cmds;
mod env_cmds;
mod eval_cmds;
mod flags;
mod front;
mod lab_cmds;
mod rl_cmds;
mod train_cmds;

use std::ffi::OsString;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use clap::{Parser, Subcommand};

pub use datasets_cmds::BuildBars;
pub use lab_cmds::{Ran, job_launcher, run_experiment};

/// Pre-trained Decision Transformers for semi-supervised offline RL: convert D4RL data, pre-train
/// on reward-free logs, fine-tune on a few labelled trajectories, evaluate in MuJoCo.
#[derive(Parser, Debug)]
#[command(
    name = "pdt",
    version,
    propagate_version = true,
    after_help = "Environment:\n  \
    PDT_DATASETS_DIR  the registry datasets' cache (default ~/.cache/pdt/datasets)\n  \
    PDT_NO_FSYNC=1    skip the syncs that make an output survive a power cut (scratch runs;\n                    \
    a kill is still survived)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Record a D4RL-style dataset in MuJoCo (ARS or online-SAC behaviour policies; maze2d's waypoint controller; kitchen's scripted controller).
    Collect(collect_cmds::CollectArgs),
    /// The paper's datasets by name: list them, build them (collect + convert), find them.
    #[command(subcommand)]
    Datasets(datasets_cmds::DatasetsCommand),
    /// Convert a D4RL HDF5 file or a Minari dataset into a pdt dataset directory (MCAP shards + manifest.json).
    Convert(data_cmds::ConvertArgs),
    /// Show what a converted dataset holds.
    Inspect(data_cmds::InspectArgs),
    /// Write a converted dataset back to a D4RL HDF5 file or a Minari dataset, for other tools.
    Export(data_cmds::ExportArgs),
    #[command(flatten)]
    Run(JobCommand),
    /// Show what a checkpoint holds.
    Checkpoint(train_cmds::CheckpointArgs),
    /// Run an experiment file: datasets x methods x label sizes x seeds as a job graph, then its report.
    Experiment(lab_cmds::ExperimentArgs),
    /// Write an experiment's table (table.md, table.csv) from its jobs' summaries.
    Report(lab_cmds::ReportArgs),
    /// Figure 3 (right): the RTG head's best return-to-go from each free cell of a maze, as a heat map.
    RtgMap(lab_cmds::RtgMapArgs),
    /// The MuJoCo environments: list them, replay recorded actions, time raw stepping.
    #[command(subcommand)]
    Env(env_cmds::EnvCommand),
}

/// The commands that run one typed job: their flags make it, [`front::run`] runs it.
#[derive(Subcommand, Debug)]
enum JobCommand {
    /// Pre-train on the reward-free data: RTG tokens zeroed and masked, action loss only.
    Pretrain(train_cmds::PretrainArgs),
    /// Fine-tune a pre-trained checkpoint on labelled trajectories (actions + RTG bins).
    Finetune(train_cmds::FinetuneArgs),
    /// Train a baseline: dt or bc (the same transformer and data path), cql or cql-bc (MLP
    /// actor-critics, TD learning).
    #[command(subcommand)]
    Train(train_cmds::Baseline),
    /// Roll a checkpoint out in MuJoCo: returns, D4RL- and dataset-normalized scores.
    Eval(eval_cmds::EvalArgs),
    /// Run one typed job (an experiment's `job.json`) and print its result as JSON.
    Job(front::JobArgs),
}

impl JobCommand {
    /// The typed job the flags describe, and whether `--json` asked for JSON.
    fn job(self) -> anyhow::Result<(pdt_job::Job, bool)> {
        match self {
            JobCommand::Pretrain(args) => train_cmds::pretrain(args),
            JobCommand::Finetune(args) => train_cmds::finetune(args),
            JobCommand::Train(which) => train_cmds::baseline(which),
            JobCommand::Eval(args) => eval_cmds::eval(args),
            JobCommand::Job(args) => front::job(args),
        }
    }
}

/// The typed job a `pdt` command line runs, without running it (`argv` with the program's
/// name first): the CLI's flags as pdt-job's one rule makes them a job.
pub fn job_of(
    argv: impl IntoIterator<Item = impl Into<OsString> + Clone>,
) -> anyhow::Result<pdt_job::Job> {
    match Cli::try_parse_from(argv)?.command {
        Command::Run(command) => Ok(command.job()?.0),
        _ => anyhow::bail!("not a command that runs a job"),
    }
}

/// What a panic said: its message when it carried one (every front end's one line for a bug).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_default()
}

/// Runs `pdt` with `argv` (the program's name first, as `std::env::args_os` gives it) and
/// returns the exit status. `launcher` is how a job of `pdt experiment` starts this same
/// program: the binary's path, or `python -m pdt`.
pub fn run(argv: impl IntoIterator<Item = OsString>, launcher: Vec<String>) -> u8 {
    // A bug must still end in one line, not a backtrace dump.
    std::panic::set_hook(Box::new(|info| {
        let msg = panic_message(info.payload());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let _ = writeln!(
            std::io::stderr(),
            "error: internal error{at}: {msg} (please report this)"
        );
    }));
    let signals = catch_stop_signals();
    let cli = match Cli::try_parse_from(argv) {
        Ok(cli) => cli,
        Err(e) if e.kind() == clap::error::ErrorKind::ValueValidation => {
            // A value its parser refused (a dataset name that is D4RL's) says why in one
            // line, as every other error does; clap's "try --help" would add two.
            let text = e.render().to_string();
            let _ = writeln!(std::io::stderr(), "{}", text.lines().next().unwrap_or(""));
            return e.exit_code().clamp(0, 255) as u8;
        }
        Err(e) => {
            // --help and --version are "errors" that print to stdout and succeed.
            let _ = e.print();
            return e.exit_code().clamp(0, 255) as u8;
        }
    };
    let result = match cli.command {
        Command::Collect(args) => collect_cmds::collect(args),
        Command::Datasets(cmd) => datasets_cmds::run(cmd),
        Command::Convert(args) => data_cmds::convert(args),
        Command::Inspect(args) => data_cmds::inspect(args),
        Command::Export(args) => data_cmds::export(args),
        Command::Run(command) => command.job().and_then(|(job, json)| front::run(&job, json)),
        Command::Checkpoint(args) => train_cmds::checkpoint(args),
        Command::Env(cmd) => env_cmds::run(cmd),
        Command::Experiment(args) => lab_cmds::experiment(args, &launcher),
        Command::Report(args) => lab_cmds::report(args),
        Command::RtgMap(args) => lab_cmds::rtg_map(args),
    };
    let _ = std::io::stdout().flush();
    match result {
        Ok(()) => 0,
        // `pdt inspect | head`: the reader went away; that is not an error.
        Err(e) if is_broken_pipe(&e) => 0,
        Err(e) => {
            let line = format!("{e:#}").replace('\n', " ");
            let _ = writeln!(std::io::stderr(), "error: {line}");
            // A stop the user asked for ends as shells expect of a signal: 128 + its number.
            match signals {
                Ok(seen) if stop().is_cancelled() => seen.exit_code(),
                _ => 1,
            }
        }
    }
}

/// The stop request of this process: every long command (convert, export, training, collection,
/// dataset builds, evaluation, experiments) polls it, saves what resuming needs, removes its
/// temporary files and ends with one line.
pub(crate) fn stop() -> pdt_data::Cancel {
    static STOP: OnceLock<pdt_data::Cancel> = OnceLock::new();
    STOP.get_or_init(pdt_data::Cancel::default).clone()
}

/// Which stop signals this process had.
struct StopSignals {
    interrupt: Arc<AtomicBool>,
    terminate: Arc<AtomicBool>,
}

impl StopSignals {
    fn exit_code(&self) -> u8 {
        match (
            self.terminate.load(Ordering::Relaxed),
            self.interrupt.load(Ordering::Relaxed),
        ) {
            (true, false) => 128 + 15,
            _ => 128 + 2,
        }
    }
}

/// SIGINT and SIGTERM set [`stop`]; a second one of the same kind ends the process at once,
/// for a user who will not wait for the checkpoint. Per kind, because `pdt experiment` passes a
/// SIGTERM on to jobs that may have had the terminal's SIGINT already.
fn catch_stop_signals() -> Result<&'static StopSignals, &'static std::io::Error> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    static INSTALLED: OnceLock<std::io::Result<StopSignals>> = OnceLock::new();
    INSTALLED
        .get_or_init(|| {
            let seen = StopSignals {
                interrupt: Arc::default(),
                terminate: Arc::default(),
            };
            for (signal, flag) in [(SIGINT, &seen.interrupt), (SIGTERM, &seen.terminate)] {
                // Registered first, so it sees the flag as the previous signal left it.
                let code = 128 + signal;
                signal_hook::flag::register_conditional_shutdown(signal, code, Arc::clone(flag))?;
                signal_hook::flag::register(signal, Arc::clone(flag))?;
                signal_hook::flag::register(signal, stop().flag())?;
            }
            Ok(seen)
        })
        .as_ref()
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// A dataset argument: a path as given, or a registry name's built directory (an error says
/// how to build it).
pub(crate) fn dataset_arg(s: &str) -> Result<std::path::PathBuf, String> {
    pdt_collect::registry::resolve(std::path::Path::new(s)).map_err(|e| e.to_string())
}

/// Prints to stdout, surfacing a closed pipe as an error `main` recognises.
pub(crate) fn out(text: &str) -> anyhow::Result<()> {
    let mut stdout = std::io::stdout().lock();
    stdout.write_all(text.as_bytes())?;
    if !text.ends_with('\n') {
        stdout.write_all(b"\n")?;
    }
    stdout.flush()?;
    Ok(())
}
