//! A CQL or CQL+BC run: its config (`[cql]`, `[train]`), its checkpoint (pdt-model's policy
//! artifact holding the actor, plus the critics, the temperatures and four optimizers for
//! `--resume`), and the loop: sample, update, log, evaluate each epoch through pdt-train's
//! [`Observer`] (every trainer's), save, resume exactly.

use std::path::{Path, PathBuf};
use std::sync::LazyLock;
use std::time::Instant;

use burn::module::Module;
use burn::prelude::*;
use pdt_data::{Dataset, RewardFreeDataset, Subset};
use pdt_model::artifact::{self, ModelSection};
use pdt_model::mlp::{Actor, TrainedScalar};
use pdt_model::{ActorShape, Artifact, DatasetIdentity, Kind, Normalizer, PolicyConfig};
use pdt_train::{
    Observer, Result, RunLock, RunLog, RunOptions, Snapshot, TrainError, check_pending_epoch,
    check_resume, median_rate, stopped_epoch,
};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::cql::{BcTerm, CqlConfig, CqlLearner, CqlNets, Critics, UpdateMetrics};
use crate::replay::{Pairs, Transitions};

/// Added to the data's state std before normalising (CORL's `normalize_states` eps).
pub const STATE_EPS: f32 = 1e-3;

/// Length, seed and cadence of a run, and its labelled subset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RlTrain {
    /// Updates (CORL trains 1M; docs/BASELINES.md says what a budget costs here).
    pub steps: u64,
    pub seed: u64,
    /// Compute threads (0: every core); results are reproducible for a given count.
    pub threads: usize,
    pub log_every: u64,
    pub save_every: u64,
    /// Labelled trajectories: the critics' data.
    pub trajectories: Subset,
    pub subset_seed: u64,
}

impl Default for RlTrain {
    fn default() -> Self {
        RlTrain {
            steps: 1_000_000,
            seed: 0,
            threads: 0,
            log_every: 100,
            save_every: 10_000,
            trajectories: Subset::All,
            subset_seed: 0,
        }
    }
}

/// A CQL or CQL+BC run's whole config, as a `--config` TOML file writes it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RlConfig {
    pub cql: CqlConfig,
    pub train: RlTrain,
}

impl RlConfig {
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        pdt_train::read_toml(path)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Sets one field by name (`cql_alpha`, `train.steps`, ...), as Python's keywords do.
    pub fn set(&mut self, key: &str, value: serde_json::Value) -> Result<()> {
        pdt_train::set_field(self, key, value)
    }

    pub fn validate(&self) -> Result<()> {
        let (c, t) = (&self.cql, &self.train);
        let bad = |field: &str, why: &str| {
            Err(TrainError::BadSetting {
                field: field.into(),
                why: why.into(),
            })
        };
        let rate = |x: f64| x.is_finite() && x > 0.0;
        match () {
            _ if c.hidden == 0 || c.layers == 0 => {
                bad("cql.hidden", "the nets need a hidden layer")
            }
            _ if c.batch_size == 0 => bad("cql.batch_size", "must be at least 1"),
            _ if c.n_actions == 0 => bad("cql.n_actions", "must be at least 1"),
            _ if !(0.0..=1.0).contains(&c.gamma) => bad("cql.gamma", "must be in [0, 1]"),
            _ if !(c.tau > 0.0 && c.tau <= 1.0) => bad("cql.tau", "must be in (0, 1]"),
            _ if !(rate(c.actor_lr) && rate(c.critic_lr) && rate(c.alpha_lr)) => {
                bad("cql.*_lr", "learning rates must be positive")
            }
            _ if !(c.cql_alpha.is_finite() && c.cql_alpha >= 0.0) => {
                bad("cql.cql_alpha", "must be at least 0")
            }
            _ if !(c.bc_weight.is_finite() && c.bc_weight >= 0.0) => {
                bad("cql.bc_weight", "must be at least 0")
            }
            _ if t.log_every == 0 || t.save_every == 0 => bad(
                "train.log_every",
                "log_every and save_every must be at least 1",
            ),
            _ => Ok(()),
        }
    }
}

/// An MLP actor reads no transformer shape: a policy asking for one gets the defaults, which
/// [`artifact::decode`] does not check for actors.
static NO_TRANSFORMER: LazyLock<ModelSection> = LazyLock::new(ModelSection::default);

impl PolicyConfig for RlConfig {
    fn model(&self) -> &ModelSection {
        &NO_TRANSFORMER
    }

    fn rtg_mask(&self) -> bool {
        true
    }

    fn rtg_head(&self) -> bool {
        false
    }

    fn dt_target(&self) -> pdt_model::DtTarget {
        pdt_model::DtTarget::LabelledBest
    }
}

/// What `--resume` needs beyond the actor: the critics, their targets and the temperature.
#[derive(Module, Debug)]
struct Learned {
    critics: Critics,
    targets: Critics,
    log_alpha: TrainedScalar,
    log_alpha_prime: TrainedScalar,
}

impl Learned {
    fn of(nets: &CqlNets) -> Learned {
        Learned {
            critics: nets.critics.clone(),
            targets: nets.targets.clone(),
            log_alpha: nets.log_alpha.clone(),
            log_alpha_prime: nets.log_alpha_prime.clone(),
        }
    }
}

/// A CQL or CQL+BC checkpoint: the policy artifact (weights = the actor) and the learner's
/// state, in one MessagePack map as every `.mpk`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RlCheckpoint {
    #[serde(flatten)]
    pub artifact: Artifact<RlConfig>,
    pub step: u64,
    /// Position of the ChaCha8 stream of batches and noise.
    pub sampler_word_pos: String,
    /// safetensors of the critics, the target critics, `log_alpha` and `log_alpha_prime`.
    #[serde(with = "serde_bytes")]
    pub critics: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub actor_optimizer: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub critic_optimizer: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub alpha_optimizer: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub alpha_prime_optimizer: Vec<u8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pending_epoch: Option<u64>,
}

impl AsRef<Artifact<RlConfig>> for RlCheckpoint {
    fn as_ref(&self) -> &Artifact<RlConfig> {
        &self.artifact
    }
}

impl RlCheckpoint {
    /// Reads and checks a checkpoint file; one of another kind says so.
    pub fn read(path: &Path) -> Result<RlCheckpoint> {
        let bytes = artifact::read_bytes(path)?;
        let view: Artifact = artifact::decode(path, &bytes)?;
        if !view.kind.is_actor() {
            return Err(TrainError::mismatch(
                path,
                format!("a {} checkpoint is not a CQL run", view.kind.name()),
            ));
        }
        Ok(artifact::decode(path, &bytes)?)
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = rmp_serde::to_vec_named(self).map_err(|e| TrainError::write(path, e))?;
        Ok(pdt_data::write_atomic(path, &bytes)?)
    }

    /// The learner as saved: nets, optimizers and stream position.
    fn restore(&self, learner: &mut CqlLearner, path: &Path) -> Result<()> {
        let device = learner.device().clone();
        learner.nets.actor = self.artifact.load_actor(&device, path)?;
        let learned = artifact::load_weights(Learned::of(&learner.nets), &self.critics, path)?;
        learner.nets.critics = learned.critics;
        learner.nets.targets = learned.targets.no_grad();
        learner.nets.log_alpha = learned.log_alpha;
        learner.nets.log_alpha_prime = learned.log_alpha_prime;
        learner
            .load_optimizers([
                &self.actor_optimizer,
                &self.critic_optimizer,
                &self.alpha_optimizer,
                &self.alpha_prime_optimizer,
            ])
            .map_err(|e| TrainError::not_a_checkpoint(path, format!("optimizer state: {e}")))?;
        let pos = self.sampler_word_pos.parse().map_err(|_| {
            TrainError::not_a_checkpoint(
                path,
                format!(
                    "sampler position '{}' is not a number",
                    self.sampler_word_pos
                ),
            )
        })?;
        learner.rng.set_word_pos(pos);
        learner.step = self.step;
        Ok(())
    }
}

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize)]
pub struct StepLine {
    #[serde(flatten)]
    pub update: UpdateMetrics,
    pub steps_per_s: f64,
    pub wall_time: f64,
}

/// The line a progress bar shows.
impl std::fmt::Display for StepLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let u = &self.update;
        write!(
            f,
            "td {:.3} gap {:.2} q {:.1} alpha {:.3}",
            u.td_loss, u.cql_gap, u.q_data, u.alpha
        )?;
        if let Some(l) = u.bc_nll {
            write!(f, " bc {l:.3}")?;
        }
        write!(f, " {:.2} steps/s", self.steps_per_s)
    }
}

/// What a finished run reports (`--json` prints it).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct RlSummary<E = ()> {
    pub kind: Kind,
    pub checkpoint: PathBuf,
    pub run_dir: PathBuf,
    pub steps: u64,
    pub resumed_from: u64,
    /// Median over the updates after warm-up (the first 10 or 10%, whichever is fewer).
    pub steps_per_s: f64,
    /// The last update's metrics (`null` when no update ran in this invocation).
    pub last: Option<UpdateMetrics>,
    pub labelled_transitions: usize,
    /// CQL+BC: the pool's `(s, a)` pairs.
    pub pool_pairs: Option<usize>,
    pub n_params: usize,
    pub weights_sha256: String,
    pub wall_time: f64,
    #[serde(default = "Vec::new", skip_serializing_if = "Vec::is_empty")]
    pub epochs: Vec<E>,
}

/// CQL on `data`'s labelled subset; with `pool`, CQL+BC: behaviour cloning on the pool's
/// reward-free `(s, a)` pairs (the same dataset's reward-free view, or another of its env).
pub fn train<E: Serialize + DeserializeOwned>(
    data: &Dataset,
    pool: Option<&RewardFreeDataset>,
    cfg: &RlConfig,
    opts: &RunOptions,
    device: &Device,
    observer: &dyn Observer<E>,
) -> Result<RlSummary<E>> {
    let started = Instant::now();
    cfg.validate()?;
    let m = data.manifest();
    if let Some(p) = pool {
        let i = p.info();
        if (i.env, i.obs_dim, i.act_dim) != (m.env, m.obs_dim, m.act_dim) {
            return Err(TrainError::BadSetting {
                field: "pool".into(),
                why: format!(
                    "the pool is {} (obs {} / act {}), the labelled data {} (obs {} / act {})",
                    i.env.name(),
                    i.obs_dim,
                    i.act_dim,
                    m.env.name(),
                    m.obs_dim,
                    m.act_dim
                ),
            });
        }
    }
    let lock = RunLock::take(&opts.run_dir)?;
    if opts.out.exists() && !opts.resume && !opts.force {
        return Err(pdt_data::DataError::OutputExists {
            path: opts.out.clone(),
        }
        .into());
    }
    let t = &cfg.train;
    let labelled = data.labelled(t.trajectories, t.subset_seed)?;
    let (mean, std) = data.state_mean_std();
    let norm = Normalizer {
        mean: mean.to_vec(),
        std: std.iter().map(|s| s + STATE_EPS).collect(),
    };
    let replay = Transitions::from_labelled(&labelled, &norm);
    let pairs = pool.map(|p| Pairs::from_reward_free(p, &norm));
    let no_data = |what: &str| TrainError::BadSetting {
        field: "data".into(),
        why: format!("{what} has no transitions to train on"),
    };
    if replay.is_empty() {
        return Err(no_data("the labelled subset"));
    }
    if pairs.as_ref().is_some_and(Pairs::is_empty) {
        return Err(no_data("the pool"));
    }
    let kind = if pool.is_some() {
        Kind::CqlBc
    } else {
        Kind::Cql
    };
    let base = Artifact {
        state_dim: m.obs_dim,
        act_dim: m.act_dim,
        max_ep_len: m.max_trajectory_length.max(m.env.max_episode_steps()),
        state_mean: norm.mean.clone(),
        state_std: norm.std.clone(),
        rtg_scale: m.env.rtg_scale(),
        actor: Some(ActorShape {
            hidden: cfg.cql.hidden,
            layers: cfg.cql.layers,
        }),
        ..Artifact::fresh(
            kind,
            cfg.clone(),
            DatasetIdentity {
                env: m.env.name().into(),
                source_sha256: m.source_sha256.clone(),
                n_trajectories: m.n_trajectories,
                n_transitions: m.n_transitions,
                labelled: Some(labelled.indices().to_vec()),
                best_return: Some(m.returns.max),
                labelled_best_return: Some(labelled.max_return()),
                kitchen_reward: m.kitchen_reward.map(|r| r.name().to_string()),
            },
        )
    };

    let mut learner = CqlLearner::new(cfg.cql.clone(), m.obs_dim, m.act_dim, t.seed, device);
    let resume = match opts.resume && opts.out.exists() {
        true => Some(resume_from(&opts.out, &base)?),
        false => None,
    };
    if let Some(c) = &resume {
        c.restore(&mut learner, &opts.out)?;
    }
    let step0 = learner.step;

    let (mut log, mut epochs) = RunLog::open::<E>(lock, &opts.run_dir, &cfg.to_toml(), step0)?;

    let snapshot = |actor: &Actor| -> Result<Artifact<RlConfig>> {
        Ok(Artifact {
            weights: pdt_model::weights_bytes(actor)
                .map_err(|e| TrainError::write(&opts.out, e))?,
            ..base.clone()
        })
    };
    let log_sync = log.syncer()?;
    let save = |learner: &CqlLearner, pending_epoch: Option<u64>| -> Result<String> {
        log_sync.sync()?;
        let nets = &learner.nets;
        let learned = Learned::of(nets);
        let [
            actor_optimizer,
            critic_optimizer,
            alpha_optimizer,
            alpha_prime_optimizer,
        ] = learner
            .optimizer_bytes()
            .map_err(|e| TrainError::write(&opts.out, e))?;
        let ckpt = RlCheckpoint {
            artifact: snapshot(&nets.actor)?,
            step: learner.step,
            sampler_word_pos: learner.rng.get_word_pos().to_string(),
            critics: pdt_model::weights_bytes(&learned)
                .map_err(|e| TrainError::write(&opts.out, e))?,
            actor_optimizer,
            critic_optimizer,
            alpha_optimizer,
            alpha_prime_optimizer,
            pending_epoch,
        };
        ckpt.write(&opts.out)?;
        Ok(ckpt.artifact.weights_sha256())
    };
    // Whatever stops an epoch's evaluation, the learner is saved first, marked so that the
    // resumed run evaluates this epoch again.
    let evaluate = |learner: &CqlLearner, epoch: u64, log: &mut RunLog| match observer.epoch(
        epoch,
        &Snapshot {
            step: learner.step,
            artifact: snapshot(&learner.nets.actor)?.view(),
        },
        &opts.cancel,
    ) {
        Ok(Some(v)) => {
            log.epoch(epoch, learner.step, &v)?;
            Ok(Some(v))
        }
        Ok(None) => Ok(None),
        Err(detail) => {
            save(learner, Some(epoch))?;
            Err(stopped_epoch(opts, epoch, learner.step, detail.to_string()))
        }
    };
    let every = opts.epoch_steps.filter(|&e| e > 0);
    if let Some(epoch) = resume.as_ref().and_then(|c| c.pending_epoch) {
        check_pending_epoch(&opts.out, every, step0, epoch)?;
        epochs.extend(evaluate(&learner, epoch, &mut log)?);
        save(&learner, None)?;
    }

    observer.start(step0, t.steps);
    let mut durations = Vec::new();
    let mut last = None;
    let mut window = (Instant::now(), 0u64);
    let b = cfg.cql.batch_size;
    for step in step0..t.steps {
        if opts.cancel.is_cancelled() {
            save(&learner, None)?;
            return Err(TrainError::Interrupted {
                step,
                path: opts.out.clone(),
            });
        }
        let step_started = Instant::now();
        let batch = replay.sample(&mut learner.rng, b);
        let u = pairs.as_ref().map(|p| p.sample(&mut learner.rng, b));
        let bc = u.as_ref().map(|pairs| BcTerm {
            pairs,
            weight: cfg.cql.bc_weight,
        });
        let update = learner.update_with(&batch, bc.as_ref());
        let losses = [update.td_loss, update.cql_gap, update.actor_loss];
        if let Some(loss) = losses.into_iter().find(|l| !l.is_finite()) {
            return Err(TrainError::Diverged { step, loss });
        }
        durations.push(step_started.elapsed().as_secs_f64());
        last = Some(update);
        window.1 += 1;
        let done = step + 1;
        if done % t.log_every == 0 || done == t.steps {
            let line = StepLine {
                update,
                steps_per_s: window.1 as f64 / window.0.elapsed().as_secs_f64().max(1e-9),
                wall_time: started.elapsed().as_secs_f64(),
            };
            log.line(&line)?;
            observer.step(line.update.step, &line);
            window = (Instant::now(), 0);
        }
        if let Some(every) = every.filter(|e| done % e == 0) {
            epochs.extend(evaluate(&learner, done / every, &mut log)?);
        }
        if done % t.save_every == 0 && done != t.steps {
            save(&learner, None)?;
        }
    }
    let weights_sha256 = save(&learner, None)?;

    Ok(RlSummary {
        kind,
        checkpoint: opts.out.clone(),
        run_dir: opts.run_dir.clone(),
        steps: learner.step,
        resumed_from: step0,
        steps_per_s: median_rate(&durations),
        last,
        labelled_transitions: replay.len(),
        pool_pairs: pairs.as_ref().map(Pairs::len),
        n_params: learner.nets.actor.num_params(),
        weights_sha256,
        wall_time: started.elapsed().as_secs_f64(),
        epochs,
    })
}

/// Loads `out` to continue it, refusing a checkpoint of another kind, config or data.
fn resume_from(out: &Path, base: &Artifact<RlConfig>) -> Result<RlCheckpoint> {
    let c = RlCheckpoint::read(out)?;
    check_resume(out, &c.artifact, base, |cfg| {
        cfg.train.steps = 0;
        cfg.train.log_every = 1;
        cfg.train.save_every = 1;
    })?;
    // The same source converted for another env is other data too.
    if c.artifact.dataset.env != base.dataset.env {
        return Err(TrainError::mismatch(
            out,
            "it was trained on other data".into(),
        ));
    }
    Ok(c)
}
