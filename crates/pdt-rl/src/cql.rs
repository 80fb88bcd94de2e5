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
//!
//! On the CPU the critics' loss is not recorded by burn's autodiff: [`critic_grads_cpu`] runs
//! both critics' forward and backward over their 7,936 rows (B = 256, N = 10) as pdt-model's
//! [`relu_mlp`](pdt_model::fused::relu_mlp) pass, with the loss's gradient in Q written out
//! here, in eight tasks (each critic's states in four parts) beside the actor's step. The same
//! loss in burn's ops, [`critic_loss`], is what it is tested against and what other devices run.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::RecordError;
use pdt_model::fused::relu_mlp::{BLOCK_ROWS, DenseGrad, ReluMlp, Workspace};
use pdt_model::mlp::{Actor, ActorConfig, Critic, CriticConfig, TrainedScalar, tanh_gaussian};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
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
        CqlNets::sized(cfg.hidden, cfg.layers, obs, act, device)
    }

    /// Fresh nets of `layers` hidden layers of `hidden` units (SAC's are two, CQL's three).
    pub fn sized(hidden: usize, layers: usize, obs: usize, act: usize, device: &Device) -> CqlNets {
        let critic = || {
            CriticConfig::new(obs, act)
                .with_hidden(hidden)
                .with_layers(layers)
                .init(device)
        };
        // Built in a fixed order, so the seeded backend RNG gives the same weights each run.
        let actor = ActorConfig::new(obs, act)
            .with_hidden(hidden)
            .with_layers(layers)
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
    /// Each critic's gap (the Lagrange variant's input).
    #[serde(skip)]
    pub gaps: [f32; 2],
}

/// What the critic loss takes from the actor and the target critics, all fixed: the TD target
/// and the 3N sampled actions of every state with their importance weights.
pub struct Sampled {
    /// `[B]`: `r + gamma (1 - done) min_j Qbar_j(s', a')`.
    pub y: Tensor<1>,
    /// `[3 B N, act]`: `[rand; next; cur]` blocks of `B N` rows, each `N` rows per state.
    pub actions: Tensor<2>,
    /// `[3 B N]`: `log 0.5^d`, `log pi(a_next|s')`, `log pi(a_cur|s)`, in the same rows.
    pub log_w: Tensor<1>,
}

/// `[B, obs]` -> `[B N, obs]`: each row repeated `n` times in place.
fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, d] = x.dims();
    x.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([b * n, d]) // (B N, d)
}

/// The critic loss's fixed inputs (module doc), on the device without autodiff. The actor's
/// Gaussian is computed once per state and shared by that state's N samples (and, at `s'`, by
/// the TD target's sample): the same values as N forwards of the repeated state, for a tenth
/// of the work.
pub fn sample_targets(
    actor: &Actor,
    targets: &Critics,
    t: &BatchTensors,
    noise: &Noise,
    cfg: &CqlConfig,
) -> Sampled {
    let [b, act] = t.a.dims();
    let n = cfg.n_actions;
    let (actor, targets) = (actor.valid(), targets.valid());
    let (s, s2) = (t.s.clone().inner(), t.s2.clone().inner());
    let (mean, log_std) = actor.gaussian(s); // (B, act) each
    let (mean2, log_std2) = actor.gaussian(s2.clone()); // (B, act) each
    // The TD target: one policy action at s', the smaller target critic, no entropy term.
    let (a2, _) = tanh_gaussian(mean2.clone(), log_std2.clone(), noise.next.clone()); // (B, act)
    let q_next = targets.min(s2, a2); // (B)
    let (r, done) = (t.r.clone().inner(), t.done.clone().inner());
    let y = r + (done.neg() + 1.0) * q_next * cfg.gamma; // (B)

    let (a_cur, logp_cur) = tanh_gaussian(
        repeat_rows(mean, n),
        repeat_rows(log_std, n),
        noise.cur_n.clone(),
    ); // (B N, act), (B N)
    let (a_nxt, logp_nxt) = tanh_gaussian(
        repeat_rows(mean2, n),
        repeat_rows(log_std2, n),
        noise.next_n.clone(),
    ); // (B N, act), (B N)
    // Importance weights: the uniform density 0.5^d, the policy's own densities.
    let log_rand = Tensor::<1>::zeros([b * n], &y.device()) + act as f64 * 0.5f64.ln(); // (B N)
    Sampled {
        y,
        actions: Tensor::cat(vec![noise.rand_n.clone(), a_nxt, a_cur], 0), // (3 B N, act)
        log_w: Tensor::cat(vec![log_rand, logp_nxt, logp_cur], 0),         // (3 B N)
    }
}

/// The conservative term's weight this step: `cql_alpha`, times the Lagrange variant's
/// `alpha' = exp(log alpha')` (clamped to [0, 1e6], fixed here).
pub fn conservative_weight(nets: &CqlNets, cfg: &CqlConfig) -> f64 {
    match cfg.lagrange {
        true => {
            let alpha_prime = nets.log_alpha_prime.get().exp().clamp(0.0, 1e6);
            cfg.cql_alpha * f64::from(alpha_prime.into_scalar::<f32>())
        }
        false => cfg.cql_alpha,
    }
}

/// The Lagrange variant's loss of `log alpha'`: `-(L_cql,1 + L_cql,2) / 2` with the critics'
/// gaps fixed, `L_cql,i = alpha' cql_alpha (gap_i - target_action_gap)`.
pub fn lagrange_loss(nets: &CqlNets, gaps: [f32; 2], cfg: &CqlConfig) -> Tensor<1> {
    let alpha_prime = nets.log_alpha_prime.get().exp().clamp(0.0, 1e6); // (1)
    let excess: f64 = gaps
        .iter()
        .map(|&g| f64::from(g) - cfg.target_action_gap)
        .sum();
    alpha_prime * (-excess * cfg.cql_alpha / 2.0) // (1)
}

/// `log sum exp` over dim 1: `[B, M]` -> `[B]`.
fn logsumexp(x: Tensor<2>) -> Tensor<1> {
    let [b, _] = x.dims();
    let m = x.clone().max_dim(1).detach(); // (B, 1)
    ((x - m.clone()).exp().sum_dim(1).log() + m).reshape([b]) // (B)
}

/// The critic loss (module doc) in burn's ops, differentiable in the critics, and its
/// statistics. The reference [`critic_grads_cpu`] is tested against; the path off the CPU.
pub fn critic_loss(
    nets: &CqlNets,
    t: &BatchTensors,
    sampled: &Sampled,
    cfg: &CqlConfig,
) -> (Tensor<1>, CriticStats) {
    let [b, _] = t.a.dims();
    let n = cfg.n_actions;
    let (s, a) = (t.s.clone().inner(), t.a.clone().inner());
    let s_n = repeat_rows(s.clone(), n); // (B N, obs)
    let states = Tensor::cat(vec![s_n.clone(), s_n.clone(), s_n], 0); // (3 B N, obs)
    let weight = conservative_weight(nets, cfg);

    let mut loss = Tensor::<1>::zeros([1], &t.r.device());
    let (mut gaps, mut td_sum, mut q_data) = ([0f32; 2], 0.0, 0.0);
    for (i, q) in [&nets.critics.q1, &nets.critics.q2].into_iter().enumerate() {
        let q_sa = q.forward(s.clone(), a.clone()); // (B)
        let td = (q_sa.clone() - sampled.y.clone()).powf_scalar(2.0).mean(); // (1)
        let scored = q.forward(states.clone(), sampled.actions.clone()) - sampled.log_w.clone(); // (3 B N)
        // Rows are [rand | next | cur] blocks of B N; regroup to (B, 3N) per state.
        let per_state = scored
            .reshape([3, b, n])
            .swap_dims(0, 1)
            .reshape([b, 3 * n]); // (B, 3N)
        let gap = (logsumexp(per_state) - q_sa.clone()).mean(); // (1)
        td_sum += td.clone().into_scalar::<f32>();
        gaps[i] = gap.clone().into_scalar::<f32>();
        if i == 0 {
            q_data = q_sa.mean().into_scalar::<f32>();
        }
        loss = loss + td + gap * weight;
    }
    let stats = CriticStats {
        td_loss: td_sum / 2.0,
        cql_gap: (gaps[0] + gaps[1]) / 2.0,
        q_data,
        gaps,
    };
    (loss, stats)
}

/// The critics' CPU pass buffers, kept by the learner from step to step.
#[derive(Debug, Default)]
pub struct CriticPass {
    /// `[B (1 + 3N), obs + act]`, state by state: `[s_j, a_j]`, then `[s_j, a]` for each of
    /// the state's 3N sampled actions (rand, next, cur, as in [`Sampled`]).
    x: Vec<f32>,
    /// One per task (critic x part).
    workspaces: [Workspace; 2 * PARTS],
}

/// Parts of the batch's states per critic in [`critic_grads_cpu`].
pub(crate) const PARTS: usize = 4;

/// The gradients and loss terms of one critic's parts, summed in order.
fn sum_parts(
    parts: impl IntoIterator<Item = (Vec<DenseGrad>, RowStats)>,
) -> (Vec<DenseGrad>, RowStats) {
    let mut parts = parts.into_iter();
    let mut total = parts.next().expect("at least one part");
    for (grads, stats) in parts {
        for (t, g) in total.0.iter_mut().zip(grads) {
            t.dw.iter_mut().zip(&g.dw).for_each(|(a, b)| *a += b);
            t.db.iter_mut().zip(&g.db).for_each(|(a, b)| *a += b);
        }
        total.1.td += stats.td;
        total.1.gap += stats.gap;
        total.1.q_data += stats.q_data;
    }
    total
}

/// A tensor's f32 values.
pub(crate) fn host<const D: usize>(t: Tensor<D>) -> Option<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().ok()
}

/// [`critic_loss`]'s gradients and statistics by pdt-model's CPU pass
/// ([`pdt_model::fused::relu_mlp`]): each critic takes its rows a few states at a time (a
/// state's data row and its 3N sampled rows together, so the loss's gradient in Q, written out
/// below, is known within the block), each critic's states in four parts,
/// the tasks spread over the rayon pool. `weight` is the conservative term's
/// ([`conservative_weight`]). `None` off the CPU device (the caller differentiates
/// [`critic_loss`] instead).
pub fn critic_grads_cpu(
    critics: &Critics,
    batch: &Batch,
    sampled: &Sampled,
    n_actions: usize,
    weight: f64,
    pass: &mut CriticPass,
) -> Option<(GradientsParams, CriticStats)> {
    let mlps = [critics.q1.mlp().cpu()?, critics.q2.mlp().cpu()?];
    let (b, obs, act, n) = (batch.b, batch.obs_dim, batch.act_dim, n_actions);
    let (y, actions, log_w) = (
        host(sampled.y.clone())?,
        host(sampled.actions.clone())?,
        host(sampled.log_w.clone())?,
    );
    let loss = CriticLossRows {
        b,
        n,
        y: &y,
        log_w: &log_w,
        weight,
    };
    let (d, group) = (obs + act, 1 + 3 * n);
    pass.x.resize(b * group * d, 0.0);
    for (r, row) in pass.x.chunks_exact_mut(d).enumerate() {
        let (j, i) = (r / group, r % group);
        let action = match i.checked_sub(1) {
            None => &batch.a[j * act..(j + 1) * act],
            Some(i) => {
                let k = loss.sampled(j, i);
                &actions[k * act..(k + 1) * act]
            }
        };
        row[..obs].copy_from_slice(&batch.s[j * obs..(j + 1) * obs]);
        row[obs..].copy_from_slice(action);
    }
    let device = sampled.y.device();
    let ws = &mut pass.workspaces;
    let ([s1, s2], grads) = critic_pass(&device, critics, &mlps, &pass.x, b, &loss, ws);
    let stats = CriticStats {
        td_loss: ((s1.td + s2.td) / 2.0) as f32,
        cql_gap: ((s1.gap + s2.gap) / 2.0) as f32,
        q_data: s1.q_data as f32,
        gaps: [s1.gap as f32, s2.gap as f32],
    };
    Some((grads, stats))
}

/// A critic loss the CPU pass takes: `group` rows per state in the pass's input, and one state's
/// loss terms and gradient in Q, known from that state's rows alone.
pub(crate) trait StateLoss: Sync {
    fn group(&self) -> usize;
    /// State `j`'s terms from its rows' Q (`[group]`), and their gradient `dq`.
    fn state(&self, j: usize, q: &[f32], dq: &mut [f32], stats: &mut RowStats);
}

/// Both critics' forward and backward over `x` (`[b group, obs + act]`, state by state) by
/// pdt-model's CPU pass, `loss` giving the gradient in Q: each critic's states in
/// `workspaces.len() / 2` fixed ranges (one workspace per task; CQL's [`PARTS`] balance two
/// threads and the actor's step beside them), summed in a fixed order whatever the thread
/// count. The gradients come back registered under the critics'
/// parameter ids, on `device` (the inner, non-autodiff one).
pub(crate) fn critic_pass(
    device: &Device,
    critics: &Critics,
    mlps: &[ReluMlp; 2],
    x: &[f32],
    b: usize,
    loss: &impl StateLoss,
    workspaces: &mut [Workspace],
) -> ([RowStats; 2], GradientsParams) {
    let parts = (workspaces.len() / 2).max(1);
    let part = b.div_ceil(parts);
    let outs: Vec<(Vec<DenseGrad>, RowStats)> = workspaces
        .par_iter_mut()
        .enumerate()
        .map(|(task, ws)| {
            let (mlp, p) = (&mlps[task / parts], task % parts);
            state_rows(
                loss,
                mlp,
                x,
                b,
                ws,
                (p * part).min(b)..((p + 1) * part).min(b),
            )
        })
        .collect();
    let mut outs = outs.into_iter();
    let (one, s1) = sum_parts(outs.by_ref().take(parts));
    let (two, s2) = sum_parts(outs);
    let mut grads = GradientsParams::new();
    for (critic, dense) in [&critics.q1, &critics.q2].into_iter().zip([one, two]) {
        for (lin, g) in critic.mlp().linears().zip(dense) {
            let [k, m] = lin.weight.dims();
            let dw = Tensor::<2>::from_data(TensorData::new(g.dw, [k, m]), device);
            grads.register(lin.weight.id, dw);
            if let Some(bias) = &lin.bias {
                let db = Tensor::<1>::from_data(TensorData::new(g.db, [m]), device);
                grads.register(bias.id, db);
            }
        }
    }
    ([s1, s2], grads)
}

/// One critic's pass over the rows of `states`: `mlp`'s gradients and its loss terms there.
fn state_rows(
    loss: &impl StateLoss,
    mlp: &ReluMlp,
    x: &[f32],
    b: usize,
    ws: &mut Workspace,
    states: std::ops::Range<usize>,
) -> (Vec<DenseGrad>, RowStats) {
    let group = loss.group();
    let d = x.len() / (b * group);
    let x = &x[states.start * group * d..states.end * group * d];
    let block = group * (BLOCK_ROWS / group).max(1);
    let mut stats = RowStats::default();
    let grads = mlp.train_pass(x, states.len() * group, block, ws, |r0, q, dq| {
        let first = states.start + r0 / group;
        for (g, (q, dq)) in q
            .chunks_exact(group)
            .zip(dq.chunks_exact_mut(group))
            .enumerate()
        {
            loss.state(first + g, q, dq, &mut stats);
        }
    });
    (grads, stats)
}

/// One critic's loss over the rows of [`CriticPass::x`].
struct CriticLossRows<'a> {
    b: usize,
    n: usize,
    y: &'a [f32],
    log_w: &'a [f32],
    /// The conservative term's weight (`cql_alpha`, times `alpha'` in the Lagrange variant).
    weight: f64,
}

/// One critic's TD loss, gap and mean data Q.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct RowStats {
    pub(crate) td: f64,
    pub(crate) gap: f64,
    pub(crate) q_data: f64,
}

impl CriticLossRows<'_> {
    /// The row of [`Sampled`] that is state `j`'s sampled action `i` (`i < 3N`): blocks of
    /// `B N` rows (rand, next, cur), `N` rows per state in each.
    fn sampled(&self, j: usize, i: usize) -> usize {
        (i / self.n) * self.b * self.n + j * self.n + i % self.n
    }
}

impl StateLoss for CriticLossRows<'_> {
    /// A state's data row, then its 3N sampled rows.
    fn group(&self) -> usize {
        1 + 3 * self.n
    }

    fn state(&self, j: usize, q: &[f32], dq: &mut [f32], stats: &mut RowStats) {
        let inv_b = 1.0 / self.b as f64;
        let q_sa = f64::from(q[0]);
        let diff = q_sa - f64::from(self.y[j]);
        // Each sampled Q less its log importance weight, then their log-sum-exp.
        let score = |i: usize| f64::from(q[1 + i]) - f64::from(self.log_w[self.sampled(j, i)]);
        let m = (0..q.len() - 1)
            .map(score)
            .fold(f64::NEG_INFINITY, f64::max);
        let lse = m
            + (0..q.len() - 1)
                .map(|i| (score(i) - m).exp())
                .sum::<f64>()
                .ln();
        stats.td += diff * diff * inv_b;
        stats.q_data += q_sa * inv_b;
        stats.gap += (lse - q_sa) * inv_b;
        // d/dQ: the TD term's 2 (Q - y) / B and the gap's -w / B at the data; the gap's
        // softmax weight times w / B at each sampled row.
        dq[0] = (2.0 * diff * inv_b - self.weight * inv_b) as f32;
        for (i, d) in dq[1..].iter_mut().enumerate() {
            *d = (self.weight * inv_b * (score(i) - lse).exp()) as f32;
        }
    }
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
    actor: &Actor,
    critics: &Critics,
    log_alpha: &TrainedScalar,
    s: Tensor<2>,
    eps: Tensor<2>,
    bc: Option<&BcTerm<'_>>,
) -> (Tensor<1>, Tensor<1>, Option<Tensor<1>>) {
    let [_, act] = eps.dims();
    let device = s.device();
    let (a, logp) = actor.sample(s.clone(), eps); // (B, act), (B)
    let log_alpha = log_alpha.get(); // (1)
    let alpha = log_alpha.clone().exp().detach(); // (1)
    // The critics as constants: the actor's gradient only (no critic weight gradients formed).
    let q = critics.valid().min(s.inner(), a); // (B)
    let sac = (logp.clone() * alpha - q.clone()).mean(); // (1)
    let target_entropy = -(act as f64);
    let temperature = (log_alpha * (logp.detach() + target_entropy)).mean().neg(); // (1)
    let Some(bc) = bc else {
        return (sac, temperature, None);
    };
    let inv_lambda = q.abs().mean().detach() / 2.5; // (1)
    let (s_u, a_u) = bc.pairs.tensors(&device); // (B_U, obs), (B_U, act)
    let nll = actor.log_prob(s_u, a_u).mean().neg(); // (1)
    let actor = sac + nll.clone() * inv_lambda * bc.weight; // (1)
    (actor, temperature, Some(nll.detach()))
}

/// The actor's and temperature's side of an update (CQL's and SAC's alike): their losses
/// ([`actor_losses`]) and Adam steps, the critics read as constants.
pub(crate) struct ActorSide<'a> {
    pub(crate) actor: &'a mut Actor,
    pub(crate) critics: &'a Critics,
    pub(crate) log_alpha: &'a mut TrainedScalar,
    pub(crate) actor_opt: &'a mut ModuleOptimizer,
    pub(crate) alpha_opt: &'a mut ModuleOptimizer,
}

impl ActorSide<'_> {
    /// Both steps at `(actor_lr, alpha_lr)`; the actor loss's value and the BC term's
    /// negative log-likelihood (CQL+BC).
    pub(crate) fn step(
        self,
        s: Tensor<2>,
        eps: Tensor<2>,
        bc: Option<&BcTerm<'_>>,
        (actor_lr, alpha_lr): (f64, f64),
    ) -> (f32, Option<f32>) {
        let (actor_loss, temperature, bc_nll) =
            actor_losses(self.actor, self.critics, self.log_alpha, s, eps, bc);
        let value = actor_loss.clone().into_scalar::<f32>();
        let g = GradientsParams::from_grads(temperature.backward(), &*self.log_alpha);
        *self.log_alpha = self.alpha_opt.step(alpha_lr, self.log_alpha.clone(), g);
        let g = GradientsParams::from_grads(actor_loss.backward(), &*self.actor);
        *self.actor = self.actor_opt.step(actor_lr, self.actor.clone(), g);
        (value, bc_nll.map(|l| l.into_scalar::<f32>()))
    }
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
    pass: CriticPass,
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
            pass: CriticPass::default(),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The optimizers' states (actor, critics, temperature, Lagrange weight), for a checkpoint.
    pub fn optimizer_bytes(&self) -> Result<[Vec<u8>; 4], RecordError> {
        let bytes = optimizer_bytes;
        Ok([
            bytes(&self.actor_opt)?,
            bytes(&self.critic_opt)?,
            bytes(&self.alpha_opt)?,
            bytes(&self.alpha_prime_opt)?,
        ])
    }

    /// Restores what [`CqlLearner::optimizer_bytes`] saved.
    pub fn load_optimizers(&mut self, saved: [&Vec<u8>; 4]) -> Result<(), RecordError> {
        let load = load_optimizer;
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
        let t = batch.tensors(&self.device);
        let noise = Noise::draw(
            &mut self.rng,
            batch.b,
            self.cfg.n_actions,
            batch.act_dim,
            &self.device.clone().inner(),
        );
        // Every loss from the same weights (CORL's order), then the steps: the policy and target
        // critics the critic loss samples from are this step's, taken before the actor's update.
        let weight = conservative_weight(&self.nets, &self.cfg);
        let (policy, targets) = (self.nets.actor.valid(), self.nets.targets.valid());
        let cfg = &self.cfg;
        let CqlNets {
            actor,
            critics,
            log_alpha,
            ..
        } = &mut self.nets;
        let (alpha_opt, actor_opt) = (&mut self.alpha_opt, &mut self.actor_opt);
        let pass = &mut self.pass;
        // The temperature's and the actor's losses and steps beside the critics' sampling and
        // CPU pass (the critics change only after both).
        let ((actor_value, bc_nll), (sampled, cpu)) = rayon::join(
            || {
                let side = ActorSide {
                    actor,
                    critics,
                    log_alpha,
                    actor_opt,
                    alpha_opt,
                };
                let lrs = (cfg.actor_lr, cfg.alpha_lr);
                side.step(t.s.clone(), noise.pi.clone(), bc, lrs)
            },
            || {
                let sampled = sample_targets(&policy, &targets, &t, &noise, cfg);
                let cpu = critic_grads_cpu(critics, batch, &sampled, cfg.n_actions, weight, pass);
                (sampled, cpu)
            },
        );
        let (critic_grads, stats) = match cpu {
            Some(cpu) => cpu,
            None => {
                // Off the CPU: burn's autodiff of the same loss, at the weights it was sampled
                // from (the critics' are unchanged by the actor's step).
                let (loss, stats) = critic_loss(&self.nets, &t, &sampled, &self.cfg);
                (
                    GradientsParams::from_grads(loss.backward(), &self.nets.critics),
                    stats,
                )
            }
        };
        let nets = &mut self.nets;
        if self.cfg.lagrange {
            let l = lagrange_loss(nets, stats.gaps, &self.cfg);
            let g = GradientsParams::from_grads(l.backward(), &nets.log_alpha_prime);
            nets.log_alpha_prime =
                self.alpha_prime_opt
                    .step(self.cfg.critic_lr, nets.log_alpha_prime.clone(), g);
        }
        nets.critics = self
            .critic_opt
            .step(self.cfg.critic_lr, nets.critics.clone(), critic_grads);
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
            bc_nll,
        }
    }
}

/// An optimizer's state as bytes, for a checkpoint.
pub(crate) fn optimizer_bytes(o: &ModuleOptimizer) -> Result<Vec<u8>, RecordError> {
    o.into_bytes().map(|b| b.to_vec())
}

/// `o` with the state [`optimizer_bytes`] saved.
pub(crate) fn load_optimizer(
    o: &ModuleOptimizer,
    b: &[u8],
) -> Result<ModuleOptimizer, RecordError> {
    o.clone()
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(b.to_vec()))
}

/// `target <- (1 - tau) target + tau online`, parameter by parameter (same structure, so the
/// same traversal order), detached.
pub(crate) fn polyak(target: Critics, online: &Critics, tau: f64) -> Critics {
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
