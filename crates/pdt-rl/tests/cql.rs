//! CQL's critic loss against a plain per-state computation, and a short run on real data.

use std::path::Path;

use burn::prelude::*;
use pdt_data::{Dataset, Subset};
use pdt_rl::replay::BatchTensors;
use pdt_rl::{
    Batch, CqlConfig, CqlLearner, CqlNets, CriticPass, Noise, Transitions, critic_grads_cpu,
    critic_loss, sample_targets,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The backend RNG that initialises the nets is process-global: tests must not interleave.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn row(t: &Tensor<2>, i: usize) -> Tensor<2> {
    let [_, d] = t.dims();
    t.clone().slice(s![i..i + 1, 0..d])
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_scalar::<f32>())
}

#[test]
fn the_critic_loss_is_the_per_state_sum_written_out() {
    let _g = serial();
    let device = Device::flex();
    device.seed(5);
    let (b, n, obs, act) = (3, 2, 4, 3);
    let cfg = CqlConfig {
        hidden: 8,
        layers: 2,
        n_actions: n,
        ..CqlConfig::default()
    };
    let nets = CqlNets::new(&cfg, obs, act, &device);
    let v = |k: usize, len: usize| {
        (0..len)
            .map(|i| ((i * 7 + k) as f32 * 0.61).sin())
            .collect::<Vec<f32>>()
    };
    let batch = Batch {
        b,
        obs_dim: obs,
        act_dim: act,
        s: v(1, b * obs),
        a: v(2, b * act),
        r: vec![1.0, -0.5, 2.0],
        s2: v(3, b * obs),
        done: vec![0.0, 1.0, 0.0],
    };
    let t: BatchTensors = batch.tensors(&device);
    let noise = Noise::draw(&mut ChaCha8Rng::seed_from_u64(9), b, n, act, &device);
    let sampled = sample_targets(&nets.actor, &nets.targets, &t, &noise, &cfg);
    let (loss, stats) = critic_loss(&nets, &t, &sampled, &cfg);

    // One state at a time, each Q a separate forward, the log-sum-exp in f64.
    let actor = &nets.actor;
    let mut want = 0.0;
    for q in [&nets.critics.q1, &nets.critics.q2] {
        let (mut td, mut gap) = (0.0, 0.0);
        for i in 0..b {
            let (s, a, s2) = (row(&t.s, i), row(&t.a, i), row(&t.s2, i));
            let (a2, _) = actor.sample(s2.clone(), row(&noise.next, i));
            let q_next = scalar(nets.targets.q1.forward(s2.clone(), a2.clone()))
                .min(scalar(nets.targets.q2.forward(s2.clone(), a2)));
            let y = f64::from(batch.r[i]) + 0.99 * (1.0 - f64::from(batch.done[i])) * q_next;
            let q_sa = scalar(q.forward(s.clone(), a));
            td += (q_sa - y).powi(2) / b as f64;
            let mut terms = Vec::new();
            for j in 0..n {
                let k = i * n + j;
                terms.push(
                    scalar(q.forward(s.clone(), row(&noise.rand_n, k))) + act as f64 * 2f64.ln(),
                );
                let (an, lpn) = actor.sample(s2.clone(), row(&noise.next_n, k));
                terms.push(scalar(q.forward(s.clone(), an)) - scalar(lpn));
                let (ac, lpc) = actor.sample(s.clone(), row(&noise.cur_n, k));
                terms.push(scalar(q.forward(s.clone(), ac)) - scalar(lpc));
            }
            let m = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let lse = m + terms.iter().map(|x| (x - m).exp()).sum::<f64>().ln();
            gap += (lse - q_sa) / b as f64;
        }
        want += td + cfg.cql_alpha * gap;
    }
    let got = scalar(loss);
    assert!(
        (got - want).abs() < 1e-4 * want.abs().max(1.0),
        "{got} vs {want}"
    );
    assert!(stats.td_loss.is_finite() && stats.cql_gap.is_finite());
}

/// The CPU pass's gradients (blocks of states, four parts per critic, the loss's gradient in Q
/// written out) against burn's autodiff of [`critic_loss`], for every critic parameter, with the
/// fixed weight and with a Lagrange weight.
#[test]
fn the_cpu_critic_pass_is_autodiffs_gradient() {
    let _g = serial();
    let device = Device::flex().autodiff();
    device.seed(8);
    // 37 states: parts of 10, 10, 10 and 7; 37 x 7 rows, several blocks.
    let (b, n, obs, act) = (37, 2, 5, 2);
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
    for lagrange in [false, true] {
        let cfg = CqlConfig {
            hidden: 32,
            layers: 3,
            n_actions: n,
            lagrange,
            ..CqlConfig::default()
        };
        let nets = CqlNets::new(&cfg, obs, act, &device);
        let t = batch.tensors(&device);
        let noise = Noise::draw(
            &mut ChaCha8Rng::seed_from_u64(4),
            b,
            n,
            act,
            &device.clone().inner(),
        );
        let sampled = sample_targets(&nets.actor, &nets.targets, &t, &noise, &cfg);
        let (loss, want) = critic_loss(&nets, &t, &sampled, &cfg);
        let reference = loss.backward();
        // Lagrange: exp(1) times cql_alpha, as the learner passes it.
        let weight = cfg.cql_alpha * if lagrange { 1f64.exp() } else { 1.0 };
        let (grads, got) = critic_grads_cpu(
            &nets.critics,
            &batch,
            &sampled,
            n,
            weight,
            &mut CriticPass::default(),
        )
        .expect("the CPU device");
        for (x, y, what) in [
            (got.td_loss, want.td_loss, "td"),
            (got.cql_gap, want.cql_gap, "gap"),
            (got.q_data, want.q_data, "q"),
        ] {
            assert!(
                (x - y).abs() < 1e-4 * y.abs().max(1.0),
                "{what}: {x} vs {y}"
            );
        }
        let mut checked = 0;
        for critic in [&nets.critics.q1, &nets.critics.q2] {
            for lin in critic.mlp().linears() {
                let pairs = [
                    (
                        lin.weight.val().grad(&reference).map(|g| g.reshape([-1])),
                        grads.get::<2>(lin.weight.id).map(|g| g.reshape([-1])),
                    ),
                    (
                        lin.bias.as_ref().unwrap().val().grad(&reference),
                        grads.get::<1>(lin.bias.as_ref().unwrap().id),
                    ),
                ];
                for (want, got) in pairs {
                    let want: Vec<f32> = want
                        .expect("autodiff's gradient")
                        .into_data()
                        .try_to_vec()
                        .unwrap();
                    let got: Vec<f32> = got
                        .expect("the CPU pass's gradient")
                        .into_data()
                        .try_to_vec()
                        .unwrap();
                    let mut scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
                    if want.len() == 1 {
                        // The output bias: the gap's terms (about weight / B each, one per row)
                        // cancel in its sum, leaving the TD term's; both sides round those terms.
                        scale = scale.max((weight / b as f64) as f32);
                    }
                    for (x, y) in got.iter().zip(&want) {
                        assert!(
                            (x - y).abs() <= 1e-4 * scale,
                            "lagrange {lagrange}: {x} vs {y}"
                        );
                    }
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, 16, "two critics x four layers x (weight, bias)");
    }
}

#[test]
fn a_short_run_on_real_data_fits_q_and_stays_conservative() {
    let _g = serial();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/hopper-medium-replay");
    let data = Dataset::open(&dir).unwrap();
    let subset = data.labelled(Subset::Count(50), 0).unwrap();
    let (mean, std) = data.state_mean_std();
    let norm = pdt_model::Normalizer {
        mean: mean.to_vec(),
        std: std.iter().map(|s| s + 1e-3).collect(),
    };
    let replay = Transitions::from_labelled(&subset, &norm);
    assert!(replay.len() > 1000);
    let cfg = CqlConfig {
        hidden: 64,
        layers: 2,
        n_actions: 4,
        batch_size: 64,
        actor_lr: 1e-3,
        ..CqlConfig::default()
    };
    let device = Device::flex().autodiff();
    let mut learner = CqlLearner::new(cfg.clone(), replay.obs_dim, replay.act_dim, 0, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut log = Vec::new();
    for _ in 0..1500 {
        let batch = replay.sample(&mut rng, cfg.batch_size);
        log.push(learner.update(&batch));
    }
    let mean = |xs: &[f32]| xs.iter().sum::<f32>() / xs.len() as f32;
    let td: Vec<f32> = log.iter().map(|m| m.td_loss).collect();
    assert!(
        mean(&td[td.len() - 30..]) < mean(&td[..30]),
        "the TD loss fell: {td:?}"
    );
    // Conservative: the data's actions are rated above uniform random ones.
    let held = replay.sample(&mut rng, 512).tensors(&device);
    let noise = Noise::draw(&mut rng, 512, 1, replay.act_dim, &device);
    let q = &learner.nets.critics.q1;
    let q_data = scalar(q.forward(held.s.clone(), held.a.clone()).mean());
    let q_rand = scalar(q.forward(held.s.clone(), noise.rand_n.clone()).mean());
    assert!(
        q_data > q_rand,
        "Q(s, a_data) {q_data} vs Q(s, a_rand) {q_rand}"
    );
    // The deterministic policy moved toward the data's actions.
    let fresh = CqlNets::new(&cfg, replay.obs_dim, replay.act_dim, &device);
    let mse = |a: Tensor<2>| scalar((a - held.a.clone()).powf_scalar(2.0).mean());
    let (trained, untrained) = (
        mse(learner.nets.actor.act(held.s.clone())),
        mse(fresh.actor.act(held.s)),
    );
    eprintln!(
        "td {} -> {}, q data {q_data} rand {q_rand}, action mse {untrained} -> {trained}",
        mean(&td[..30]),
        mean(&td[td.len() - 30..])
    );
    assert!(
        trained < untrained,
        "action MSE {trained} vs a fresh actor's {untrained}"
    );
}

/// Every trained value of the nets, in order.
fn weights(nets: &CqlNets) -> Vec<f32> {
    struct All(Vec<f32>);
    impl burn::module::ModuleVisitor for All {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.0.extend(p.val().into_data().iter::<f32>());
        }
    }
    let mut all = All(Vec::new());
    nets.actor.visit(&mut all);
    nets.critics.visit(&mut all);
    nets.log_alpha.visit(&mut all);
    all.0
}

/// A synthetic dataset in the real format, and its labelled subset's normalizer.
fn synthetic(dir: &Path, name: &str, rewards: impl Fn(&mut Vec<f32>)) -> std::path::PathBuf {
    let mut file = pdt_data::synthetic::d4rl_like(30, 4, 2, 7);
    rewards(&mut file.rewards);
    pdt_data::synthetic::write_dataset(dir, name, &file, pdt_data::EnvId::Hopper, 64 << 20).unwrap()
}

fn tiny() -> CqlConfig {
    CqlConfig {
        hidden: 16,
        layers: 2,
        n_actions: 3,
        batch_size: 16,
        ..CqlConfig::default()
    }
}

/// `steps` CQL+BC updates: transitions from `labelled`'s subset, pairs from `pool`'s
/// reward-free view.
fn cql_bc(labelled: &Path, pool: &Path, seed: u64, steps: usize) -> Vec<f32> {
    let data = Dataset::open(labelled).unwrap();
    let subset = data.labelled(Subset::Count(5), 0).unwrap();
    let (mean, std) = data.state_mean_std();
    let norm = pdt_model::Normalizer {
        mean: mean.to_vec(),
        std: std.to_vec(),
    };
    let replay = Transitions::from_labelled(&subset, &norm);
    let pairs =
        pdt_rl::Pairs::from_reward_free(&pdt_data::RewardFreeDataset::open(pool).unwrap(), &norm);
    let cfg = tiny();
    let device = Device::flex().autodiff();
    let mut learner = CqlLearner::new(cfg.clone(), replay.obs_dim, replay.act_dim, seed, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..steps {
        let batch = replay.sample(&mut rng, cfg.batch_size);
        let u = pairs.sample(&mut rng, cfg.batch_size);
        let m = learner.update_with(
            &batch,
            Some(&pdt_rl::BcTerm {
                pairs: &u,
                weight: 1.0,
            }),
        );
        assert!(m.bc_nll.is_some_and(f32::is_finite));
    }
    weights(&learner.nets)
}

#[test]
fn the_same_seed_gives_the_same_weights() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = synthetic(tmp.path(), "d", |_| {});
    let a = cql_bc(&dir, &dir, 3, 5);
    assert_eq!(a, cql_bc(&dir, &dir, 3, 5));
    assert_ne!(a, cql_bc(&dir, &dir, 4, 5));
}

#[test]
fn cql_bc_never_reads_the_pools_rewards() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let plain = synthetic(tmp.path(), "plain", |_| {});
    let scrambled = synthetic(tmp.path(), "scrambled", |r| {
        r.reverse();
        r.iter_mut().for_each(|x| *x = *x * -7.0 + 3.0);
    });
    // The pool's rewards changed everywhere: the weights do not.
    let base = cql_bc(&plain, &plain, 1, 5);
    assert_eq!(base, cql_bc(&plain, &scrambled, 1, 5));
    // The labelled subset's rewards are read: scrambling them changes the weights.
    assert_ne!(base, cql_bc(&scrambled, &plain, 1, 5));
}

#[test]
fn the_lagrange_weight_follows_the_gap_to_its_target() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = synthetic(tmp.path(), "d", |_| {});
    let data = Dataset::open(&dir).unwrap();
    let subset = data.labelled(Subset::All, 0).unwrap();
    let (mean, std) = data.state_mean_std();
    let norm = pdt_model::Normalizer {
        mean: mean.to_vec(),
        std: std.to_vec(),
    };
    let replay = Transitions::from_labelled(&subset, &norm);
    let device = Device::flex().autodiff();
    // A fresh critic's gap is about log(3N) above 0: below a target of 50, above one of -50.
    let mut alphas = Vec::new();
    for target in [50.0, -50.0] {
        let cfg = CqlConfig {
            lagrange: true,
            target_action_gap: target,
            ..tiny()
        };
        let mut learner = CqlLearner::new(cfg.clone(), replay.obs_dim, replay.act_dim, 0, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut last = None;
        for _ in 0..5 {
            last = learner
                .update(&replay.sample(&mut rng, cfg.batch_size))
                .alpha_prime;
        }
        alphas.push(last.unwrap());
    }
    let start = 1f32.exp();
    assert!(
        alphas[0] < start && alphas[1] > start,
        "{alphas:?} around {start}"
    );
}
