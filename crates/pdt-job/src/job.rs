//! A run as a typed value: [`Job`] says everything one run needs (its data, its whole config,
//! where it writes, the protocol that scores it), [`execute`] runs it in this process, and a
//! [`JobResult`] comes back. The CLI parses its flags into one, Python its keyword arguments,
//! an experiment's plan holds them, the local executor hands them to `pdt job SPEC.json` and
//! the Ray executor ships them to its workers as they are.
//!
//! Front ends describe a training run with a [`TrainRequest`] (what the user said: a config
//! file, settings by field name, the protocol's numbers) and [`TrainRequest::job`] applies the
//! one rule that turns it into a job: defaults, then the file, then the settings; epochs fix
//! the run's length; fine-tuning keeps the pre-trained model and refuses a config that asks
//! for another.
//!
//! A job's relative paths are relative to the directory it runs in: an experiment's jobs name
//! their files under the experiment's directory this way, so that a job means the same on any
//! machine.

use std::path::{Path, PathBuf};

use pdt_collect::registry::{self, BuildObserver, BuildOptions, BuildReport, Entry};
use pdt_data::{Cancel, Dataset, RewardFreeDataset};
use pdt_eval::{EvalReport, EvalRequest, Policy};
use pdt_model::{DeviceChoice, Kind};
use pdt_rl::{RlConfig, RlSummary};
use pdt_train::{Checkpoint, ModelSection, Observer, RunOptions, Summary, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::error::{JobError, Result};
use crate::protocol::{EpochEval, EpochScore, Score, plan_steps, score_of};

/// One run of pdt.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "job", rename_all = "kebab-case")]
pub enum Job {
    /// A registry dataset, collected in MuJoCo and converted (`pdt datasets build`).
    Build(BuildJob),
    /// Reward-free pre-training.
    Pretrain(TrainJob),
    /// PDT's fine-tuning of a pre-trained checkpoint ([`TrainJob::checkpoint`]).
    Finetune(TrainJob),
    /// The Decision Transformer from scratch on the labelled subset.
    Dt(TrainJob),
    /// Behavioural cloning on the whole reward-free pool.
    Bc(TrainJob),
    Cql(RlJob),
    /// CQL on the labelled subset while the actor imitates the pool ([`RlJob::pool`]).
    CqlBc(RlJob),
    /// Rollouts of a checkpoint in MuJoCo.
    Eval(EvalJob),
}

/// A transformer run: pre-training, fine-tuning, DT or BC.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainJob {
    /// A pdt dataset directory, or a registry name.
    pub data: PathBuf,
    /// Fine-tuning's pre-trained checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<PathBuf>,
    /// The whole config; a fine-tuning's model is its checkpoint's.
    pub config: TrainConfig,
    pub output: Output,
    #[serde(default)]
    pub protocol: Protocol,
    #[serde(default)]
    pub device: DeviceChoice,
}

/// A TD-learning run: CQL or CQL+BC.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlJob {
    /// The dataset whose labelled trajectories the critics learn from.
    pub data: PathBuf,
    /// CQL+BC's reward-free pool (default: `data`'s own, read without rewards).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pool: Option<PathBuf>,
    pub config: RlConfig,
    pub output: Output,
    #[serde(default)]
    pub protocol: Protocol,
    #[serde(default)]
    pub device: DeviceChoice,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalJob {
    pub checkpoint: PathBuf,
    pub request: EvalRequest,
    /// Episode i resets with seed + i.
    #[serde(default)]
    pub seed: u64,
    /// Compute threads (0: every core).
    #[serde(default)]
    pub threads: usize,
    /// Every step, written to this MCAP file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
}

impl EvalJob {
    /// An evaluation of keyword arguments: `checkpoint`, `seed`, `threads`, `record`, and the
    /// request's fields (`episodes`, `env`, `mode`, `target_return`, ...).
    pub fn from_keywords(keywords: serde_json::Map<String, serde_json::Value>) -> Result<Self> {
        from_keywords(keywords, "request")
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildJob {
    /// A registry name (`pdt datasets list`).
    pub dataset: String,
    /// Compute threads (0: every core).
    #[serde(default)]
    pub threads: usize,
}

/// Where a training run writes, and whether it continues.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// The checkpoint (`.mpk`).
    pub out: PathBuf,
    /// `metrics.jsonl` and `config.toml` (default: `out` with the extension `.run`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_dir: Option<PathBuf>,
    /// Continue the checkpoint if there is one (checked once the run holds its directory, so
    /// that a run started beside another sees what that one wrote). An experiment's jobs all
    /// do: the next run of the experiment continues them wherever a stop left them.
    #[serde(default)]
    pub resume: bool,
    /// Replace an existing checkpoint (without `resume`).
    #[serde(default)]
    pub force: bool,
}

/// The paper's protocol (4.1.2) for a scored run: evaluate after every epoch, score the last
/// five.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// The epochs; the run is `count` x `steps` long. Without them, one evaluation at the end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<Epochs>,
    /// Each evaluation; `episodes` 0 evaluates nothing.
    pub eval: EvalRequest,
    /// Epoch `e`'s episodes start from [`epoch_seed`](crate::protocol::epoch_seed)`(seed, e)`;
    /// absent, `seed` is the training seed. An experiment gives every method of a seed the same
    /// one, apart from their training seeds, so that its paired tests compare the same
    /// evaluation starts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Epochs {
    pub count: u64,
    pub steps: u64,
}

impl Default for Protocol {
    fn default() -> Self {
        Protocol {
            epochs: None,
            eval: EvalRequest {
                episodes: 0,
                ..EvalRequest::default()
            },
            seed: None,
        }
    }
}

impl Protocol {
    fn scored(&self) -> bool {
        self.eval.episodes > 0 || self.epochs.is_some()
    }

    /// The run's options: `output`, evaluated at each epoch's end when episodes are asked for.
    fn run_options(&self, output: &Output, steps: &mut u64, cancel: &Cancel) -> Result<RunOptions> {
        let mut opts = RunOptions::new(&output.out);
        if let Some(dir) = &output.run_dir {
            opts.run_dir = dir.clone();
        }
        opts.resume = output.resume;
        opts.force = output.force;
        opts.cancel = cancel.clone();
        let epochs = self.epochs.map(|e| (e.count, e.steps));
        plan_steps(steps, &mut opts, self.eval.episodes, epochs, None)?;
        Ok(opts)
    }
}

impl Job {
    /// The name the CLI and the JSON give it (`finetune`, `cql-bc`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Job::Build(_) => "build",
            Job::Pretrain(_) => "pretrain",
            Job::Finetune(_) => "finetune",
            Job::Dt(_) => "dt",
            Job::Bc(_) => "bc",
            Job::Cql(_) => "cql",
            Job::CqlBc(_) => "cql-bc",
            Job::Eval(_) => "eval",
        }
    }

    /// Compute threads it asks for (0: every core); a front end sizes its pool by it.
    pub fn threads(&self) -> usize {
        match self {
            Job::Build(b) => b.threads,
            Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) | Job::Bc(t) => t.config.train.threads,
            Job::Cql(r) | Job::CqlBc(r) => r.config.train.threads,
            Job::Eval(e) => e.threads,
        }
    }

    /// The checkpoint a training job writes.
    pub fn checkpoint_out(&self) -> Option<&Path> {
        match self {
            Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) | Job::Bc(t) => Some(&t.output.out),
            Job::Cql(r) | Job::CqlBc(r) => Some(&r.output.out),
            Job::Build(_) | Job::Eval(_) => None,
        }
    }

    /// A training job's protocol (every training job has one; pre-training's scores nothing).
    pub fn protocol(&self) -> Option<&Protocol> {
        match self {
            Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) | Job::Bc(t) => Some(&t.protocol),
            Job::Cql(r) | Job::CqlBc(r) => Some(&r.protocol),
            Job::Build(_) | Job::Eval(_) => None,
        }
    }

    /// The same job with its relative paths taken from `root` (a registry name stays a name).
    pub fn under(&self, root: &Path) -> Job {
        let at = |p: &PathBuf| match p.is_relative() {
            true => root.join(p),
            false => p.clone(),
        };
        let data = |p: &PathBuf| match registry::find(&p.to_string_lossy()) {
            Ok(Some(_)) => p.clone(),
            _ => at(p),
        };
        let output = |o: &Output| Output {
            out: at(&o.out),
            run_dir: o.run_dir.as_ref().map(at),
            ..o.clone()
        };
        let train = |t: &TrainJob| TrainJob {
            data: data(&t.data),
            checkpoint: t.checkpoint.as_ref().map(at),
            output: output(&t.output),
            ..t.clone()
        };
        let rl = |r: &RlJob| RlJob {
            data: data(&r.data),
            pool: r.pool.as_ref().map(data),
            output: output(&r.output),
            ..r.clone()
        };
        match self {
            Job::Build(b) => Job::Build(b.clone()),
            Job::Pretrain(t) => Job::Pretrain(train(t)),
            Job::Finetune(t) => Job::Finetune(train(t)),
            Job::Dt(t) => Job::Dt(train(t)),
            Job::Bc(t) => Job::Bc(train(t)),
            Job::Cql(r) => Job::Cql(rl(r)),
            Job::CqlBc(r) => Job::CqlBc(rl(r)),
            Job::Eval(e) => Job::Eval(EvalJob {
                checkpoint: at(&e.checkpoint),
                record: e.record.as_ref().map(at),
                ..e.clone()
            }),
        }
    }

    /// Reads a job file (`pdt job SPEC.json`).
    pub fn read(path: &Path) -> Result<Job> {
        let bad = |detail: String| JobError::Spec {
            path: path.to_path_buf(),
            detail,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))
    }
}

// ---------------------------------------------------------------------------------------------
// The one rule: what a front end was told, made into a job.

/// Which training job a [`TrainRequest`] makes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainKind {
    Pretrain,
    Finetune,
    Dt,
    Bc,
    Cql,
    CqlBc,
}

/// A training run as a user describes it, the CLI's flags and Python's keyword arguments
/// alike: settings by the config's field names (`lr`, `steps`, `model.n_layer`, ...), a config
/// file under them, and the protocol's numbers.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainRequest {
    pub data: PathBuf,
    pub out: PathBuf,
    /// Fine-tuning's pre-trained checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// CQL+BC's pool.
    pub pool: Option<PathBuf>,
    /// A TOML file with any of the config's fields, applied over the defaults.
    pub config: Option<PathBuf>,
    /// Sections as a config file holds them (an experiment's `[model]`, `[train]`, ...),
    /// applied over the file.
    pub sections: Option<toml::Table>,
    /// Fields by name, applied over the file (`field` or `section.field`).
    pub settings: serde_json::Map<String, serde_json::Value>,
    pub run_dir: Option<PathBuf>,
    pub resume: bool,
    pub force: bool,
    /// Rollouts after each epoch (0: none).
    pub eval_episodes: usize,
    pub epochs: Option<u64>,
    pub steps_per_epoch: Option<u64>,
    /// The evaluation's choices (its `episodes` is `eval_episodes`).
    pub env: Option<String>,
    pub mode: Option<pdt_eval::ModeChoice>,
    pub target_return: Option<pdt_model::DtTarget>,
    pub rtg_samples: Option<usize>,
    pub max_steps: Option<usize>,
    /// The evaluations' seed (the training seed when absent).
    pub eval_seed: Option<u64>,
    pub device: DeviceChoice,
}

/// Splits keyword arguments (Python's) into the fields of `T` and the rest, which go into
/// `rest_key` (a request's settings, an evaluation's request); `null`s are left out.
fn from_keywords<T: Default + Serialize + serde::de::DeserializeOwned>(
    keywords: serde_json::Map<String, serde_json::Value>,
    rest_key: &str,
) -> Result<T> {
    let fields = serde_json::to_value(T::default()).unwrap_or_default();
    let mut own = serde_json::Map::new();
    let mut rest = serde_json::Map::new();
    for (k, v) in keywords.into_iter().filter(|(_, v)| !v.is_null()) {
        match k != rest_key && fields.get(&k).is_some() {
            true => own.insert(k, v),
            false => rest.insert(k, v),
        };
    }
    own.insert(rest_key.into(), rest.into());
    serde_json::from_value(own.into()).map_err(|e| JobError::Request(e.to_string()))
}

impl TrainRequest {
    /// A request of keyword arguments: the request's own fields by name (`data`, `out`,
    /// `eval_episodes`, `target_return`, ...), every other one a setting (`lr`, `n_layer`,
    /// `trajectories`, ...).
    pub fn from_keywords(keywords: serde_json::Map<String, serde_json::Value>) -> Result<Self> {
        from_keywords(keywords, "settings")
    }

    /// The job: default config, then the file, then the settings, each refused by name where
    /// no run can use it; epochs x steps per epoch is the run's length (a `steps` setting
    /// that disagrees is refused); `threads` 0 becomes this machine's cores, so the config
    /// records the count results depend on. Fine-tuning starts from the checkpoint's model,
    /// and a file or a setting that asks for another shape is refused.
    pub fn job(&self, kind: TrainKind) -> Result<Job> {
        let pre = match &self.checkpoint {
            Some(path) => Some(Checkpoint::read(path)?.config().model.clone()),
            None => None,
        };
        self.job_from(kind, pre.as_ref())
    }

    /// [`TrainRequest::job`] with the pre-trained model given rather than read from the
    /// checkpoint: an experiment plans its fine-tunings before their pre-training has run.
    pub fn job_from(&self, kind: TrainKind, pre_model: Option<&ModelSection>) -> Result<Job> {
        let refuse = |why: &str| Err(JobError::Request(why.into()));
        match (kind, &self.checkpoint, &self.pool) {
            (TrainKind::Finetune, None, _) => {
                return refuse("fine-tuning needs the pre-trained checkpoint");
            }
            (TrainKind::Finetune, Some(_), _) => {}
            (_, Some(_), _) => {
                return refuse(
                    "only fine-tuning starts from a checkpoint (resume continues a run)",
                );
            }
            (TrainKind::CqlBc, _, _) | (_, _, None) => {}
            (_, _, Some(_)) => return refuse("only cql-bc imitates a pool"),
        }
        if self.epochs.is_some() != self.steps_per_epoch.is_some() {
            return refuse("epochs and steps per epoch go together");
        }
        if kind == TrainKind::Pretrain && (self.eval_episodes > 0 || self.epochs.is_some()) {
            return refuse(
                "evaluation episodes and epochs belong to the scored runs (finetune, dt, bc, \
                 cql, cql-bc: the paper's protocol), not to pre-training",
            );
        }
        let protocol = Protocol {
            epochs: self
                .epochs
                .zip(self.steps_per_epoch)
                .map(|(count, steps)| Epochs { count, steps }),
            eval: EvalRequest {
                env: self.env.clone(),
                mode: self.mode,
                target_return: self.target_return,
                rtg_samples: self.rtg_samples.unwrap_or(pdt_eval::DEFAULT_RTG_SAMPLES),
                max_steps: self.max_steps,
                episodes: self.eval_episodes,
            },
            seed: self.eval_seed,
        };
        let output = Output {
            out: self.out.clone(),
            run_dir: self.run_dir.clone(),
            resume: self.resume,
            force: self.force,
        };
        let given = ["steps", "train.steps"]
            .iter()
            .any(|k| self.settings.contains_key(*k));
        let shared = (protocol, output, given);
        match kind {
            TrainKind::Pretrain => self.transformer(Job::Pretrain, None, shared),
            TrainKind::Finetune => self.transformer(Job::Finetune, pre_model, shared),
            TrainKind::Dt => self.transformer(Job::Dt, None, shared),
            TrainKind::Bc => self.transformer(Job::Bc, None, shared),
            TrainKind::Cql => self.rl(Job::Cql, None, shared),
            TrainKind::CqlBc => {
                let pool = self.pool.clone().unwrap_or(self.data.clone());
                self.rl(Job::CqlBc, Some(pool), shared)
            }
        }
    }

    /// A transformer job, `wrap`ped as its kind; `pre_model` is fine-tuning's.
    fn transformer(
        &self,
        wrap: fn(TrainJob) -> Job,
        pre_model: Option<&ModelSection>,
        (protocol, output, steps_given): (Protocol, Output, bool),
    ) -> Result<Job> {
        let mut config = TrainConfig::default();
        let pre = self.checkpoint.as_deref().zip(pre_model);
        if let Some((_, model)) = pre {
            config.model = model.clone();
        }
        self.configure(&mut config, |c, k, v| c.set(k, v))?;
        if let Some((path, model)) = pre {
            keeps_the_model(&config.model, model, path)?;
        }
        let given = steps_given.then_some(config.train.steps);
        let epochs = protocol.epochs.map(|e| (e.count, e.steps));
        let mut dry = RunOptions::new(&self.out);
        crate::protocol::plan_epochs(&mut config, &mut dry, self.eval_episodes, epochs, given)?;
        config.train.threads = pdt_train::thread_count(config.train.threads);
        config.validate()?;
        Ok(wrap(TrainJob {
            data: self.data.clone(),
            checkpoint: self.checkpoint.clone(),
            config,
            output,
            protocol,
            device: self.device,
        }))
    }

    /// A TD-learning job, `wrap`ped as its kind.
    fn rl(
        &self,
        wrap: fn(RlJob) -> Job,
        pool: Option<PathBuf>,
        (protocol, output, steps_given): (Protocol, Output, bool),
    ) -> Result<Job> {
        let mut config = RlConfig::default();
        self.configure(&mut config, |c, k, v| c.set(k, v))?;
        let given = steps_given.then_some(config.train.steps);
        let epochs = protocol.epochs.map(|e| (e.count, e.steps));
        let mut dry = RunOptions::new(&self.out);
        let steps = &mut config.train.steps;
        plan_steps(steps, &mut dry, self.eval_episodes, epochs, given)?;
        config.train.threads = pdt_train::thread_count(config.train.threads);
        config.validate()?;
        Ok(wrap(RlJob {
            data: self.data.clone(),
            pool,
            config,
            output,
            protocol,
            device: self.device,
        }))
    }
}

impl TrainRequest {
    /// The file, then the sections, then the settings, over `config`.
    fn configure<C: Serialize + serde::de::DeserializeOwned>(
        &self,
        config: &mut C,
        set: impl Fn(&mut C, &str, serde_json::Value) -> pdt_train::Result<()>,
    ) -> Result<()> {
        if let Some(path) = &self.config {
            pdt_train::overlay_toml(config, path)?;
        }
        if let Some(doc) = &self.sections {
            pdt_train::overlay(config, doc)?;
        }
        for (key, value) in &self.settings {
            set(config, key, value.clone())?;
        }
        Ok(())
    }
}

/// Fine-tuning keeps the pre-trained model: the first field a config changed is refused.
fn keeps_the_model(asked: &ModelSection, has: &ModelSection, path: &Path) -> Result<()> {
    let asked = serde_json::to_value(asked).unwrap_or_default();
    let has = serde_json::to_value(has).unwrap_or_default();
    let fields = asked.as_object().into_iter().flatten();
    for (field, a) in fields {
        let h = has.get(field).unwrap_or(&serde_json::Value::Null);
        if a != h {
            return Err(JobError::Request(format!(
                "model.{field}={a}: fine-tuning keeps the model of {} (model.{field}={h})",
                path.display()
            )));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Running a job.

/// What a front end shows of a running job: bars, lines, and the stop request.
pub trait Front: Sync {
    /// A training run of `kind` starts: what watches its steps (a progress bar).
    fn training(&self, kind: Kind) -> Box<dyn Watch + '_>;
    /// Rollouts start: what receives (episodes done, episodes running).
    fn evaluating(&self, episodes: usize) -> Box<dyn Fn(usize, usize) + Sync + '_>;
    /// A dataset build starts: what watches its collection and conversion.
    fn building(&self, entry: &Entry) -> Box<dyn BuildObserver + '_>;
    /// Set when the user asks to stop; every job polls it, saves what resuming needs, and
    /// ends.
    fn cancel(&self) -> Cancel;
}

/// A training run's watcher: the steps, and a line for the user (each epoch's score).
pub trait Watch: Observer<EpochScore> {
    fn note(&self, _line: &str) {}
}

/// A watcher that shows nothing.
pub struct Silent;

impl Observer<EpochScore> for Silent {}

impl Watch for Silent {}

/// Nothing shown; never cancelled (tests, scripts).
pub struct Quiet;

impl Front for Quiet {
    fn training(&self, _kind: Kind) -> Box<dyn Watch + '_> {
        Box::new(Silent)
    }

    fn evaluating(&self, _episodes: usize) -> Box<dyn Fn(usize, usize) + Sync + '_> {
        Box::new(|_, _| ())
    }

    fn building(&self, _entry: &Entry) -> Box<dyn BuildObserver + '_> {
        Box::new(())
    }

    fn cancel(&self) -> Cancel {
        Cancel::default()
    }
}

/// A transformer run's summary, with the protocol's score when epochs were evaluated: what
/// `pdt pretrain|finetune|train dt|bc --json` prints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    #[serde(flatten)]
    pub summary: Summary<EpochScore>,
    pub action_loss_grew: bool,
    pub action_loss_warning: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<Score>,
}

/// A TD-learning run's summary with the protocol's score: `pdt train cql|cql-bc --json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RlReport {
    #[serde(flatten)]
    pub summary: RlSummary<EpochScore>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<Score>,
}

/// What a job gives back; its JSON is the CLI's `--json` output and an experiment's
/// `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum JobResult {
    Train(TrainReport),
    Rl(RlReport),
    Eval(EvalReport),
    Build(BuildReport),
}

impl JobResult {
    /// The protocol's score, for the runs that have one.
    pub fn score(&self) -> Option<&Score> {
        match self {
            JobResult::Train(t) => t.score.as_ref(),
            JobResult::Rl(r) => r.score.as_ref(),
            JobResult::Eval(_) | JobResult::Build(_) => None,
        }
    }
}

impl TrainReport {
    pub fn of(summary: Summary<EpochScore>) -> TrainReport {
        TrainReport {
            action_loss_grew: summary.action_loss_grew(),
            action_loss_warning: summary.action_loss_warning(),
            score: score_of(&summary.epochs),
            summary,
        }
    }
}

/// Runs `job` in this process, on the calling thread's pool (a front end sizes it by
/// [`Job::threads`]); `front` shows its progress and carries the stop request.
pub fn execute(job: &Job, front: &dyn Front) -> Result<JobResult> {
    let cancel = front.cancel();
    match job {
        Job::Build(b) => build(b, front, &cancel),
        Job::Eval(e) => eval(e, front, &cancel),
        Job::Pretrain(t) | Job::Bc(t) | Job::Finetune(t) | Job::Dt(t) => {
            let mut cfg = t.config.clone();
            let opts = t
                .protocol
                .run_options(&t.output, &mut cfg.train.steps, &cancel)?;
            let device = t.device.device(true)?;
            let data = registry::resolve(&t.data)?;
            let kind = match job {
                Job::Pretrain(_) => Kind::Pretrain,
                Job::Bc(_) => Kind::Bc,
                Job::Finetune(_) => Kind::Finetune,
                _ => Kind::Dt,
            };
            let seed = cfg.train.seed;
            let summary = observed(front, kind, &t.protocol, &t.output.out, seed, |observer| {
                Ok(match kind {
                    Kind::Pretrain | Kind::Bc => {
                        let pool = RewardFreeDataset::open(&data)?;
                        pdt_train::pretrain(&pool, &cfg, kind, &opts, &device, observer)?
                    }
                    _ => {
                        let labelled = Dataset::open(&data)?;
                        let pre = t
                            .checkpoint
                            .as_ref()
                            .map(|p| Checkpoint::read(p))
                            .transpose()?;
                        let init = pre.as_ref().zip(t.checkpoint.as_deref());
                        pdt_train::finetune(&labelled, init, &cfg, &opts, &device, observer)?
                    }
                })
            })?;
            Ok(JobResult::Train(TrainReport::of(summary)))
        }
        Job::Cql(r) | Job::CqlBc(r) => {
            let mut cfg = r.config.clone();
            let opts = r
                .protocol
                .run_options(&r.output, &mut cfg.train.steps, &cancel)?;
            let device = r.device.device(true)?;
            let labelled = Dataset::open(&registry::resolve(&r.data)?)?;
            // The pool is opened reward-free: no reward of it is ever decoded.
            let pool = match &r.pool {
                Some(p) => Some(RewardFreeDataset::open(&registry::resolve(p)?)?),
                None => None,
            };
            let kind = if pool.is_some() {
                Kind::CqlBc
            } else {
                Kind::Cql
            };
            let seed = cfg.train.seed;
            let summary = observed(front, kind, &r.protocol, &r.output.out, seed, |observer| {
                Ok(pdt_rl::train(
                    &labelled,
                    pool.as_ref(),
                    &cfg,
                    &opts,
                    &device,
                    observer,
                )?)
            })?;
            Ok(JobResult::Rl(RlReport {
                score: score_of(&summary.epochs),
                summary,
            }))
        }
    }
}

/// Runs `train` watched by the front end's watcher for `kind`, and, when the run is scored,
/// by the protocol over it: each epoch evaluated from the protocol's seed (the run's training
/// seed `train_seed` when it has none), its line shown above the bar. Every trainer's run is
/// observed this one way.
fn observed<T>(
    front: &dyn Front,
    kind: Kind,
    protocol: &Protocol,
    out: &Path,
    train_seed: u64,
    train: impl FnOnce(&dyn Observer<EpochScore>) -> Result<T>,
) -> Result<T> {
    let watch = front.training(kind);
    if !protocol.scored() {
        return train(&*watch);
    }
    let note = |line: &str| watch.note(line);
    train(&EpochEval {
        inner: &*watch,
        request: &protocol.eval,
        out,
        seed: protocol.seed.unwrap_or(train_seed),
        report: &note,
    })
}

fn eval(e: &EvalJob, front: &dyn Front, cancel: &Cancel) -> Result<JobResult> {
    let policy = Policy::read(&e.checkpoint)?;
    let progress = front.evaluating(e.request.episodes);
    let (summary, ev) = e.request.run(
        &policy,
        e.seed,
        e.record.is_some(),
        &e.checkpoint,
        &*progress,
        cancel,
    )?;
    drop(progress);
    if let Some(path) = &e.record {
        pdt_eval::write_recording(path, &summary.env, &ev.steps)?;
    }
    Ok(JobResult::Eval(EvalReport {
        summary,
        checkpoint: e.checkpoint.clone(),
        seed: e.seed,
        record: e.record.clone(),
    }))
}

fn build(b: &BuildJob, front: &dyn Front, cancel: &Cancel) -> Result<JobResult> {
    let entry = registry::get(&b.dataset)?;
    let opts = BuildOptions {
        root: registry::datasets_dir(),
        policy_cache: pdt_collect::default_cache_dir(),
        transitions: None,
        force: false,
        cancel: cancel.clone(),
    };
    let observer = front.building(entry);
    let report = registry::build_all(&[entry], &opts, 1, &*observer)
        .pop()
        .ok_or_else(|| JobError::Request(format!("{}: nothing was built", b.dataset)))??;
    Ok(JobResult::Build(report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keywords(v: serde_json::Value) -> serde_json::Map<String, serde_json::Value> {
        v.as_object().cloned().unwrap()
    }

    fn request() -> TrainRequest {
        TrainRequest::from_keywords(keywords(serde_json::json!({
            "data": "d", "out": "o.mpk", "lr": 3e-4, "trajectories": 10, "steps": null,
            "eval_episodes": 4, "epochs": 3, "steps_per_epoch": 7, "rtg_samples": 5,
            "target_return": "chen", "threads": 1,
        })))
        .unwrap()
    }

    #[test]
    fn keywords_split_into_the_request_and_settings_by_name() {
        let r = request();
        assert_eq!(
            (r.eval_episodes, r.epochs, r.rtg_samples),
            (4, Some(3), Some(5))
        );
        assert_eq!(r.target_return, Some(pdt_model::DtTarget::Chen));
        let mut names: Vec<&str> = r.settings.keys().map(String::as_str).collect();
        names.sort_unstable();
        assert_eq!(
            names,
            ["lr", "threads", "trajectories"],
            "nulls are left out"
        );
        let Job::Dt(t) = r.job(TrainKind::Dt).unwrap() else {
            panic!()
        };
        assert_eq!(t.config.train.lr, 3e-4);
        assert_eq!(t.config.train.steps, 21, "epochs x steps per epoch");
        assert_eq!(t.protocol.eval.episodes, 4);
        // Unknown names are refused by the config, naming the known ones.
        let mut bad = request();
        bad.settings.insert("lrr".into(), 1.into());
        let e = bad.job(TrainKind::Dt).unwrap_err().to_string();
        assert!(e.contains("lrr") && e.contains("warmup_steps"), "{e}");
        // Evaluation keywords land in the request.
        let e = EvalJob::from_keywords(keywords(serde_json::json!({
            "checkpoint": "c.mpk", "episodes": 3, "mode": "dt", "seed": 2,
        })))
        .unwrap();
        assert_eq!(
            (e.request.episodes, e.request.mode, e.seed),
            (3, Some(pdt_eval::ModeChoice::Dt), 2)
        );
        let e = EvalJob::from_keywords(keywords(
            serde_json::json!({"checkpoint": "c", "epsiodes": 3}),
        ));
        assert!(e.unwrap_err().to_string().contains("epsiodes"));
    }

    #[test]
    fn the_rule_refuses_what_no_run_of_the_kind_can_use() {
        let refused = |r: &TrainRequest, kind, needle: &str| {
            let e = r.job(kind).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        };
        let mut r = request();
        r.settings.insert("steps".into(), 20.into());
        refused(&r, TrainKind::Dt, "3 x 7");
        refused(&request(), TrainKind::Pretrain, "not to pre-training");
        refused(
            &request(),
            TrainKind::Finetune,
            "needs the pre-trained checkpoint",
        );
        let mut r = request();
        r.pool = Some("p".into());
        refused(&r, TrainKind::Cql, "only cql-bc");
        let mut r = request();
        r.steps_per_epoch = None;
        refused(&r, TrainKind::Bc, "go together");
        // CQL+BC imitates the data's own pool unless told otherwise.
        let mut r = request();
        r.settings.remove("lr");
        let Job::CqlBc(j) = r.job(TrainKind::CqlBc).unwrap() else {
            panic!()
        };
        assert_eq!(j.pool.as_deref(), Some(Path::new("d")));
    }

    #[test]
    fn fine_tuning_keeps_the_pre_trained_model() {
        let pre = ModelSection {
            embed_dim: 16,
            token_order: Some(pdt_model::TokenOrder::StateFirst),
            ..ModelSection::default()
        };
        let mut r = request();
        r.checkpoint = Some("pre.mpk".into());
        let Job::Finetune(t) = r.job_from(TrainKind::Finetune, Some(&pre)).unwrap() else {
            panic!()
        };
        assert_eq!(t.config.model, pre, "the checkpoint's, not the default");
        r.settings.insert("embed_dim".into(), 32.into());
        let e = r
            .job_from(TrainKind::Finetune, Some(&pre))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.embed_dim=32") && e.contains("model.embed_dim=16"),
            "{e}"
        );
        // Restating the checkpoint's own shape is no request for another.
        r.settings.insert("embed_dim".into(), 16.into());
        assert!(r.job_from(TrainKind::Finetune, Some(&pre)).is_ok());
    }

    #[test]
    fn a_job_is_its_json() {
        let job = request().job(TrainKind::Dt).unwrap();
        let text = serde_json::to_string(&job).unwrap();
        assert!(text.starts_with(r#"{"job":"dt","#), "{text}");
        assert_eq!(serde_json::from_str::<Job>(&text).unwrap(), job);
        let e = serde_json::from_str::<Job>(r#"{"job":"dt","data":"d"}"#).unwrap_err();
        assert!(e.to_string().contains("config"), "{e}");
        // Relative paths are the directory's it runs in; `under` anchors them.
        let Job::Dt(t) = job.under(Path::new("/r")) else {
            panic!()
        };
        assert_eq!((t.data, t.output.out), ("/r/d".into(), "/r/o.mpk".into()));
    }
}
