//! The dataset registry by name (`pdt.datasets`): the paper's datasets regenerated in MuJoCo,
//! listed, built into the cache and found there, as `pdt datasets list|build|path` does it.

use std::path::PathBuf;

use pyo3::prelude::*;

use pdt_collect::registry::{self, BuildOptions};

use crate::blocking::run_blocking;
use crate::errors::Failure;

fn root(dir: Option<PathBuf>) -> PathBuf {
    dir.unwrap_or_else(registry::datasets_dir)
}

/// `pdt datasets list --json`: every entry with `built` (its build report or None) and `path`.
#[pyfunction]
#[pyo3(signature = (dir=None))]
pub(crate) fn datasets_list(dir: Option<PathBuf>) -> PyResult<String> {
    let rows = registry::listing(&root(dir)).map_err(Failure::from)?;
    serde_json::to_string(&rows).map_err(|e| Failure::other(e.to_string()).into())
}

/// Where registry dataset `name` is built, or the one-line error `--data NAME` gives.
#[pyfunction]
#[pyo3(signature = (name, dir=None))]
pub(crate) fn datasets_path(name: &str, dir: Option<PathBuf>) -> PyResult<PathBuf> {
    Ok(registry::built_dir(name, &root(dir)).map_err(Failure::from)?)
}

/// What `--data ARG` reads: `arg` when it names an existing path, else the built registry
/// dataset it names, else the one-line error (a registry name not built, D4RL's name of a
/// regenerated dataset); anything else is returned as given.
#[pyfunction]
pub(crate) fn datasets_resolve(arg: PathBuf) -> PyResult<PathBuf> {
    Ok(registry::resolve(&arg).map_err(Failure::from)?)
}

/// Builds registry dataset `name` (collect in MuJoCo, then convert; resumes an interrupted
/// build; a built one is left as it is unless `force`). Returns the build report's JSON.
#[pyfunction]
#[pyo3(signature = (name, transitions=None, dir=None, force=false, threads=0))]
pub(crate) fn datasets_build(
    py: Python<'_>,
    name: &str,
    transitions: Option<u64>,
    dir: Option<PathBuf>,
    force: bool,
    threads: usize,
) -> PyResult<String> {
    let entry = registry::get(name).map_err(Failure::from)?;
    let root = root(dir);
    run_blocking(py, threads, |stop| {
        let opts = BuildOptions {
            root,
            policy_cache: pdt_collect::default_cache_dir(),
            transitions,
            force,
            cancel: stop.clone(),
        };
        let bars = pdt_cli::BuildBars::one(entry, transitions);
        let report = registry::build_all(&[entry], &opts, 1, &bars)
            .pop()
            .ok_or_else(|| Failure::other(format!("{name}: nothing was built")))?
            .map_err(Failure::from)?;
        serde_json::to_string(&report).map_err(|e| Failure::other(e.to_string()))
    })
}
