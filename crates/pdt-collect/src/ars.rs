//! Augmented Random Search (Mania, Guy and Recht 2018, "V2-t"): linear policies on running-
//! normalized states, antithetic random directions, the top-b directions' update. The behaviour
//! policies of `pdt collect` (SPEC.md §6).
//!
//! Deterministic for a seed whatever the thread count: every direction is drawn from one seeded
//! stream in order, every rollout has its own reset seed, rollouts run in parallel but their
//! results (returns, state statistics) are combined in index order.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{CollectError, Result};
use pdt_data::Cancel;
use pdt_env::{EnvName, Environment, make_env};

/// ARS hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArsConfig {
    /// N: directions per iteration.
    pub directions: usize,
    /// b: best directions used in the update.
    pub top: usize,
    /// alpha.
    pub step_size: f64,
    /// nu.
    pub noise: f64,
    /// Subtract the per-step healthy bonus from training rewards (Hopper, Walker2d), which
    /// otherwise rewards standing still.
    pub subtract_alive_bonus: bool,
    /// Stop after this many environment steps.
    pub budget_steps: u64,
    /// Evaluate the current policy every this many iterations.
    pub eval_every: usize,
    pub eval_episodes: usize,
}

impl ArsConfig {
    /// The settings SPEC.md §6 records for each robot.
    pub fn for_env(env: EnvName) -> ArsConfig {
        use pdt_data::EnvId;
        let (directions, top, step_size, noise, alive, budget) = match env.id {
            EnvId::Halfcheetah => (32, 4, 0.02, 0.03, false, 3_000_000),
            EnvId::Hopper => (8, 4, 0.01, 0.025, true, 2_000_000),
            _ => (40, 30, 0.03, 0.025, true, 3_000_000),
        };
        ArsConfig {
            directions,
            top,
            step_size,
            noise,
            subtract_alive_bonus: alive,
            budget_steps: budget,
            eval_every: 5,
            eval_episodes: 3,
        }
    }
}

/// A linear policy `a = clip(M (s - mean) / std, -1, 1)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearPolicy {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[act_dim, obs_dim]`, row-major.
    pub weights: Vec<f64>,
    pub obs_mean: Vec<f64>,
    pub obs_std: Vec<f64>,
}

impl LinearPolicy {
    pub fn zeros(obs_dim: usize, act_dim: usize) -> LinearPolicy {
        LinearPolicy {
            obs_dim,
            act_dim,
            weights: vec![0.0; obs_dim * act_dim],
            obs_mean: vec![0.0; obs_dim],
            obs_std: vec![1.0; obs_dim],
        }
    }

    pub fn act(&self, obs: &[f64], perturb: Option<(&[f64], f64)>) -> Vec<f32> {
        let x: Vec<f64> = obs
            .iter()
            .zip(&self.obs_mean)
            .zip(&self.obs_std)
            .map(|((o, m), s)| (o - m) / s)
            .collect();
        (0..self.act_dim)
            .map(|i| {
                let row = i * self.obs_dim;
                let a: f64 = (0..self.obs_dim)
                    .map(|j| {
                        let w =
                            self.weights[row + j] + perturb.map_or(0.0, |(d, nu)| nu * d[row + j]);
                        w * x[j]
                    })
                    .sum();
                a.clamp(-1.0, 1.0) as f32
            })
            .collect()
    }
}

/// Running mean and variance (Chan et al.'s parallel combination of Welford's statistics).
#[derive(Clone, Debug, Default)]
struct Stats {
    n: f64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Stats {
    fn new(dim: usize) -> Stats {
        Stats {
            n: 0.0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    fn push(&mut self, x: &[f64]) {
        self.n += 1.0;
        for ((m, m2), &v) in self.mean.iter_mut().zip(&mut self.m2).zip(x) {
            let d = v - *m;
            *m += d / self.n;
            *m2 += d * (v - *m);
        }
    }

    fn merge(&mut self, o: &Stats) {
        if o.n == 0.0 {
            return;
        }
        let n = self.n + o.n;
        for i in 0..self.mean.len() {
            let d = o.mean[i] - self.mean[i];
            self.mean[i] += d * o.n / n;
            self.m2[i] += o.m2[i] + d * d * self.n * o.n / n;
        }
        self.n = n;
    }

    fn std(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m2| {
                let s = (m2 / self.n.max(1.0)).sqrt();
                if s < 1e-8 { 1.0 } else { s }
            })
            .collect()
    }
}

/// One step of a rollout, as `pdt collect` writes it.
#[derive(Clone, Debug)]
pub struct Transition {
    pub obs: Vec<f64>,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub action: Vec<f32>,
    pub reward: f64,
    pub next_obs: Vec<f64>,
    pub terminated: bool,
    pub truncated: bool,
}

/// A rollout's true return, its training return, its states and (when asked) its steps.
pub struct Rollout {
    pub ret: f64,
    pub train_ret: f64,
    pub steps: usize,
    stats: Stats,
    pub transitions: Vec<Transition>,
}

/// Runs one episode of `policy` (optionally perturbed, optionally with Gaussian action noise).
pub fn rollout(
    env: &mut dyn Environment,
    policy: &LinearPolicy,
    perturb: Option<(&[f64], f64)>,
    seed: u64,
    alive_bonus: f64,
    record: bool,
    action_noise: Option<(f64, u64)>,
) -> Rollout {
    let mut noise_rng = action_noise.map(|(sigma, s)| (sigma, ChaCha8Rng::seed_from_u64(s)));
    let mut act = |obs: &[f64]| {
        let mut action = policy.act(obs, perturb);
        if let Some((sigma, rng)) = noise_rng.as_mut() {
            for a in &mut action {
                let z: f64 = StandardNormal.sample(rng);
                *a = (f64::from(*a) + *sigma * z).clamp(-1.0, 1.0) as f32;
            }
        }
        action
    };
    rollout_with(env, &mut act, seed, alive_bonus, record)
}

/// Runs one episode with actions from `act(obs)`, from a reset with `seed`.
pub fn rollout_with(
    env: &mut dyn Environment,
    act: &mut dyn FnMut(&[f64]) -> Vec<f32>,
    seed: u64,
    alive_bonus: f64,
    record: bool,
) -> Rollout {
    let mut obs = env.reset(Some(seed));
    let mut stats = Stats::new(obs.len());
    let (mut ret, mut train_ret, mut steps) = (0.0, 0.0, 0);
    let mut transitions = Vec::new();
    loop {
        stats.push(&obs);
        let action = act(&obs);
        let (qpos, qvel) = if record {
            (env.qpos(), env.qvel())
        } else {
            (Vec::new(), Vec::new())
        };
        let Ok(step) = env.step(&action) else {
            // An unstable simulation ends the rollout; its steps so far still count.
            break;
        };
        steps += 1;
        ret += step.reward;
        train_ret += step.reward - alive_bonus;
        let done = step.terminated || step.truncated;
        if record {
            transitions.push(Transition {
                obs: obs.clone(),
                qpos,
                qvel,
                action,
                reward: step.reward,
                next_obs: step.obs.clone(),
                terminated: step.terminated,
                truncated: step.truncated,
            });
        }
        obs = step.obs;
        if done {
            break;
        }
    }
    Rollout {
        ret,
        train_ret,
        steps,
        stats,
        transitions,
    }
}

/// A policy kept during training, with its evaluated return.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Snapshot {
    pub iteration: usize,
    pub env_steps: u64,
    pub eval_return: f64,
    pub policy: LinearPolicy,
}

/// Everything a training run produced (the cache `pdt collect` keeps).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ArsRun {
    pub env: String,
    pub seed: u64,
    pub config: ArsConfig,
    pub snapshots: Vec<Snapshot>,
    pub env_steps: u64,
    pub seconds: f64,
}

impl ArsRun {
    /// The best evaluated policy (policies sometimes collapse: never just the latest).
    pub fn expert(&self) -> &Snapshot {
        self.snapshots
            .iter()
            .max_by(|a, b| a.eval_return.total_cmp(&b.eval_return))
            .unwrap_or(&self.snapshots[0])
    }

    /// The first policy within reach of a third of the expert's return (the closest one).
    pub fn medium(&self) -> &Snapshot {
        let target = self.expert().eval_return / 3.0;
        self.snapshots
            .iter()
            .min_by(|a, b| {
                (a.eval_return - target)
                    .abs()
                    .total_cmp(&(b.eval_return - target).abs())
            })
            .unwrap_or(&self.snapshots[0])
    }
}

fn rollout_seed(seed: u64, iteration: usize, k: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((iteration as u64) << 20)
        .wrapping_add(k as u64)
}

/// Trains ARS for the budget or `stop_after` iterations. With `record`, every training rollout
/// comes back as transitions (medium-replay); `progress(iteration, env_steps, best)` reports
/// along the way.
pub fn train(
    env: EnvName,
    seed: u64,
    cfg: &ArsConfig,
    stop_after: Option<usize>,
    record: bool,
    progress: &(dyn Fn(usize, u64, f64) + Sync),
    cancel: &Cancel,
) -> Result<(ArsRun, Vec<Vec<Transition>>)> {
    let started = std::time::Instant::now();
    let probe = make_env(env)?;
    let (obs_dim, act_dim) = (probe.obs_dim(), probe.act_dim());
    let name = probe.name();
    let alive = if cfg.subtract_alive_bonus { 1.0 } else { 0.0 };
    let mut envs: Vec<std::sync::Mutex<Box<dyn Environment>>> = (0..2 * cfg.directions)
        .map(|_| make_env(env).map(std::sync::Mutex::new))
        .collect::<std::result::Result<_, pdt_env::EnvError>>()?;
    let mut eval_envs: Vec<Box<dyn Environment>> = (0..cfg.eval_episodes.max(1))
        .map(|_| make_env(env))
        .collect::<std::result::Result<_, pdt_env::EnvError>>()?;
    let mut policy = LinearPolicy::zeros(obs_dim, act_dim);
    let mut stats = Stats::new(obs_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut env_steps = 0u64;
    let mut snapshots = Vec::new();
    let mut kept = Vec::new();
    let mut iteration = 0usize;
    let n_w = obs_dim * act_dim;
    let evaluate = |policy: &LinearPolicy, eval_envs: &mut Vec<Box<dyn Environment>>, it: usize| {
        let rets: Vec<f64> = eval_envs
            .par_iter_mut()
            .enumerate()
            .map(|(e, env)| {
                rollout(
                    env.as_mut(),
                    policy,
                    None,
                    rollout_seed(!seed, it, e),
                    0.0,
                    false,
                    None,
                )
                .ret
            })
            .collect();
        rets.iter().sum::<f64>() / rets.len() as f64
    };
    let snapshot = |policy: &LinearPolicy,
                    eval_envs: &mut Vec<Box<dyn Environment>>,
                    iteration,
                    env_steps| Snapshot {
        iteration,
        env_steps,
        eval_return: evaluate(policy, eval_envs, iteration),
        policy: policy.clone(),
    };
    while env_steps < cfg.budget_steps && stop_after.is_none_or(|s| iteration < s) {
        if cancel.is_cancelled() {
            return Err(CollectError::Interrupted { iteration });
        }
        let deltas: Vec<Vec<f64>> = (0..cfg.directions)
            .map(|_| (0..n_w).map(|_| StandardNormal.sample(&mut rng)).collect())
            .collect();
        let results: Vec<Rollout> = envs
            .par_iter_mut()
            .enumerate()
            .map(|(i, env)| {
                let (k, sign) = (i / 2, if i % 2 == 0 { 1.0 } else { -1.0 });
                let env = env.get_mut().unwrap_or_else(|e| e.into_inner());
                let delta: Vec<f64> = deltas[k].iter().map(|d| sign * d).collect();
                rollout(
                    env.as_mut(),
                    &policy,
                    Some((&delta, cfg.noise)),
                    rollout_seed(seed, iteration, k),
                    alive,
                    record,
                    None,
                )
            })
            .collect();
        for r in &results {
            env_steps += r.steps as u64;
            stats.merge(&r.stats);
        }
        // Rank directions by the better of their two rollouts; update from the top b.
        let mut order: Vec<usize> = (0..cfg.directions).collect();
        let score = |k: usize| results[2 * k].train_ret.max(results[2 * k + 1].train_ret);
        order.sort_by(|&a, &b| score(b).total_cmp(&score(a)).then(a.cmp(&b)));
        let top = &order[..cfg.top.min(cfg.directions)];
        let used: Vec<f64> = top
            .iter()
            .flat_map(|&k| [results[2 * k].train_ret, results[2 * k + 1].train_ret])
            .collect();
        let mean = used.iter().sum::<f64>() / used.len() as f64;
        let sigma =
            (used.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / used.len() as f64).sqrt();
        let scale = cfg.step_size / (top.len() as f64 * sigma.max(1e-8));
        for &k in top {
            let diff = results[2 * k].train_ret - results[2 * k + 1].train_ret;
            for (w, d) in policy.weights.iter_mut().zip(&deltas[k]) {
                *w += scale * diff * d;
            }
        }
        if record {
            kept.extend(results.into_iter().map(|r| r.transitions));
        }
        // V2: the states seen so far normalize the next iteration's rollouts.
        policy.obs_mean = stats.mean.clone();
        policy.obs_std = stats.std();
        iteration += 1;
        if iteration.is_multiple_of(cfg.eval_every) {
            snapshots.push(snapshot(&policy, &mut eval_envs, iteration, env_steps));
            let best = snapshots
                .iter()
                .map(|s| s.eval_return)
                .fold(f64::NEG_INFINITY, f64::max);
            progress(iteration, env_steps, best);
        }
    }
    if snapshots.is_empty() {
        snapshots.push(snapshot(&policy, &mut eval_envs, iteration, env_steps));
    }
    Ok((
        ArsRun {
            env: name,
            seed,
            config: cfg.clone(),
            snapshots,
            env_steps,
            seconds: started.elapsed().as_secs_f64(),
        },
        kept,
    ))
}
