//! A checkpoint acting in the caller's own loop.

use std::path::PathBuf;

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;

use pdt_eval::{Episode, Policy};

use crate::blocking::run_blocking;
use crate::errors::{Failure, Outcome};

/// A target return as Python gives it: a number, `"labelled-best"` or `"chen"`.
#[derive(FromPyObject)]
pub(crate) enum TargetArg {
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
pub(crate) struct PyPolicy {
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
