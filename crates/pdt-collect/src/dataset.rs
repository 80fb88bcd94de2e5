//! One collection request -> one D4RL dataset: what `pdt collect` does between parsing its
//! arguments and printing its summary.

use std::path::{Path, PathBuf};

use pdt_data::{Cancel, D4rlFile};
use pdt_env::{EnvName, MazeLayout};
use serde::Serialize;

use crate::ars::{self, ArsConfig, ArsRun, Transition};
use crate::collect::Size;
use crate::collect::{self, Quality};
use crate::error::{CollectError, Result};
use crate::kitchen::{self, KitchenCollect, KitchenStats};
use crate::sac::{self as online, SacPolicies, SacProgress, SacRun, SacRunConfig};
use pdt_data::kitchen::KitchenReward;

/// Which algorithm trains the locomotion behaviour policies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Behaviour {
    /// Augmented Random Search: minutes, linear policies.
    #[default]
    Ars,
    /// Online SAC, as D4RL: hours for the full 1M steps, resumable.
    Sac,
}

impl Behaviour {
    /// The name flags and the registry use.
    pub fn name(self) -> &'static str {
        match self {
            Behaviour::Ars => "ars",
            Behaviour::Sac => "sac",
        }
    }
}

impl std::str::FromStr for Behaviour {
    type Err = pdt_model::NameError;

    fn from_str(s: &str) -> std::result::Result<Self, pdt_model::NameError> {
        pdt_model::parse_name("behaviour", s)
    }
}

impl std::fmt::Display for Behaviour {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectRequest {
    pub env: EnvName,
    pub behaviour: Behaviour,
    /// SAC's env-step budget (default 1M).
    pub sac_steps: Option<u64>,
    /// The behaviour policy (locomotion; maze2d always uses the waypoint controller).
    pub quality: Quality,
    /// Episodes to record (locomotion; default 100; medium-replay keeps every training rollout
    /// unless set).
    pub episodes: Option<usize>,
    /// Transitions to record (maze2d's single stream; default 100k).
    pub steps: Option<u64>,
    /// Locomotion: record exactly this many transitions instead of whole episodes (D4RL's
    /// medium and expert: 1M, medium-expert 2M); for medium-replay, the replay's first ones.
    pub transitions: Option<u64>,
    /// SAC: the medium and expert policies to record, instead of the run's (medium-replay
    /// still needs the run, retrained up to the medium policy's env step).
    pub sac_policies: Option<SacPolicies>,
    /// Seed of the policy training, the resets and the noise.
    pub seed: u64,
    /// Gaussian noise added to medium and expert actions (D4RL's policies are stochastic);
    /// kitchen's controller adds it to its free moves, a third of it in contact.
    pub action_noise: f64,
    /// Kitchen: how the recorded rewards are labelled.
    pub kitchen_reward: KitchenReward,
    /// ARS's environment-step budget (default per robot).
    pub budget_steps: Option<u64>,
    /// Where trained ARS runs are cached ([`default_cache_dir`]); SAC runs live in its `sac`
    /// subdirectory.
    pub policy_cache: PathBuf,
    pub cancel: Cancel,
}

/// Hears about ARS training, the long part of a collection (the CLI draws a bar).
pub trait CollectObserver: Sync {
    /// ARS training starts, with this environment-step budget.
    fn ars_start(&self, _budget_steps: u64) {}
    fn ars_progress(&self, _iteration: usize, _env_steps: u64, _best_eval_return: f64) {}
    /// Training finished and its run was cached at `cached`.
    fn ars_trained(&self, _run: &ArsRun, _cached: &Path) {}
    /// SAC training starts (or resumes) in `dir`.
    fn sac_start(&self, _dir: &Path, _total_steps: u64) {}
    /// An episode of SAC training ended.
    fn sac_progress(&self, _progress: &SacProgress) {}
    fn sac_trained(&self, _run: &SacRun, _dir: &Path) {}
    /// Recording about `total` transitions starts (medium, expert, medium-expert, random).
    fn record_start(&self, _total: u64) {}
    /// `done` transitions are recorded.
    fn recorded(&self, _done: u64) {}
}

impl CollectObserver for () {}

/// A collected dataset, ready to write.
pub struct Collected {
    pub file: D4rlFile,
    pub summary: CollectSummary,
    /// The medium and expert policies behind the data (locomotion, but random).
    pub policies: Option<BehaviourPolicies>,
}

/// A dataset's medium and expert behaviour policies.
#[derive(Clone, Debug)]
pub enum BehaviourPolicies {
    Ars {
        medium: crate::ars::LinearPolicy,
        expert: crate::ars::LinearPolicy,
    },
    Sac(SacPolicies),
}

impl BehaviourPolicies {
    /// Mean returns of `episodes` deterministic episodes of each (no action noise, the SAC
    /// policy's mean action), the figure D4RL-normalized quality bars are about.
    pub fn evaluate(&self, env: EnvName, episodes: usize, seed: u64) -> Result<PolicyReturns> {
        let ars = |p: &crate::ars::LinearPolicy| -> Result<f64> {
            let size = Size::Episodes(episodes);
            let eps = collect::policy_episodes(env, p, size, seed, 0.0, &|_| {})?;
            let total: f64 = eps.iter().flatten().map(|t| t.reward).sum();
            Ok(total / episodes.max(1) as f64)
        };
        Ok(match self {
            BehaviourPolicies::Ars { medium, expert } => PolicyReturns {
                medium: ars(medium)?,
                expert: ars(expert)?,
            },
            BehaviourPolicies::Sac(p) => PolicyReturns {
                medium: online::evaluate(env, &p.medium.actor, episodes, seed)?,
                expert: online::evaluate(env, &p.expert.actor, episodes, seed)?,
            },
        })
    }
}

/// What `pdt collect --json` prints.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct CollectSummary {
    pub env: String,
    pub quality: String,
    /// Trajectories as `pdt convert` will split them (maze2d's stream splits at goal changes).
    pub trajectories: usize,
    pub transitions: usize,
    pub return_mean: f64,
    pub return_min: f64,
    pub return_max: f64,
    pub d4rl_normalized_mean: f64,
    /// The evaluated returns of the ARS medium and expert policies (locomotion).
    pub policy_eval_return: Option<PolicyReturns>,
    /// The SAC run behind the policies (`--behaviour sac`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sac: Option<SacSummary>,
    /// Kitchen: the labelling rule, and how often the controller did each task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitchen: Option<KitchenStats>,
    pub seed: u64,
}

/// What `--json` says of a SAC run.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct SacSummary {
    pub run_dir: PathBuf,
    pub env_steps: u64,
    /// Training time over every leg of the run.
    pub seconds: f64,
    /// Updates per second: one over the latest leg's median update time.
    pub updates_per_s: f64,
    pub snapshots: usize,
}

#[derive(Clone, Copy, Debug, Serialize, serde::Deserialize)]
pub struct PolicyReturns {
    pub medium: f64,
    pub expert: f64,
}

/// `$XDG_CACHE_HOME/pdt/ars`, else `~/.cache/pdt/ars`.
pub fn default_cache_dir() -> PathBuf {
    cache_base().join("ars")
}

/// `$XDG_CACHE_HOME/pdt`, else `~/.cache/pdt`.
pub fn cache_base() -> PathBuf {
    std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"))
        .join("pdt")
}

/// Collects the dataset `req` asks for.
pub fn collect(req: &CollectRequest, observer: &dyn CollectObserver) -> Result<Collected> {
    let env = req.env;
    let name = env.display();
    let q = req.quality;
    let size = match req.transitions {
        Some(n) => Size::Transitions(n as usize),
        None => Size::Episodes(req.episodes.unwrap_or(100)),
    };
    if env.id == pdt_data::EnvId::Kitchen {
        return collect_kitchen(req, size, observer);
    }
    if q.is_kitchen() {
        return Err(CollectError::Unsupported {
            env: name,
            what: format!(
                "{q} is a kitchen quality; locomotion's are random, medium, medium-replay, \
                 expert and medium-expert"
            ),
        });
    }
    let size = match req.transitions {
        Some(n) => Size::Transitions(n as usize),
        None => Size::Episodes(req.episodes.unwrap_or(100)),
    };
    let mut sac_summary = None;
    let mut policies = None;
    // Transitions recorded, counted from `offset` (medium-expert's second half).
    let tick = |offset: u64| move |done: u64| observer.recorded(offset + done);
    let (episodes, goals, meta, policy_return) = if let Some(layout) = MazeLayout::of(env.id) {
        let n = req.steps.unwrap_or(100_000) as usize;
        let (stream, goals) = collect::maze_stream(layout, n, req.seed)?;
        let meta = collect::base_metadata(
            &name,
            "waypoint-controller",
            "D4RL waypoint controller (pdt)",
            req.seed,
        );
        (vec![stream], Some(goals), meta, None)
    } else if q == Quality::Random {
        let eps = collect::random_episodes(env, size, req.seed)?;
        let meta = collect::base_metadata(&name, "random", "uniform random actions", req.seed);
        (eps, None, meta, None)
    } else if req.behaviour == Behaviour::Sac {
        let mut ran = None;
        let sac = match &req.sac_policies {
            Some(p) => {
                if p.env != env.display() || p.seed != req.seed {
                    return Err(CollectError::Unsupported {
                        env: name,
                        what: format!(
                            "the SAC policies given are of {} seed {}, not seed {}",
                            p.env, p.seed, req.seed
                        ),
                    });
                }
                let defaults = SacRunConfig {
                    steps: p.config.steps,
                    ..SacRunConfig::default()
                };
                if q == Quality::MediumReplay && p.config != defaults {
                    return Err(CollectError::Unsupported {
                        env: name,
                        what: "medium-replay retrains SAC with pdt's default settings, and \
                               these policies were trained with others"
                            .into(),
                    });
                }
                if q == Quality::MediumReplay {
                    // The replay's first `transitions` need only the run's first steps.
                    let steps = p.medium.env_steps.min(req.transitions.unwrap_or(u64::MAX));
                    ran = Some(sac_run(req, Some(steps), observer)?);
                }
                p.clone()
            }
            None => {
                let (run, dir) = sac_run(req, None, observer)?;
                let p = SacPolicies::pick(&run, env)?
                    .ok_or(CollectError::Empty { env: name.clone() })?;
                ran = Some((run, dir));
                p
            }
        };
        let (medium, expert) = (&sac.medium, &sac.expert);
        let sampled = |actor, size, seed, offset| {
            online::policy_episodes(env, actor, size, seed, &tick(offset))
        };
        if q != Quality::MediumReplay {
            observer.record_start(expected(size, env));
        }
        let mut meta = collect::base_metadata(&name, q.name(), "SAC (pdt)", req.seed);
        let eps = match (q, &ran) {
            (Quality::MediumReplay, Some((_, dir))) => {
                let mut kept = online::replay_episodes(dir, env, medium.env_steps)?;
                if let Some(n) = req.transitions {
                    collect::cut(&mut kept, n as usize);
                }
                subsample(kept, req.episodes)
            }
            (Quality::Medium, _) => sampled(&medium.actor, size, req.seed, 0)?,
            (Quality::Expert, _) => sampled(&expert.actor, size, req.seed, 0)?,
            (Quality::MediumExpert, _) => {
                let (a, b) = size.halves();
                let mut e = sampled(&medium.actor, a, req.seed, 0)?;
                let after = e.iter().map(Vec::len).sum::<usize>() as u64;
                e.extend(sampled(&expert.actor, b, req.seed ^ 1, after)?);
                e
            }
            _ => unreachable!("random is handled above; medium-replay always trains"),
        };
        let policy = if q == Quality::Expert { expert } else { medium };
        meta.insert("policy".into(), online::policy_metadata(policy));
        if q == Quality::MediumExpert {
            meta.insert("expert_policy".into(), online::policy_metadata(expert));
        }
        let returns = PolicyReturns {
            medium: medium.eval_return,
            expert: expert.eval_return,
        };
        sac_summary = ran.map(|(run, dir)| SacSummary {
            run_dir: dir,
            env_steps: run.env_steps,
            seconds: run.seconds,
            updates_per_s: if run.update_seconds > 0.0 {
                1.0 / run.update_seconds
            } else {
                0.0
            },
            snapshots: run.snapshots.len(),
        });
        policies = Some(BehaviourPolicies::Sac(sac));
        (eps, None, meta, Some(returns))
    } else {
        let mut cfg = ArsConfig::for_env(env);
        if let Some(b) = req.budget_steps {
            cfg.budget_steps = b;
        }
        let run = ars_run(req, &cfg, observer)?;
        let mut meta = collect::base_metadata(&name, q.name(), "ARS V2-t (pdt)", req.seed);
        let (medium, expert) = (run.medium(), run.expert());
        let noisy = |policy, size, seed, offset| {
            collect::policy_episodes(env, policy, size, seed, req.action_noise, &tick(offset))
        };
        if q != Quality::MediumReplay {
            observer.record_start(expected(size, env));
        }
        let eps = match q {
            Quality::MediumReplay => {
                // Re-run training up to the medium policy, keeping every rollout: the same seed
                // replays the same run.
                let (_, mut kept) = ars::train(
                    env,
                    req.seed,
                    &cfg,
                    Some(medium.iteration),
                    true,
                    &|_, _, _| {},
                    &req.cancel,
                )?;
                if let Some(n) = req.transitions {
                    collect::cut(&mut kept, n as usize);
                }
                subsample(kept, req.episodes)
            }
            Quality::Medium => noisy(&medium.policy, size, req.seed, 0)?,
            Quality::Expert => noisy(&expert.policy, size, req.seed, 0)?,
            Quality::MediumExpert => {
                let (a, b) = size.halves();
                let mut e = noisy(&medium.policy, a, req.seed, 0)?;
                let after = e.iter().map(Vec::len).sum::<usize>() as u64;
                e.extend(noisy(&expert.policy, b, req.seed ^ 1, after)?);
                e
            }
            Quality::Random => unreachable!("handled above"),
            Quality::Complete | Quality::Partial | Quality::Mixed => {
                unreachable!("kitchen's, refused above")
            }
        };
        meta.insert(
            "policy".into(),
            collect::policy_metadata(collect::pick(&run, q)),
        );
        if q == Quality::MediumExpert {
            meta.insert("expert_policy".into(), collect::policy_metadata(expert));
        }
        let returns = PolicyReturns {
            medium: medium.eval_return,
            expert: expert.eval_return,
        };
        policies = Some(BehaviourPolicies::Ars {
            medium: medium.policy.clone(),
            expert: expert.policy.clone(),
        });
        (eps, None, meta, Some(returns))
    };
    let file = collect::to_d4rl(&episodes, goals.as_deref(), meta)?;
    let quality = if env.is_maze() {
        "waypoint-controller"
    } else {
        q.name()
    };
    let mut summary = summarize(&episodes, env, quality, policy_return, req.seed);
    summary.sac = sac_summary;
    Ok(Collected {
        file,
        summary,
        policies,
    })
}

/// Kitchen: the scripted controller's episodes, labelled by the request's rule.
fn collect_kitchen(
    req: &CollectRequest,
    size: Size,
    observer: &dyn CollectObserver,
) -> Result<Collected> {
    let (env, q) = (req.env, req.quality);
    if !q.is_kitchen() {
        return Err(CollectError::Unsupported {
            env: env.display(),
            what: format!(
                "kitchen's qualities are its scripted controller's plans, complete, partial and \
                 mixed, not {q}"
            ),
        });
    }
    let kreq = KitchenCollect {
        quality: q,
        size,
        seed: req.seed,
        action_noise: req.action_noise,
        reward: req.kitchen_reward,
    };
    observer.record_start(expected(size, env));
    let eps = kitchen::episodes(&kreq, &|n| observer.recorded(n))?;
    let stats = kitchen::stats(&eps, req.kitchen_reward);
    let episodes: Vec<Vec<Transition>> = eps.into_iter().map(|e| e.transitions).collect();
    let mut meta = collect::base_metadata(
        &env.display(),
        q.name(),
        "scripted DLS-IK controller (pdt)",
        req.seed,
    );
    let text = |s: &str| collect::scalar(pdt_data::Values::Str(vec![s.to_string()]));
    meta.insert("kitchen_reward".into(), text(req.kitchen_reward.name()));
    meta.insert(
        "action_noise".into(),
        collect::scalar(pdt_data::Values::F64(vec![req.action_noise])),
    );
    let file = collect::to_d4rl(&episodes, None, meta)?;
    let mut summary = summarize(&episodes, env, q.name(), None, req.seed);
    summary.kitchen = Some(stats);
    Ok(Collected {
        file,
        summary,
        policies: None,
    })
}

/// About how many transitions `size` records (whole episodes: at the env's episode length).
fn expected(size: Size, env: EnvName) -> u64 {
    match size {
        Size::Transitions(n) => n as u64,
        Size::Episodes(n) => (n * env.id.max_episode_steps()) as u64,
    }
}

/// At most `n` of the replay's episodes, evenly spaced through training.
fn subsample(kept: Vec<Vec<Transition>>, n: Option<usize>) -> Vec<Vec<Transition>> {
    match n {
        Some(n) if n < kept.len() => {
            let stride = kept.len() as f64 / n as f64;
            (0..n)
                .map(|i| kept[(i as f64 * stride) as usize].clone())
                .collect()
        }
        _ => kept,
    }
}

/// The SAC run for the request's (env, seed), trained or resumed in the cache up to the
/// budget (`steps`, else the request's), its snapshots cut to the budget (a longer run in the
/// same directory serves a shorter request).
fn sac_run(
    req: &CollectRequest,
    steps: Option<u64>,
    observer: &dyn CollectObserver,
) -> Result<(SacRun, PathBuf)> {
    let cfg = SacRunConfig {
        steps: steps.or(req.sac_steps).unwrap_or(1_000_000),
        ..SacRunConfig::default()
    };
    let dir = req
        .policy_cache
        .join("sac")
        .join(format!("{}-seed{}", req.env.display(), req.seed));
    observer.sac_start(&dir, cfg.steps);
    let mut run = online::train(
        req.env,
        req.seed,
        &cfg,
        &dir,
        &|p| observer.sac_progress(p),
        &req.cancel,
    )?;
    run.snapshots.retain(|s| s.env_steps <= cfg.steps);
    observer.sac_trained(&run, &dir);
    Ok((run, dir))
}

/// The cached ARS run for the request's (env, seed, config), training it if needed.
fn ars_run(
    req: &CollectRequest,
    cfg: &ArsConfig,
    observer: &dyn CollectObserver,
) -> Result<ArsRun> {
    let key = format!(
        "{}-seed{}-n{}-b{}-a{}-nu{}-s{}.json",
        req.env.display(),
        req.seed,
        cfg.directions,
        cfg.top,
        cfg.step_size,
        cfg.noise,
        cfg.budget_steps
    );
    let cache = &req.policy_cache;
    let path = cache.join(key);
    // A missing or unreadable cache entry just means training again.
    if let Ok(text) = std::fs::read_to_string(&path)
        && let Ok(run) = serde_json::from_str::<ArsRun>(&text)
        && &run.config == cfg
        && run.seed == req.seed
    {
        return Ok(run);
    }
    observer.ars_start(cfg.budget_steps);
    let (run, _) = ars::train(
        req.env,
        req.seed,
        cfg,
        None,
        false,
        &|it, steps, best| observer.ars_progress(it, steps, best),
        &req.cancel,
    )?;
    let cache_err = |path: &Path, e: String| CollectError::Cache {
        path: path.to_path_buf(),
        detail: e,
    };
    std::fs::create_dir_all(cache).map_err(|e| cache_err(cache, e.to_string()))?;
    let text = serde_json::to_string(&run).map_err(|e| cache_err(&path, e.to_string()))?;
    pdt_data::write_atomic(&path, text.as_bytes())?;
    observer.ars_trained(&run, &path);
    Ok(run)
}

fn summarize(
    episodes: &[Vec<Transition>],
    env: EnvName,
    quality: &str,
    policy_eval_return: Option<PolicyReturns>,
    seed: u64,
) -> CollectSummary {
    // Per trajectory as `pdt convert` will split them (maze2d's stream splits at goal changes).
    let mut returns = Vec::new();
    let mut acc = None;
    for t in episodes.iter().flatten() {
        *acc.get_or_insert(0.0) += t.reward;
        if t.terminated || t.truncated {
            returns.extend(acc.take());
        }
    }
    returns.extend(acc);
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    CollectSummary {
        env: env.display(),
        quality: quality.into(),
        trajectories: returns.len(),
        transitions: episodes.iter().map(Vec::len).sum(),
        return_mean: mean,
        return_min: returns.iter().copied().fold(f64::INFINITY, f64::min),
        return_max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        d4rl_normalized_mean: env.id.reference().normalize(mean),
        policy_eval_return,
        sac: None,
        kitchen: None,
        seed,
    }
}
