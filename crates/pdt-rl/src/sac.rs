//! Soft actor-critic (Haarnoja et al. 2018, with the learned temperature of its follow-up) as
//! rlkit and CleanRL write it, the learner of the online behaviour policies that make the D4RL
//! recipe's datasets (pdt-collect drives it against the env). Read top-down: the TD target,
//! the critics' TD loss, one update.
//!
//! For a batch `(s, a, r, s', done)`:
//! - `y = r + gamma (1 - done) (min_j Qbar_j(s', a') - alpha log pi(a'|s'))`, `a' ~ pi(.|s')`
//!   (the entropy term in the backup, which CQL leaves out);
//! - critic loss `sum_i mean (Q_i(s, a) - y)^2`;
//! - actor loss `mean(alpha log pi(a~|s) - min_i Q_i(s, a~))` and temperature loss
//!   `-mean(log_alpha (log pi + target_entropy))`, `target_entropy = -act_dim`: CQL's
//!   ([`actor_losses`](crate::cql::actor_losses)).
//!
//! Every loss from the same weights, then the steps (temperature, actor, critics) and the
//! Polyak-averaged targets, as [`crate::cql`]. On the CPU the critics' pass is pdt-model's
//! [`relu_mlp`](pdt_model::fused::relu_mlp) with the TD loss's gradient written out here
//! ([`TdRows`]); [`td_loss`] is the same loss in burn's ops, for tests and other devices.

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use pdt_model::fused::relu_mlp::Workspace;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::cql::{
    ActorSide, CqlNets, Critics, RowStats, StateLoss, critic_pass, host, load_optimizer,
    optimizer_bytes, polyak,
};
use crate::error::StateError;
use crate::replay::{Batch, BatchTensors};

/// SAC's settings: rlkit's for MuJoCo locomotion (two hidden layers of 256, Adam at 3e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    pub hidden: usize,
    pub layers: usize,
    pub gamma: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub batch_size: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: 256,
            layers: 2,
            gamma: 0.99,
            tau: 5e-3,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            batch_size: 256,
        }
    }
}

/// The TD target `[B]` (module doc), on the device without autodiff; `eps` `[B, act]` is the
/// standard-normal noise of `a' ~ pi(.|s')`.
pub fn td_target(nets: &CqlNets, t: &BatchTensors, eps: Tensor<2>, gamma: f64) -> Tensor<1> {
    let (actor, targets) = (nets.actor.valid(), nets.targets.valid());
    let s2 = t.s2.clone().inner(); // (B, obs)
    let (a2, logp2) = actor.sample(s2.clone(), eps); // (B, act), (B)
    let alpha = nets.log_alpha.get().inner().exp(); // (1)
    let soft_q = targets.min(s2, a2) - logp2 * alpha; // (B)
    let (r, done) = (t.r.clone().inner(), t.done.clone().inner());
    r + (done.neg() + 1.0) * soft_q * gamma // (B)
}

/// The critics' TD loss in burn's ops, differentiable in the critics: what [`SacLearner`]'s
/// CPU pass is tested against and what other devices differentiate.
pub fn td_loss(critics: &Critics, t: &BatchTensors, y: Tensor<1>) -> Tensor<1> {
    let device = t.r.device();
    let mut loss = Tensor::<1>::zeros([1], &device);
    for q in [&critics.q1, &critics.q2] {
        let q_sa = q.forward(t.s.clone(), t.a.clone()); // (B)
        loss = loss + (q_sa - y.clone()).powf_scalar(2.0).mean(); // (1)
    }
    loss
}

/// The TD loss state by state for the CPU pass: one row per state, `d/dQ = 2 (Q - y) / B`.
struct TdRows<'a> {
    b: usize,
    y: &'a [f32],
}

impl StateLoss for TdRows<'_> {
    fn group(&self) -> usize {
        1
    }

    fn state(&self, j: usize, q: &[f32], dq: &mut [f32], stats: &mut RowStats) {
        let inv_b = 1.0 / self.b as f64;
        let diff = f64::from(q[0]) - f64::from(self.y[j]);
        stats.td += diff * diff * inv_b;
        stats.q_data += f64::from(q[0]) * inv_b;
        dq[0] = (2.0 * diff * inv_b) as f32;
    }
}

/// The CPU pass's buffers: the `[B, obs + act]` rows and one workspace per critic. Each
/// critic takes its 256 rows whole (one task each, so two threads split them evenly): CQL's
/// four parts of 64 rows would be GEMMs too short to run at speed.
#[derive(Debug, Default)]
struct TdPass {
    x: Vec<f32>,
    workspaces: [Workspace; 2],
}

/// The critics' gradients and statistics at `y`: the CPU pass, or burn's autodiff of
/// [`td_loss`] off the CPU.
fn critic_grads(
    critics: &Critics,
    batch: &Batch,
    t: &BatchTensors,
    y: Tensor<1>,
    pass: &mut TdPass,
) -> (GradientsParams, RowStats) {
    let mlps = critics.q1.mlp().cpu().zip(critics.q2.mlp().cpu());
    if let (Some((m1, m2)), Some(y_host)) = (mlps, host(y.clone())) {
        let (b, obs, act) = (batch.b, batch.obs_dim, batch.act_dim);
        pass.x.resize(b * (obs + act), 0.0);
        for (j, row) in pass.x.chunks_exact_mut(obs + act).enumerate() {
            row[..obs].copy_from_slice(&batch.s[j * obs..(j + 1) * obs]);
            row[obs..].copy_from_slice(&batch.a[j * act..(j + 1) * act]);
        }
        let loss = TdRows { b, y: &y_host };
        let ws = &mut pass.workspaces;
        let ([s1, s2], grads) = critic_pass(&y.device(), critics, &[m1, m2], &pass.x, b, &loss, ws);
        let stats = RowStats {
            td: (s1.td + s2.td) / 2.0,
            gap: 0.0,
            q_data: s1.q_data,
        };
        return (grads, stats);
    }
    let loss = td_loss(critics, t, y);
    let td = f64::from(loss.clone().into_scalar::<f32>()) / 2.0;
    let q_data = critics.q1.forward(t.s.clone(), t.a.clone()).mean();
    let stats = RowStats {
        td,
        gap: 0.0,
        q_data: f64::from(q_data.into_scalar::<f32>()),
    };
    (GradientsParams::from_grads(loss.backward(), critics), stats)
}

/// What one SAC update reports.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct SacMetrics {
    pub step: u64,
    /// Mean over the two critics of the TD loss.
    pub td_loss: f32,
    /// Mean `Q_1(s, a)` of the batch.
    pub q_data: f32,
    pub actor_loss: f32,
    pub alpha: f32,
}

/// The learner's state for a checkpoint: nets, optimizers and the stream position.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SacState {
    pub step: u64,
    pub rng_word_pos: u128,
    /// safetensors of the actor, critics, targets and `log_alpha`.
    #[serde(with = "serde_bytes")]
    pub nets: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub actor_optimizer: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub critic_optimizer: Vec<u8>,
    #[serde(with = "serde_bytes")]
    pub alpha_optimizer: Vec<u8>,
}

/// Everything [`SacState`] saves, as one module (so one safetensors blob).
#[derive(Module, Debug)]
struct Saved {
    actor: pdt_model::mlp::Actor,
    critics: Critics,
    targets: Critics,
    log_alpha: pdt_model::mlp::TrainedScalar,
}

/// SAC's nets (CQL's, without use of `log_alpha_prime`), their three Adam optimizers and the
/// seeded stream of update noise.
pub struct SacLearner {
    pub cfg: SacConfig,
    pub nets: CqlNets,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    alpha_opt: ModuleOptimizer,
    pub rng: ChaCha8Rng,
    pub step: u64,
    device: Device,
    pass: TdPass,
}

impl SacLearner {
    /// `device` must be an autodiff device; `seed` fixes the weights and the noise.
    pub fn new(cfg: SacConfig, obs: usize, act: usize, seed: u64, device: &Device) -> SacLearner {
        device.seed(seed);
        SacLearner {
            nets: CqlNets::sized(cfg.hidden, cfg.layers, obs, act, device),
            cfg,
            actor_opt: AdamConfig::new().init(),
            critic_opt: AdamConfig::new().init(),
            alpha_opt: AdamConfig::new().init(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            step: 0,
            device: device.clone(),
            pass: TdPass::default(),
        }
    }

    fn saved(&self) -> Saved {
        Saved {
            actor: self.nets.actor.clone(),
            critics: self.nets.critics.clone(),
            targets: self.nets.targets.clone(),
            log_alpha: self.nets.log_alpha.clone(),
        }
    }

    /// The learner as a checkpoint holds it.
    pub fn state(&self) -> Result<SacState, StateError> {
        let bytes = |o| optimizer_bytes(o).map_err(StateError::Optimizer);
        Ok(SacState {
            step: self.step,
            rng_word_pos: self.rng.get_word_pos(),
            nets: pdt_model::weights_bytes(&self.saved())?,
            actor_optimizer: bytes(&self.actor_opt)?,
            critic_optimizer: bytes(&self.critic_opt)?,
            alpha_optimizer: bytes(&self.alpha_opt)?,
        })
    }

    /// Restores what [`SacLearner::state`] saved (`path` names the file in errors).
    pub fn restore(&mut self, state: &SacState, path: &std::path::Path) -> Result<(), StateError> {
        let saved = pdt_model::artifact::load_weights(self.saved(), &state.nets, path)?;
        self.nets.actor = saved.actor;
        self.nets.critics = saved.critics;
        self.nets.targets = saved.targets.no_grad();
        self.nets.log_alpha = saved.log_alpha;
        let load = |o: &ModuleOptimizer, b: &Vec<u8>| {
            load_optimizer(o, b).map_err(StateError::LoadOptimizer)
        };
        self.actor_opt = load(&self.actor_opt, &state.actor_optimizer)?;
        self.critic_opt = load(&self.critic_opt, &state.critic_optimizer)?;
        self.alpha_opt = load(&self.alpha_opt, &state.alpha_optimizer)?;
        self.rng.set_word_pos(state.rng_word_pos);
        self.step = state.step;
        Ok(())
    }

    /// `[rows, act]` standard-normal noise from the learner's stream.
    fn normal(&mut self, rows: usize, act: usize) -> Tensor<2> {
        let v: Vec<f32> = (0..rows * act)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        Tensor::from_data(
            TensorData::new(v, [rows, act]),
            &self.device.clone().inner(),
        )
    }

    /// One SAC update on `batch` (module doc).
    pub fn update(&mut self, batch: &Batch) -> SacMetrics {
        let t = batch.tensors(&self.device);
        // The stream's draws in a fixed order: a' at s', then a~ at s.
        let (eps_next, eps_pi) = (
            self.normal(batch.b, batch.act_dim),
            self.normal(batch.b, batch.act_dim),
        );
        // The TD target reads this step's policy, temperature and target critics, taken before
        // the actor's and temperature's steps that run beside it.
        let before = self.nets.clone();
        let cfg = &self.cfg;
        let CqlNets {
            actor,
            critics,
            log_alpha,
            ..
        } = &mut self.nets;
        let (alpha_opt, actor_opt) = (&mut self.alpha_opt, &mut self.actor_opt);
        let pass = &mut self.pass;
        // The temperature's and actor's losses and steps beside the TD target and the critics'
        // pass: all read the same weights, and the critics change only after both.
        let (actor_value, (critic_grads, stats)) = rayon::join(
            || {
                let side = ActorSide {
                    actor,
                    critics,
                    log_alpha,
                    actor_opt,
                    alpha_opt,
                };
                side.step(t.s.clone(), eps_pi, None, (cfg.actor_lr, cfg.alpha_lr))
                    .0
            },
            || {
                let y = td_target(&before, &t, eps_next, cfg.gamma); // (B)
                critic_grads(&before.critics, batch, &t, y, pass)
            },
        );
        let nets = &mut self.nets;
        nets.critics = self
            .critic_opt
            .step(cfg.critic_lr, nets.critics.clone(), critic_grads);
        nets.targets = polyak(nets.targets.clone(), &nets.critics, cfg.tau);
        self.step += 1;
        SacMetrics {
            step: self.step,
            td_loss: stats.td as f32,
            q_data: stats.q_data as f32,
            actor_loss: actor_value,
            alpha: nets.log_alpha.get().exp().into_scalar::<f32>(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU pass's TD gradients against burn's autodiff of [`td_loss`], for every critic
    /// parameter (37 states: four uneven parts per critic).
    #[test]
    fn the_cpu_td_pass_is_autodiffs_gradient() {
        let device = Device::flex().autodiff();
        let (b, obs, act) = (37, 5, 2);
        let v = |k: usize, len: usize| {
            (0..len)
                .map(|i| ((i * 13 + k) as f32 * 0.37).sin() * 1.5)
                .collect::<Vec<f32>>()
        };
        let batch = Batch {
            b,
            obs_dim: obs,
            act_dim: act,
            s: v(1, b * obs),
            a: v(2, b * act).iter().map(|x| x.tanh()).collect(),
            r: v(3, b),
            s2: v(4, b * obs),
            done: (0..b).map(|i| f32::from(i % 5 == 0)).collect(),
        };
        let cfg = SacConfig {
            hidden: 32,
            ..SacConfig::default()
        };
        let mut learner = SacLearner::new(cfg, obs, act, 3, &device);
        let t = batch.tensors(&device);
        let eps = learner.normal(b, act);
        let y = td_target(&learner.nets, &t, eps, 0.99);
        let reference = td_loss(&learner.nets.critics, &t, y.clone()).backward();
        let (grads, stats) = critic_grads(
            &learner.nets.critics,
            &batch,
            &t,
            y.clone(),
            &mut TdPass::default(),
        );
        let want_td: f32 = td_loss(&learner.nets.critics, &t, y).into_scalar::<f32>() / 2.0;
        assert!((stats.td as f32 - want_td).abs() < 1e-4 * want_td.max(1.0));
        let mut checked = 0;
        for critic in [&learner.nets.critics.q1, &learner.nets.critics.q2] {
            for lin in critic.mlp().linears() {
                let want = lin.weight.val().grad(&reference).expect("a gradient");
                let got = grads.get::<2>(lin.weight.id).expect("a gradient");
                let (want, got) = (
                    host(want.reshape([-1])).unwrap(),
                    host(got.reshape([-1])).unwrap(),
                );
                let scale = want.iter().fold(1e-3f32, |m, x| m.max(x.abs()));
                for (w, g) in want.iter().zip(&got) {
                    assert!((w - g).abs() < 1e-4 * scale, "{w} vs {g}");
                }
                checked += 1;
            }
        }
        assert_eq!(checked, 6);
    }
}
