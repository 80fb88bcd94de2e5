//! Datasets: conversion, export, and a converted dataset's trajectories as numpy arrays.

use std::path::PathBuf;
use std::time::Instant;

use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::PyIndexError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use pdt_data::{ConvertOptions, Dataset, EnvId, ExportOptions, Values};

use crate::blocking::{run_blocking, to_json};
use crate::errors::Failure;

/// `pdt.convert`: a D4RL HDF5 file -> a pdt dataset directory; the CLI's `--json` summary.
#[pyfunction]
#[pyo3(signature = (
    src, out, env=None, force=false, shard_mib=pdt_data::DEFAULT_SHARD_MIB, threads=0,
    kitchen_reward=None
))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn convert(
    py: Python<'_>,
    src: PathBuf,
    out: PathBuf,
    env: Option<String>,
    force: bool,
    shard_mib: u64,
    threads: usize,
    kitchen_reward: Option<String>,
) -> PyResult<String> {
    let kitchen_reward = kitchen_reward
        .map(|r| r.parse::<pdt_data::kitchen::KitchenReward>())
        .transpose()
        .map_err(Failure::value)?;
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
            kitchen_reward,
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
pub(crate) fn export(py: Python<'_>, dir: PathBuf, out: PathBuf, force: bool) -> PyResult<u64> {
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
pub(crate) fn export_minari(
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
pub(crate) struct PyDataset {
    data: Dataset,
}

/// A flat column as a `[rows, *shape]` array.
pub(crate) fn shaped<'py, T: numpy::Element>(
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
pub(crate) fn info_rows<'py>(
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
