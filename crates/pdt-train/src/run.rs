//! What every training run shares, whichever trainer runs it (pdt-train's transformer runs,
//! pdt-rl's CQL): the one [`Observer`] a front end or the protocol watches a run through, the
//! [`Snapshot`] it sees at each epoch, where a run writes ([`RunOptions`]), its held directory
//! ([`RunLock`], [`RunLog`]), and the rules for resuming ([`check_resume`],
//! [`check_pending_epoch`], [`stopped_epoch`]).

use std::io::Write;
use std::path::{Path, PathBuf};

use pdt_data::Cancel;
use pdt_model::{Artifact, ConfigView};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Why an epoch's evaluation failed (the protocol's rollouts; a test's observer).
pub type EpochError = Box<dyn std::error::Error + Send + Sync>;

/// The weights at the end of an epoch, as a policy reads them.
pub struct Snapshot {
    /// Optimisation steps done.
    pub step: u64,
    pub artifact: Artifact<ConfigView>,
}

/// Receives a run's progress (a front end draws a bar) and, at the end of each epoch, may
/// evaluate the weights: `E` is what an epoch's evaluation gives back (the protocol's scores;
/// `()` for none). Every trainer takes this one trait.
pub trait Observer<E = ()> {
    fn start(&self, _done: u64, _total: u64) {}
    /// A logged step: its number and a one-line account of its losses.
    fn step(&self, _step: u64, _line: &dyn std::fmt::Display) {}
    /// At the end of each epoch ([`RunOptions::epoch_steps`]; the paper's fine-tuning protocol)
    /// with the weights so far. What it returns is written to `metrics.jsonl` as
    /// `{"epoch", "step", "eval"}` and kept in the run's summary. An error stops the run after
    /// saving the checkpoint at this step; a resumed run evaluates this epoch first. `cancel`
    /// is the run's [`RunOptions::cancel`]: an evaluation that honours it ends the run as
    /// [`TrainError::Interrupted`].
    fn epoch(
        &self,
        _epoch: u64,
        _snapshot: &Snapshot,
        _cancel: &Cancel,
    ) -> std::result::Result<Option<E>, EpochError> {
        Ok(None)
    }
}

impl Observer for () {}

/// Where a run writes.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The checkpoint.
    pub out: PathBuf,
    /// `metrics.jsonl` and `config.toml` go here.
    pub run_dir: PathBuf,
    /// Continue from `out` if it exists.
    pub resume: bool,
    /// Replace an existing `out` (without `resume`).
    pub force: bool,
    /// Call [`Observer::epoch`] every this many steps.
    pub epoch_steps: Option<u64>,
    /// Checked before every step (and by the observer's evaluations): once set, the weights so
    /// far are saved to the checkpoint, which `resume` continues, and the run ends with
    /// [`TrainError::Interrupted`].
    pub cancel: Cancel,
}

impl RunOptions {
    /// `pre.mpk` -> run directory `pre.run/` beside it.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        let out = out.into();
        let run_dir = out.with_extension("run");
        RunOptions {
            out,
            run_dir,
            resume: false,
            force: false,
            epoch_steps: None,
            cancel: Cancel::default(),
        }
    }
}

/// A run's directory, held: `lock` is locked while one process trains into it, so that two
/// never write one run. Taken before a run looks at its output, so that the second of two
/// runs started together sees what the first wrote.
pub struct RunLock {
    _file: std::fs::File,
}

impl RunLock {
    pub fn take(run_dir: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(run_dir).map_err(|e| TrainError::io(run_dir, e))?;
        match pdt_data::lock_file(&run_dir.join("lock"))? {
            Some(file) => Ok(RunLock { _file: file }),
            None => Err(TrainError::Busy {
                path: run_dir.to_path_buf(),
            }),
        }
    }
}

/// A run's directory: its `config.toml`, and `metrics.jsonl`, one JSON object per line.
pub struct RunLog {
    file: std::fs::File,
    path: PathBuf,
    _lock: RunLock,
}

impl RunLog {
    /// Writes `config.toml` into `run_dir` and opens `metrics.jsonl`: appended to when the run
    /// resumes at `step0` > 0, with the epoch results it holds up to there; new otherwise.
    ///
    /// A run killed after its last checkpoint logged steps (and evaluations) the resumed run
    /// will do again; those lines, and a line cut short, go first, so the log of a resumed run
    /// is the uninterrupted run's.
    pub fn open<E: DeserializeOwned>(
        lock: RunLock,
        run_dir: &Path,
        config_toml: &str,
        step0: u64,
    ) -> Result<(RunLog, Vec<E>)> {
        let config = run_dir.join("config.toml");
        pdt_data::write_atomic(&config, config_toml.as_bytes())?;
        let path = run_dir.join("metrics.jsonl");
        let epochs = match step0 > 0 {
            true => {
                cut_log(&path, step0)?;
                earlier_epochs(&path, step0)
            }
            false => Vec::new(),
        };
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(step0 > 0)
            .write(true)
            .truncate(step0 == 0)
            .open(&path)
            .map_err(|e| TrainError::io(&path, e))?;
        Ok((
            RunLog {
                file,
                path,
                _lock: lock,
            },
            epochs,
        ))
    }

    /// The last line before `step0` that reads as `L` (a step's metrics, say): what a run resumed
    /// at its end, which takes no step, reports as its last losses.
    pub fn last_before<L: DeserializeOwned>(&self, step0: u64) -> Option<L> {
        #[derive(Deserialize)]
        struct Line<L> {
            step: u64,
            #[serde(flatten)]
            line: L,
        }
        let text = std::fs::read_to_string(&self.path).unwrap_or_default();
        text.lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<Line<L>>(l).ok())
            .find(|l| l.step <= step0)
            .map(|l| l.line)
    }

    /// A handle that puts the log's lines on disk: a checkpoint is written after it syncs, so
    /// the epochs a resume reads back from the log are never lost to a power cut the checkpoint
    /// survived.
    pub fn syncer(&self) -> Result<LogSync> {
        Ok(LogSync {
            file: self
                .file
                .try_clone()
                .map_err(|e| TrainError::io(&self.path, e))?,
            path: self.path.clone(),
        })
    }

    /// One line: a step's metrics.
    pub fn line(&mut self, value: &impl Serialize) -> Result<()> {
        let text = serde_json::to_string(value).unwrap_or_default();
        writeln!(self.file, "{text}").map_err(|e| TrainError::io(&self.path, e))
    }

    /// One line: an epoch's evaluation, as [`earlier_epochs`] reads it back.
    pub fn epoch(&mut self, epoch: u64, step: u64, eval: &impl Serialize) -> Result<()> {
        self.line(&serde_json::json!({"epoch": epoch, "step": step, "eval": eval}))
    }
}

/// [`RunLog::syncer`]'s handle.
pub struct LogSync {
    file: std::fs::File,
    path: PathBuf,
}

impl LogSync {
    pub fn sync(&self) -> Result<()> {
        if !pdt_data::durable::fsync_enabled() {
            return Ok(());
        }
        self.file
            .sync_data()
            .map_err(|e| TrainError::io(&self.path, e))
    }
}

/// A resumed run that stopped during `epoch`'s evaluation must have the same epochs, so that
/// it evaluates that epoch again before it trains on.
pub fn check_pending_epoch(out: &Path, every: Option<u64>, step0: u64, epoch: u64) -> Result<()> {
    if every.is_none_or(|e| !step0.is_multiple_of(e) || step0 / e != epoch) {
        return Err(TrainError::mismatch(
            out,
            format!(
                "the run stopped during epoch {epoch}'s evaluation: resume it with the same \
                 epochs and evaluation (--epochs/--steps-per-epoch/--eval-episodes) to finish it"
            ),
        ));
    }
    Ok(())
}

/// What ends a run whose epoch evaluation failed at `step` (the checkpoint is saved first):
/// an interruption when the run was cancelled, the evaluation's error otherwise.
pub fn stopped_epoch(opts: &RunOptions, epoch: u64, step: u64, detail: String) -> TrainError {
    match opts.cancel.is_cancelled() {
        true => TrainError::Interrupted {
            step,
            path: opts.out.clone(),
        },
        false => TrainError::Epoch {
            epoch,
            detail,
            path: opts.out.clone(),
        },
    }
}

/// Steps per second: 1 / the median step time after warm-up (the first 10 or 10%, whichever
/// is fewer); 0 when this invocation took no step (a run resumed at its end), since a summary
/// is JSON and JSON has no NaN (serde writes it as `null`, which no reader takes for a number).
pub fn median_rate(durations: &[f64]) -> f64 {
    let warm = (durations.len() / 10).min(10);
    let mut after = durations[warm..].to_vec();
    after.sort_by(f64::total_cmp);
    after
        .get(after.len() / 2)
        .map_or(0.0, |d| 1.0 / d.max(1e-9))
}

/// The epoch results `metrics.jsonl` holds up to `step0` (a later line for the same epoch
/// wins). Lines that do not read as `E` are skipped: the file is a log, not the checkpoint.
pub fn earlier_epochs<E: DeserializeOwned>(path: &Path, step0: u64) -> Vec<E> {
    #[derive(Deserialize)]
    struct Line<E> {
        epoch: u64,
        step: u64,
        eval: E,
    }
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut by_epoch = std::collections::BTreeMap::new();
    for line in text.lines() {
        if let Ok(l) = serde_json::from_str::<Line<E>>(line)
            && l.step <= step0
        {
            by_epoch.insert(l.epoch, l.eval);
        }
    }
    by_epoch.into_values().collect()
}

/// Keeps the lines of `metrics.jsonl` up to `step0`: whole JSON objects whose `step` is at
/// most `step0`, and lines without a step (none are written today).
fn cut_log(path: &Path, step0: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let keep = |line: &str| match serde_json::from_str::<serde_json::Value>(line) {
        Ok(v) => v
            .get("step")
            .and_then(|s| s.as_u64())
            .is_none_or(|s| s <= step0),
        Err(_) => false,
    };
    let kept: String = text
        .lines()
        .filter(|l| keep(l))
        .flat_map(|l| [l, "\n"])
        .collect();
    if kept.len() != text.len() {
        pdt_data::write_atomic(path, kept.as_bytes())?;
    }
    Ok(())
}

/// Refuses to continue `theirs` (read from `out`) as the run `ours` describes when the kind,
/// the config or the data differ. `cadence` blanks what may change on resume: the length and
/// the logging cadence.
pub fn check_resume<C: Clone + PartialEq>(
    out: &Path,
    theirs: &Artifact<C>,
    ours: &Artifact<C>,
    cadence: impl Fn(&mut C),
) -> Result<()> {
    let mismatch = |detail: String| TrainError::mismatch(out, detail);
    if theirs.kind != ours.kind {
        return Err(mismatch(format!(
            "cannot resume a {} run as {}",
            theirs.kind.name(),
            ours.kind.name()
        )));
    }
    let (mut a, mut b) = (theirs.config.clone(), ours.config.clone());
    cadence(&mut a);
    cadence(&mut b);
    if a != b {
        return Err(mismatch(
            "its config differs from this run's (only --steps may change on --resume)".into(),
        ));
    }
    if theirs.dataset.source_sha256 != ours.dataset.source_sha256 {
        return Err(mismatch("it was trained on other data".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_run_one_writer() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunLock::take(dir.path()).unwrap();
        let err = RunLock::take(dir.path()).err().unwrap();
        assert!(matches!(err, TrainError::Busy { .. }), "{err}");
        drop(first);
        RunLock::take(dir.path()).unwrap();
    }

    #[test]
    fn a_resumed_log_drops_what_came_after_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let lines = [
            r#"{"step":5,"loss_action":1.0}"#,
            r#"{"epoch":1,"step":8,"eval":0.5}"#,
            r#"{"step":10,"loss_action":0.9}"#,
            r#"{"epoch":2,"step":16,"eval":0.7}"#,
            r#"{"step":15,"loss_a"#,
        ];
        std::fs::write(&path, lines.join("\n")).unwrap();
        let lock = RunLock::take(dir.path()).unwrap();
        let (mut log, epochs) = RunLog::open::<f64>(lock, dir.path(), "", 8).unwrap();
        assert_eq!(epochs, vec![0.5]);
        log.line(&serde_json::json!({"step": 10, "loss_action": 0.8}))
            .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text.lines().collect::<Vec<_>>(),
            [lines[0], lines[1], r#"{"loss_action":0.8,"step":10}"#]
        );
    }
}
