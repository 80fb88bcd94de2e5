//! The local executor: a [`Plan`]'s jobs as `pdt job SPEC.json` processes on this machine,
//! `jobs` at a time, each in the plan's root, where its relative paths point.
//!
//! Each job runs in `runs/NAME/JOB-ID/`: `job.json` (the typed job), `command.txt` (the command
//! line that runs it again), `summary.json` (its result, renamed into place only when the
//! process succeeded), `stderr.log`, and on failure `error.txt` (its last line). A job with a
//! `summary.json` is done and is skipped by a later run; one whose checkpoint exists without it
//! was interrupted, and continues it (an experiment's jobs resume when their checkpoint is
//! there; checkpoints are written atomically, so a kill at any moment leaves the last one
//! whole). A failed job is recorded and the jobs that need it are blocked; the rest
//! go on. Processes keep a failure, a crash or a stray panic out of the experiment itself.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use pdt_data::Cancel;
use serde::Serialize;

use crate::error::{LabError, Result};
use crate::experiment::{Node, Plan, files};

/// How a job ended in this run.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case", tag = "outcome", content = "detail")]
pub enum Outcome {
    /// Finished by an earlier run.
    AlreadyDone,
    Done,
    Failed(String),
    /// A job it needs failed (named).
    Blocked(String),
    /// The run was stopped before it finished (or started).
    Stopped,
}

/// What the executor tells its front end.
pub trait ExperimentObserver: Sync {
    /// Before the first job: how many there are and how many an earlier run finished.
    fn planned(&self, _total: usize, _already_done: usize) {}
    fn started(&self, _job: &Node, _running: usize) {}
    fn finished(&self, _job: &Node, _outcome: &Outcome, _seconds: f64) {}
}

impl ExperimentObserver for () {}

/// A run's account.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    pub root: PathBuf,
    pub total: usize,
    pub already_done: usize,
    pub done: usize,
    pub failed: Vec<(String, String)>,
    pub blocked: Vec<String>,
    pub stopped: bool,
    pub seconds: f64,
}

impl RunSummary {
    /// Every job has its summary.
    pub fn complete(&self) -> bool {
        self.already_done + self.done == self.total
    }
}

/// A job's command line as a shell would take it (`launcher`: how `pdt` is started, the
/// binary's path or `python -m pdt`).
pub fn command_line(launcher: &[String], args: &[String]) -> String {
    launcher
        .iter()
        .chain(args)
        .cloned()
        .map(|a| {
            let plain = !a.is_empty()
                && a.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
            match plain {
                true => a,
                false => format!("'{}'", a.replace('\'', r"'\''")),
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// A job's output counts as its summary only when it reads as a job's result.
fn is_summary(path: &Path) -> bool {
    read_summary(path).is_ok()
}

/// Why `path` is not a job's result, if it is not.
fn read_summary(path: &Path) -> std::result::Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    serde_json::from_slice::<pdt_job::JobResult>(&bytes)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// Whether a job finished in an earlier run.
pub fn is_done(plan: &Plan, job: &Node) -> bool {
    finished(&plan.job_dir(job))
}

/// The executors' one rule: the job whose directory this is finished (its summary reads as a
/// job's result). pdt-py's Ray executor asks it too.
pub fn finished(job_dir: &Path) -> bool {
    is_summary(&job_dir.join(files::SUMMARY))
}

struct Running {
    child: Child,
    started: Instant,
    tmp: PathBuf,
}

/// Runs the plan's unfinished jobs, at most `jobs` at once, each started by `launcher` and its
/// job file's path (`launcher` runs `pdt job`: the binary's path and `job`, or
/// `python -m pdt job`).
/// Stops launching when `cancel` is set and asks the running processes to stop (SIGTERM):
/// each saves its checkpoint, and the next run resumes it.
pub fn run_local(
    plan: &Plan,
    launcher: &[String],
    jobs: usize,
    observer: &dyn ExperimentObserver,
    cancel: &Cancel,
) -> Result<RunSummary> {
    let started = Instant::now();
    plan.write_inputs()?;
    let lock_path = plan.root.join("lock");
    let lock = File::create(&lock_path).map_err(|e| LabError::io(&lock_path, e))?;
    if lock.try_lock().is_err() {
        return Err(LabError::Locked(plan.root.clone()));
    }
    let mut outcome: BTreeMap<&str, Outcome> = BTreeMap::new();
    for j in &plan.jobs {
        if is_done(plan, j) {
            outcome.insert(&j.id, Outcome::AlreadyDone);
        }
    }
    let already_done = outcome.len();
    observer.planned(plan.jobs.len(), already_done);
    let mut running: BTreeMap<&str, Running> = BTreeMap::new();
    let mut told_to_stop = false;
    loop {
        if cancel.is_cancelled() && !told_to_stop {
            // A terminal's Ctrl-C reaches the jobs too (one process group); a SIGTERM sent to
            // this process alone is passed on. Each job saves its checkpoint and ends; the
            // next run resumes it.
            for r in running.values() {
                terminate(&r.child);
            }
            told_to_stop = true;
        }
        // Collect what ended.
        let ended: Vec<&str> = running
            .iter_mut()
            .filter_map(|(id, r)| matches!(r.child.try_wait(), Ok(Some(_)) | Err(_)).then_some(*id))
            .collect();
        for id in ended {
            let Some(mut r) = running.remove(id) else {
                continue;
            };
            let job = plan
                .jobs
                .iter()
                .find(|j| j.id == id)
                .expect("a running job is planned");
            let status = r
                .child
                .wait()
                .map_err(|e| LabError::io(&plan.job_dir(job), e))?;
            let o = finish(plan, job, status.success(), cancel.is_cancelled(), &r.tmp);
            observer.finished(job, &o, r.started.elapsed().as_secs_f64());
            outcome.insert(id, o);
        }
        // Block what cannot run; launch what can.
        let mut progressed = false;
        for job in &plan.jobs {
            if outcome.contains_key(job.id.as_str()) || running.contains_key(job.id.as_str()) {
                continue;
            }
            if cancel.is_cancelled() {
                outcome.insert(&job.id, Outcome::Stopped);
                continue;
            }
            let failed_dep = job.deps.iter().find(|d| {
                matches!(
                    outcome.get(d.as_str()),
                    Some(Outcome::Failed(_) | Outcome::Blocked(_) | Outcome::Stopped)
                )
            });
            if let Some(d) = failed_dep {
                let o = Outcome::Blocked(d.clone());
                observer.finished(job, &o, 0.0);
                outcome.insert(&job.id, o);
                progressed = true;
                continue;
            }
            let ready = job.deps.iter().all(|d| {
                matches!(
                    outcome.get(d.as_str()),
                    Some(Outcome::Done | Outcome::AlreadyDone)
                )
            });
            if ready && running.len() < jobs.max(1) {
                match spawn(plan, job, launcher) {
                    Ok(r) => {
                        running.insert(&job.id, r);
                        observer.started(job, running.len());
                    }
                    Err(e) => {
                        let o = Outcome::Failed(e.to_string());
                        observer.finished(job, &o, 0.0);
                        outcome.insert(&job.id, o);
                    }
                }
                progressed = true;
            }
        }
        if running.is_empty() && !progressed {
            // Everything has an outcome (a job left without one could never become ready).
            for job in &plan.jobs {
                outcome.entry(&job.id).or_insert(Outcome::Stopped);
            }
            break;
        }
        if !progressed {
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    drop(lock);
    let count = |f: &dyn Fn(&Outcome) -> bool| outcome.values().filter(|o| f(o)).count();
    Ok(RunSummary {
        root: plan.root.clone(),
        total: plan.jobs.len(),
        already_done,
        done: count(&|o| *o == Outcome::Done),
        failed: outcome
            .iter()
            .filter_map(|(id, o)| match o {
                Outcome::Failed(e) => Some((id.to_string(), e.clone())),
                _ => None,
            })
            .collect(),
        blocked: outcome
            .iter()
            .filter(|(_, o)| matches!(o, Outcome::Blocked(_)))
            .map(|(id, _)| id.to_string())
            .collect(),
        stopped: count(&|o| *o == Outcome::Stopped) > 0,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// A job's command line, as `command.txt` keeps it: run from the plan's root.
pub fn command_of(plan: &Plan, launcher: &[String], node: &Node) -> String {
    command_in(&plan.root, launcher, &node.id)
}

/// [`command_of`] for the job `id` of the plan under `root`.
pub fn command_in(root: &Path, launcher: &[String], id: &str) -> String {
    let spec = Path::new(id).join(files::JOB).display().to_string();
    let root = root.display().to_string();
    format!(
        "cd {} && {}",
        command_line(&[], &[root]),
        command_line(launcher, &[spec])
    )
}

fn spawn(plan: &Plan, node: &Node, launcher: &[String]) -> Result<Running> {
    let (program, prefix) = launcher
        .split_first()
        .ok_or_else(|| LabError::io(&plan.root, "no program to start jobs with"))?;
    let dir = plan.job_dir(node);
    std::fs::create_dir_all(&dir).map_err(|e| LabError::io(&dir, e))?;
    let _ = std::fs::remove_file(dir.join(files::ERROR));
    let spec = dir.join(files::JOB);
    let json = serde_json::to_vec_pretty(&node.job).map_err(|e| LabError::io(&spec, e))?;
    pdt_data::write_atomic(&spec, &json)?;
    let command = command_of(plan, launcher, node) + "\n";
    pdt_data::write_atomic(&dir.join(files::COMMAND), command.as_bytes())?;
    let tmp = dir.join(format!("{}.partial", files::SUMMARY));
    let stdout = File::create(&tmp).map_err(|e| LabError::io(&tmp, e))?;
    let log = dir.join(files::STDERR);
    let stderr = File::create(&log).map_err(|e| LabError::io(&log, e))?;
    let child = Command::new(program)
        .args(prefix)
        .arg(Path::new(&node.id).join(files::JOB))
        .current_dir(&plan.root)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr)
        .spawn()
        .map_err(|e| LabError::io(Path::new(program), format!("cannot start: {e}")))?;
    Ok(Running {
        child,
        started: Instant::now(),
        tmp,
    })
}

/// Asks a job to save and end, as a SIGTERM from outside would.
fn terminate(child: &Child) {
    #[cfg(unix)]
    if let Ok(pid) = i32::try_from(child.id()) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGTERM,
        );
    }
    #[cfg(not(unix))]
    let _ = child;
}

/// Renames a successful job's output into place, or records its error line.
/// A job that ended: done when it succeeded and printed its result; stopped when the
/// experiment was told to stop (whatever it managed to print first: the next run resumes it);
/// failed otherwise, with the reason in `error.txt`.
fn finish(plan: &Plan, job: &Node, success: bool, cancelled: bool, tmp: &Path) -> Outcome {
    let dir = plan.job_dir(job);
    let summary = dir.join(files::SUMMARY);
    let printed = read_summary(tmp);
    if success && printed.is_ok() && pdt_data::durable::place(tmp, &summary).is_ok() {
        return Outcome::Done;
    }
    let _ = std::fs::remove_file(tmp);
    if cancelled {
        return Outcome::Stopped;
    }
    let line = match (success, printed) {
        // Its own last line says nothing of this: say what stdout held.
        (true, Err(why)) => format!("exited 0 but printed no job result on stdout ({why})"),
        _ => {
            let log = std::fs::read_to_string(dir.join(files::STDERR)).unwrap_or_default();
            log.lines()
                .rev()
                .map(|l| l.rsplit('\r').next().unwrap_or(l).trim())
                .find(|l| !l.is_empty())
                .unwrap_or("exited without a message")
                .to_string()
        }
    };
    let _ = std::fs::write(dir.join(files::ERROR), format!("{line}\n"));
    Outcome::Failed(line)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::{Experiment, ExperimentFile};

    #[test]
    fn a_job_without_its_result_is_stopped_when_told_to_stop_else_failed_saying_why() {
        let text = "datasets = [\"pdt/hopper-medium-v0\"]\nmethods = [\"dt\"]\nlabels = [10]";
        let f: ExperimentFile = toml::from_str(text).expect("a file");
        let x = Experiment::check(f, "t", Path::new(".")).expect("valid");
        let root = tempfile::tempdir().expect("a directory");
        let plan = x.plan(root.path(), 1).expect("a plan");
        let job = plan
            .jobs
            .iter()
            .find(|j| j.cell.is_some())
            .expect("a scored job");
        let dir = plan.job_dir(job);
        std::fs::create_dir_all(&dir).expect("its directory");
        let out = root.path().join("stdout.json");
        let cut = |o: &Path| std::fs::write(o, b"{\"job\": \"dt\", \"steps\":").expect("written");
        // Exited 0 as it was told to stop, before its whole result was out: resumed next run.
        cut(&out);
        assert_eq!(finish(&plan, job, true, true, &out), Outcome::Stopped);
        assert!(!dir.join(files::ERROR).exists() && !out.exists());
        cut(&out);
        let Outcome::Failed(why) = finish(&plan, job, true, false, &out) else {
            panic!("not failed")
        };
        assert!(
            why.starts_with("exited 0 but printed no job result"),
            "{why}"
        );
        std::fs::write(dir.join(files::STDERR), "epoch 2: fine\nerror: disk full\n").expect("log");
        let Outcome::Failed(why) = finish(&plan, job, false, false, &out) else {
            panic!("not failed")
        };
        assert_eq!(why, "error: disk full");
        let error = std::fs::read_to_string(dir.join(files::ERROR)).expect("error.txt");
        assert_eq!(error, "error: disk full\n");
    }
}
