//! # pdt-py
//!
//! `pdt._pdt`, the extension module behind `import pdt` (`py/python/pdt/__init__.py` is the
//! public API and its documentation). Every function is a thin call into the crates, so Python
//! and the `pdt` binary compute the same thing: the summaries are the CLI's `--json` objects
//! (handed over as JSON text), the errors are the CLI's messages.
//!
//! Long calls ([`convert`], [`export`], [`train`], [`evaluate`]) run on a worker thread with the
//! GIL released while the calling thread watches for Ctrl-C ([`run_blocking`]): a
//! `KeyboardInterrupt` asks the work to stop at its next step, waits for it to clean up (no
//! half-written outputs; an interrupted training run saves its checkpoint for `resume`), then
//! raises. Progress bars are the CLI's, on stderr, and only when stderr is a terminal.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1};
use pyo3::create_exception;
use pyo3::exceptions::{
    PyException, PyFileExistsError, PyFileNotFoundError, PyIndexError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use pdt_data::{Cancel, ConvertOptions, DataError, Dataset, EnvId, ExportOptions, Values};
use pdt_env::{EnvError, Environment};
use pdt_eval::{Episode, EvalError, Policy};
use pdt_job::{EvalJob, Job, JobError, TrainKind, TrainRequest};
use pdt_model::ArtifactError;
use pdt_progress::TrainBar;
use pdt_train::{Kind, TrainError, thread_count};

create_exception!(
    _pdt,
    PdtError,
    PyException,
    "An error from pdt: a corrupt file, a checkpoint that does not fit, unstable physics."
);

// ---------------------------------------------------------------------------------------------
// Errors: the crates' messages, raised as the Python exception a user would catch.

/// Which Python exception a crate error becomes.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Class {
    Value,
    NotFound,
    Exists,
    Interrupted,
    Other,
}

/// A crate error on its way to Python.
struct Failure {
    class: Class,
    message: String,
}

fn io_class(err: &std::io::Error) -> Class {
    match err.kind() {
        std::io::ErrorKind::NotFound => Class::NotFound,
        _ => Class::Other,
    }
}

fn data_class(e: &DataError) -> Class {
    match e {
        DataError::Io { err, .. } => io_class(err),
        DataError::OutputExists { .. } => Class::Exists,
        DataError::SubsetTooLarge { .. }
        | DataError::BadSubset(_)
        | DataError::EnvNotGuessed { .. } => Class::Value,
        DataError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

fn artifact_class(e: &ArtifactError) -> Class {
    match e {
        ArtifactError::Io { err, .. } => io_class(err),
        _ => Class::Other,
    }
}

fn env_class(e: &EnvError) -> Class {
    match e {
        EnvError::AssetsMissing { .. } => Class::NotFound,
        EnvError::UnknownEnv { .. }
        | EnvError::Unsupported { .. }
        | EnvError::ActionLength { .. }
        | EnvError::NonFiniteAction { .. }
        | EnvError::StateLength { .. } => Class::Value,
        _ => Class::Other,
    }
}

fn train_class(e: &TrainError) -> Class {
    match e {
        TrainError::Data(d) => data_class(d),
        TrainError::Artifact(a) => artifact_class(a),
        TrainError::Io { err, .. } => io_class(err),
        TrainError::Config { .. } | TrainError::BadSetting { .. } => Class::Value,
        TrainError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

fn eval_class(e: &EvalError) -> Class {
    match e {
        EvalError::Data(d) => data_class(d),
        EvalError::Artifact(a) => artifact_class(a),
        EvalError::Env(e) => env_class(e),
        EvalError::Io { source, .. } => io_class(source),
        EvalError::Request(_) => Class::Value,
        EvalError::Interrupted { .. } => Class::Interrupted,
        _ => Class::Other,
    }
}

fn job_class(e: &JobError) -> Class {
    match e {
        JobError::Protocol(_) | JobError::Request(_) | JobError::Device(_) => Class::Value,
        JobError::Spec { .. } => Class::Value,
        JobError::Train(t) => train_class(t),
        JobError::Data(d) => data_class(d),
        JobError::Eval(e) => eval_class(e),
        JobError::Collect(_) => Class::Other,
    }
}

impl From<JobError> for Failure {
    fn from(e: JobError) -> Self {
        Failure {
            class: job_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<DataError> for Failure {
    fn from(e: DataError) -> Self {
        Failure {
            class: data_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<TrainError> for Failure {
    fn from(e: TrainError) -> Self {
        Failure {
            class: train_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<EnvError> for Failure {
    fn from(e: EnvError) -> Self {
        Failure {
            class: env_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<ArtifactError> for Failure {
    fn from(e: ArtifactError) -> Self {
        Failure {
            class: artifact_class(&e),
            message: e.to_string(),
        }
    }
}

impl From<EvalError> for Failure {
    fn from(e: EvalError) -> Self {
        Failure {
            class: eval_class(&e),
            message: e.to_string(),
        }
    }
}

impl Failure {
    fn value(message: impl Into<String>) -> Self {
        Failure {
            class: Class::Value,
            message: message.into(),
        }
    }

    fn other(message: impl Into<String>) -> Self {
        Failure {
            class: Class::Other,
            message: message.into(),
        }
    }
}

impl From<Failure> for PyErr {
    fn from(f: Failure) -> PyErr {
        match f.class {
            Class::Value => PyValueError::new_err(f.message),
            Class::NotFound => PyFileNotFoundError::new_err(f.message),
            Class::Exists => PyFileExistsError::new_err(f.message),
            Class::Interrupted => pyo3::exceptions::PyKeyboardInterrupt::new_err(f.message),
            Class::Other => PdtError::new_err(f.message),
        }
    }
}

type Outcome<T> = std::result::Result<T, Failure>;

// ---------------------------------------------------------------------------------------------
// Long work: off the GIL, on a sized thread pool, stoppable with Ctrl-C.

/// Runs `work` on a worker thread inside a pool of `threads` threads, with the GIL released.
/// The calling thread checks for signals every 50 ms; on Ctrl-C it cancels the [`Cancel`]
/// `work` hands its long operations, waits for the work to wind down, and raises
/// `KeyboardInterrupt`.
fn run_blocking<T: Send>(
    py: Python<'_>,
    threads: usize,
    work: impl FnOnce(&Cancel) -> Outcome<T> + Send,
) -> PyResult<T> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(thread_count(threads))
        .build()
        .map_err(|e| PdtError::new_err(format!("cannot start the thread pool: {e}")))?;
    let stop = Cancel::default();
    let (outcome, interrupt) = py.detach(|| {
        let mut interrupt: Option<PyErr> = None;
        let outcome = std::thread::scope(|s| {
            let (done_tx, done_rx) = mpsc::channel::<()>();
            let stop = &stop;
            let pool = &pool;
            let worker = s.spawn(move || {
                let out = pool.install(|| work(stop));
                let _ = done_tx.send(());
                out
            });
            while let Err(mpsc::RecvTimeoutError::Timeout) =
                done_rx.recv_timeout(Duration::from_millis(50))
            {
                if interrupt.is_none()
                    && let Err(e) = Python::attach(|py| py.check_signals())
                {
                    stop.cancel();
                    interrupt = Some(e);
                }
            }
            worker.join()
        });
        (outcome, interrupt)
    });
    if let Some(e) = interrupt {
        return Err(e);
    }
    match outcome {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(f)) => Err(f.into()),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(PdtError::new_err(format!(
                "internal error: {msg} (please report this)"
            )))
        }
    }
}

fn to_json(v: &serde_json::Value) -> String {
    v.to_string()
}

// ---------------------------------------------------------------------------------------------
// Data.

/// `pdt.convert`: a D4RL HDF5 file -> a pdt dataset directory; the CLI's `--json` summary.
#[pyfunction]
#[pyo3(signature = (
    src, out, env=None, force=false, shard_mib=pdt_data::DEFAULT_SHARD_MIB, threads=0
))]
fn convert(
    py: Python<'_>,
    src: PathBuf,
    out: PathBuf,
    env: Option<String>,
    force: bool,
    shard_mib: u64,
    threads: usize,
) -> PyResult<String> {
    let env = env
        .map(|e| e.parse::<EnvId>())
        .transpose()
        .map_err(|e| Failure::value(e.to_string()))?;
    let env = pdt_data::env_for(&src, env).map_err(Failure::from)?;
    if shard_mib == 0 {
        return Err(Failure::value("shard_mib must be at least 1").into());
    }
    run_blocking(py, threads, |stop| {
        let opts = ConvertOptions {
            force,
            shard_bytes: shard_mib << 20,
            cancel: stop.clone(),
            ..ConvertOptions::new(env)
        };
        let started = Instant::now();
        let bars = pdt_progress::Bars::new();
        let report = pdt_data::convert(&src, &out, &opts, &bars)?;
        Ok(to_json(&report.to_json(
            &src,
            &out,
            started.elapsed().as_secs_f64(),
        )))
    })
}

/// `pdt.export`: a pdt dataset directory -> a D4RL HDF5 file; returns its size in bytes.
#[pyfunction]
#[pyo3(signature = (dir, out, force=false))]
fn export(py: Python<'_>, dir: PathBuf, out: PathBuf, force: bool) -> PyResult<u64> {
    run_blocking(py, 0, |stop| {
        let bars = pdt_progress::Bars::new();
        let opts = ExportOptions {
            force,
            cancel: stop.clone(),
            ..ExportOptions::default()
        };
        Ok(pdt_data::export(&dir, &out, opts, &bars)?)
    })
}

/// `pdt.export_minari`: a pdt dataset directory -> a Minari dataset under `root`; returns
/// its directory and id.
#[pyfunction]
#[pyo3(signature = (dir, root, dataset_id=None, gym_version=4, force=false))]
fn export_minari(
    py: Python<'_>,
    dir: PathBuf,
    root: PathBuf,
    dataset_id: Option<String>,
    gym_version: u32,
    force: bool,
) -> PyResult<(String, String)> {
    if !(4..=5).contains(&gym_version) {
        return Err(Failure::value("gym_version must be 4 or 5").into());
    }
    run_blocking(py, 0, |_| {
        let (written, id) =
            pdt_data::export_minari(&dir, &root, dataset_id.as_deref(), gym_version, force)?;
        Ok((written.display().to_string(), id))
    })
}

/// A converted dataset in memory (`pdt.Dataset` wraps it).
#[pyclass(name = "_Dataset", module = "pdt._pdt", frozen)]
struct PyDataset {
    data: Dataset,
}

/// A flat column as a `[rows, *shape]` array.
fn shaped<'py, T: numpy::Element>(
    py: Python<'py>,
    values: Vec<T>,
    rows: usize,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    let mut dims = vec![rows];
    dims.extend_from_slice(shape);
    Ok(PyArray1::from_vec(py, values).reshape(dims)?.into_any())
}

/// Rows `range` of an info column, as an array shaped `[rows, *step_shape]` (a list for
/// strings).
fn info_rows<'py>(
    py: Python<'py>,
    values: &Values,
    step_shape: &[usize],
    range: std::ops::Range<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let per: usize = step_shape.iter().product();
    let (a, b) = (range.start * per, range.end * per);
    let rows = range.len();
    macro_rules! arr {
        ($v:expr) => {
            shaped(py, $v[a..b].to_vec(), rows, step_shape)
        };
    }
    match values {
        Values::F32(v) => arr!(v),
        Values::F64(v) => arr!(v),
        Values::I8(v) => arr!(v),
        Values::I16(v) => arr!(v),
        Values::I32(v) => arr!(v),
        Values::I64(v) => arr!(v),
        Values::U8(v) => arr!(v),
        Values::U16(v) => arr!(v),
        Values::U32(v) => arr!(v),
        Values::U64(v) => arr!(v),
        Values::Bool(v) => arr!(v),
        Values::Str(v) => Ok(PyList::new(py, &v[a..b])?.into_any()),
    }
}

#[pymethods]
impl PyDataset {
    #[new]
    fn open(py: Python<'_>, dir: PathBuf) -> PyResult<Self> {
        let data = run_blocking(py, 0, |_| Ok(Dataset::open(&dir)?))?;
        Ok(PyDataset { data })
    }

    fn __len__(&self) -> usize {
        self.data.len()
    }

    /// The manifest's summary (`pdt inspect --json`), as JSON text.
    fn info(&self) -> String {
        serde_json::to_string(&self.data.manifest().summary()).unwrap_or_default()
    }

    /// The dataset's directory.
    fn dir(&self) -> PathBuf {
        self.data.dir().to_path_buf()
    }

    /// Per-dimension state mean and std (what checkpoints normalize with).
    fn state_mean_std<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<f32>>, Bound<'py, PyArray1<f32>>) {
        let (mean, std) = self.data.state_mean_std();
        (
            PyArray1::from_slice(py, mean),
            PyArray1::from_slice(py, std),
        )
    }

    /// Trajectory `i` as a dict of arrays.
    fn trajectory<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyDict>> {
        let (Some(t), Some(range)) = (self.data.get(i), self.data.step_range(i)) else {
            return Err(PyIndexError::new_err(format!(
                "trajectory {i} out of range (the dataset has {})",
                self.data.len()
            )));
        };
        let s = &t.steps;
        let n = t.len();
        let d = PyDict::new(py);
        d.set_item("index", i)?;
        d.set_item(
            "observations",
            shaped(py, s.observations.to_vec(), n, &[s.obs_dim])?,
        )?;
        d.set_item("actions", shaped(py, s.actions.to_vec(), n, &[s.act_dim])?)?;
        d.set_item("rewards", PyArray1::from_slice(py, t.rewards))?;
        d.set_item("returns_to_go", PyArray1::from_vec(py, t.returns_to_go()))?;
        d.set_item("terminals", PyArray1::from_slice(py, s.terminals))?;
        d.set_item("timeouts", PyArray1::from_slice(py, s.timeouts))?;
        if let Some(next) = s.next_observations {
            d.set_item(
                "next_observations",
                shaped(py, next.to_vec(), n, &[s.obs_dim])?,
            )?;
        }
        d.set_item("truncated", s.truncated)?;
        let infos = PyDict::new(py);
        for col in &self.data.steps().infos {
            let shape: Vec<usize> = col.step_shape.iter().map(|&x| x as usize).collect();
            infos.set_item(
                &col.name,
                info_rows(py, &col.values, &shape, range.clone())?,
            )?;
        }
        d.set_item("infos", infos)?;
        Ok(d)
    }

    /// The indices of a seeded labelled subset: `n` trajectories (`"all"` for every one),
    /// exactly the ones `pdt finetune --trajectories n --subset-seed seed` trains on.
    fn labelled_indices(&self, n: &str, seed: u64) -> PyResult<Vec<usize>> {
        let subset: pdt_data::Subset = n.parse().map_err(Failure::from)?;
        Ok(self
            .data
            .labelled(subset, seed)
            .map_err(Failure::from)?
            .indices()
            .to_vec())
    }
}

// ---------------------------------------------------------------------------------------------
// Training.

/// Any job of keyword arguments (`pdt.pretrain`, `pdt.finetune`, `pdt.train_dt`,
/// `pdt.train_bc`, `pdt.train_cql`, `pdt.train_cql_bc`, `pdt.evaluate`): `kind` names it,
/// `keywords` is a JSON object. A training job's keywords are pdt-job's request fields (data,
/// out, checkpoint, pool, config, resume, force, run_dir, eval_episodes, epochs,
/// steps_per_epoch, env, mode, target_return, rtg_samples, max_steps) and settings by the
/// config's field names, made into a job by the one rule the CLI's flags go through. Returns
/// the result's JSON, the CLI's `--json` object.
#[pyfunction]
fn run_job(py: Python<'_>, kind: &str, keywords: &str) -> PyResult<String> {
    let keywords: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(keywords).map_err(|e| Failure::value(format!("keywords: {e}")))?;
    let job = match kind {
        "eval" => Job::Eval(EvalJob::from_keywords(keywords).map_err(Failure::from)?),
        _ => {
            let kind: TrainKind = serde_json::from_value(kind.into())
                .map_err(|_| Failure::value(format!("unknown run kind '{kind}'")))?;
            let request = TrainRequest::from_keywords(keywords).map_err(Failure::from)?;
            request.job(kind).map_err(Failure::from)?
        }
    };
    run_blocking(py, job.threads(), |stop| {
        let result = pdt_job::execute(&job, &PyFront { stop }).map_err(Failure::from)?;
        serde_json::to_string(&result).map_err(|e| Failure::value(e.to_string()))
    })
}

/// The CLI's bars on stderr (shown only on a terminal), and Ctrl-C's stop request.
struct PyFront<'a> {
    stop: &'a Cancel,
}

impl pdt_job::Front for PyFront<'_> {
    fn training(&self, kind: Kind) -> Box<dyn pdt_job::Watch + '_> {
        Box::new(TrainBar::new(kind.name()))
    }

    fn evaluating(&self, episodes: usize) -> Box<dyn Fn(usize, usize) + Sync + '_> {
        let bar = pdt_progress::EvalBar::new(episodes);
        Box::new(move |t, live| bar.update(t, live))
    }

    fn building(
        &self,
        _entry: &pdt_collect::registry::Entry,
    ) -> Box<dyn pdt_collect::registry::BuildObserver + '_> {
        Box::new(())
    }

    fn cancel(&self) -> Cancel {
        self.stop.clone()
    }
}

/// A target return as Python gives it: a number, `"labelled-best"` or `"chen"`.
#[derive(FromPyObject)]
enum TargetArg {
    Return(f64),
    Name(String),
}

impl TargetArg {
    fn target(self) -> Outcome<pdt_model::DtTarget> {
        let text = match self {
            TargetArg::Return(r) => r.to_string(),
            TargetArg::Name(s) => s,
        };
        text.parse()
            .map_err(|e: pdt_model::BadTarget| Failure::value(e.to_string()))
    }
}

/// A checkpoint acting in the caller's own loop (`pdt.Policy` wraps it).
#[pyclass(name = "_Policy", module = "pdt._pdt")]
struct PyPolicy {
    // Boxed: the model holds 64-byte-aligned tensors, more than Python's allocator gives the
    // object itself.
    policy: Box<Policy>,
    path: PathBuf,
    episode: Option<Episode>,
}

#[pymethods]
impl PyPolicy {
    #[new]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let policy = run_blocking(py, 1, |_| Ok(Policy::read(&path)?))?;
        Ok(PyPolicy {
            policy: Box::new(policy),
            path,
            episode: None,
        })
    }

    /// Starts an episode; returns the mode's description (`pdt (max of 10 RTG samples)`).
    #[pyo3(signature = (mode=None, target_return=None, rtg_samples=None, seed=0))]
    fn reset(
        &mut self,
        mode: Option<String>,
        target_return: Option<TargetArg>,
        rtg_samples: Option<usize>,
        seed: u64,
    ) -> PyResult<String> {
        let request = pdt_eval::EvalRequest {
            mode: mode
                .as_deref()
                .map(str::parse)
                .transpose()
                .map_err(Failure::from)?,
            target_return: target_return.map(TargetArg::target).transpose()?,
            rtg_samples: rtg_samples.unwrap_or(pdt_eval::DEFAULT_RTG_SAMPLES),
            ..pdt_eval::EvalRequest::default()
        };
        let (_, mode) = request.resolve(&self.policy).map_err(Failure::from)?;
        self.episode = Some(
            self.policy
                .episode(mode, seed, &self.path)
                .map_err(Failure::from)?,
        );
        Ok(mode.to_string())
    }

    /// The action for `obs`, given the reward the previous action earned.
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyReadonlyArray1<'py, f64>,
        reward: f64,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let obs = obs.as_slice()?.to_vec();
        let Some(episode) = self.episode.as_mut() else {
            return Err(Failure::value("call reset() before act()").into());
        };
        let (policy, path) = (&self.policy, &self.path);
        let action = py
            .detach(|| policy.act(episode, &obs, reward, path))
            .map_err(Failure::from)?;
        Ok(PyArray1::from_vec(py, action))
    }

    #[getter]
    fn state_dim(&self) -> usize {
        self.policy.state_dim
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.policy.act_dim
    }

    /// The env of the checkpoint's dataset (`hopper`).
    #[getter]
    fn env(&self) -> &'static str {
        self.policy.env.name()
    }

    /// `pretrain`, `finetune`, `dt`, `bc`, `cql` or `cql-bc`.
    #[getter]
    fn kind(&self) -> &'static str {
        self.policy.kind.name()
    }

    /// The best trajectory return of the fine-tuning data (DT's default target).
    #[getter]
    fn best_return(&self) -> Option<f64> {
        self.policy.best_return
    }
}

// ---------------------------------------------------------------------------------------------
// Environments.

/// One MuJoCo environment (`pdt.make_env` wraps it in gymnasium's shape).
// Not thread-safe, like a gymnasium env: pyo3 refuses use from another thread.
#[pyclass(name = "_Env", module = "pdt._pdt", unsendable)]
struct PyEnv {
    env: Box<dyn Environment>,
}

#[pymethods]
impl PyEnv {
    #[new]
    fn make(id: &str) -> PyResult<Self> {
        Ok(PyEnv {
            env: pdt_env::make(id).map_err(Failure::from)?,
        })
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env.reset(seed))
    }

    /// `(obs, reward, terminated, truncated)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool, bool)> {
        let step = self.env.step(action.as_slice()?).map_err(|e| match e {
            // Stepping a finished episode is a usage error, as in gymnasium.
            EnvError::EpisodeOver { .. } => Failure {
                class: Class::Other,
                message: e.to_string(),
            },
            e => Failure::from(e),
        })?;
        Ok((
            PyArray1::from_vec(py, step.obs),
            step.reward,
            step.terminated,
            step.truncated,
        ))
    }

    fn set_state<'py>(
        &mut self,
        py: Python<'py>,
        qpos: PyReadonlyArray1<'py, f64>,
        qvel: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let obs = self
            .env
            .set_state(qpos.as_slice()?, qvel.as_slice()?)
            .map_err(Failure::from)?;
        Ok(PyArray1::from_vec(py, obs))
    }

    fn qpos<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env.qpos())
    }

    fn qvel<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env.qvel())
    }

    fn action_bounds<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>) {
        let (lo, hi) = self.env.action_bounds();
        (PyArray1::from_vec(py, lo), PyArray1::from_vec(py, hi))
    }

    #[getter]
    fn name(&self) -> String {
        self.env.name()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.env.act_dim()
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.env.dt()
    }

    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.env.max_episode_steps()
    }
}

// ---------------------------------------------------------------------------------------------
// The command line and experiments.

/// `python -m pdt ARGS`: the `pdt` command line in this process (the binary's code), its exit
/// status returned. A job of `pdt experiment` is started as `python -m pdt` again.
#[pyfunction]
fn cli(py: Python<'_>, argv: Vec<String>) -> PyResult<u8> {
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
fn experiment_local(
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

impl From<pdt_lab::LabError> for Failure {
    fn from(e: pdt_lab::LabError) -> Self {
        let class = match &e {
            pdt_lab::LabError::Experiment { .. } => Class::Value,
            pdt_lab::LabError::NotARun(_) => Class::NotFound,
            _ => Class::Other,
        };
        Failure {
            class,
            message: e.to_string(),
        }
    }
}

/// An experiment file's job graph under `runs/NAME` as JSON (`pdt experiment --dry-run
/// --json`'s jobs, with the experiment, root and thread count), after writing the inputs its
/// jobs read (`model.toml`, `cql.toml`, `plan.json`). Threads: as asked, else the file's, else an
/// earlier run's, else one per job.
#[pyfunction]
#[pyo3(signature = (file, runs, threads=None))]
fn experiment_plan(file: PathBuf, runs: PathBuf, threads: Option<usize>) -> PyResult<String> {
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
fn experiment_files() -> std::collections::BTreeMap<&'static str, &'static str> {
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
fn job_finished(dir: PathBuf) -> bool {
    pdt_lab::local::finished(&dir)
}

/// `command.txt` of job `id` under `root`, started by `launcher` (`python -m pdt job`).
#[pyfunction]
fn job_command(root: PathBuf, id: &str, launcher: Vec<String>) -> String {
    pdt_lab::local::command_in(&root, &launcher, id)
}

/// Where registry datasets are built (`$PDT_DATASETS_DIR`, else the user's cache).
#[pyfunction]
fn datasets_dir() -> PathBuf {
    pdt_collect::registry::datasets_dir()
}

/// `pdt report DIR`: writes the table, Figure 2 and the curves; what it wrote, as JSON.
#[pyfunction]
fn experiment_report(dir: PathBuf) -> PyResult<String> {
    let (files, _) = pdt_report::report::write(&dir).map_err(Failure::from)?;
    serde_json::to_string(&files).map_err(|e| PdtError::new_err(e.to_string()))
}

/// Where `import pdt` found gymnasium's robot XMLs (the installed gymnasium==1.4.0).
#[pyfunction]
fn set_assets_dir(dir: PathBuf) {
    pdt_env::set_assets_dir(dir);
}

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
    m.add_class::<PyDataset>()?;
    m.add_class::<PyPolicy>()?;
    m.add_class::<PyEnv>()?;
    Ok(())
}
