//! Rollouts of a checkpoint in its environment (SPEC.md §2).
//!
//! Every step: (1) from the context up to `s_t`, the RTG head's logits; PDT draws N bins from
//! the softmax and takes the largest value as `R_t` (paper Eq. 3), DT uses its target return,
//! decremented by each reward; (2) with `R_t` in the context, the action. Contexts keep the last
//! K steps.
//!
//! The fast path runs the episodes side by side, always at the same step, through the model on
//! plain buffers ([`pdt_model::fused::step`]): each token's embedding and first-layer keys and
//! values computed once, the action pass reusing the RTG pass's keys and values, one group of
//! episodes per thread, and the environments stepped in parallel with rayon.
//! [`rollout_reference`] is the plain one-episode, two-full-forwards loop the fast path is
//! tested against.

use std::path::Path;
use std::time::Instant;

use burn::prelude::*;
use pdt_data::kitchen::KitchenReward;
use pdt_data::{Cancel, EnvId};
use pdt_env::{EnvName, Environment, Kitchen, KitchenOptions, make_env};
use pdt_model::fused::step::{Head, Scratch, Slot, StepModel, Window};
use pdt_model::mlp::Actor;
use pdt_model::{
    Artifact, DtTarget, Inputs, Kind, Normalizer, Pdt, PolicyConfig, RtgBins, RtgMode, TokenOrder,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};

/// PDT mode's N: bins drawn from the RTG head each step, the largest kept (paper Eq. 3 gives
/// "e.g. N = 250"; docs/SCIENCE.md measured 10 best on the tuning data).
pub const DEFAULT_RTG_SAMPLES: usize = 10;

/// Episodes an evaluation runs unless asked otherwise.
pub const DEFAULT_EPISODES: usize = 10;

/// How `R_t` is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    /// Sample `samples` bins from the RTG head, keep the largest (paper Eq. 3).
    Pdt { samples: usize },
    /// A fixed target return, decremented by each reward (the Decision Transformer).
    Dt { target: f64 },
    /// No return-to-go: an MLP actor's deterministic action, `tanh(mean)` (CQL, CQL+BC).
    Actor,
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Mode::Pdt { samples } => write!(f, "pdt (max of {samples} RTG samples)"),
            // The exact target is `EvalSummary::target_return`; one decimal reads.
            Mode::Dt { target } if target.fract() == 0.0 => {
                write!(f, "dt (target return {target})")
            }
            Mode::Dt { target } => write!(f, "dt (target return {target:.1})"),
            Mode::Actor => write!(f, "actor (tanh of the policy's mean)"),
        }
    }
}

/// The net that acts: the transformer (burn's, for the reference loop, and the same weights as
/// plain buffers for the fast path), or the MLP actor of the TD-learning baselines.
enum Net {
    Transformer(Box<Pdt>, Box<StepModel>),
    Actor(Actor),
}

/// A checkpoint ready to act: the model on the CPU plus what turns observations into inputs.
pub struct Policy {
    net: Net,
    device: Device,
    norm: Normalizer,
    /// The trained RTG head's bins; `None` where no RTG head was trained.
    bins: Option<RtgBins>,
    rtg_scale: f32,
    /// As the model was trained: masked for reward-free checkpoints (pre-training, BC), visible
    /// for fine-tuning, DT and `rtg_mask = false` pre-training.
    rtg_mode: RtgMode,
    /// False for reward-free checkpoints: their RTG inputs are zeros, as in training.
    reads_returns: bool,
    context: usize,
    max_ep_len: usize,
    pub state_dim: usize,
    pub act_dim: usize,
    /// The env of the checkpoint's dataset.
    pub env: EnvId,
    /// The best trajectory return of the whole dataset, for the paper's dataset-normalized
    /// score only: it was read from trajectories the run had no rewards for.
    pub best_return: Option<f64>,
    /// The best trajectory return of the labelled subset (labelled runs).
    pub labelled_best_return: Option<f64>,
    /// DT mode's target when none is asked for, as the run's config says.
    pub dt_target: DtTarget,
    pub kind: Kind,
    /// Kitchen: the rule the dataset's rewards were labelled by, which episodes are rewarded
    /// by (the paper's `ordered` when the checkpoint does not say).
    pub kitchen_reward: KitchenReward,
}

impl Policy {
    /// Reads a checkpoint file as a policy.
    pub fn read(path: &Path) -> Result<Policy> {
        Policy::from_artifact(&Artifact::read(path)?, path)
    }

    /// Loads a checkpoint's model for evaluation (on the CPU, dropout off); `path` names it in
    /// errors.
    pub fn from_artifact<C: PolicyConfig>(a: &Artifact<C>, path: &Path) -> Result<Policy> {
        let device = Device::flex();
        let net = match a.kind.is_actor() {
            true => Net::Actor(a.load_actor(&device, path)?),
            false => {
                let model = a.load_model(&device, path)?;
                let step = model
                    .step_model(a.rtg_mode())
                    .ok_or_else(|| EvalError::Checkpoint {
                        path: path.to_path_buf(),
                        detail: "the model's weights do not read as float32".into(),
                    })?;
                Net::Transformer(Box::new(model), Box::new(step))
            }
        };
        let env = a
            .dataset
            .env
            .parse::<EnvId>()
            .map_err(|e| EvalError::Checkpoint {
                path: path.to_path_buf(),
                detail: format!("dataset env: {e}"),
            })?;
        Ok(Policy {
            net,
            device,
            norm: a.normalizer(),
            bins: a.trained_rtg_head(),
            rtg_scale: a.rtg_scale,
            rtg_mode: a.rtg_mode(),
            reads_returns: a.kind.reads_returns(),
            context: a.config.model().context,
            max_ep_len: a.max_ep_len,
            state_dim: a.state_dim,
            act_dim: a.act_dim,
            env,
            best_return: a.dataset.best_return,
            labelled_best_return: a.dataset.labelled_best_return,
            dt_target: a.config.dt_target(),
            kind: a.kind,
            kitchen_reward: match &a.dataset.kitchen_reward {
                Some(rule) => rule.parse().map_err(|e| EvalError::Checkpoint {
                    path: path.to_path_buf(),
                    detail: format!("dataset kitchen_reward: {e}"),
                })?,
                None => KitchenReward::default(),
            },
        })
    }

    /// The mode a checkpoint is evaluated in when none is asked for: PDT where an RTG head was
    /// trained, the actor's own action for an MLP actor, else DT aiming at the run's target
    /// ([`Policy::target`] of its `dt_target`; by default the labelled subset's best return).
    pub fn default_mode(&self, samples: usize) -> Result<Mode> {
        if self.acts_alone() {
            return Ok(Mode::Actor);
        }
        Ok(match (self.rtg_mode, self.bins) {
            (RtgMode::Visible, Some(_)) => Mode::Pdt { samples },
            _ => Mode::Dt {
                target: self.target(self.dt_target)?,
            },
        })
    }

    /// DT mode's target return under `rule`. Reward-free models (pre-training, BC) read zeros
    /// in place of every return, so theirs is 0 whatever the rule.
    pub fn target(&self, rule: DtTarget) -> Result<f64> {
        if !self.reads_returns {
            return Ok(0.0);
        }
        rule.resolve(self.env.chen_target(), self.labelled_best_return)
            .ok_or_else(|| {
                EvalError::Request(match rule {
                    DtTarget::Chen => format!(
                        "Chen et al. give no target return for {}: pass a return",
                        self.env.name()
                    ),
                    _ => "the checkpoint does not record its labelled subset's best return \
                          (written before pdt did): pass a target return"
                        .into(),
                })
            })
    }

    /// Whether the model reads returns-to-go (labelled runs); reward-free models read zeros.
    pub fn reads_returns(&self) -> bool {
        self.reads_returns
    }

    fn check(&self, env: &dyn Environment, mode: Mode, path: &Path) -> Result<()> {
        if (env.obs_dim(), env.act_dim()) != (self.state_dim, self.act_dim) {
            return Err(EvalError::Checkpoint {
                path: path.to_path_buf(),
                detail: format!(
                    "the model is for obs {} / act {}, {} has obs {} / act {}",
                    self.state_dim,
                    self.act_dim,
                    env.name(),
                    env.obs_dim(),
                    env.act_dim()
                ),
            });
        }
        self.check_mode(mode, path)
    }

    /// The RTG head's distribution over its bins at the first step of an episode that starts at
    /// each of `observations` (raw, as the env gives them): one row of probabilities per
    /// observation, and the bins' centres in return units. Figure 3 (right) reads it per maze cell.
    pub fn first_step_rtg(
        &self,
        observations: &[Vec<f64>],
        path: &Path,
    ) -> Result<(Vec<Vec<f64>>, Vec<f64>)> {
        let (Net::Transformer(_, step), Some(bins), RtgMode::Visible) =
            (&self.net, self.bins, self.rtg_mode)
        else {
            return Err(EvalError::Checkpoint {
                path: path.to_path_buf(),
                detail: format!(
                    "a {} checkpoint has no trained RTG head (fine-tune one with the RTG head)",
                    self.kind.name()
                ),
            });
        };
        if let Some(o) = observations.iter().find(|o| o.len() != self.state_dim) {
            return Err(EvalError::Checkpoint {
                path: path.to_path_buf(),
                detail: format!(
                    "the model takes {}-dimensional observations, not {}",
                    self.state_dim,
                    o.len()
                ),
            });
        }
        let mut rows = Vec::with_capacity(observations.len());
        let mut scratch = Scratch::default();
        for chunk in observations.chunks(256) {
            let windows: Vec<Window> = chunk
                .iter()
                .map(|o| {
                    let mut w = Window::default();
                    step.push(&mut w, Slot::State, &self.normalized(o), 0);
                    w
                })
                .collect();
            let refs: Vec<&Window> = windows.iter().collect();
            let logits = step.read(&refs, &mut scratch, Head::Rtg); // (B, bins)
            rows.extend(logits.chunks(bins.n).map(softmax));
        }
        let centres = (0..bins.n).map(|i| f64::from(bins.centre(i))).collect();
        Ok((rows, centres))
    }

    /// Whether the policy is an MLP actor, which takes no return-to-go.
    pub fn acts_alone(&self) -> bool {
        matches!(self.net, Net::Actor(_))
    }

    fn check_mode(&self, mode: Mode, path: &Path) -> Result<()> {
        if self.acts_alone() != (mode == Mode::Actor) {
            let detail = match self.acts_alone() {
                true => format!(
                    "a {} checkpoint is an MLP actor that takes no return-to-go: evaluate it \
                     without --mode or --target-return",
                    self.kind.name()
                ),
                false => format!(
                    "a {} checkpoint is a transformer: evaluate it in pdt or dt mode",
                    self.kind.name()
                ),
            };
            return Err(EvalError::Checkpoint {
                path: path.to_path_buf(),
                detail,
            });
        }
        if let Mode::Pdt { samples } = mode {
            if self.bins.is_none() || self.rtg_mode == RtgMode::Masked {
                return Err(EvalError::Checkpoint {
                    path: path.to_path_buf(),
                    detail: format!(
                        "a {} checkpoint has no trained RTG head: evaluate it in dt mode (--mode dt)",
                        self.kind.name()
                    ),
                });
            }
            if samples == 0 {
                return Err(EvalError::Checkpoint {
                    path: path.to_path_buf(),
                    detail: "rtg samples must be at least 1".into(),
                });
            }
        }
        Ok(())
    }

    /// Both passes for one group of histories, all at the same step: `R_t` (raw units) and the
    /// actions, flattened. The windows take step t's tokens as they become known; the action
    /// token is the caller's to push ([`Policy::record_action`]).
    fn act_batch(
        &self,
        group: &mut [&mut History],
        mode: Mode,
        scratch: &mut Scratch,
        path: &Path,
    ) -> Result<(Vec<f64>, Vec<f32>)> {
        let step = match &self.net {
            Net::Transformer(_, step) => step,
            Net::Actor(actor) => return self.act_alone(actor, group, path),
        };
        if step.order() == TokenOrder::ReturnFirst {
            // No RTG head: R_t is the target, then s_t, where one pass reads a_t.
            let r_t = self.choose_rtg(None, group, mode);
            for (h, &r) in group.iter_mut().zip(&r_t) {
                let (t, s_t) = (h.rtg.len(), h.states.len() - self.state_dim);
                step.push(&mut h.window, Slot::Rtg, &[self.scaled(r)], t);
                step.push(&mut h.window, Slot::State, &h.states[s_t..], t);
            }
            let windows: Vec<&Window> = group.iter().map(|h| &h.window).collect();
            let actions = step.read(&windows, scratch, Head::Action); // (B, act_dim)
            return Ok((r_t, actions));
        }
        for h in group.iter_mut() {
            let (t, s_t) = (h.rtg.len(), h.states.len() - self.state_dim);
            step.push(&mut h.window, Slot::State, &h.states[s_t..], t);
        }
        let windows: Vec<&Window> = group.iter().map(|h| &h.window).collect();
        let logits = step.read(&windows, scratch, Head::Rtg); // (B, bins)
        let logits = matches!(mode, Mode::Pdt { .. }).then_some(logits);
        let r_t = self.choose_rtg(logits, group, mode);
        for (h, &r) in group.iter_mut().zip(&r_t) {
            let t = h.rtg.len();
            step.push(&mut h.window, Slot::Rtg, &[self.scaled(r)], t);
        }
        let windows: Vec<&Window> = group.iter().map(|h| &h.window).collect();
        let actions = step.extend(&windows, scratch); // (B, act_dim)
        Ok((r_t, actions))
    }

    /// Step t's `R_t` and action, taken: into the history, and the action token into the
    /// window (the next step's passes read it).
    fn record_action(&self, h: &mut History, r_t: f64, action: &[f32]) {
        if let Net::Transformer(_, step) = &self.net {
            let t = h.rtg.len();
            step.push(&mut h.window, Slot::Action, action, t);
        }
        h.rtg.push(self.scaled(r_t));
        h.actions.extend_from_slice(action);
    }

    /// The MLP actor's actions from each history's newest state; `R_t` is 0 (none is read).
    fn act_alone(
        &self,
        actor: &Actor,
        group: &[&mut History],
        path: &Path,
    ) -> Result<(Vec<f64>, Vec<f32>)> {
        let s = self.state_dim;
        let newest: Vec<f32> = group
            .iter()
            .flat_map(|h| h.states[h.states.len() - s..].iter().copied())
            .collect();
        let states =
            Tensor::<2>::from_data(TensorData::new(newest, [group.len(), s]), &self.device);
        let actions = actor.act(states); // (B, act_dim)
        Ok((vec![0.0; group.len()], values(actions, "actions", path)?))
    }

    /// A return-to-go as the model takes it: divided by `rtg_scale` (zero for a model that was
    /// never shown one).
    fn scaled(&self, r: f64) -> f32 {
        match self.reads_returns {
            true => (r / f64::from(self.rtg_scale)) as f32,
            false => 0.0,
        }
    }

    /// `R_t` (raw return units) for each history, from its RTG logits or its DT target.
    fn choose_rtg(
        &self,
        logits: Option<Vec<f32>>,
        hist: &mut [&mut History],
        mode: Mode,
    ) -> Vec<f64> {
        match (mode, logits, self.bins) {
            (Mode::Pdt { samples }, Some(logits), Some(bins)) => {
                let n = bins.n;
                hist.iter_mut()
                    .zip(logits.chunks(n))
                    .map(|(h, l)| f64::from(bins.centre(max_of_samples(l, samples, &mut h.rng))))
                    .collect()
            }
            _ => hist.iter().map(|h| h.target).collect(),
        }
    }
}

/// A model output's values; a backend that cannot hand them over is an error, not an empty
/// action.
fn values<const D: usize>(t: Tensor<D>, what: &'static str, path: &Path) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| EvalError::Output {
            path: path.to_path_buf(),
            what,
            detail: format!("{e:?}"),
        })
}

/// Probabilities from logits (shifted by the largest, so no logit overflows).
fn softmax(logits: &[f32]) -> Vec<f64> {
    let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f64> = logits.iter().map(|&l| f64::from(l - top).exp()).collect();
    let total: f64 = e.iter().sum();
    e.into_iter().map(|x| x / total).collect()
}

/// The largest of `n` bins drawn from `softmax(logits)` (paper Eq. 3).
fn max_of_samples(logits: &[f32], n: usize, rng: &mut ChaCha8Rng) -> usize {
    let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut cdf: Vec<f64> = logits
        .iter()
        .map(|&l| f64::from(l - top).exp())
        .scan(0.0, |acc, p| {
            *acc += p;
            Some(*acc)
        })
        .collect();
    let total = cdf.last().copied().unwrap_or(1.0);
    cdf.iter_mut().for_each(|c| *c /= total);
    (0..n)
        .map(|_| {
            let u: f64 = rng.random();
            cdf.partition_point(|&c| c <= u).min(logits.len() - 1)
        })
        .max()
        .unwrap_or(0)
}

/// One episode driven by the caller's own environment loop (Python's `Policy.act`): the
/// caller steps its env and hands back each observation with the reward the last action earned.
pub struct Episode {
    hist: History,
    mode: Mode,
    started: bool,
    scratch: Scratch,
}

impl Episode {
    /// Steps acted so far.
    pub fn len(&self) -> usize {
        self.hist.rtg.len()
    }

    pub fn is_empty(&self) -> bool {
        self.hist.rtg.is_empty()
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }
}

impl Policy {
    /// A new episode in `mode`. Its RTG sampling stream is that of episode 0 of
    /// [`Policy::evaluate`] with the same `seed`, so a loop over an env reset with `seed` takes
    /// the same actions.
    pub fn episode(&self, mode: Mode, seed: u64, path: &Path) -> Result<Episode> {
        self.check_mode(mode, path)?;
        Ok(Episode {
            hist: self.history(mode, episode_seeds(seed, 0).1),
            mode,
            started: false,
            scratch: Scratch::default(),
        })
    }

    /// The action for observation `obs`; `reward` is what the previous action earned (ignored
    /// at the first step); `path` names the checkpoint in errors.
    pub fn act(&self, ep: &mut Episode, obs: &[f64], reward: f64, path: &Path) -> Result<Vec<f32>> {
        if obs.len() != self.state_dim {
            return Err(EvalError::Request(format!(
                "the observation has {} values, the policy takes {}",
                obs.len(),
                self.state_dim
            )));
        }
        if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
            return Err(EvalError::Request(format!("observation {i} is {}", obs[i])));
        }
        if ep.started {
            ep.hist.target -= reward;
        }
        ep.started = true;
        self.push_state(&mut ep.hist, obs);
        let (r_t, action) = self.act_batch(&mut [&mut ep.hist], ep.mode, &mut ep.scratch, path)?;
        self.record_action(&mut ep.hist, r_t[0], &action);
        Ok(action)
    }

    fn history(&self, mode: Mode, rng_seed: u64) -> History {
        History {
            states: Vec::new(),
            actions: Vec::new(),
            rtg: Vec::new(),
            target: match mode {
                Mode::Dt { target } => target,
                Mode::Pdt { .. } | Mode::Actor => 0.0,
            },
            rng: ChaCha8Rng::seed_from_u64(rng_seed),
            window: Window::default(),
        }
    }
}

/// One episode's history: normalized states, actions and the scaled `R_t` fed at each step.
struct History {
    states: Vec<f32>,
    actions: Vec<f32>,
    rtg: Vec<f32>,
    /// DT: the return still to collect.
    target: f64,
    rng: ChaCha8Rng,
    /// The transformer's tokens of the last K steps (the fast path's).
    window: Window,
}

/// What happened in one episode.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeResult {
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: usize,
    /// Why the episode stopped early (MuJoCo instability, a non-finite action), if it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    /// Kitchen: the tasks done, in the order they were done.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tasks: Option<Vec<String>>,
}

/// One step of one episode, for `--record`.
#[derive(Clone, Debug)]
pub struct StepRecord {
    pub episode: usize,
    pub t: usize,
    pub time: f64,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub obs: Vec<f64>,
    pub action: Vec<f32>,
    pub reward: f64,
    pub return_to_go: f64,
}

/// Settings of one evaluation.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub env: EnvName,
    pub episodes: usize,
    pub seed: u64,
    pub mode: Mode,
    /// Stop every episode after this many steps (default: the env's limit).
    pub max_steps: Option<usize>,
    /// Keep every step for `--record`.
    pub record: bool,
    /// Stops the evaluation with [`EvalError::Interrupted`].
    pub cancel: Cancel,
}

/// The outcome of an evaluation.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub env: String,
    pub episodes: Vec<EpisodeResult>,
    pub env_steps: usize,
    pub seconds: f64,
    pub steps: Vec<StepRecord>,
    /// Every action taken, per episode (for tests comparing paths).
    pub actions: Vec<Vec<Vec<f32>>>,
}

/// The seeds of episode `i`: its reset and its RTG sampling stream.
fn episode_seeds(seed: u64, i: usize) -> (u64, u64) {
    (
        seed.wrapping_add(i as u64),
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (0xA5A5_0000 + i as u64),
    )
}

struct Live {
    env: Box<dyn Environment>,
    hist: History,
    obs: Vec<f64>,
    ret: f64,
    len: usize,
    done: bool,
    failure: Option<String>,
    actions: Vec<Vec<f32>>,
}

impl Policy {
    /// The env an episode runs in: kitchen rewarded by the data's rule.
    pub fn make_env(&self, name: EnvName) -> Result<Box<dyn Environment>> {
        if name.id == EnvId::Kitchen {
            let opts = KitchenOptions {
                reward: Some(self.kitchen_reward),
                ..KitchenOptions::paper()
            };
            return Ok(Box::new(Kitchen::new(opts)?));
        }
        Ok(make_env(name)?)
    }

    fn start(&self, opts: &EvalOptions, i: usize) -> Result<Live> {
        let mut env = self.make_env(opts.env)?;
        let (reset_seed, rng_seed) = episode_seeds(opts.seed, i);
        let obs = env.reset(Some(reset_seed));
        let mut hist = self.history(opts.mode, rng_seed);
        self.push_state(&mut hist, &obs);
        Ok(Live {
            env,
            hist,
            obs,
            ret: 0.0,
            len: 0,
            done: false,
            failure: None,
            actions: Vec::new(),
        })
    }

    fn push_state(&self, hist: &mut History, obs: &[f64]) {
        let s = self.normalized(obs);
        hist.states.extend_from_slice(&s);
    }

    /// An observation as the model reads it.
    fn normalized(&self, obs: &[f64]) -> Vec<f32> {
        let raw: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let mut s = vec![0.0; self.state_dim];
        self.norm.apply(&raw, &mut s);
        s
    }

    /// Steps one live episode with its chosen `R_t` and action.
    fn advance(
        &self,
        live: &mut Live,
        r_t: f64,
        action: Vec<f32>,
        limit: usize,
        record: Option<&mut Vec<StepRecord>>,
        episode: usize,
    ) {
        let t = live.len;
        self.record_action(&mut live.hist, r_t, &action);
        // The physics state the action was taken in, for the recording.
        let state = record.as_ref().map(|_| (live.env.qpos(), live.env.qvel()));
        match live.env.step(&action) {
            Ok(step) => {
                live.ret += step.reward;
                live.len += 1;
                live.hist.target -= step.reward;
                if let (Some(rec), Some((qpos, qvel))) = (record, state) {
                    rec.push(StepRecord {
                        episode,
                        t,
                        time: t as f64 * live.env.dt(),
                        qpos,
                        qvel,
                        obs: live.obs.clone(),
                        action: action.clone(),
                        reward: step.reward,
                        return_to_go: r_t,
                    });
                }
                live.obs = step.obs;
                live.done = step.terminated || step.truncated || live.len >= limit;
                if !live.done {
                    let obs = live.obs.clone();
                    self.push_state(&mut live.hist, &obs);
                }
            }
            Err(e) => {
                live.failure = Some(e.to_string());
                live.done = true;
            }
        }
        live.actions.push(action);
    }

    /// The fast path: all episodes side by side, one batched model call per pass.
    pub fn evaluate(&self, opts: &EvalOptions, path: &Path) -> Result<Evaluation> {
        self.evaluate_with(opts, path, &|_, _| ())
    }

    /// [`Policy::evaluate`], calling `progress(step, live_episodes)` before every step.
    pub fn evaluate_with(
        &self,
        opts: &EvalOptions,
        path: &Path,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Evaluation> {
        let started = Instant::now();
        let mut live: Vec<Live> = (0..opts.episodes)
            .map(|i| self.start(opts, i))
            .collect::<Result<_>>()?;
        if let Some(first) = live.first() {
            self.check(first.env.as_ref(), opts.mode, path)?;
        }
        let limit = opts
            .max_steps
            .unwrap_or(usize::MAX)
            .min(live.first().map_or(0, |l| l.env.max_episode_steps()));
        let mut records = Vec::new();
        let mut scratch: Vec<Scratch> = Vec::new();
        loop {
            let n_live = live.iter().filter(|l| !l.done).count();
            let Some(first) = live.iter().find(|l| !l.done) else {
                break;
            };
            if opts.cancel.is_cancelled() {
                return Err(EvalError::Interrupted { step: first.len });
            }
            progress(first.len, n_live);
            // One model call per thread, each over a contiguous group of the live episodes:
            // small tensors scale badly across threads inside one op, whole passes scale well.
            // The grouping depends only on the thread count, so results do too.
            let groups = rayon::current_num_threads().clamp(1, n_live);
            let chunk = n_live.div_ceil(groups);
            let mut hist: Vec<&mut History> = live
                .iter_mut()
                .filter(|l| !l.done)
                .map(|l| &mut l.hist)
                .collect();
            scratch.resize_with(groups, Scratch::default);
            let per_group: Vec<(Vec<f64>, Vec<f32>)> = hist
                .par_chunks_mut(chunk)
                .zip(scratch.par_iter_mut())
                .map(|(group, scratch)| self.act_batch(group, opts.mode, scratch, path))
                .collect::<Result<_>>()?;
            let (mut r_t, mut actions) = (Vec::new(), Vec::new());
            for (r, a) in per_group {
                r_t.extend(r);
                actions.extend(a);
            }
            let a = self.act_dim;
            let mut batch: Vec<(usize, &mut Live)> = live
                .iter_mut()
                .enumerate()
                .filter(|(_, l)| !l.done)
                .collect();
            let mut per_ep: Vec<Vec<StepRecord>> = vec![Vec::new(); batch.len()];
            batch
                .par_iter_mut()
                .zip(per_ep.par_iter_mut())
                .enumerate()
                .for_each(|(j, ((ep, l), rec))| {
                    let action = actions[j * a..(j + 1) * a].to_vec();
                    self.advance(l, r_t[j], action, limit, opts.record.then_some(rec), *ep);
                });
            records.extend(per_ep.into_iter().flatten());
        }
        Ok(self.finish(opts, live, records, started))
    }

    fn finish(
        &self,
        opts: &EvalOptions,
        live: Vec<Live>,
        steps: Vec<StepRecord>,
        started: Instant,
    ) -> Evaluation {
        let env = live
            .first()
            .map_or_else(|| opts.env.display(), |l| l.env.name());
        let env_steps = live.iter().map(|l| l.len).sum();
        let (episodes, actions) = live
            .into_iter()
            .map(|l| {
                (
                    EpisodeResult {
                        ret: l.ret,
                        length: l.len,
                        failure: l.failure,
                        tasks: l.env.task_completions().map(names),
                    },
                    l.actions,
                )
            })
            .unzip();
        Evaluation {
            env,
            episodes,
            env_steps,
            seconds: started.elapsed().as_secs_f64(),
            steps,
            actions,
        }
    }
}

fn names(tasks: Vec<&'static str>) -> Vec<String> {
    tasks.into_iter().map(String::from).collect()
}

/// The reference path: one episode at a time, two full forward passes per step over a
/// left-padded K-step context, exactly as the public Decision Transformer loops do. Slow; it
/// exists so tests can hold the fast path to it.
pub fn rollout_reference(policy: &Policy, opts: &EvalOptions, path: &Path) -> Result<Evaluation> {
    let started = Instant::now();
    let mut all = Vec::new();
    for i in 0..opts.episodes {
        let mut l = policy.start(opts, i)?;
        policy.check(l.env.as_ref(), opts.mode, path)?;
        let limit = opts
            .max_steps
            .unwrap_or(usize::MAX)
            .min(l.env.max_episode_steps());
        while !l.done {
            let model = match &policy.net {
                Net::Transformer(model, _) => model,
                // An MLP actor has no context to pad: its one path is the reference.
                Net::Actor(_) => {
                    let mut scratch = Scratch::default();
                    let (r_t, action) =
                        policy.act_batch(&mut [&mut l.hist], opts.mode, &mut scratch, path)?;
                    policy.advance(&mut l, r_t[0], action, limit, None, i);
                    continue;
                }
            };
            let k = policy.context;
            let out = model.forward(policy.padded_inputs(&l.hist, 0.0), policy.rtg_mode);
            let logits = match (opts.mode, out.rtg_logits) {
                (Mode::Pdt { .. }, Some(logits)) => Some(values(
                    logits.slice(s![.., k - 1..k, ..]),
                    "RTG logits",
                    path,
                )?),
                _ => None,
            };
            let r_t = policy.choose_rtg(logits, &mut [&mut l.hist], opts.mode)[0];
            // Second full pass with R_t in place.
            let inputs = policy.padded_inputs(&l.hist, policy.scaled(r_t));
            let out = model.forward(inputs, policy.rtg_mode);
            let action = values(out.action.slice(s![.., k - 1..k, ..]), "actions", path)?;
            policy.advance(&mut l, r_t, action, limit, None, i);
        }
        all.push(l);
    }
    Ok(policy.finish(opts, all, Vec::new(), started))
}

impl Policy {
    /// A `[1, K]` context left-padded with zeros, with `r_t` (scaled) as the newest `R_t` and a
    /// zero placeholder as the newest `a_t`.
    fn padded_inputs(&self, h: &History, r_t: f32) -> Inputs {
        let (s, a, k) = (self.state_dim, self.act_dim, self.context);
        let len = h.states.len() / s;
        let n = len.min(k);
        let pad = k - n;
        let from = len - n;
        let mut states = vec![0.0; pad * s];
        states.extend_from_slice(&h.states[from * s..]);
        let mut actions = vec![0.0; pad * a];
        actions.extend_from_slice(&h.actions[from * a..]);
        actions.resize(k * a, 0.0);
        let mut rtg = vec![0.0; pad];
        rtg.extend_from_slice(&h.rtg[from..]);
        rtg.push(r_t);
        let mut timesteps = vec![0i64; pad];
        timesteps.extend((from..len).map(|t| t.min(self.max_ep_len - 1) as i64));
        let mut real = vec![false; pad];
        real.extend(std::iter::repeat_n(true, n));
        let dev = &self.device;
        Inputs {
            states: Tensor::from_data(TensorData::new(states, [1, k, s]), dev),
            actions: Tensor::from_data(TensorData::new(actions, [1, k, a]), dev),
            rtg: Tensor::from_data(TensorData::new(rtg, [1, k, 1]), dev),
            timesteps: Tensor::from_data(TensorData::new(timesteps, [1, k]), dev),
            real: Tensor::from_data(TensorData::new(real, [1, k]), dev),
            dropout: None,
        }
    }
}

/// What `pdt eval --json` prints (and each fine-tuning epoch records).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalSummary {
    pub env: String,
    pub mode: String,
    pub episodes: Vec<EpisodeResult>,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub d4rl_normalized_mean: f64,
    /// Return / the best trajectory return of the dataset; null when the checkpoint does not
    /// know it (reward-free checkpoints).
    pub dataset_normalized_mean: Option<f64>,
    /// DT mode's target return, as used; null in PDT mode, for an MLP actor and for models
    /// that read no returns.
    #[serde(default)]
    pub target_return: Option<f64>,
    pub failures: usize,
    pub env_steps: usize,
    pub env_steps_per_s: f64,
    /// Kitchen: per task, the share of episodes that did it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_rates: Option<std::collections::BTreeMap<String, f64>>,
}

impl Evaluation {
    /// Per task, the share of episodes that did it (kitchen's; `None` for envs without tasks).
    fn task_rates(&self) -> Option<std::collections::BTreeMap<String, f64>> {
        let mut rates = std::collections::BTreeMap::new();
        for e in &self.episodes {
            for t in e.tasks.as_ref()? {
                *rates.entry(t.clone()).or_insert(0.0) += 1.0 / self.episodes.len() as f64;
            }
        }
        Some(rates)
    }

    pub fn summary(&self, env: EnvId, best_return: Option<f64>, mode: Mode) -> EvalSummary {
        let n = self.episodes.len().max(1) as f64;
        let mean = self.episodes.iter().map(|e| e.ret).sum::<f64>() / n;
        let var = self
            .episodes
            .iter()
            .map(|e| (e.ret - mean).powi(2))
            .sum::<f64>()
            / n;
        EvalSummary {
            env: self.env.clone(),
            mode: mode.to_string(),
            episodes: self.episodes.clone(),
            return_mean: mean,
            return_std: var.sqrt(),
            length_mean: self.episodes.iter().map(|e| e.length as f64).sum::<f64>() / n,
            d4rl_normalized_mean: env.reference().normalize(mean),
            dataset_normalized_mean: best_return.filter(|b| *b > 0.0).map(|b| mean / b),
            target_return: match mode {
                Mode::Dt { target } => Some(target),
                _ => None,
            },
            failures: self.episodes.iter().filter(|e| e.failure.is_some()).count(),
            env_steps: self.env_steps,
            env_steps_per_s: self.env_steps as f64 / self.seconds.max(1e-9),
            task_rates: self.task_rates(),
        }
    }
}
