//! Online SAC against pdt's MuJoCo envs: the behaviour policies D4RL made its locomotion datasets
//! with (expert = a fully trained SAC policy, medium = an early-stopped one at about a third of
//! D4RL's expert return, medium-replay = the replay buffer up to it). pdt-rl's [`SacLearner`]
//! does the updates; this module steps the env (CleanRL/rlkit: uniform random actions for the
//! first steps, then the stochastic policy, one update per env step), evaluates the
//! deterministic policy every `eval_every` steps and keeps each evaluated policy as a
//! [`SacSnapshot`].
//!
//! A run lives in a directory (locked while a process trains it), so a multi-hour run survives a
//! kill: `replay.bin`, every
//! transition so far, appended (fixed-size records, the medium-replay data); and `state.mpk`,
//! written atomically at episode ends every `save_every` steps (and on a stop): the learner, the
//! loop's stream position, the snapshots and how many records of `replay.bin` are real. Resuming
//! reads both, drops records past the state's count, and continues exactly: episodes reset
//! from seeds that are functions of the run's seed and the episode's index, so nothing of the
//! env but its physics state needs saving, and a save is only ever at an episode's end.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use pdt_data::{Cancel, MetaArray, MetaNode, Values};
use pdt_env::{EnvName, Environment, make_env};
use pdt_model::mlp::CpuActor;
use pdt_rl::{SacConfig, SacLearner, SacState, Transitions};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::ars::{Transition, rollout_with};
use crate::collect::{Recorded, Size, episodes_of, scalar};
use crate::error::{CollectError, Result};

/// A SAC run's budget and cadence (env steps), and the learner's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacRunConfig {
    pub sac: SacConfig,
    /// Env steps in all (D4RL's experts: 1M).
    pub steps: u64,
    /// Uniform random actions, and no updates, for this many steps first.
    pub random_steps: u64,
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// Steps between saves (at the next episode end).
    pub save_every: u64,
}

impl Default for SacRunConfig {
    fn default() -> Self {
        SacRunConfig {
            sac: SacConfig::default(),
            steps: 1_000_000,
            random_steps: 5_000,
            eval_every: 10_000,
            eval_episodes: 10,
            save_every: 20_000,
        }
    }
}

/// A policy kept during training, with its evaluated return (deterministic actions).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SacSnapshot {
    pub env_steps: u64,
    pub eval_return: f64,
    pub actor: CpuActor,
}

/// A SAC snapshot's actor as D4RL's `metadata/policy` group names rlkit's: `fc0`, `fc1`, ...
/// for the hidden layers, `last_fc` (the mean) and `last_fc_log_std`, each `weight`
/// `[out, in]` (torch's layout) and `bias` `[out]`; and its evaluated return.
pub fn policy_metadata(snapshot: &SacSnapshot) -> MetaNode {
    let layer = |k: usize, w: Vec<f64>, b: Vec<f64>| {
        let n = b.len();
        MetaNode::Group(BTreeMap::from([
            (
                "weight".to_string(),
                MetaNode::Array(MetaArray {
                    shape: vec![n as u64, k as u64],
                    values: Values::F64(w),
                }),
            ),
            (
                "bias".to_string(),
                MetaNode::Array(MetaArray {
                    shape: vec![n as u64],
                    values: Values::F64(b),
                }),
            ),
        ]))
    };
    // Columns `cols` of a [k, n] row-major layer, transposed to [out, in].
    let torch = |d: &pdt_model::fused::relu_mlp::Dense, cols: std::ops::Range<usize>| {
        let w = cols
            .clone()
            .flat_map(|j| (0..d.k).map(move |i| f64::from(d.w[i * d.n + j])))
            .collect();
        let b = cols.map(|j| f64::from(d.b[j])).collect();
        layer(d.k, w, b)
    };
    let layers = &snapshot.actor.net.layers;
    let act = snapshot.actor.act_dim;
    let mut group = BTreeMap::new();
    if let Some((last, hidden)) = layers.split_last() {
        for (i, d) in hidden.iter().enumerate() {
            group.insert(format!("fc{i}"), torch(d, 0..d.n));
        }
        group.insert("last_fc".to_string(), torch(last, 0..act));
        group.insert("last_fc_log_std".to_string(), torch(last, act..2 * act));
    }
    group.insert(
        "eval_return".to_string(),
        scalar(Values::F64(vec![snapshot.eval_return])),
    );
    group.insert(
        "env_steps".to_string(),
        scalar(Values::I64(vec![snapshot.env_steps as i64])),
    );
    MetaNode::Group(group)
}

/// What a run has produced so far.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SacRun {
    pub env: String,
    pub seed: u64,
    pub config: SacRunConfig,
    pub snapshots: Vec<SacSnapshot>,
    pub env_steps: u64,
    /// Training time so far, over every resumed leg.
    pub seconds: f64,
    /// The median time of one update (batch draw included) in the latest leg (0 before any).
    #[serde(default)]
    pub update_seconds: f64,
}

impl SacRun {
    /// The best evaluated policy (SAC's returns dip: never just the latest).
    pub fn expert(&self) -> Option<&SacSnapshot> {
        self.snapshots
            .iter()
            .max_by(|a, b| a.eval_return.total_cmp(&b.eval_return))
    }

    /// The `k` snapshots nearest [`crate::collect::medium_target`] by their training-time
    /// evaluations, nearest first (the earliest of equals).
    pub fn medium_candidates(&self, k: usize) -> Vec<&SacSnapshot> {
        let Some(expert) = self.expert() else {
            return Vec::new();
        };
        let target = crate::collect::medium_target(&self.env, expert.eval_return);
        let mut near: Vec<&SacSnapshot> = self.snapshots.iter().collect();
        near.sort_by(|a, b| {
            (a.eval_return - target)
                .abs()
                .total_cmp(&(b.eval_return - target).abs())
        });
        near.truncate(k);
        near
    }
}

/// Snapshots nearest the medium target that [`SacPolicies::pick`] evaluates again.
pub const MEDIUM_CANDIDATES: usize = 5;
/// Fresh episodes each of them gets, their seeds drawn from the run's seed xor this one
/// (unlike the training-time evaluations' and a build report's).
pub const MEDIUM_EPISODES: usize = 30;
pub const MEDIUM_SEED: u64 = 0x3ED1;

/// A run's two behaviour policies on their own (`pdt collect --save-policies`, about 0.7
/// MB): what the registry ships, so medium, expert and medium-expert rebuild in minutes, and
/// medium-replay knows how far to retrain, without the hours of SAC behind them.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacPolicies {
    pub env: String,
    pub seed: u64,
    pub config: SacRunConfig,
    /// Env steps the run had trained when the policies were picked.
    pub env_steps: u64,
    pub medium: SacSnapshot,
    pub expert: SacSnapshot,
    /// Every snapshot's (env steps, evaluated return): the run's learning curve.
    pub curve: Vec<(u64, f64)>,
}

impl SacPolicies {
    /// The run's expert (its best snapshot) and medium (none before its first evaluation).
    /// A snapshot's 10 training-time episodes are too few to pick the medium by: while SAC is
    /// learning its returns swing from one snapshot to the next (Walker2d: 703, 1,643, 2,040,
    /// 934 at 130k-160k steps), and the snapshot that read nearest the target is mostly the one
    /// that read luckiest. So the [`MEDIUM_CANDIDATES`] nearest are evaluated again on
    /// [`MEDIUM_EPISODES`] fresh episodes each, and the nearest by that is the medium.
    pub fn pick(run: &SacRun, env: EnvName) -> Result<Option<SacPolicies>> {
        let Some(expert) = run.expert() else {
            return Ok(None);
        };
        let target = crate::collect::medium_target(&run.env, expert.eval_return);
        let mut medium: Option<(f64, &SacSnapshot)> = None;
        for s in run.medium_candidates(MEDIUM_CANDIDATES) {
            let ret = evaluate(env, &s.actor, MEDIUM_EPISODES, run.seed ^ MEDIUM_SEED)?;
            if medium.is_none_or(|(best, _)| (ret - target).abs() < (best - target).abs()) {
                medium = Some((ret, s));
            }
        }
        let Some((_, medium)) = medium else {
            return Ok(None);
        };
        Ok(Some(SacPolicies {
            env: run.env.clone(),
            seed: run.seed,
            config: run.config.clone(),
            env_steps: run.env_steps,
            medium: medium.clone(),
            expert: expert.clone(),
            curve: run
                .snapshots
                .iter()
                .map(|s| (s.env_steps, s.eval_return))
                .collect(),
        }))
    }

    /// Reads policies written by [`SacPolicies::write`]; `origin` names them in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<SacPolicies> {
        rmp_serde::from_slice(bytes)
            .map_err(|e| io_err(origin, format!("not a pdt SAC policies file: {e}")))
    }

    pub fn read(path: &Path) -> Result<SacPolicies> {
        let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
        SacPolicies::from_bytes(&bytes, path)
    }

    /// Writes them atomically (msgpack).
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = rmp_serde::to_vec_named(self).map_err(|e| io_err(path, e))?;
        Ok(pdt_data::write_atomic(path, &bytes)?)
    }
}

/// `state.mpk`: the run and everything the loop needs to continue exactly.
#[derive(Serialize, Deserialize)]
struct SavedRun {
    run: SacRun,
    episodes: u64,
    /// Records of `replay.bin` that belong to the run.
    replay_len: u64,
    /// Position of the loop's stream (random actions, policy noise, batch indices).
    rng_word_pos: u128,
    learner: SacState,
}

/// What the observer hears.
#[derive(Clone, Copy, Debug)]
pub struct SacProgress {
    pub env_steps: u64,
    pub total_steps: u64,
    pub episodes: u64,
    /// The latest and the best evaluated return so far.
    pub last_eval: Option<f64>,
    pub best_eval: Option<f64>,
}

/// The sizes of one replay record.
#[derive(Clone, Copy, Debug)]
struct Layout {
    obs: usize,
    act: usize,
    nq: usize,
    nv: usize,
}

impl Layout {
    /// obs, action, reward, next obs (f32), terminated, truncated (u8), qpos, qvel (f64).
    fn record_bytes(self) -> usize {
        4 * (2 * self.obs + self.act + 1) + 2 + 8 * (self.nq + self.nv)
    }

    fn encode(self, t: &Transition, out: &mut Vec<u8>) {
        let f32s = t.obs.iter().map(|&x| x as f32);
        f32s.for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        t.action
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        out.extend_from_slice(&(t.reward as f32).to_le_bytes());
        for x in &t.next_obs {
            out.extend_from_slice(&(*x as f32).to_le_bytes());
        }
        out.push(u8::from(t.terminated));
        out.push(u8::from(t.truncated));
        for x in t.qpos.iter().chain(&t.qvel) {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }

    fn decode(self, b: &[u8]) -> Transition {
        let mut at = 0;
        let mut f32s = |n: usize| -> Vec<f32> {
            let v = b[at..at + 4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            at += 4 * n;
            v
        };
        let obs = f32s(self.obs).into_iter().map(f64::from).collect();
        let action = f32s(self.act);
        let reward = f64::from(f32s(1)[0]);
        let next_obs = f32s(self.obs).into_iter().map(f64::from).collect();
        let (terminated, truncated) = (b[at] != 0, b[at + 1] != 0);
        at += 2;
        let f64s: Vec<f64> = b[at..at + 8 * (self.nq + self.nv)]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        let (qpos, qvel) = f64s.split_at(self.nq);
        Transition {
            obs,
            qpos: qpos.to_vec(),
            qvel: qvel.to_vec(),
            action,
            reward,
            next_obs,
            terminated,
            truncated,
        }
    }
}

/// A transition into the learner's replay: states as f32, and only a true termination cuts
/// the bootstrap (a time limit does not).
fn push(replay: &mut Transitions, t: &Transition) {
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (s, s2) = (f32s(&t.obs), f32s(&t.next_obs));
    replay.push(&s, &t.action, t.reward as f32, &s2, t.terminated);
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CollectError {
    CollectError::Cache {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

/// The run directory's two files.
pub fn state_path(dir: &Path) -> PathBuf {
    dir.join("state.mpk")
}

pub fn replay_path(dir: &Path) -> PathBuf {
    dir.join("replay.bin")
}

/// The reset seed of episode `i` (training, or evaluation `k` of round `i`).
fn episode_seed(seed: u64, i: u64, k: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(i << 16)
        .wrapping_add(k)
}

/// The mean return of `episodes` deterministic episodes of `actor`, in parallel.
pub fn evaluate(env: EnvName, actor: &CpuActor, episodes: usize, seed: u64) -> Result<f64> {
    let rets: Vec<f64> = (0..episodes.max(1))
        .into_par_iter()
        .map(|k| {
            let mut e = make_env(env)?;
            let mut act = |obs: &[f64]| {
                let s: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
                actor.act(&s, None)
            };
            Ok(rollout_with(
                e.as_mut(),
                &mut act,
                episode_seed(seed, 0, k as u64),
                0.0,
                false,
            )
            .ret)
        })
        .collect::<Result<_>>()?;
    Ok(rets.iter().sum::<f64>() / rets.len() as f64)
}

/// Episodes of a snapshot's stochastic policy (D4RL sampled its datasets' actions), recorded.
pub fn policy_episodes(
    env: EnvName,
    actor: &CpuActor,
    size: Size,
    seed: u64,
    recorded: Recorded,
) -> Result<Vec<Vec<Transition>>> {
    let episode = |i: u64| {
        let mut e = make_env(env)?;
        let s = seed.wrapping_mul(1_000_003).wrapping_add(i);
        let mut rng = ChaCha8Rng::seed_from_u64(s ^ 0x5AC);
        let mut act = |obs: &[f64]| {
            let x: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
            let eps: Vec<f32> = (0..actor.act_dim)
                .map(|_| StandardNormal.sample(&mut rng))
                .collect();
            actor.act(&x, Some(&eps))
        };
        Ok(rollout_with(e.as_mut(), &mut act, s, 0.0, true).transitions)
    };
    episodes_of(size, episode, recorded)
}

/// The run's transitions of the first `env_steps` steps, as episodes (medium-replay).
pub fn replay_episodes(dir: &Path, env: EnvName, env_steps: u64) -> Result<Vec<Vec<Transition>>> {
    let layout = layout_of(make_env(env)?.as_ref());
    let path = replay_path(dir);
    let mut bytes = Vec::new();
    File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| io_err(&path, e))?;
    let rec = layout.record_bytes();
    let n = (bytes.len() / rec).min(env_steps as usize);
    let mut episodes = vec![Vec::new()];
    for chunk in bytes[..n * rec].chunks_exact(rec) {
        let t = layout.decode(chunk);
        let end = t.terminated || t.truncated;
        if let Some(e) = episodes.last_mut() {
            e.push(t);
        }
        if end {
            episodes.push(Vec::new());
        }
    }
    episodes.retain(|e| !e.is_empty());
    Ok(episodes)
}

fn layout_of(env: &dyn Environment) -> Layout {
    Layout {
        obs: env.obs_dim(),
        act: env.act_dim(),
        nq: env.qpos().len(),
        nv: env.qvel().len(),
    }
}

/// Trains (or resumes, when `dir` holds a run of the same env, seed and config) online SAC up
/// to `cfg.steps` env steps. `observer` hears about every finished episode; `cancel` stops at
/// the current episode's end with a save, and returns [`CollectError::SacInterrupted`].
pub fn train(
    env: EnvName,
    seed: u64,
    cfg: &SacRunConfig,
    dir: &Path,
    observer: &(dyn Fn(&SacProgress) + Sync),
    cancel: &Cancel,
) -> Result<SacRun> {
    let started = Instant::now();
    let mut e = make_env(env)?;
    let (lo, hi) = e.action_bounds();
    if lo.iter().chain(&hi).any(|b| (b.abs() - 1.0).abs() > 1e-9) {
        return Err(CollectError::Unsupported {
            env: e.name(),
            what: "SAC's tanh policy needs an action space of [-1, 1]".into(),
        });
    }
    let layout = layout_of(e.as_ref());
    let device = pdt_model::DeviceChoice::Cpu
        .device(true)
        .map_err(|d| io_err(dir, d))?;
    let mut learner = SacLearner::new(cfg.sac.clone(), layout.obs, layout.act, seed, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5AC0_11EC);
    let mut replay = Transitions::new(layout.obs, layout.act);
    let mut run = SacRun {
        env: e.name(),
        seed,
        config: cfg.clone(),
        snapshots: Vec::new(),
        env_steps: 0,
        seconds: 0.0,
        update_seconds: 0.0,
    };
    let mut episodes = 0u64;
    std::fs::create_dir_all(dir).map_err(|err| io_err(dir, err))?;
    // One process per run directory: a second one would interleave its records with ours.
    let lock_path = dir.join("lock");
    let lock = File::create(&lock_path).map_err(|err| io_err(&lock_path, err))?;
    if lock.try_lock().is_err() {
        return Err(io_err(
            dir,
            "another pdt process is training this SAC run; wait for it or use another --seed",
        ));
    }
    let (spath, rpath) = (state_path(dir), replay_path(dir));
    let rec = layout.record_bytes();
    if let Ok(bytes) = std::fs::read(&spath) {
        let saved: SavedRun = rmp_serde::from_slice(&bytes)
            .map_err(|err| io_err(&spath, format!("not a SAC run: {err}")))?;
        let (was, now) = (&saved.run.config, cfg);
        let same = was.sac == now.sac
            && was.random_steps == now.random_steps
            && (was.eval_every, was.eval_episodes) == (now.eval_every, now.eval_episodes);
        if saved.run.env != run.env || saved.run.seed != seed || !same {
            return Err(io_err(
                &spath,
                format!(
                    "holds a run of {} seed {} with other settings; use another directory",
                    saved.run.env, saved.run.seed
                ),
            ));
        }
        let mut bytes = Vec::new();
        File::open(&rpath)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(|err| io_err(&rpath, err))?;
        let want = saved.replay_len as usize * rec;
        if bytes.len() < want {
            return Err(io_err(
                &rpath,
                format!(
                    "{} records, the state needs {}",
                    bytes.len() / rec,
                    saved.replay_len
                ),
            ));
        }
        for chunk in bytes[..want].chunks_exact(rec) {
            push(&mut replay, &layout.decode(chunk));
        }
        // Records written after the last save belong to no state: drop them.
        OpenOptions::new()
            .write(true)
            .open(&rpath)
            .and_then(|f| f.set_len(want as u64))
            .map_err(|err| io_err(&rpath, err))?;
        learner
            .restore(&saved.learner, &spath)
            .map_err(|d| io_err(&spath, d))?;
        rng.set_word_pos(saved.rng_word_pos);
        episodes = saved.episodes;
        run.snapshots = saved.run.snapshots;
        run.env_steps = saved.run.env_steps;
        run.seconds = saved.run.seconds;
    } else if rpath.exists() {
        // A replay without a state is a run killed before its first save: start over.
        std::fs::remove_file(&rpath).map_err(|err| io_err(&rpath, err))?;
    }
    let mut log = BufWriter::new(
        OpenOptions::new()
            .create(true)
            .append(true)
            .open(&rpath)
            .map_err(|err| io_err(&rpath, err))?,
    );
    let mut record = Vec::with_capacity(rec);
    let mut last_save = run.env_steps;
    let save = |run: &SacRun,
                episodes: u64,
                learner: &SacLearner,
                rng: &ChaCha8Rng,
                log: &mut BufWriter<File>,
                seconds: f64|
     -> Result<()> {
        // The records the state counts are on disk before the state is (crate docs).
        log.flush().map_err(|err| io_err(&rpath, err))?;
        if pdt_data::durable::fsync_enabled() {
            log.get_ref()
                .sync_data()
                .map_err(|err| io_err(&rpath, err))?;
        }
        let mut run = run.clone();
        run.seconds = seconds;
        let saved = SavedRun {
            replay_len: run.env_steps,
            run,
            episodes,
            rng_word_pos: rng.get_word_pos(),
            learner: learner.state().map_err(|d| io_err(&spath, d))?,
        };
        let bytes = rmp_serde::to_vec_named(&saved).map_err(|err| io_err(&spath, err))?;
        Ok(pdt_data::write_atomic(&spath, &bytes)?)
    };
    let base_seconds = run.seconds;
    let cpu = |l: &SacLearner| {
        l.nets
            .actor
            .cpu()
            .ok_or_else(|| io_err(dir, "the actor's weights do not read as f32"))
    };
    let mut actor = cpu(&learner)?;
    let mut update_times = Vec::new();
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    while run.env_steps < cfg.steps {
        // One episode; saves and stops happen only between episodes.
        let mut obs = e.reset(Some(episode_seed(seed, episodes, u64::MAX)));
        loop {
            let random = run.env_steps < cfg.random_steps;
            let action: Vec<f32> = match random {
                false => {
                    let s: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
                    let eps: Vec<f32> = (0..layout.act)
                        .map(|_| StandardNormal.sample(&mut rng))
                        .collect();
                    actor.act(&s, Some(&eps))
                }
                _ => (0..layout.act)
                    .map(|_| rng.random_range(-1.0f32..1.0))
                    .collect(),
            };
            let (qpos, qvel) = (e.qpos(), e.qvel());
            let step = e.step(&action)?;
            let t = Transition {
                obs: std::mem::take(&mut obs),
                qpos,
                qvel,
                action,
                reward: step.reward,
                next_obs: step.obs.clone(),
                terminated: step.terminated,
                truncated: step.truncated,
            };
            record.clear();
            layout.encode(&t, &mut record);
            log.write_all(&record).map_err(|err| io_err(&rpath, err))?;
            push(&mut replay, &t);
            run.env_steps += 1;
            obs = step.obs;
            if run.env_steps > cfg.random_steps {
                let t0 = Instant::now();
                let batch = replay.sample(&mut rng, cfg.sac.batch_size);
                learner.update(&batch);
                update_times.push(t0.elapsed().as_secs_f64());
                actor = cpu(&learner)?;
            }
            // Every `eval_every` steps, and at the budget's end (so a short run has a policy).
            let last = run.env_steps >= cfg.steps;
            if run.env_steps.is_multiple_of(cfg.eval_every) || last {
                let k = run.env_steps / cfg.eval_every;
                let eval_return = evaluate(env, &actor, cfg.eval_episodes, !seed ^ k)?;
                run.snapshots.push(SacSnapshot {
                    env_steps: run.env_steps,
                    eval_return,
                    actor: actor.clone(),
                });
            }
            if step.terminated || step.truncated || last {
                break;
            }
        }
        episodes += 1;
        let best = run.expert().map(|s| s.eval_return);
        observer(&SacProgress {
            env_steps: run.env_steps,
            total_steps: cfg.steps,
            episodes,
            last_eval: run.snapshots.last().map(|s| s.eval_return),
            best_eval: best,
        });
        let stop = cancel.is_cancelled();
        if !update_times.is_empty()
            && (stop || run.env_steps >= cfg.steps || run.env_steps - last_save >= cfg.save_every)
        {
            run.update_seconds = median(&mut update_times.clone());
        }
        if stop || run.env_steps - last_save >= cfg.save_every || run.env_steps >= cfg.steps {
            let seconds = base_seconds + started.elapsed().as_secs_f64();
            save(&run, episodes, &learner, &rng, &mut log, seconds)?;
            last_save = run.env_steps;
        }
        if stop {
            return Err(CollectError::SacInterrupted {
                env_steps: run.env_steps,
                dir: dir.to_path_buf(),
            });
        }
    }
    run.seconds = base_seconds + started.elapsed().as_secs_f64();
    if !update_times.is_empty() {
        run.update_seconds = median(&mut update_times);
    }
    Ok(run)
}
