//! Experiments: the plan, the local executor (the CLI's own), the contract of a job's
//! directory the Ray executor shares, and the report.

use std::path::PathBuf;

use pyo3::prelude::*;

use crate::blocking::run_blocking;
use crate::errors::{Failure, PdtError};

/// `python -m pdt ARGS`: the `pdt` command line in this process (the binary's code), its exit
/// status returned. A job of `pdt experiment` is started as `python -m pdt` again.
#[pyfunction]
pub(crate) fn cli(py: Python<'_>, argv: Vec<String>) -> PyResult<u8> {
    let exe: String = py.import("sys")?.getattr("executable")?.extract()?;
    let launcher = vec![exe, "-m".into(), "pdt".into()];
    let argv: Vec<std::ffi::OsString> = std::iter::once("pdt".to_string())
        .chain(argv)
        .map(Into::into)
        .collect();
    Ok(py.detach(|| pdt_cli::run(argv, launcher)))
}

/// `pdt experiment FILE` on this machine (pdt.experiment's local executor): the CLI's own run,
/// each job started as `python -m pdt job`; returns `--json`'s object. Failed jobs or a stop
/// raise after the report is written.
#[pyfunction]
#[pyo3(signature = (file, runs, jobs, threads=None))]
pub(crate) fn experiment_local(
    py: Python<'_>,
    file: PathBuf,
    runs: PathBuf,
    jobs: usize,
    threads: Option<usize>,
) -> PyResult<String> {
    let exe: String = py.import("sys")?.getattr("executable")?.extract()?;
    let launcher = pdt_cli::job_launcher(&[exe, "-m".into(), "pdt".into()]);
    let ran = run_blocking(py, 1, |stop| {
        pdt_cli::run_experiment(&file, &runs, jobs, threads, &launcher, stop)
            .map_err(|e| Failure::other(format!("{e:#}")))
    })?;
    match ran.failure {
        Some(e) => Err(PdtError::new_err(format!("{e:#}"))),
        None => Ok(ran.json.to_string()),
    }
}

/// An experiment file's job graph under `runs/NAME` as JSON (`pdt experiment --dry-run
/// --json`'s jobs, with the experiment, root and thread count), after writing the inputs its
/// executors read (`plan.json`). Threads: as asked, else the file's, else an
/// earlier run's, else one per job.
#[pyfunction]
#[pyo3(signature = (file, runs, threads=None))]
pub(crate) fn experiment_plan(
    file: PathBuf,
    runs: PathBuf,
    threads: Option<usize>,
) -> PyResult<String> {
    let plan = (|| -> std::result::Result<_, pdt_lab::LabError> {
        let x = pdt_lab::experiment::Experiment::load(&file)?;
        let plan = x.plan_under(&runs, threads, 1)?;
        plan.write_inputs()?;
        Ok(plan)
    })()
    .map_err(Failure::from)?;
    serde_json::to_string(&plan).map_err(|e| PdtError::new_err(e.to_string()))
}

/// The contract of an experiment's job directories, as the local executor keeps it (the Ray
/// executor writes the same files): the file names, the "done" rule, the command line.
#[pyfunction]
pub(crate) fn experiment_files() -> std::collections::BTreeMap<&'static str, &'static str> {
    use pdt_lab::experiment::files;
    [
        ("summary", files::SUMMARY),
        ("job", files::JOB),
        ("command", files::COMMAND),
        ("stderr", files::STDERR),
        ("error", files::ERROR),
        ("checkpoint", files::CHECKPOINT),
    ]
    .into_iter()
    .collect()
}

/// Whether the job whose directory `dir` is finished (the local executor's rule).
#[pyfunction]
pub(crate) fn job_finished(dir: PathBuf) -> bool {
    pdt_lab::local::finished(&dir)
}

/// `command.txt` of job `id` under `root`, started by `launcher` (`python -m pdt job`).
#[pyfunction]
pub(crate) fn job_command(root: PathBuf, id: &str, launcher: Vec<String>) -> String {
    pdt_lab::local::command_in(&root, &launcher, id)
}

/// Where registry datasets are built (`$PDT_DATASETS_DIR`, else the user's cache).
#[pyfunction]
pub(crate) fn datasets_dir() -> PathBuf {
    pdt_collect::registry::datasets_dir()
}

/// `pdt report DIR`: writes the table, Figure 2 and the curves; what it wrote, as JSON.
#[pyfunction]
pub(crate) fn experiment_report(dir: PathBuf) -> PyResult<String> {
    let (files, _) = pdt_report::report::write(&dir).map_err(Failure::from)?;
    serde_json::to_string(&files).map_err(|e| PdtError::new_err(e.to_string()))
}

/// Where `import pdt` found gymnasium's robot XMLs (the installed gymnasium==1.4.0).
#[pyfunction]
pub(crate) fn set_assets_dir(dir: PathBuf) {
    pdt_env::set_assets_dir(dir);
}
