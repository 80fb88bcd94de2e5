//! The training loop shared by every kind of run (a custom loop, as burn's book suggests when
//! masking phases don't fit a generic Learner): sample a batch, forward, loss, backward, clip the
//! global gradient norm, AdamW step with linear warm-up; log, checkpoint, resume.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use pdt_data::{Dataset, EnvId, RewardFreeDataset};
use pdt_model::{
    Artifact, DatasetIdentity, DropoutKey, Kind, Normalizer, Pdt, RtgMode, TokenOrder, init_seeded,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::batch::{BatchShape, HostBatch, Pool};
use crate::checkpoint::{Checkpoint, weights_bytes};
use crate::config::{Freeze, RtgGradient, TrainConfig};
use crate::error::{Result, TrainError};
use crate::run::{
    Observer, RunLock, RunLog, RunOptions, Snapshot, check_pending_epoch, check_resume,
    median_rate, stopped_epoch,
};

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize)]
pub struct StepMetrics {
    pub step: u64,
    pub loss_action: f32,
    /// Cross-entropy of the RTG bin; `null` when the run does not train the RTG head.
    pub loss_rtg: Option<f32>,
    pub lr: f64,
    /// Global norm of the gradient the optimizer got, before clipping.
    pub grad_norm: f32,
    /// Norm of the action loss's gradient alone, before clipping.
    pub grad_norm_action: f32,
    /// Norm of the RTG loss's gradient alone (unweighted, before clipping); `null` without an
    /// RTG loss.
    pub grad_norm_rtg: Option<f32>,
    pub steps_per_s: f64,
    /// Seconds since the run started.
    pub wall_time: f64,
}

/// What a finished run reports (`--json` prints it); `E` is an epoch's evaluation.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Summary<E = ()> {
    pub kind: Kind,
    pub checkpoint: PathBuf,
    pub run_dir: PathBuf,
    pub steps: u64,
    /// The step the run started from (non-zero after `--resume`).
    pub resumed_from: u64,
    /// Median over the steps after warm-up (the first 10 or 10%, whichever is fewer).
    pub steps_per_s: f64,
    pub loss_action: f32,
    pub loss_rtg: Option<f32>,
    /// Mean action loss over the first and the last fifth of the logged steps of this
    /// invocation (`null` with fewer than 4 logged steps): fine-tuning should not end higher
    /// than it started ([`Summary::action_loss_grew`]).
    pub loss_action_early: Option<f32>,
    pub loss_action_late: Option<f32>,
    pub n_params: usize,
    pub weights_sha256: String,
    pub wall_time: f64,
    /// What [`Observer::epoch`] returned at each epoch; after `resume`, the earlier epochs too
    /// (read back from `metrics.jsonl`).
    #[serde(default = "Vec::new", skip_serializing_if = "Vec::is_empty")]
    pub epochs: Vec<E>,
}

impl<E> Summary<E> {
    /// True when the action loss ended more than 10% above where it started: the sign that
    /// another loss is crowding it out of the shared trunk (docs/SCIENCE.md).
    pub fn action_loss_grew(&self) -> bool {
        matches!((self.loss_action_early, self.loss_action_late), (Some(a), Some(b)) if b > 1.1 * a)
    }

    /// What the CLI prints and Python warns when [`Summary::action_loss_grew`].
    pub fn action_loss_warning(&self) -> Option<String> {
        let (a, b) = self.loss_action_early.zip(self.loss_action_late)?;
        self.action_loss_grew().then(|| {
            format!(
                "the action loss grew during fine-tuning ({a:.4} -> {b:.4}, first vs last fifth of \
                 the logged steps); another loss is crowding it out of the trunk (try \
                 --rtg-gradient detached, rtg_gradient=\"detached\" in Python, or a smaller \
                 rtg_weight; docs/SCIENCE.md)"
            )
        })
    }
}

/// The line a progress bar shows: each loss with its own gradient norm, so that an RTG loss
/// that swamps the action loss shows at once (docs/SCIENCE.md).
impl std::fmt::Display for StepMetrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "mse {:.4}", self.loss_action)?;
        if self.grad_norm_action.is_finite() {
            write!(f, " |g| {:.3}", self.grad_norm_action)?;
        }
        match (self.loss_rtg, self.grad_norm_rtg) {
            (Some(l), Some(g)) => write!(f, " ce {l:.3} |g| {g:.3}")?,
            (Some(l), None) => write!(f, " ce {l:.3}")?,
            _ => {}
        }
        write!(f, " {:.2} steps/s", self.steps_per_s)
    }
}

/// Reward-free runs: PDT pre-training and the BC baseline. They read `RewardFreeDataset`
/// only, so no reward can reach them. BC is scored by the paper's protocol like every other
/// method: `observer` evaluates its epochs.
pub fn pretrain<E: Serialize + DeserializeOwned>(
    data: &RewardFreeDataset,
    cfg: &TrainConfig,
    kind: Kind,
    opts: &RunOptions,
    device: &Device,
    observer: &dyn Observer<E>,
) -> Result<Summary<E>> {
    cfg.validate()?;
    assert!(
        matches!(kind, Kind::Pretrain | Kind::Bc),
        "pretrain runs are reward-free"
    );
    let mut cfg = cfg.clone();
    cfg.model.token_order.get_or_insert(TokenOrder::StateFirst);
    let info = data.info();
    let max_ep_len = info.max_trajectory_length.max(info.env.max_episode_steps());
    let pool = Pool::reward_free(data);
    let norm = Normalizer {
        mean: info.state_mean.clone(),
        std: info.state_std.clone(),
    };
    let base = Checkpoint::fresh(Artifact {
        state_dim: info.obs_dim,
        act_dim: info.act_dim,
        max_ep_len,
        state_mean: norm.mean.clone(),
        state_std: norm.std.clone(),
        rtg_scale: info.env.rtg_scale(),
        ..Artifact::fresh(
            kind,
            cfg,
            DatasetIdentity {
                env: info.env.name().into(),
                source_sha256: info.source_sha256.clone(),
                n_trajectories: info.n_trajectories,
                n_transitions: info.n_transitions,
                labelled: None,
                best_return: None,
                labelled_best_return: None,
                kitchen_reward: None,
            },
        )
    });
    run(Setup {
        mode: base.artifact.rtg_mode(),
        base,
        pool,
        rtg_loss: false,
        init: None,
        freeze: Freeze::None,
        opts,
        device,
        observer,
    })
}

/// Labelled runs: PDT fine-tuning (from `init`, a pre-trained checkpoint) and the DT baseline
/// (`init` = `None`: from scratch).
pub fn finetune<E: Serialize + DeserializeOwned>(
    data: &Dataset,
    init: Option<(&Checkpoint, &Path)>,
    cfg: &TrainConfig,
    opts: &RunOptions,
    device: &Device,
    observer: &dyn Observer<E>,
) -> Result<Summary<E>> {
    let kind = if init.is_some() {
        Kind::Finetune
    } else {
        Kind::Dt
    };
    let m = data.manifest();
    let mut cfg = cfg.clone();
    let (max_ep_len, norm, pretrained_from) = match init {
        Some((ckpt, path)) => {
            let a = &ckpt.artifact;
            if (a.state_dim, a.act_dim) != (m.obs_dim, m.act_dim) {
                return Err(TrainError::mismatch(
                    path,
                    format!(
                        "the checkpoint is for obs {} / act {}, the data {} has obs {} / act {}",
                        a.state_dim,
                        a.act_dim,
                        data.dir().display(),
                        m.obs_dim,
                        m.act_dim
                    ),
                ));
            }
            // The weights fix the model: a config that asks for another one is refused, never
            // silently replaced (an unset token order is the checkpoint's).
            let mut theirs = a.config.model.clone();
            theirs.token_order.get_or_insert(TokenOrder::StateFirst);
            cfg.model.token_order = cfg.model.token_order.or(theirs.token_order);
            if cfg.model != theirs {
                return Err(TrainError::mismatch(
                    path,
                    format!(
                        "fine-tuning keeps the pre-trained model ({}); the config asks for {}",
                        theirs.shape(),
                        cfg.model.shape()
                    ),
                ));
            }
            (a.max_ep_len, a.normalizer(), Some(a.weights_sha256()))
        }
        None => {
            // Chen et al.'s order unless the config asks for PDT's (docs/BASELINES.md).
            cfg.model.token_order.get_or_insert(TokenOrder::ReturnFirst);
            let (mean, std) = data.state_mean_std();
            (
                m.max_trajectory_length.max(m.env.max_episode_steps()),
                Normalizer {
                    mean: mean.to_vec(),
                    std: std.to_vec(),
                },
                None,
            )
        }
    };
    cfg.validate()?;
    if kind == Kind::Finetune
        && cfg.finetune.rtg_head
        && cfg.model.token_order == Some(TokenOrder::ReturnFirst)
    {
        return Err(TrainError::BadSetting {
            field: "finetune.rtg_head".into(),
            why: "the pre-trained model's tokens are return-first, and an RTG head needs \
                  state-first ones (R_t is predicted at s_t, before R_t): fine-tune with \
                  rtg_head = false, or pre-train state-first"
                .into(),
        });
    }
    if cfg.finetune.dt_target == pdt_model::DtTarget::Chen && m.env.chen_target().is_none() {
        return Err(TrainError::BadSetting {
            field: "finetune.dt_target".into(),
            why: format!(
                "Chen et al. give no target return for {} (use labelled-best or a return)",
                m.env.name()
            ),
        });
    }
    let labelled = data.labelled(cfg.finetune.trajectories, cfg.finetune.subset_seed)?;
    let pool = Pool::labelled(&labelled);
    let env: EnvId = m.env;
    let base = Checkpoint::fresh(Artifact {
        state_dim: m.obs_dim,
        act_dim: m.act_dim,
        max_ep_len,
        pretrained_from,
        state_mean: norm.mean.clone(),
        state_std: norm.std.clone(),
        rtg_scale: env.rtg_scale(),
        rtg_range: pool.rtg_range(),
        ..Artifact::fresh(
            kind,
            cfg.clone(),
            DatasetIdentity {
                env: env.name().into(),
                source_sha256: m.source_sha256.clone(),
                n_trajectories: m.n_trajectories,
                n_transitions: m.n_transitions,
                labelled: Some(labelled.indices().to_vec()),
                best_return: Some(m.returns.max),
                labelled_best_return: Some(labelled.max_return()),
                kitchen_reward: m.kitchen_reward.map(|r| r.name().to_string()),
            },
        )
    });
    run(Setup {
        mode: base.artifact.rtg_mode(),
        base,
        pool,
        // DT is trained on actions only, as in Chen et al.; PDT adds the RTG head (Eq. 2).
        rtg_loss: kind == Kind::Finetune && cfg.finetune.rtg_head,
        init: init.map(|(c, p)| (c, p.to_path_buf())),
        freeze: if kind == Kind::Finetune {
            cfg.finetune.freeze
        } else {
            Freeze::None
        },
        opts,
        device,
        observer,
    })
}

struct Setup<'a, E> {
    /// The checkpoint every save starts from (weights, optimizer and step filled in).
    base: Checkpoint,
    pool: Pool<'a>,
    mode: RtgMode,
    rtg_loss: bool,
    /// Weights to start from.
    init: Option<(&'a Checkpoint, PathBuf)>,
    freeze: Freeze,
    opts: &'a RunOptions,
    device: &'a Device,
    observer: &'a dyn Observer<E>,
}

/// What a run starts from: its directory, held; the checkpoint it continues, if any; the model,
/// the optimizer and the batch stream, where that checkpoint left them (or fresh).
struct Start {
    lock: RunLock,
    resume: Option<Checkpoint>,
    model: Pdt,
    optim: burn::optim::ModuleOptimizer,
    rng: ChaCha8Rng,
}

/// Takes the run's directory and refuses what it cannot run (an output in the way, no steps,
/// a checkpoint of another run), then sets up what [`run`] trains.
fn start<E>(s: &Setup<'_, E>) -> Result<Start> {
    let opts = s.opts;
    let t = &s.base.artifact.config.train;
    let lock = RunLock::take(&opts.run_dir)?;
    if opts.out.exists() && !opts.resume && !opts.force {
        return Err(TrainError::Data(pdt_data::DataError::OutputExists {
            path: opts.out.clone(),
        }));
    }
    if s.pool.n_steps() == 0 {
        return Err(TrainError::BadSetting {
            field: "data".into(),
            why: "no steps to train on".into(),
        });
    }
    let resume = match opts.resume && opts.out.exists() {
        true => Some(resume_from(&opts.out, &s.base)?),
        false => None,
    };

    // Same seed, same thread count -> same weights on any device: the CPU's seeded backend RNG
    // draws the initialisation, a ChaCha8 stream the batches, and (seed, step) keys the dropout
    // masks.
    let mut model = match (&resume, &s.init) {
        (Some(c), _) => c.load_model(s.device, &opts.out)?,
        (None, Some((c, path))) => c.load_model(s.device, path)?,
        (None, None) => init_seeded(s.device, t.seed, |d| s.base.model_config().init(d)),
    };
    model = match s.freeze {
        Freeze::None => model,
        Freeze::Attention => model.freeze(true, false),
        Freeze::AttentionMlp => model.freeze(true, true),
    };
    let mut optim = AdamWConfig::new()
        .with_beta_1(0.9)
        .with_beta_2(0.999)
        .with_epsilon(1e-8)
        .with_weight_decay(t.weight_decay as f32)
        .init();
    let mut rng = ChaCha8Rng::seed_from_u64(t.seed);
    if let Some(c) = &resume {
        optim = optim
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(c.optimizer.clone()))
            .map_err(|e| {
                TrainError::not_a_checkpoint(&opts.out, format!("optimizer state: {e}"))
            })?;
        // A position that does not parse would silently restart the batch stream, and the
        // resumed run would no longer be the uninterrupted one.
        let pos = c.sampler_word_pos.parse().map_err(|_| {
            TrainError::not_a_checkpoint(
                &opts.out,
                format!("sampler position '{}' is not a number", c.sampler_word_pos),
            )
        })?;
        rng.set_word_pos(pos);
    }
    Ok(Start {
        lock,
        resume,
        model,
        optim,
        rng,
    })
}

fn run<E: Serialize + DeserializeOwned>(s: Setup<'_, E>) -> Result<Summary<E>> {
    let started = Instant::now();
    let opts = s.opts;
    let cfg = &s.base.artifact.config;
    let t = &cfg.train;
    let Start {
        lock,
        resume,
        mut model,
        mut optim,
        mut rng,
    } = start(&s)?;
    let step0 = resume.as_ref().map_or(0, |c| c.step);

    // A resumed run's summary keeps the epochs evaluated before it stopped (the paper's score
    // averages the last five, whichever invocation evaluated them).
    let (mut log, mut epochs) = RunLog::open::<E>(lock, &opts.run_dir, &cfg.to_toml(), step0)?;

    let a = &s.base.artifact;
    let shape = BatchShape {
        b: t.batch_size,
        k: cfg.model.context,
        obs: a.state_dim,
        act: a.act_dim,
        max_ep_len: a.max_ep_len,
        rtg_scale: a.rtg_scale,
        bins: a.rtg_bins(),
    };
    let norm = a.normalizer();
    s.observer.start(step0, t.steps);
    let mut durations = Vec::new();
    // A run resumed at its end takes no step here: its last losses are its log's.
    #[derive(serde::Deserialize)]
    struct Losses {
        loss_action: f32,
        loss_rtg: Option<f32>,
    }
    let mut last = log
        .last_before::<Losses>(step0)
        .map_or((f32::NAN, None), |l| (l.loss_action, l.loss_rtg));
    let mut logged_action = Vec::new();
    let mut window = (Instant::now(), 0u64);
    let log_sync = log.syncer()?;
    let save = |model: &Pdt,
                optim: &burn::optim::ModuleOptimizer,
                step: u64,
                rng: &ChaCha8Rng,
                pending_epoch: Option<u64>|
     -> Result<String> {
        log_sync.sync()?;
        let mut ckpt = Checkpoint {
            step,
            sampler_word_pos: rng.get_word_pos().to_string(),
            optimizer: optim
                .into_bytes()
                .map_err(|e| TrainError::io(&opts.out, std::io::Error::other(e.to_string())))?
                .to_vec(),
            pending_epoch,
            ..s.base.clone()
        };
        ckpt.artifact.weights = weights_bytes(model)?;
        ckpt.write(&opts.out)?;
        Ok(ckpt.artifact.weights_sha256())
    };
    // One epoch's evaluation. Whatever stops it (an unstable simulation, Ctrl-C), the weights
    // are saved first, marked so that the resumed run evaluates this epoch again.
    let evaluate = |model: &Pdt,
                    optim: &burn::optim::ModuleOptimizer,
                    rng: &ChaCha8Rng,
                    done: u64,
                    epoch: u64,
                    log: &mut RunLog|
     -> Result<Option<E>> {
        let mut artifact = s.base.artifact.view();
        artifact.weights = weights_bytes(model)?;
        let snapshot = Snapshot {
            step: done,
            artifact,
        };
        match s.observer.epoch(epoch, &snapshot, &opts.cancel) {
            Ok(Some(v)) => {
                log.epoch(epoch, done, &v)?;
                Ok(Some(v))
            }
            Ok(None) => Ok(None),
            Err(detail) => {
                save(model, optim, done, rng, Some(epoch))?;
                Err(stopped_epoch(opts, epoch, done, detail.to_string()))
            }
        }
    };
    let every = opts.epoch_steps.filter(|&e| e > 0);
    if let Some(epoch) = resume.as_ref().and_then(|c| c.pending_epoch) {
        // The epoch whose evaluation stopped the run, with the same epochs as then.
        check_pending_epoch(&opts.out, every, step0, epoch)?;
        epochs.extend(evaluate(&model, &optim, &rng, step0, epoch, &mut log)?);
        // Evaluated: a later resume must not evaluate it again.
        save(&model, &optim, step0, &rng, None)?;
    }

    for step in step0..t.steps {
        if opts.cancel.is_cancelled() {
            save(&model, &optim, step, &rng, None)?;
            return Err(TrainError::Interrupted {
                step,
                path: opts.out.clone(),
            });
        }
        let step_started = Instant::now();
        let batch = s.pool.sample(&mut rng, &shape, &norm);
        // Dropout masks are keyed by (seed, step): a resumed run draws what the uninterrupted one would.
        let key = DropoutKey(t.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step);
        let n_real = batch.real.iter().filter(|&&r| r).count().max(1) as f32;
        let parts = batch.split(rayon::current_num_threads());
        let log_now = (step + 1) % t.log_every == 0 || step + 1 == t.steps;
        let pass = |terms: Terms| backward(&model, &parts, s.mode, terms, key, n_real, s.device);
        let rule = s.rtg_loss.then_some(cfg.finetune.rtg_gradient);
        let (grads, la, lr_loss, norms) = step_gradient(
            &model,
            rule,
            cfg.finetune.rtg_weight as f32,
            t.grad_clip as f32,
            log_now,
            &pass,
        );
        // Linear warm-up, as the DT reference's LambdaLR.
        let lr = t.lr * ((step + 1) as f64 / t.warmup_steps.max(1) as f64).min(1.0);
        model = optim.step(lr, model, grads);

        if !la.is_finite() || lr_loss.is_some_and(|l| !l.is_finite()) {
            return Err(TrainError::Diverged {
                step,
                loss: if la.is_finite() {
                    lr_loss.unwrap_or(f32::NAN)
                } else {
                    la
                },
            });
        }
        durations.push(step_started.elapsed().as_secs_f64());
        last = (la, lr_loss);
        window.1 += 1;
        let done = step + 1;
        if done % t.log_every == 0 || done == t.steps {
            let m = StepMetrics {
                step: done,
                loss_action: la,
                loss_rtg: lr_loss,
                lr,
                grad_norm: norms.total,
                grad_norm_action: norms.action,
                grad_norm_rtg: norms.rtg,
                steps_per_s: window.1 as f64 / window.0.elapsed().as_secs_f64().max(1e-9),
                wall_time: started.elapsed().as_secs_f64(),
            };
            log.line(&m)?;
            s.observer.step(m.step, &m);
            logged_action.push(la);
            window = (Instant::now(), 0);
        }
        if let Some(every) = every.filter(|e| done % e == 0) {
            epochs.extend(evaluate(
                &model,
                &optim,
                &rng,
                done,
                done / every,
                &mut log,
            )?);
        }
        // After the epoch's evaluation, so a checkpoint at an epoch's end has been evaluated.
        if done % t.save_every == 0 && done != t.steps {
            save(&model, &optim, done, &rng, None)?;
        }
    }
    let weights_sha256 = save(&model, &optim, t.steps.max(step0), &rng, None)?;

    let early_late = early_late(&logged_action);
    Ok(Summary {
        kind: s.base.artifact.kind,
        checkpoint: opts.out.clone(),
        run_dir: opts.run_dir.clone(),
        steps: t.steps.max(step0),
        resumed_from: step0,
        steps_per_s: median_rate(&durations),
        loss_action: last.0,
        loss_rtg: last.1,
        loss_action_early: early_late.map(|e| e.0),
        loss_action_late: early_late.map(|e| e.1),
        n_params: model.num_params(),
        weights_sha256,
        wall_time: started.elapsed().as_secs_f64(),
        epochs,
    })
}

/// Loads `out` to continue it, refusing a checkpoint of another kind or config.
fn resume_from(out: &Path, base: &Checkpoint) -> Result<Checkpoint> {
    let c = Checkpoint::read(out)?;
    check_resume(out, &c.artifact, &base.artifact, |cfg| {
        cfg.train.steps = 0;
        cfg.train.log_every = 1;
        cfg.train.save_every = 1;
    })?;
    Ok(c)
}

/// The mean of the first and the last fifth of `xs` (at least one value each); `None` for
/// fewer than 4 values.
fn early_late(xs: &[f32]) -> Option<(f32, f32)> {
    if xs.len() < 4 {
        return None;
    }
    let k = (xs.len() / 5).max(1);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    Some((mean(&xs[..k]), mean(&xs[xs.len() - k..])))
}

/// What one backward pass differentiates.
#[derive(Clone, Copy, Debug)]
struct Terms {
    action: bool,
    /// The RTG cross-entropy's weight; `None` leaves it out.
    rtg: Option<f64>,
    /// The RTG head reads the trunk through a stop-gradient.
    detach_rtg: bool,
}

impl Terms {
    const ACTION: Terms = Terms {
        action: true,
        rtg: None,
        detach_rtg: false,
    };
    const RTG: Terms = Terms {
        action: false,
        rtg: Some(1.0),
        detach_rtg: false,
    };

    fn joint(rtg_weight: f64, detach_rtg: bool) -> Terms {
        Terms {
            action: true,
            rtg: Some(rtg_weight),
            detach_rtg,
        }
    }
}

/// Norms (before clipping) of the gradient the optimizer gets and of each loss's own.
#[derive(Clone, Copy, Debug)]
struct GradNorms {
    total: f32,
    /// NaN on the steps where the `joint` rule does not compute it (those not logged).
    action: f32,
    rtg: Option<f32>,
}

/// One step's clipped gradient, with the action and RTG losses, from the backward passes that
/// `rule` needs (`None`: no RTG loss); `w` is `rtg_weight`, `c` the clip norm. The rules are
/// [`RtgGradient`]'s; docs/SCIENCE.md compares them.
fn step_gradient(
    model: &Pdt,
    rule: Option<RtgGradient>,
    w: f32,
    c: f32,
    log_now: bool,
    pass: &dyn Fn(Terms) -> Pass,
) -> (GradientsParams, f32, Option<f32>, GradNorms) {
    let all = |_: ParamId| true;
    match rule {
        None => {
            let p = pass(Terms::ACTION);
            let n = grad_norm(model, &p.grads, &all);
            let grads = scale_grads(model, p.grads, &|_| clip_coef(n, c));
            let norms = GradNorms {
                total: n,
                action: n,
                rtg: None,
            };
            (grads, p.loss_action, None, norms)
        }
        Some(RtgGradient::Joint) => {
            let p = pass(Terms::joint(f64::from(w), false));
            let n = grad_norm(model, &p.grads, &all);
            // Each loss's own norm costs two more passes: only on the steps that are logged.
            let (action, rtg) = match log_now {
                true => (
                    grad_norm(model, &pass(Terms::ACTION).grads, &all),
                    Some(grad_norm(model, &pass(Terms::RTG).grads, &all)),
                ),
                false => (f32::NAN, None),
            };
            let grads = scale_grads(model, p.grads, &|_| clip_coef(n, c));
            (
                grads,
                p.loss_action,
                p.loss_rtg,
                GradNorms {
                    total: n,
                    action,
                    rtg,
                },
            )
        }
        Some(RtgGradient::Detached) => {
            // The two losses reach disjoint parameters: the RTG head's gradient is g_r's.
            let p = pass(Terms::joint(1.0, true));
            let head = model.rtg_head_ids();
            let in_head = |id: ParamId| head.contains(&id);
            let na = grad_norm(model, &p.grads, &|id| !in_head(id));
            let nr = grad_norm(model, &p.grads, &in_head);
            let (ka, kr) = (clip_coef(na, c), w * clip_coef(w * nr, c));
            let grads = scale_grads(model, p.grads, &|id| if in_head(id) { kr } else { ka });
            let norms = GradNorms {
                total: na.hypot(w * nr),
                action: na,
                rtg: Some(nr),
            };
            (grads, p.loss_action, p.loss_rtg, norms)
        }
        Some(rule @ (RtgGradient::ClipEach | RtgGradient::Normalized)) => {
            let (a, r) = (pass(Terms::ACTION), pass(Terms::RTG));
            let na = grad_norm(model, &a.grads, &all);
            let nr = grad_norm(model, &r.grads, &all);
            let (ka, kr) = match rule {
                RtgGradient::ClipEach => (clip_coef(na, c), w * clip_coef(nr, c)),
                _ => (1.0, w * na / nr.max(1e-12)),
            };
            let sum = add_grads(
                model,
                scale_grads(model, a.grads, &|_| ka),
                scale_grads(model, r.grads, &|_| kr),
            );
            let n = grad_norm(model, &sum, &all);
            // clip-each has clipped its parts; normalized clips the sum.
            let k = if rule == RtgGradient::ClipEach {
                1.0
            } else {
                clip_coef(n, c)
            };
            let grads = scale_grads(model, sum, &|_| k);
            (
                grads,
                a.loss_action,
                r.loss_rtg,
                GradNorms {
                    total: n,
                    action: na,
                    rtg: Some(nr),
                },
            )
        }
    }
}

/// The gradients of one pass and the losses it saw (each summed over the step's batch).
struct Pass {
    grads: GradientsParams,
    loss_action: f32,
    loss_rtg: Option<f32>,
}

/// Forward and backward over the step's batch, data parallel over the thread pool: each thread
/// runs a contiguous slice of the batch (small tensors split badly inside one op), and the
/// gradients are summed. Each slice's loss is normalised by the whole batch's count, so the sum
/// is the full batch's gradient. The slicing depends only on the thread count.
#[allow(clippy::too_many_arguments)]
fn backward(
    model: &Pdt,
    parts: &[HostBatch],
    mode: RtgMode,
    terms: Terms,
    key: DropoutKey,
    n_real: f32,
    device: &Device,
) -> Pass {
    let results: Vec<Pass> = parts
        .par_iter()
        .enumerate()
        .map(|(g, part)| {
            // burn's autodiff tape is shared through the parameters' nodes: each slice gets
            // fresh leaves (same ids, same values) so the backward passes stay separate.
            let fresh;
            let model = if parts.len() == 1 {
                model
            } else {
                fresh = model.clone().map(&mut FreshLeaves);
                &fresh
            };
            let (loss, la, lr) = losses(
                model,
                part,
                mode,
                terms,
                key.at_part(g as u64),
                n_real,
                device,
            );
            Pass {
                grads: GradientsParams::from_grads(loss.backward(), model),
                loss_action: la.into_scalar::<f32>(),
                loss_rtg: lr.map(|l| l.into_scalar::<f32>()),
            }
        })
        .collect();
    let mut results = results.into_iter();
    let mut total = results.next().expect("at least one part");
    for p in results {
        total.grads = add_grads(model, total.grads, p.grads);
        total.loss_action += p.loss_action;
        total.loss_rtg = total.loss_rtg.zip(p.loss_rtg).map(|(x, y)| x + y);
    }
    total
}

/// `(differentiated, action MSE, RTG cross-entropy)`, the losses of `batch` (a slice of the
/// step's batch), each a sum over the slice's real steps divided by `n_real`, the whole batch's
/// count, so slices' losses and gradients add up.
fn losses(
    model: &Pdt,
    batch: &HostBatch,
    mode: RtgMode,
    terms: Terms,
    key: DropoutKey,
    n_real: f32,
    device: &Device,
) -> (Tensor<1>, Tensor<1>, Option<Tensor<1>>) {
    let (b, k, act) = (batch.b, batch.k, batch.act);
    let inputs = batch.inputs(device, Some(key));
    let target = inputs.actions.clone(); // (B, K, act)
    let real = inputs.real.clone().float(); // (B, K)
    let out = model.forward_with(inputs, mode, terms.detach_rtg);

    let err = out.action - target; // (B, K, act)
    let se = (err.clone() * err).sum_dim(2).reshape([b, k]); // (B, K)
    let loss_action = (se * real.clone()).sum() / (n_real * act as f32); // (1)
    // `finetune` refuses an RTG loss for a model without an RTG head (return-first).
    let (Some(rtg_weight), Some(logits)) = (terms.rtg, out.rtg_logits) else {
        return (loss_action.clone(), loss_action, None);
    };
    let bins = logits.dims()[2];
    let logp = log_softmax(logits, 2); // (B, K, bins)
    let target_bin =
        Tensor::<3, Int>::from_data(TensorData::new(batch.rtg_bin.clone(), [b, k, 1]), device); // (B, K, 1)
    debug_assert!(batch.rtg_bin.iter().all(|&i| (i as usize) < bins));
    let nll = -logp.gather(2, target_bin).reshape([b, k]); // (B, K)
    let loss_rtg = (nll * real).sum() / n_real; // (1)
    // Eq. 2: the action term plus the (weighted) RTG term.
    let total = match terms.action {
        true => loss_action.clone() + loss_rtg.clone() * rtg_weight,
        false => loss_rtg.clone() * rtg_weight,
    };
    (total, loss_action.detach(), Some(loss_rtg.detach()))
}

/// The same parameters (ids and values) as new autodiff leaves, trainable where they were.
struct FreshLeaves;

impl burn::module::ModuleMapper for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, value, mapper) = param.consume();
        let trainable = value.is_require_grad();
        Param::from_mapped_value(id, value.detach().set_require_grad(trainable), mapper)
    }
}

/// `a + b`, parameter by parameter.
fn add_grads(model: &Pdt, mut a: GradientsParams, mut b: GradientsParams) -> GradientsParams {
    struct Add<'a> {
        a: &'a mut GradientsParams,
        b: &'a mut GradientsParams,
    }
    impl ModuleVisitor for Add<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            match (self.a.remove::<D>(p.id), self.b.remove::<D>(p.id)) {
                (Some(x), Some(y)) => self.a.register::<D>(p.id, x + y),
                (Some(x), None) | (None, Some(x)) => self.a.register::<D>(p.id, x),
                (None, None) => {}
            }
        }
    }
    model.visit(&mut Add {
        a: &mut a,
        b: &mut b,
    });
    a
}

/// The L2 norm of the gradients of the parameters `keep` selects.
fn grad_norm(model: &Pdt, grads: &GradientsParams, keep: &dyn Fn(ParamId) -> bool) -> f32 {
    struct SquaredNorm<'a> {
        grads: &'a GradientsParams,
        keep: &'a dyn Fn(ParamId) -> bool,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for SquaredNorm<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if !(self.keep)(p.id) {
                return;
            }
            if let Some(g) = self.grads.get::<D>(p.id) {
                let sq = (g.clone() * g).sum();
                self.total = Some(match self.total.take() {
                    Some(t) => t + sq,
                    None => sq,
                });
            }
        }
    }
    let mut sq = SquaredNorm {
        grads,
        keep,
        total: None,
    };
    model.visit(&mut sq);
    sq.total.map_or(0.0, |t| t.sqrt().into_scalar::<f32>())
}

/// PyTorch's `clip_grad_norm_` coefficient (eps included): what brings a gradient of norm
/// `norm` down to `max`, or 1 when it is already within (burn's own clipping works per tensor).
fn clip_coef(norm: f32, max: f32) -> f32 {
    if norm > max { max / (norm + 1e-6) } else { 1.0 }
}

/// Each parameter's gradient times `k(id)`; a factor of exactly 1 leaves a gradient untouched.
fn scale_grads(
    model: &Pdt,
    mut grads: GradientsParams,
    k: &dyn Fn(ParamId) -> f32,
) -> GradientsParams {
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        k: &'a dyn Fn(ParamId) -> f32,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let k = (self.k)(p.id);
            if k == 1.0 {
                return;
            }
            if let Some(g) = self.grads.remove::<D>(p.id) {
                self.grads.register::<D>(p.id, g * k);
            }
        }
    }
    model.visit(&mut Scale {
        grads: &mut grads,
        k,
    });
    grads
}
