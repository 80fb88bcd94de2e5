//! # pdt-progress
//!
//! Progress bars for pdt's long work, on stderr, shared by the `pdt` binary and the Python
//! package: [`Bars`] for a [`pdt_data::Progress`] report (convert, export), [`TrainBar`] for a
//! training run (every trainer's [`pdt_train::Observer`], and pdt-job's [`pdt_job::Watch`]),
//! [`EvalBar`] for rollouts, [`JobsBar`] for an experiment. They are hidden when stderr is not a
//! terminal, so logs and tests see only the final summary.

use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};

/// One bar per stage of a [`pdt_data::Progress`] report.
#[derive(Default)]
pub struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

impl Bars {
    pub fn new() -> Self {
        Self::default()
    }

    fn finish_current(&self) {
        if let Some(bar) = self.bar.lock().ok().and_then(|mut b| b.take()) {
            bar.finish_and_clear();
        }
    }
}

impl pdt_data::Progress for Bars {
    fn stage(&self, name: &str, total: u64) {
        self.finish_current();
        let bar = ProgressBar::new(total);
        let style = ProgressStyle::with_template(
            "{msg:>22} [{bar:30}] {pos}/{len} {elapsed_precise} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        bar.set_message(name.to_string());
        if let Ok(mut slot) = self.bar.lock() {
            *slot = Some(bar);
        }
    }

    fn advance(&self, n: u64) {
        if let Some(bar) = self.bar.lock().ok().as_ref().and_then(|b| b.as_ref()) {
            bar.inc(n);
        }
    }
}

impl Drop for Bars {
    fn drop(&mut self) {
        self.finish_current();
    }
}

/// A training run's bar: step, loss, steps/s, ETA.
pub struct TrainBar {
    bar: ProgressBar,
}

impl TrainBar {
    pub fn new(kind: &str) -> Self {
        let bar = ProgressBar::new(0);
        let style = ProgressStyle::with_template(
            "{prefix:>9} [{bar:30}] {pos}/{len} {msg} {elapsed_precise} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        bar.set_prefix(kind.to_string());
        TrainBar { bar }
    }
}

impl TrainBar {
    /// Position and message, for work that is not a training run (ARS steps).
    pub fn set(&self, pos: u64, msg: &str) {
        self.bar.set_position(pos);
        self.bar.set_message(msg.to_string());
    }

    /// A line above the bar (the bar redraws below it).
    pub fn println(&self, line: &str) {
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }
}

impl<E> pdt_train::Observer<E> for TrainBar {
    fn start(&self, done: u64, total: u64) {
        self.bar.set_length(total);
        self.bar.set_position(done);
    }

    fn step(&self, step: u64, line: &dyn std::fmt::Display) {
        self.bar.set_position(step);
        self.bar.set_message(line.to_string());
    }
}

/// Each epoch's score goes above the bar.
impl pdt_job::Watch for TrainBar {
    fn note(&self, line: &str) {
        self.println(line);
    }
}

impl Drop for TrainBar {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Evaluation progress: the step all live episodes are at, and how many are still running.
pub struct EvalBar {
    bar: ProgressBar,
    episodes: usize,
}

impl EvalBar {
    pub fn new(episodes: usize) -> Self {
        let bar = ProgressBar::new_spinner();
        let style = ProgressStyle::with_template("{spinner} eval {msg} {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner());
        bar.set_style(style);
        EvalBar { bar, episodes }
    }

    /// Shows the step and the live episodes (an eval progress callback).
    pub fn update(&self, t: usize, live: usize) {
        self.bar.set_message(format!(
            "step {t}, {live}/{} episodes running",
            self.episodes
        ));
        self.bar.tick();
    }
}

impl Drop for EvalBar {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// `pdt experiment`'s bar: jobs finished of all, the ones running, ETA; a line per job that
/// ends.
pub struct JobsBar {
    bar: ProgressBar,
    running: Mutex<Vec<String>>,
}

impl JobsBar {
    pub fn new() -> Self {
        let bar = ProgressBar::new(0);
        let style = ProgressStyle::with_template(
            "     jobs [{bar:30}] {pos}/{len} {elapsed_precise} ETA {eta} {wide_msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        JobsBar {
            bar,
            running: Mutex::new(Vec::new()),
        }
    }

    fn show_running(&self) {
        if let Ok(r) = self.running.lock() {
            self.bar
                .set_message(format!("running {}: {}", r.len(), r.join(", ")));
        }
    }

    fn println(&self, line: &str) {
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }
}

impl Default for JobsBar {
    fn default() -> Self {
        Self::new()
    }
}

impl pdt_lab::local::ExperimentObserver for JobsBar {
    fn planned(&self, total: usize, already_done: usize) {
        self.bar.set_length(total as u64);
        self.bar.set_position(already_done as u64);
        // The ETA is of this run's jobs, not of those an earlier run finished.
        self.bar.reset_eta();
    }

    fn started(&self, job: &pdt_lab::experiment::Node, _running: usize) {
        if let Ok(mut r) = self.running.lock() {
            r.push(job.id.clone());
        }
        self.show_running();
    }

    fn finished(
        &self,
        job: &pdt_lab::experiment::Node,
        outcome: &pdt_lab::local::Outcome,
        seconds: f64,
    ) {
        use pdt_lab::local::Outcome;
        if let Ok(mut r) = self.running.lock() {
            r.retain(|id| id != &job.id);
        }
        let line = match outcome {
            Outcome::Done => format!("done    {} ({seconds:.0} s)", job.id),
            Outcome::Failed(e) => format!("FAILED  {}: {e}", job.id),
            Outcome::Blocked(d) => format!("blocked {} ({d} failed)", job.id),
            Outcome::AlreadyDone | Outcome::Stopped => String::new(),
        };
        if !line.is_empty() {
            self.println(&line);
        }
        if matches!(
            outcome,
            Outcome::Done | Outcome::Failed(_) | Outcome::Blocked(_)
        ) {
            self.bar.inc(1);
        }
        self.show_running();
    }
}

impl Drop for JobsBar {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}
