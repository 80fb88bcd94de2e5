//! Long work: off the GIL, on a sized thread pool, stoppable with Ctrl-C.

use std::sync::mpsc;
use std::time::Duration;

use pyo3::prelude::*;

use pdt_data::Cancel;
use pdt_train::thread_count;

use crate::errors::{Outcome, PdtError};

/// Runs `work` on a worker thread inside a pool of `threads` threads, with the GIL released.
/// The calling thread checks for signals every 50 ms; on Ctrl-C it cancels the [`Cancel`]
/// `work` hands its long operations, waits for the work to wind down, and raises
/// `KeyboardInterrupt`.
pub(crate) fn run_blocking<T: Send>(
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
            let msg = pdt_cli::panic_message(&*panic);
            Err(PdtError::new_err(format!(
                "internal error: {msg} (please report this)"
            )))
        }
    }
}

pub(crate) fn to_json(v: &serde_json::Value) -> String {
    v.to_string()
}
