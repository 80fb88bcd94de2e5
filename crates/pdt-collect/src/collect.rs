//! `pdt collect`: D4RL-style datasets regenerated in real MuJoCo (SPEC.md §6), written in the
//! D4RL HDF5 layout so `pdt convert` takes them exactly like downloaded files.
//!
//! - Locomotion: behaviour policies from [`crate::ars`]. `random` = uniform actions; `medium` =
//!   the ARS policy nearest a third of the expert's evaluated return; `expert` = the best
//!   evaluated policy; `medium-replay` = every training rollout up to the medium policy;
//!   `medium-expert` = medium and expert episodes, half each. Medium and expert episodes add
//!   Gaussian action noise (default 0.1), as D4RL's stochastic SAC policies vary their actions.
//! - maze2d: D4RL's waypoint controller (PD law `10 (waypoint - pos) - vel`, clipped to
//!   [-1, 1], waypoints by breadth-first search over the maze's cells), one long stream, a new
//!   goal drawn when the current one is reached or after the env's episode length.
//!   Two D4RL quirks are kept on purpose: `timeouts` marks goal changes (not episode ends), and
//!   the reward is computed from the *current* state (1 within 0.5 of the goal). One is not:
//!   D4RL's script does not advance its recorded state after a goal change, so its next
//!   transition starts from a stale state; pdt always records the true state, so every
//!   transition replays.

use std::collections::{BTreeMap, VecDeque};

use pdt_data::{D4rlFile, InfoColumn, MetaArray, MetaNode, Steps, Values};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ars::{ArsRun, LinearPolicy, Transition, rollout, rollout_with};
use crate::error::{CollectError, Result};
use pdt_env::{EnvName, Environment, make_env};
use pdt_env::{Maze, MazeLayout};

/// The return SAC's medium policy is picked for: D4RL's "a third of the expert". The expert
/// D4RL meant is its own (the reference return normalized scores divide by), so a run whose
/// best policy falls short of it still gives a medium at D4RL's level, about 33 normalized
/// (HalfCheetah's 600k-step SAC expert scores 74: a third of it, 25, sat on the bar's edge).
/// Never more than half the run's own expert, so a weak run's medium stays well below its
/// expert. `env` is the run's gymnasium id; one pdt cannot parse falls back to the run's expert.
/// ARS keeps a third of its own expert: Hopper's scores D4RL's 100, where both pick the same
/// snapshot, and the shipped pool (datasets/hopper-medium-replay) was recorded by that rule.
pub fn medium_target(env: &str, run_expert: f64) -> f64 {
    match EnvName::parse(env) {
        Ok(name) => (name.id.reference().max / 3.0).min(run_expert / 2.0),
        Err(_) => run_expert / 3.0,
    }
}

/// D4RL's dataset qualities: locomotion's, then kitchen's (its scripted controller's plans,
/// [`crate::kitchen`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Quality {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
    Complete,
    Partial,
    Mixed,
}

impl Quality {
    pub fn name(self) -> &'static str {
        match self {
            Quality::Random => "random",
            Quality::Medium => "medium",
            Quality::MediumReplay => "medium-replay",
            Quality::Expert => "expert",
            Quality::MediumExpert => "medium-expert",
            Quality::Complete => "complete",
            Quality::Partial => "partial",
            Quality::Mixed => "mixed",
        }
    }

    /// Kitchen's qualities (the others are locomotion's).
    pub fn is_kitchen(self) -> bool {
        matches!(self, Quality::Complete | Quality::Partial | Quality::Mixed)
    }
}

impl std::str::FromStr for Quality {
    type Err = pdt_model::NameError;

    fn from_str(s: &str) -> std::result::Result<Self, pdt_model::NameError> {
        pdt_model::parse_name("quality", s)
    }
}

impl std::fmt::Display for Quality {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How much a collection records: whole episodes, or transitions (D4RL's medium and expert
/// datasets hold exactly 1M, the last episode cut short and marked a time limit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    Episodes(usize),
    Transitions(usize),
}

impl Size {
    /// Medium-expert's two halves (the medium half rounds down).
    pub fn halves(self) -> (Size, Size) {
        match self {
            Size::Episodes(n) => (Size::Episodes(n / 2), Size::Episodes(n - n / 2)),
            Size::Transitions(n) => (Size::Transitions(n / 2), Size::Transitions(n - n / 2)),
        }
    }
}

/// Hears how many transitions a collection has recorded so far.
pub type Recorded<'a> = &'a (dyn Fn(u64) + Sync);

/// Episodes `episode(0)`, `episode(1)`, ... as many as `size` asks, in parallel batches taken
/// in index order: the data does not depend on the thread count.
pub fn episodes_of(
    size: Size,
    episode: impl Fn(u64) -> Result<Vec<Transition>> + Sync,
    recorded: Recorded,
) -> Result<Vec<Vec<Transition>>> {
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicU64, Ordering};
    let n = match size {
        Size::Episodes(n) => {
            let done = AtomicU64::new(0);
            return (0..n as u64)
                .into_par_iter()
                .map(|i| {
                    let e = episode(i)?;
                    recorded(done.fetch_add(e.len() as u64, Ordering::Relaxed) + e.len() as u64);
                    Ok(e)
                })
                .collect();
        }
        Size::Transitions(n) => n,
    };
    let batch = 4 * rayon::current_num_threads().max(1) as u64;
    let (mut out, mut total, mut next) = (Vec::new(), 0, 0);
    while total < n {
        let eps: Vec<Vec<Transition>> = (next..next + batch)
            .into_par_iter()
            .map(&episode)
            .collect::<Result<_>>()?;
        next += batch;
        let before = total;
        for e in eps {
            if total >= n {
                break;
            }
            total += e.len();
            out.push(e);
        }
        if total == before {
            return Err(CollectError::Empty {
                env: "every episode of a batch".into(),
            });
        }
        recorded(total.min(n) as u64);
    }
    cut(&mut out, n);
    Ok(out)
}

/// Keeps the first `n` transitions of `episodes`; the last one kept ends in a time limit
/// (D4RL's `timeouts`) unless it ends in a termination, so the data splits into whole
/// trajectories even where an episode was cut short (or a replay stopped mid-episode).
pub fn cut(episodes: &mut Vec<Vec<Transition>>, n: usize) {
    let mut left = n;
    episodes.retain_mut(|e| {
        if left == 0 {
            return false;
        }
        e.truncate(left);
        left -= e.len();
        true
    });
    if let Some(t) = episodes.last_mut().and_then(|e| e.last_mut())
        && !t.terminated
    {
        t.truncated = true;
    }
}

/// Episodes of a behaviour policy, as transitions.
pub fn policy_episodes(
    env: EnvName,
    policy: &LinearPolicy,
    size: Size,
    seed: u64,
    action_noise: f64,
    recorded: Recorded,
) -> Result<Vec<Vec<Transition>>> {
    let episode = |i: u64| {
        let mut e = make_env(env)?;
        let s = seed.wrapping_mul(1_000_003).wrapping_add(i);
        let noise = (action_noise > 0.0).then_some((action_noise, s ^ 0xACE));
        Ok(rollout(e.as_mut(), policy, None, s, 0.0, true, noise).transitions)
    };
    episodes_of(size, episode, recorded)
}

/// Uniform random actions in [-1, 1], one stream of actions through the episodes.
pub fn random_episodes(env: EnvName, size: Size, seed: u64) -> Result<Vec<Vec<Transition>>> {
    let mut e = make_env(env)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = e.act_dim();
    let mut act = |_: &[f64]| (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (mut out, mut total) = (Vec::new(), 0);
    for i in 0.. {
        match size {
            Size::Episodes(k) if i >= k => break,
            Size::Transitions(k) if total >= k => break,
            _ => {}
        }
        let ep = rollout_with(e.as_mut(), &mut act, seed.wrapping_add(i as u64), 0.0, true);
        total += ep.transitions.len();
        out.push(ep.transitions);
    }
    if let Size::Transitions(k) = size {
        cut(&mut out, k);
    }
    Ok(out)
}

/// The cells of a maze a point at `pos` (qpos coordinates) is in: walls of cell (i, j) span
/// qpos (i - 0.7 .. i + 0.3) because of D4RL's 0.2 body offset.
fn cell_of(pos: [f64; 2]) -> (usize, usize) {
    let c = |x: f64| (x + 0.2).round().max(0.0) as usize;
    (c(pos[0]), c(pos[1]))
}

/// Breadth-first shortest path over free cells, from `from` to `to` (both included).
fn plan(layout: MazeLayout, from: (usize, usize), to: (usize, usize)) -> Vec<(usize, usize)> {
    let rows = layout.rows();
    let free = |(i, j): (usize, usize)| {
        rows.get(i)
            .and_then(|r| r.as_bytes().get(j))
            .is_some_and(|&c| c != b'#')
    };
    let mut prev: BTreeMap<(usize, usize), (usize, usize)> = BTreeMap::new();
    let mut queue = VecDeque::from([from]);
    prev.insert(from, from);
    while let Some(c) = queue.pop_front() {
        if c == to {
            break;
        }
        let (i, j) = c;
        for n in [
            (i + 1, j),
            (i.wrapping_sub(1), j),
            (i, j + 1),
            (i, j.wrapping_sub(1)),
        ] {
            if free(n) && !prev.contains_key(&n) {
                prev.insert(n, c);
                queue.push_back(n);
            }
        }
    }
    let mut path = vec![to];
    let mut c = to;
    while c != from {
        match prev.get(&c) {
            Some(&p) => {
                path.push(p);
                c = p;
            }
            None => return vec![to],
        }
    }
    path.reverse();
    path
}

/// maze2d's waypoint controller over a stream of `steps` transitions.
pub fn maze_stream(
    layout: MazeLayout,
    steps: usize,
    seed: u64,
) -> Result<(Vec<Transition>, Vec<[f64; 2]>)> {
    let mut env = Maze::new(layout)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6A7E);
    let mut starts = layout.cells(b'O');
    starts.extend(layout.cells(b'G'));
    let new_goal = |rng: &mut ChaCha8Rng| {
        let (i, j) = starts[rng.random_range(0..starts.len())];
        [
            i as f64 + rng.random_range(-0.1..0.1),
            j as f64 + rng.random_range(-0.1..0.1),
        ]
    };
    let max_steps = layout.max_episode_steps();
    let mut goal = new_goal(&mut rng);
    env.set_goal(goal);
    let mut obs = env.reset(Some(seed));
    let mut waypoints = Vec::new();
    let mut ts = 0;
    let (mut out, mut goals) = (Vec::with_capacity(steps), Vec::with_capacity(steps));
    while out.len() < steps {
        let pos = [obs[0], obs[1]];
        let vel = [obs[2], obs[3]];
        if ts == 0 {
            waypoints = plan(layout, cell_of(pos), cell_of(goal))
                .into_iter()
                .skip(1)
                .map(|(i, j)| [i as f64, j as f64])
                .collect::<Vec<_>>();
            waypoints.pop();
            waypoints.push(goal);
        }
        while waypoints.len() > 1 && dist(pos, waypoints[0]) < 0.3 {
            waypoints.remove(0);
        }
        let target = waypoints.first().copied().unwrap_or(goal);
        let action: Vec<f32> = (0..2)
            .map(|d| (10.0 * (target[d] - pos[d]) - vel[d]).clamp(-1.0, 1.0) as f32)
            .collect();
        let reached = dist(pos, goal) < 0.1;
        ts += 1;
        let change = reached || ts >= max_steps;
        let (qpos, qvel) = (env.qpos(), env.qvel());
        let step = env.step(&action)?;
        // D4RL's reward: from the current state, not the next one.
        let reward = if dist(pos, goal) <= 0.5 { 1.0 } else { 0.0 };
        out.push(Transition {
            obs: obs.clone(),
            qpos,
            qvel,
            action,
            reward,
            next_obs: step.obs.clone(),
            terminated: false,
            truncated: change,
        });
        goals.push(goal);
        obs = step.obs;
        if change {
            goal = new_goal(&mut rng);
            env.set_goal(goal);
            env.restart_clock();
            ts = 0;
        }
    }
    Ok((out, goals))
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

pub(crate) fn scalar(v: Values) -> MetaNode {
    MetaNode::Array(MetaArray {
        shape: Vec::new(),
        values: v,
    })
}

/// A snapshot's policy parameters and evaluated return as a `metadata/policy` group.
pub fn policy_metadata(snapshot: &crate::ars::Snapshot) -> MetaNode {
    let (p, eval_return) = (&snapshot.policy, snapshot.eval_return);
    let arr = |shape: Vec<u64>, v: &[f64]| {
        MetaNode::Array(MetaArray {
            shape,
            values: Values::F64(v.to_vec()),
        })
    };
    MetaNode::Group(BTreeMap::from([
        (
            "weights".to_string(),
            arr(vec![p.act_dim as u64, p.obs_dim as u64], &p.weights),
        ),
        (
            "obs_mean".to_string(),
            arr(vec![p.obs_dim as u64], &p.obs_mean),
        ),
        (
            "obs_std".to_string(),
            arr(vec![p.obs_dim as u64], &p.obs_std),
        ),
        (
            "eval_return".to_string(),
            scalar(Values::F64(vec![eval_return])),
        ),
    ]))
}

/// Transitions -> the D4RL layout: observations, actions, rewards, terminals, timeouts,
/// next_observations, infos/qpos, infos/qvel (float64, so replays are exact), optional
/// infos/goal, and the metadata tree.
pub fn to_d4rl(
    episodes: &[Vec<Transition>],
    goals: Option<&[[f64; 2]]>,
    metadata: BTreeMap<String, MetaNode>,
) -> Result<D4rlFile> {
    let all: Vec<&Transition> = episodes.iter().flatten().collect();
    let Some(first) = all.first() else {
        return Err(CollectError::Empty {
            env: "collect".into(),
        });
    };
    let (obs_dim, act_dim) = (first.obs.len(), first.action.len());
    let (nq, nv) = (first.qpos.len(), first.qvel.len());
    let mut steps = Steps {
        obs_dim,
        act_dim,
        observations: Vec::with_capacity(all.len() * obs_dim),
        actions: Vec::with_capacity(all.len() * act_dim),
        terminals: Vec::with_capacity(all.len()),
        timeouts: Vec::with_capacity(all.len()),
        next_observations: Some(Vec::with_capacity(all.len() * obs_dim)),
        infos: Vec::new(),
    };
    let mut rewards = Vec::with_capacity(all.len());
    let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
    for t in &all {
        steps.observations.extend(t.obs.iter().map(|&x| x as f32));
        steps.actions.extend_from_slice(&t.action);
        steps.terminals.push(t.terminated);
        steps.timeouts.push(t.truncated);
        if let Some(n) = steps.next_observations.as_mut() {
            n.extend(t.next_obs.iter().map(|&x| x as f32));
        }
        rewards.push(t.reward as f32);
        qpos.extend_from_slice(&t.qpos);
        qvel.extend_from_slice(&t.qvel);
    }
    steps.infos.push(InfoColumn {
        name: "qpos".into(),
        step_shape: vec![nq as u32],
        values: Values::F64(qpos),
    });
    steps.infos.push(InfoColumn {
        name: "qvel".into(),
        step_shape: vec![nv as u32],
        values: Values::F64(qvel),
    });
    if let Some(goals) = goals {
        steps.infos.push(InfoColumn {
            name: "goal".into(),
            step_shape: vec![2],
            values: Values::F64(goals.iter().flatten().copied().collect()),
        });
    }
    Ok(D4rlFile {
        steps,
        rewards,
        metadata,
        ignored_keys: Vec::new(),
    })
}

/// The metadata every collected file carries.
pub fn base_metadata(
    env: &str,
    quality: &str,
    algorithm: &str,
    seed: u64,
) -> BTreeMap<String, MetaNode> {
    BTreeMap::from([
        (
            "algorithm".to_string(),
            scalar(Values::Str(vec![algorithm.to_string()])),
        ),
        (
            "env".to_string(),
            scalar(Values::Str(vec![env.to_string()])),
        ),
        (
            "quality".to_string(),
            scalar(Values::Str(vec![quality.to_string()])),
        ),
        ("seed".to_string(), scalar(Values::I64(vec![seed as i64]))),
        (
            "generator".to_string(),
            scalar(Values::Str(vec![format!(
                "pdt {}",
                env!("CARGO_PKG_VERSION")
            )])),
        ),
    ])
}

/// The snapshot a quality uses.
pub fn pick(run: &ArsRun, quality: Quality) -> &crate::ars::Snapshot {
    match quality {
        Quality::Expert => run.expert(),
        _ => run.medium(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medium_target_is_a_third_of_d4rls_expert_capped_by_the_runs() {
        // HalfCheetah's reference expert is 12,135: a third, 4,045, below half of 8,916.
        assert!((medium_target("HalfCheetah-v4", 8916.0) - 4045.0).abs() < 1e-9);
        // A weak run (ARS's 2,124) keeps its medium at half its own expert.
        assert_eq!(medium_target("HalfCheetah-v4", 2124.0), 1062.0);
        assert_eq!(medium_target("no-such-env", 300.0), 100.0);
    }

    fn episode(len: usize, terminated: bool) -> Vec<Transition> {
        (0..len)
            .map(|i| Transition {
                obs: vec![i as f64],
                qpos: Vec::new(),
                qvel: Vec::new(),
                action: vec![0.0],
                reward: 1.0,
                next_obs: vec![i as f64 + 1.0],
                terminated: terminated && i + 1 == len,
                truncated: false,
            })
            .collect()
    }

    #[test]
    fn qualities_read_by_their_d4rl_names() {
        for q in [
            Quality::Random,
            Quality::Medium,
            Quality::MediumReplay,
            Quality::Expert,
            Quality::MediumExpert,
            Quality::Complete,
            Quality::Partial,
            Quality::Mixed,
        ] {
            assert_eq!(q.name().parse::<Quality>(), Ok(q));
            assert_eq!(
                q.is_kitchen(),
                ["complete", "partial", "mixed"].contains(&q.name())
            );
        }
        assert_eq!(
            pdt_model::names::<Quality>(),
            [
                "random",
                "medium",
                "medium-replay",
                "expert",
                "medium-expert",
                "complete",
                "partial",
                "mixed"
            ]
        );
        assert_eq!(
            "best".parse::<Quality>().unwrap_err().to_string(),
            "unknown quality 'best' (random, medium, medium-replay, expert, medium-expert, \
             complete, partial, mixed)"
        );
    }

    #[test]
    fn a_cut_keeps_the_first_transitions_and_ends_them_in_a_time_limit() {
        let mut eps = vec![episode(3, true), episode(4, false), episode(5, false)];
        cut(&mut eps, 5);
        assert_eq!(eps.iter().map(Vec::len).collect::<Vec<_>>(), [3, 2]);
        assert!(eps[0][2].terminated && !eps[0][2].truncated);
        assert!(eps[1][1].truncated && !eps[1][1].terminated);
        // A tail that ends in a termination keeps it, and no time limit is added.
        let mut eps = vec![episode(3, true)];
        cut(&mut eps, 10);
        assert!(eps[0][2].terminated && !eps[0][2].truncated);
    }

    #[test]
    fn episodes_by_transitions_do_not_depend_on_the_thread_count() {
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    episodes_of(
                        Size::Transitions(1000),
                        |i| Ok(episode(7 + (i as usize * 13) % 50, i % 3 == 0)),
                        &|_| {},
                    )
                    .unwrap()
                })
        };
        let (one, three) = (run(1), run(3));
        assert_eq!(one.iter().map(Vec::len).sum::<usize>(), 1000);
        let lens = |e: &[Vec<Transition>]| e.iter().map(Vec::len).collect::<Vec<_>>();
        assert_eq!(lens(&one), lens(&three));
        assert_eq!(
            Size::Transitions(5).halves(),
            (Size::Transitions(2), Size::Transitions(3))
        );
    }
}
