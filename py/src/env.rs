//! pdt-env's MuJoCo environments, stepped from Python.

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;

use pdt_data::EnvId;
use pdt_env::{
    EnvError, EnvName, Environment, InfoValue, Kitchen, KitchenOptions, MadeEnv, ModelSource,
};

use crate::errors::{Class, Failure};

/// One MuJoCo environment (`pdt.make_env` wraps it in gymnasium's shape).
// Not thread-safe, like a gymnasium env: pyo3 refuses use from another thread.
#[pyclass(name = "_Env", module = "pdt._pdt", unsendable)]
pub(crate) struct PyEnv {
    env: MadeEnv,
}

impl PyEnv {
    fn env(&self) -> &dyn Environment {
        self.env.env()
    }

    fn env_mut(&mut self) -> &mut dyn Environment {
        self.env.env_mut()
    }

    fn kitchen(&self) -> PyResult<&Kitchen> {
        self.env
            .kitchen()
            .ok_or_else(|| usage(format!("{} is not FrankaKitchen-v1", self.env().name())))
    }
}

/// A bad argument: Python's `ValueError`.
fn usage(message: String) -> PyErr {
    Failure {
        class: Class::Value,
        message,
    }
    .into()
}

#[pymethods]
impl PyEnv {
    /// `options`: FrankaKitchen-v1's keyword arguments as JSON (gymnasium-robotics' names).
    #[new]
    #[pyo3(signature = (id, options=None))]
    fn make(id: &str, options: Option<&str>) -> PyResult<Self> {
        let name = EnvName::parse(id).map_err(Failure::from)?;
        let opts = match options {
            None => None,
            // Not read: `make_with` refuses any options for another env, naming it.
            Some(_) if name.id != EnvId::Kitchen => Some(KitchenOptions::default()),
            Some(json) => Some(
                serde_json::from_str(json).map_err(|e| usage(format!("FrankaKitchen-v1: {e}")))?,
            ),
        };
        Ok(PyEnv {
            env: pdt_env::make_with(name, opts).map_err(Failure::from)?,
        })
    }

    /// Kitchen's 59-dim `observation` (gymnasium-robotics' dict's).
    fn observation<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        Ok(PyArray1::from_slice(py, self.kitchen()?.observation()))
    }

    /// Kitchen's goals: `(task, achieved qpos, desired goal)` per task of the env.
    #[allow(clippy::type_complexity)]
    fn goals<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<
        Vec<(
            &'static str,
            Bound<'py, PyArray1<f64>>,
            Bound<'py, PyArray1<f64>>,
        )>,
    > {
        Ok(self
            .kitchen()?
            .goals()
            .into_iter()
            .map(|(task, achieved, goal)| {
                (
                    task,
                    PyArray1::from_vec(py, achieved),
                    PyArray1::from_slice(py, goal),
                )
            })
            .collect())
    }

    /// Kitchen's `info`: tasks to complete, this step's completions, the episode's.
    #[allow(clippy::type_complexity)]
    fn kitchen_info(&self) -> PyResult<(Vec<&'static str>, Vec<&'static str>, Vec<&'static str>)> {
        let k = self.kitchen()?;
        Ok((
            k.tasks_to_complete(),
            k.step_task_completions(),
            k.episode_task_completions(),
        ))
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env_mut().reset(seed))
    }

    /// `(obs, reward, terminated, truncated)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool, bool)> {
        let step = self
            .env_mut()
            .step(action.as_slice()?)
            .map_err(|e| match e {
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
            .env_mut()
            .set_state(qpos.as_slice()?, qvel.as_slice()?)
            .map_err(Failure::from)?;
        Ok(PyArray1::from_vec(py, obs))
    }

    /// gymnasium's `info` numbers of the last reset or step: `(key, value, is_float32)`.
    fn info(&self) -> Vec<(&'static str, f64, bool)> {
        self.env()
            .info()
            .into_iter()
            .map(|(k, v)| match v {
                InfoValue::F64(x) => (k, x, false),
                InfoValue::F32(x) => (k, f64::from(x), true),
            })
            .collect()
    }

    /// `None`: the env never truncates itself, gymnasium's `TimeLimit` does (`gymnasium.make`).
    #[pyo3(signature = (steps))]
    fn set_time_limit(&mut self, steps: Option<usize>) {
        self.env_mut().set_time_limit(steps);
    }

    /// The MuJoCo model, for a renderer: `(true, path)` of an XML file or `(false, xml)`.
    fn model_source(&self) -> (bool, String) {
        match self.env().model_source() {
            ModelSource::File(p) => (true, p.display().to_string()),
            ModelSource::Xml(x) => (false, x),
        }
    }

    fn qpos<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env().qpos())
    }

    fn qvel<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.env().qvel())
    }

    fn action_bounds<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>) {
        let (lo, hi) = self.env().action_bounds();
        (PyArray1::from_vec(py, lo), PyArray1::from_vec(py, hi))
    }

    #[getter]
    fn name(&self) -> String {
        self.env().name()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env().obs_dim()
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.env().act_dim()
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.env().dt()
    }

    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.env().max_episode_steps()
    }
}
