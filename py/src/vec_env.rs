//! N environments stepped in one call (`pdt.make_vec`): the batch of actions crosses into Rust
//! once, the sub-envs step side by side on a thread pool with the GIL released, and the results
//! come back as gymnasium's batched arrays. Autoreset is gymnasium 1.x's `NEXT_STEP` mode, the
//! one `SyncVectorEnv` defaults to: the step after a sub-env's episode ended resets it (its
//! action ignored, reward 0, the reset's obs and info).

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

use pdt_env::{EnvError, EnvName, Environment, Info, InfoValue, Step};

use crate::errors::{Class, Failure};

/// The batched arrays a step or reset hands back.
type Batch<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

/// What one sub-env did in a batched call: `None` where it was left alone (a masked reset).
type Outcome = Option<Result<(Step, Info), EnvError>>;

#[pyclass(name = "_VecEnv", module = "pdt._pdt", unsendable)]
pub(crate) struct PyVecEnv {
    envs: Vec<Box<dyn Environment>>,
    /// The sub-envs whose episode ended on the last step: the next step resets them.
    autoreset: Vec<bool>,
    /// [n, obs_dim]: the last observation of every sub-env (a masked reset keeps the others').
    obs: Array2<f64>,
    /// Steps after which a sub-env's episode is truncated.
    limit: usize,
    pool: Option<rayon::ThreadPool>,
}

impl PyVecEnv {
    /// Runs `f` on every sub-env, on the pool when there is one, and gathers the outcomes in
    /// order (the sub-envs are independent, so the thread count never changes a result).
    fn each(
        &mut self,
        py: Python<'_>,
        f: impl Fn(usize, &mut dyn Environment) -> Outcome + Sync,
    ) -> Vec<Outcome> {
        let envs = &mut self.envs;
        let pool = &self.pool;
        py.detach(|| match pool {
            Some(pool) => pool.install(|| {
                envs.par_iter_mut()
                    .enumerate()
                    .map(|(i, e)| f(i, e.as_mut()))
                    .collect()
            }),
            None => envs
                .iter_mut()
                .enumerate()
                .map(|(i, e)| f(i, e.as_mut()))
                .collect(),
        })
    }

    /// Stores the observations, batches the outcomes (rewards and flags of the sub-envs left
    /// alone are 0 and false; only a masked reset leaves any, and it returns neither) and the
    /// info in gymnasium's layout: every key that some sub-env reported, as an array over the
    /// sub-envs, with the mask `_key` saying which did.
    fn gather<'py>(&mut self, py: Python<'py>, outcomes: Vec<Outcome>) -> PyResult<Batch<'py>> {
        let n = self.envs.len();
        let mut rewards = vec![0.0; n];
        let mut terminated = vec![false; n];
        let mut truncated = vec![false; n];
        // gymnasium's dict order: keys in the order the sub-envs, in turn, first report them.
        let mut keys: Vec<(&'static str, Vec<InfoValue>, Vec<bool>)> = Vec::new();
        let mut failure = None;
        for (i, outcome) in outcomes.into_iter().enumerate() {
            let (step, info) = match outcome {
                None => continue,
                Some(Ok(done)) => done,
                Some(Err(e)) => {
                    // The others stepped: their results stand, and this one's episode is over.
                    failure.get_or_insert((i, e));
                    self.autoreset[i] = true;
                    continue;
                }
            };
            self.obs
                .row_mut(i)
                .assign(&numpy::ndarray::ArrayView1::from(&step.obs));
            rewards[i] = step.reward;
            terminated[i] = step.terminated;
            truncated[i] = step.truncated;
            self.autoreset[i] = step.terminated || step.truncated;
            for (key, value) in info {
                let slot = match keys.iter().position(|(k, _, _)| *k == key) {
                    Some(j) => j,
                    None => {
                        let zero = match value {
                            InfoValue::F64(_) => InfoValue::F64(0.0),
                            InfoValue::F32(_) => InfoValue::F32(0.0),
                        };
                        keys.push((key, vec![zero; n], vec![false; n]));
                        keys.len() - 1
                    }
                };
                keys[slot].1[i] = value;
                keys[slot].2[i] = true;
            }
        }
        if let Some((i, e)) = failure {
            return Err(Failure {
                class: crate::errors::env_class(&e),
                message: format!("sub-env {i}: {e}"),
            }
            .into());
        }
        let info = PyDict::new(py);
        for (key, values, mask) in keys {
            match values.first() {
                Some(InfoValue::F32(_)) => {
                    let v: Vec<f32> = values.iter().map(|v| as_f64(*v) as f32).collect();
                    info.set_item(key, v.into_pyarray(py))?;
                }
                _ => {
                    let v: Vec<f64> = values.iter().map(|v| as_f64(*v)).collect();
                    info.set_item(key, v.into_pyarray(py))?;
                }
            }
            info.set_item(format!("_{key}"), mask.into_pyarray(py))?;
        }
        Ok((
            self.obs.clone().into_pyarray(py),
            rewards.into_pyarray(py),
            terminated.into_pyarray(py),
            truncated.into_pyarray(py),
            info,
        ))
    }
}

fn as_f64(v: InfoValue) -> f64 {
    match v {
        InfoValue::F64(x) => x,
        InfoValue::F32(x) => f64::from(x),
    }
}

fn value_error(message: String) -> PyErr {
    Failure {
        class: Class::Value,
        message,
    }
    .into()
}

/// A reset's outcome: its observation, no reward, nothing ended.
fn reset(env: &mut dyn Environment, seed: Option<u64>) -> Outcome {
    let obs = env.reset(seed);
    Some(Ok((
        Step {
            obs,
            reward: 0.0,
            terminated: false,
            truncated: false,
        },
        env.info(),
    )))
}

#[pymethods]
impl PyVecEnv {
    /// `n` copies of env `id` (any name `pdt.make_env` takes but kitchen's), truncating
    /// episodes after `max_episode_steps` (default: the env's, as `gymnasium.make`'s
    /// `TimeLimit`); `threads` sizes the pool (0: every core; 1: step in the calling thread).
    #[new]
    #[pyo3(signature = (id, n, threads=0, max_episode_steps=None))]
    fn new(id: &str, n: usize, threads: usize, max_episode_steps: Option<usize>) -> PyResult<Self> {
        if n == 0 {
            return Err(value_error(
                "a vector env needs at least one sub-env".into(),
            ));
        }
        let name = EnvName::parse(id).map_err(Failure::from)?;
        if name.id == pdt_data::EnvId::Kitchen {
            return Err(value_error(
                "FrankaKitchen-v1 is not vectorized (its observations are dicts and its step is \
                 the physics): use gymnasium.vector.SyncVectorEnv over pdt/FrankaKitchen-v1"
                    .into(),
            ));
        }
        let mut envs = (0..n)
            .map(|_| pdt_env::make_env(name))
            .collect::<Result<Vec<_>, _>>()
            .map_err(Failure::from)?;
        let limit = max_episode_steps.unwrap_or_else(|| envs[0].max_episode_steps());
        for env in &mut envs {
            env.set_time_limit(Some(limit));
        }
        let threads = pdt_train::thread_count(threads).min(n);
        let pool = match threads {
            1 => None,
            t => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(|e| value_error(format!("cannot start the thread pool: {e}")))?,
            ),
        };
        let obs_dim = envs[0].obs_dim();
        Ok(PyVecEnv {
            envs,
            autoreset: vec![false; n],
            obs: Array2::zeros((n, obs_dim)),
            limit,
            pool,
        })
    }

    /// Resets the sub-envs `mask` selects (all when `None`), sub-env i with `seeds[i]` (None
    /// continues its stream). Returns `(obs, info)`.
    #[pyo3(signature = (seeds, mask=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
        mask: Option<Vec<bool>>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyDict>)> {
        let n = self.envs.len();
        let mask = mask.unwrap_or_else(|| vec![true; n]);
        if seeds.len() != n || mask.len() != n {
            return Err(value_error(format!(
                "{} seeds and {} mask entries for {n} sub-envs",
                seeds.len(),
                mask.len()
            )));
        }
        let outcomes = self.each(py, |i, env| match mask[i] {
            true => reset(env, seeds[i]),
            false => None,
        });
        let (obs, _, _, _, info) = self.gather(py, outcomes)?;
        Ok((obs, info))
    }

    /// One step of every sub-env: `actions` is [n, act_dim] float32. Returns `(obs, rewards,
    /// terminated, truncated, info)`. Every action is checked before any sub-env moves.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Batch<'py>> {
        let actions = actions.as_array();
        let (n, act_dim) = (self.envs.len(), self.envs[0].act_dim());
        if actions.dim() != (n, act_dim) {
            return Err(value_error(format!(
                "{}: actions are [{n}, {act_dim}], got {:?}",
                self.envs[0].name(),
                actions.shape()
            )));
        }
        if let Some(((i, j), a)) = actions.indexed_iter().find(|(_, a)| !a.is_finite()) {
            return Err(value_error(format!(
                "{}: sub-env {i}'s action {j} is {a}: actions must be finite",
                self.envs[0].name()
            )));
        }
        let rows: Vec<Vec<f32>> = actions.outer_iter().map(|r| r.to_vec()).collect();
        let autoreset = self.autoreset.clone();
        let outcomes = self.each(py, |i, env| match autoreset[i] {
            true => reset(env, None),
            false => Some(env.step(&rows[i]).map(|s| (s, env.info()))),
        });
        self.gather(py, outcomes)
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    #[getter]
    fn name(&self) -> String {
        self.envs[0].name()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.envs[0].obs_dim()
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.envs[0].dt()
    }

    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.limit
    }

    fn action_bounds<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>) {
        let (lo, hi) = self.envs[0].action_bounds();
        (lo.into_pyarray(py), hi.into_pyarray(py))
    }
}
