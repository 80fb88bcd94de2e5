//! # pdt-py
//!
//! `pdt._pdt`, the extension module behind `import pdt` (`py/python/pdt/__init__.py` is the
//! public API and its documentation). Every function is a thin call into the crates, so Python
//! and the `pdt` binary compute the same thing: the summaries are the CLI's `--json` objects
//! (handed over as JSON text), the errors are the CLI's messages.
//!
//! By subject: [`data`] (conversion, export, datasets as numpy), [`datasets`] (the registry by
//! name), [`train`] (every training and
//! evaluation run: keyword arguments made into pdt-job's typed job by the CLI's rule), [`eval`]
//! (a policy in the caller's loop), [`env`] (MuJoCo environments), [`vec_env`] (N of them
//! stepped in one call), [`experiment`] (plans, the
//! local executor, the job directories' contract the Ray executor shares), [`errors`].
//!
//! Long calls run on a worker thread with the GIL released while the calling thread watches
//! for Ctrl-C ([`blocking::run_blocking`]): a `KeyboardInterrupt` asks the work to stop at its
//! next step, waits for it to clean up (no half-written outputs; an interrupted training run
//! saves its checkpoint for `resume`), then raises. Progress bars are the CLI's, on stderr, and
//! only when stderr is a terminal.

mod blocking;
mod data;
mod datasets;
mod env;
mod errors;
mod eval;
mod experiment;
mod train;
mod vec_env;

use pyo3::prelude::*;

use data::{PyDataset, convert, export, export_minari};
use datasets::{datasets_build, datasets_list, datasets_path, datasets_resolve};
use env::PyEnv;
use errors::PdtError;
use eval::PyPolicy;
use experiment::{
    cli, datasets_dir, experiment_files, experiment_local, experiment_plan, experiment_report,
    job_command, job_finished, set_assets_dir,
};
use train::run_job;
use vec_env::PyVecEnv;

#[pymodule]
fn _pdt(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("PdtError", m.py().get_type::<PdtError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // Python's signatures take their defaults from here, not from copies.
    m.add("DEFAULT_RTG_SAMPLES", pdt_eval::DEFAULT_RTG_SAMPLES)?;
    m.add("DEFAULT_EPISODES", pdt_eval::DEFAULT_EPISODES)?;
    m.add("DEFAULT_SHARD_MIB", pdt_data::DEFAULT_SHARD_MIB)?;
    let trajectories = match pdt_train::TrainConfig::default().finetune.trajectories {
        pdt_data::Subset::Count(n) => n.into_pyobject(m.py())?.into_any(),
        pdt_data::Subset::All => "all".into_pyobject(m.py())?.into_any(),
    };
    m.add("DEFAULT_TRAJECTORIES", trajectories)?;
    m.add_function(wrap_pyfunction!(convert, m)?)?;
    m.add_function(wrap_pyfunction!(export, m)?)?;
    m.add_function(wrap_pyfunction!(export_minari, m)?)?;
    m.add_function(wrap_pyfunction!(run_job, m)?)?;
    m.add_function(wrap_pyfunction!(set_assets_dir, m)?)?;
    m.add_function(wrap_pyfunction!(cli, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_plan, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_report, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_files, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_local, m)?)?;
    m.add_function(wrap_pyfunction!(job_finished, m)?)?;
    m.add_function(wrap_pyfunction!(job_command, m)?)?;
    m.add_function(wrap_pyfunction!(datasets_dir, m)?)?;
    m.add_function(wrap_pyfunction!(datasets_list, m)?)?;
    m.add_function(wrap_pyfunction!(datasets_path, m)?)?;
    m.add_function(wrap_pyfunction!(datasets_build, m)?)?;
    m.add_function(wrap_pyfunction!(datasets_resolve, m)?)?;
    m.add_class::<PyDataset>()?;
    m.add_class::<PyPolicy>()?;
    m.add_class::<PyEnv>()?;
    m.add_class::<PyVecEnv>()?;
    Ok(())
}
