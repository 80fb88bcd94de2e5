//! pdt-env's MuJoCo environments, stepped from Python.

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;

use pdt_env::{EnvError, Environment};

use crate::errors::{Class, Failure};

/// One MuJoCo environment (`pdt.make_env` wraps it in gymnasium's shape).
// Not thread-safe, like a gymnasium env: pyo3 refuses use from another thread.
#[pyclass(name = "_Env", module = "pdt._pdt", unsendable)]
pub(crate) struct PyEnv {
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
