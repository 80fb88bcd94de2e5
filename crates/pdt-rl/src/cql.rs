//! CQL(H) as CORL writes it (its D4RL defaults), read top-down: the noise a step draws, the
//! critic loss (TD + the conservative term), the actor and temperature losses, and one update
//! in CORL's order (temperature, actor, critics, then the Polyak-averaged targets).
//!
//! Critic loss, for each critic `Q_i` and batch `(s, a, r, s', done)`:
//! - `y = r + gamma (1 - done) min_j Qbar_j(s', a')`, `a' ~ pi(.|s')`, no entropy in the
//!   backup; `L_TD,i = mean (Q_i(s, a) - y)^2`;
//! - per state, N actions each: `a_rand ~ U(-1, 1)^d`, `a_next ~ pi(.|s')`, `a_cur ~ pi(.|s)`,
//!   all scored at `s` with importance weights:
//!   `cat = [Q_i(s, a_rand) - log 0.5^d, Q_i(s, a_next) - log pi(a_next|s'),
//!   Q_i(s, a_cur) - log pi(a_cur|s)]` (3N terms, sampled actions detached);
//!   `L_cql,i = cql_alpha mean_s (logsumexp(cat) - Q_i(s, a))`;
//! - critic loss = `sum_i (L_TD,i + L_cql,i)`.
//!
//! The Lagrange variant (`lagrange`, off by default, as CORL's locomotion runs) replaces the
//! fixed weight by a learned `alpha' = exp(log alpha')` (clamped to [0, 1e6]):
//! `L_cql,i = alpha' cql_alpha (gap_i - target_action_gap)`, and `log alpha'` follows
//! `-(L_cql,1 + L_cql,2) / 2` (gaps fixed) at the critics' learning rate: it grows while the
//! gap exceeds the target and shrinks below it.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use pdt_model::mlp::{Actor, ActorConfig, Critic, CriticConfig, TrainedScalar};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::replay::{Batch, BatchTensors, PairBatch};

/// CQL's settings; the defaults are CORL's for D4RL locomotion.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CqlConfig {
    pub hidden: usize,
    pub layers: usize,
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    /// Weight of the conservative term.
    pub cql_alpha: f64,
    /// N: actions sampled per state for the conservative term, of each of the three kinds.
    pub n_actions: usize,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub batch_size: usize,
    /// CQL+BC: the weight of the pool's behaviour-cloning term (unused by CQL).
    pub bc_weight: f64,
    /// Learn the conservative weight (CQL-Lagrange) toward `target_action_gap`.
    pub lagrange: bool,
    pub target_action_gap: f64,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            hidden: 256,
            layers: 3,
            gamma: 0.99,
            tau: 5e-3,
            cql_alpha: 10.0,
            n_actions: 10,
            actor_lr: 3e-5,
            critic_lr: 3e-4,
            alpha_lr: 3e-5,
            batch_size: 256,
            bc_weight: 1.0,
            lagrange: false,
            target_action_gap: -1.0,
        }
    }
}

/// The two critics, trained as one module.
#[derive(Module, Debug)]
pub struct Critics {
    pub q1: Critic,
    pub q2: Critic,
}

impl Critics {
    /// `min(Q1, Q2)` at `[N, obs]`, `[N, act]` -> `[N]`.
    pub fn min(&self, s: Tensor<2>, a: Tensor<2>) -> Tensor<1> {
        self.q1
            .forward(s.clone(), a.clone())
            .min_pair(self.q2.forward(s, a)) // (N)
    }
}

/// Everything CQL trains.
#[derive(Clone, Debug)]
pub struct CqlNets {
    pub actor: Actor,
    pub critics: Critics,
    /// Polyak averages of `critics`, never differentiated.
    pub targets: Critics,
    pub log_alpha: TrainedScalar,
    /// The Lagrange variant's `log alpha'` (CORL starts it at 1).
    pub log_alpha_prime: TrainedScalar,
}

impl CqlNets {
    /// Fresh nets: a seeded device gives the same weights every time.
    pub fn new(cfg: &CqlConfig, obs: usize, act: usize, device: &Device) -> CqlNets {
        let critic = || {
            CriticConfig::new(obs, act)
                .with_hidden(cfg.hidden)
                .with_layers(cfg.layers)
                .init(device)
        };
        // Built in a fixed order, so the seeded backend RNG gives the same weights each run.
        let actor = ActorConfig::new(obs, act)
            .with_hidden(cfg.hidden)
            .with_layers(cfg.layers)
            .init(device);
        // Ids from paths inside the pair (`q1.net...`, `q2.net...`): built apart, the two
        // critics would share ids, and with them gradients and optimizer state.
        let critics = pdt_model::with_path_ids(Critics {
            q1: critic(),
            q2: critic(),
        });
        let targets = critics.clone().no_grad();
        CqlNets {
            actor,
            critics,
            targets,
            log_alpha: TrainedScalar::new(0.0, device),
            log_alpha_prime: TrainedScalar::new(1.0, device),
        }
    }
}

/// The standard-normal and uniform draws of one step, from the learner's seeded stream (so a
/// step is a function of the seed and the step, whatever the thread count).
pub struct Noise {
    /// `[B, act]`: `a' ~ pi(.|s')` of the TD target.
    pub next: Tensor<2>,
    /// `[B N, act]` each: the conservative term's policy actions at `s` and at `s'`.
    pub cur_n: Tensor<2>,
    pub next_n: Tensor<2>,
    /// `[B N, act]`: uniform actions in [-1, 1].
    pub rand_n: Tensor<2>,
    /// `[B, act]`: the actor loss's `a~ ~ pi(.|s)`.
    pub pi: Tensor<2>,
}

impl Noise {
    pub fn draw(rng: &mut ChaCha8Rng, b: usize, n: usize, act: usize, device: &Device) -> Noise {
        let mut normal = |rows: usize| {
            let v: Vec<f32> = (0..rows * act)
                .map(|_| StandardNormal.sample(&mut *rng))
                .collect();
            Tensor::<2>::from_data(TensorData::new(v, [rows, act]), device)
        };
        let (next, cur_n, next_n, pi) = (normal(b), normal(b * n), normal(b * n), normal(b));
        let u: Vec<f32> = (0..b * n * act)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        Noise {
            next,
            cur_n,
            next_n,
            rand_n: Tensor::from_data(TensorData::new(u, [b * n, act]), device),
            pi,
        }
    }
}

/// What one critic loss saw.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct CriticStats {
    /// Mean over the two critics of the TD loss.
    pub td_loss: f32,
    /// Mean over the critics of `mean_s (logsumexp(cat) - Q(s, a))`: how far Q rates the
    /// sampled actions above the data's.
    pub cql_gap: f32,
    /// Mean `Q_1(s, a)` of the batch.
    pub q_data: f32,
}

/// What the critic loss hands the Lagrange variant: `-(L_cql,1 + L_cql,2) / 2` with the gaps
/// fixed, differentiable in `log alpha'`.
pub struct LagrangeLoss(pub Tensor<1>);

/// `[B, obs]` -> `[B N, obs]`: each row repeated `n` times in place.
fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, d] = x.dims();
    x.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([b * n, d]) // (B N, d)
}

/// `log sum exp` over dim 1: `[B, M]` -> `[B]`.
fn logsumexp(x: Tensor<2>) -> Tensor<1> {
    let [b, _] = x.dims();
    let m = x.clone().max_dim(1).detach(); // (B, 1)
    ((x - m.clone()).exp().sum_dim(1).log() + m).reshape([b]) // (B)
}

/// The critic loss (module doc), its statistics and, with `lagrange`, the loss of `log alpha'`.
pub fn critic_loss(
    nets: &CqlNets,
    t: &BatchTensors,
    noise: &Noise,
    cfg: &CqlConfig,
) -> (Tensor<1>, CriticStats, Option<LagrangeLoss>) {
    let [b, act] = t.a.dims();
    let n = cfg.n_actions;
    let actor = &nets.actor;
    // The TD target: one policy action at s', the smaller target critic, no entropy term.
    let (a2, _) = actor.sample(t.s2.clone(), noise.next.clone()); // (B, act)
    let q_next = nets.targets.min(t.s2.clone(), a2.detach()); // (B)
    let y = (t.r.clone() + (t.done.clone().neg() + 1.0) * q_next * cfg.gamma).detach(); // (B)

    // The 3N sampled actions of every state, scored at s: [rand; next; cur] in one pass.
    let s_n = repeat_rows(t.s.clone(), n); // (B N, obs)
    let (a_cur, logp_cur) = actor.sample(s_n.clone(), noise.cur_n.clone()); // (B N, act), (B N)
    let (a_nxt, logp_nxt) = actor.sample(repeat_rows(t.s2.clone(), n), noise.next_n.clone());
    let states = Tensor::cat(vec![s_n.clone(), s_n.clone(), s_n], 0); // (3 B N, obs)
    let actions = Tensor::cat(
        vec![noise.rand_n.clone(), a_nxt.detach(), a_cur.detach()],
        0,
    ); // (3 B N, act)
    // Importance weights: the uniform density 0.5^d, the policy's own densities.
    let log_rand = Tensor::<1>::zeros([b * n], &t.r.device()) + act as f64 * 0.5f64.ln(); // (B N)
    let log_w = Tensor::cat(vec![log_rand, logp_nxt.detach(), logp_cur.detach()], 0); // (3 B N)

    let mut loss = Tensor::<1>::zeros([1], &t.r.device());
    let (mut td_sum, mut gap_sum, mut q_data) = (0.0, 0.0, 0.0);
    let alpha_prime = cfg
        .lagrange
        .then(|| nets.log_alpha_prime.get().exp().clamp(0.0, 1e6)); // (1)
    let mut lagrange = Tensor::<1>::zeros([1], &t.r.device());
    for (i, q) in [&nets.critics.q1, &nets.critics.q2].into_iter().enumerate() {
        let q_sa = q.forward(t.s.clone(), t.a.clone()); // (B)
        let td = (q_sa.clone() - y.clone()).powf_scalar(2.0).mean(); // (1)
        let scored = q.forward(states.clone(), actions.clone()) - log_w.clone(); // (3 B N)
        // Rows are [rand | next | cur] blocks of B N; regroup to (B, 3N) per state.
        let per_state = scored
            .reshape([3, b, n])
            .swap_dims(0, 1)
            .reshape([b, 3 * n]); // (B, 3N)
        let gap = (logsumexp(per_state) - q_sa.clone()).mean(); // (1)
        td_sum += td.clone().into_scalar::<f32>();
        gap_sum += gap.clone().into_scalar::<f32>();
        if i == 0 {
            q_data = q_sa.mean().into_scalar::<f32>();
        }
        let conservative = match &alpha_prime {
            Some(ap) => {
                let excess = gap.clone() - cfg.target_action_gap; // (1)
                lagrange = lagrange - ap.clone() * excess.clone().detach() * (cfg.cql_alpha / 2.0);
                excess * ap.clone().detach() * cfg.cql_alpha
            }
            None => gap * cfg.cql_alpha,
        };
        loss = loss + td + conservative;
    }
    let stats = CriticStats {
        td_loss: td_sum / 2.0,
        cql_gap: gap_sum / 2.0,
        q_data,
    };
    (loss, stats, alpha_prime.map(|_| LagrangeLoss(lagrange)))
}

/// CQL+BC's behaviour-cloning term: pairs of the reward-free pool and their weight.
pub struct BcTerm<'a> {
    pub pairs: &'a PairBatch,
    pub weight: f64,
}

/// The actor loss `mean(alpha log pi(a~|s) - min_i Q_i(s, a~))` (alpha fixed) and the
/// temperature loss `-mean(log_alpha (log pi + target_entropy))` (log pi fixed).
///
/// With a [`BcTerm`] (CQL+BC), the actor loss is TD3+BC's objective
/// `lambda mean_L(alpha log pi(a~|s) - min_i Q_i(s, a~)) + w mean_U(-log pi(a|s))`,
/// `lambda = 2.5 / mean_L |min_i Q_i(s, a~)|` (fixed), so one weight serves every env's reward
/// scale, divided by `lambda`: `mean_L(...) + w (mean_L |Q| / 2.5) mean_U(-log pi(a|s))`. The
/// same minimiser each step; with lambda on the CQL term the critics diverged (Q of the data
/// from +3 to -130 within 1,000 updates on hopper-medium, with or without the BC term,
/// docs/BASELINES.md), likely because fresh critics' near-zero Q makes lambda ~ 250 at first
/// and Adam's second moment then keeps the actor's steps tiny. The third value is the BC
/// term's negative log-likelihood.
pub fn actor_losses(
    nets: &CqlNets,
    s: Tensor<2>,
    eps: Tensor<2>,
    bc: Option<&BcTerm<'_>>,
) -> (Tensor<1>, Tensor<1>, Option<Tensor<1>>) {
    let [_, act] = eps.dims();
    let device = s.device();
    let (a, logp) = nets.actor.sample(s.clone(), eps); // (B, act), (B)
    let log_alpha = nets.log_alpha.get(); // (1)
    let alpha = log_alpha.clone().exp().detach(); // (1)
    let q = nets.critics.min(s, a); // (B)
    let sac = (logp.clone() * alpha - q.clone()).mean(); // (1)
    let target_entropy = -(act as f64);
    let temperature = (log_alpha * (logp.detach() + target_entropy)).mean().neg(); // (1)
    let Some(bc) = bc else {
        return (sac, temperature, None);
    };
    let inv_lambda = q.abs().mean().detach() / 2.5; // (1)
    let (s_u, a_u) = bc.pairs.tensors(&device); // (B_U, obs), (B_U, act)
    let nll = nets.actor.log_prob(s_u, a_u).mean().neg(); // (1)
    let actor = sac + nll.clone() * inv_lambda * bc.weight; // (1)
    (actor, temperature, Some(nll.detach()))
}

/// What one update reports.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct UpdateMetrics {
    pub step: u64,
    pub td_loss: f32,
    pub cql_gap: f32,
    pub q_data: f32,
    pub actor_loss: f32,
    pub alpha: f32,
    /// The Lagrange variant's conservative weight `alpha'`.
    pub alpha_prime: Option<f32>,
    /// CQL+BC: the pool's negative log-likelihood under the policy.
    pub bc_nll: Option<f32>,
}

/// CQL's nets, their three Adam optimizers and the seeded stream of batches and noise.
pub struct CqlLearner {
    pub cfg: CqlConfig,
    pub nets: CqlNets,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    alpha_opt: ModuleOptimizer,
    alpha_prime_opt: ModuleOptimizer,
    pub rng: ChaCha8Rng,
    pub step: u64,
    device: Device,
}

impl CqlLearner {
    /// `device` must be an autodiff device; `seed` fixes the weights, batches and noise.
    pub fn new(cfg: CqlConfig, obs: usize, act: usize, seed: u64, device: &Device) -> CqlLearner {
        device.seed(seed);
        CqlLearner {
            nets: CqlNets::new(&cfg, obs, act, device),
            cfg,
            actor_opt: AdamConfig::new().init(),
            critic_opt: AdamConfig::new().init(),
            alpha_opt: AdamConfig::new().init(),
            alpha_prime_opt: AdamConfig::new().init(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            step: 0,
            device: device.clone(),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The optimizers' states (actor, critics, temperature, Lagrange weight), for a checkpoint.
    pub fn optimizer_bytes(&self) -> Result<[Vec<u8>; 4], String> {
        let bytes = |o: &ModuleOptimizer| {
            o.into_bytes()
                .map(|b| b.to_vec())
                .map_err(|e| e.to_string())
        };
        Ok([
            bytes(&self.actor_opt)?,
            bytes(&self.critic_opt)?,
            bytes(&self.alpha_opt)?,
            bytes(&self.alpha_prime_opt)?,
        ])
    }

    /// Restores what [`CqlLearner::optimizer_bytes`] saved.
    pub fn load_optimizers(&mut self, saved: [&Vec<u8>; 4]) -> Result<(), String> {
        let load = |o: &ModuleOptimizer, b: &Vec<u8>| {
            o.clone()
                .from_bytes(burn::tensor::Bytes::from_bytes_vec(b.clone()))
                .map_err(|e| e.to_string())
        };
        self.actor_opt = load(&self.actor_opt, saved[0])?;
        self.critic_opt = load(&self.critic_opt, saved[1])?;
        self.alpha_opt = load(&self.alpha_opt, saved[2])?;
        self.alpha_prime_opt = load(&self.alpha_prime_opt, saved[3])?;
        Ok(())
    }

    /// One CQL update on `batch`: temperature, actor and critics from the same weights, then the
    /// targets move toward the new critics.
    pub fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        self.update_with(batch, None)
    }

    /// [`CqlLearner::update`], with CQL+BC's behaviour-cloning term when `bc` is given: the
    /// critics train on `batch` (the labelled subset) only.
    pub fn update_with(&mut self, batch: &Batch, bc: Option<&BcTerm<'_>>) -> UpdateMetrics {
        // One batch of 3 B N sampled actions per critic: its GEMMs, not batch slices, go parallel.
        pdt_model::fused::with_parallel_gemm(|| self.update_on(batch, bc))
    }

    fn update_on(&mut self, batch: &Batch, bc: Option<&BcTerm<'_>>) -> UpdateMetrics {
        let t = batch.tensors(&self.device);
        let noise = Noise::draw(
            &mut self.rng,
            batch.b,
            self.cfg.n_actions,
            batch.act_dim,
            &self.device,
        );
        let (actor_loss, temperature, bc_nll) =
            actor_losses(&self.nets, t.s.clone(), noise.pi.clone(), bc);
        let (critic_loss, stats, lagrange) = critic_loss(&self.nets, &t, &noise, &self.cfg);
        let actor_value = actor_loss.clone().into_scalar::<f32>();

        let nets = &mut self.nets;
        let g = GradientsParams::from_grads(temperature.backward(), &nets.log_alpha);
        nets.log_alpha = self
            .alpha_opt
            .step(self.cfg.alpha_lr, nets.log_alpha.clone(), g);
        let g = GradientsParams::from_grads(actor_loss.backward(), &nets.actor);
        nets.actor = self
            .actor_opt
            .step(self.cfg.actor_lr, nets.actor.clone(), g);
        if let Some(LagrangeLoss(l)) = lagrange {
            let g = GradientsParams::from_grads(l.backward(), &nets.log_alpha_prime);
            nets.log_alpha_prime =
                self.alpha_prime_opt
                    .step(self.cfg.critic_lr, nets.log_alpha_prime.clone(), g);
        }
        let g = GradientsParams::from_grads(critic_loss.backward(), &nets.critics);
        nets.critics = self
            .critic_opt
            .step(self.cfg.critic_lr, nets.critics.clone(), g);
        nets.targets = polyak(nets.targets.clone(), &nets.critics, self.cfg.tau);

        self.step += 1;
        UpdateMetrics {
            step: self.step,
            td_loss: stats.td_loss,
            cql_gap: stats.cql_gap,
            q_data: stats.q_data,
            actor_loss: actor_value,
            alpha: nets.log_alpha.get().exp().into_scalar::<f32>(),
            alpha_prime: self
                .cfg
                .lagrange
                .then(|| nets.log_alpha_prime.get().exp().into_scalar::<f32>()),
            bc_nll: bc_nll.map(|l| l.into_scalar::<f32>()),
        }
    }
}

/// `target <- (1 - tau) target + tau online`, parameter by parameter (same structure, so the
/// same traversal order), detached.
fn polyak(target: Critics, online: &Critics, tau: f64) -> Critics {
    struct Collect(Vec<Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let v = p.val().detach();
            let n = v.shape().num_elements();
            self.0.push(v.reshape([n]));
        }
    }
    struct Blend(std::vec::IntoIter<Tensor<1>>, f64);
    impl ModuleMapper for Blend {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, value, mapper) = p.consume();
            let shape = value.shape();
            let online = self.0.next().expect("the same structure").reshape(shape);
            let blended = (value * (1.0 - self.1) + online * self.1).detach();
            Param::from_mapped_value(id, blended, mapper)
        }
    }
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Blend(c.0.into_iter(), tau))
}
