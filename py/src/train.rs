//! Training and evaluation runs: keyword arguments made into pdt-job's typed job by the one
//! rule the CLI's flags go through, and run behind the CLI's bars.

use pyo3::prelude::*;

use pdt_data::Cancel;
use pdt_job::{EvalJob, Job, TrainKind, TrainRequest};
use pdt_progress::TrainBar;
use pdt_train::Kind;

use crate::blocking::run_blocking;
use crate::errors::Failure;

/// Any job of keyword arguments (`pdt.pretrain`, `pdt.finetune`, `pdt.train_dt`,
/// `pdt.train_bc`, `pdt.train_cql`, `pdt.train_cql_bc`, `pdt.evaluate`): `kind` names it,
/// `keywords` is a JSON object. A training job's keywords are pdt-job's request fields (data,
/// out, checkpoint, pool, config, resume, force, run_dir, eval_episodes, epochs,
/// steps_per_epoch, env, mode, target_return, rtg_samples, max_steps) and settings by the
/// config's field names, made into a job by the one rule the CLI's flags go through. Returns
/// the result's JSON, the CLI's `--json` object.
#[pyfunction]
pub(crate) fn run_job(py: Python<'_>, kind: &str, keywords: &str) -> PyResult<String> {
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
pub(crate) struct PyFront<'a> {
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
