//! The MLP actor and critics of the TD-learning baselines (CQL, CQL+BC; pdt-rl trains them),
//! read top-down: an [`Mlp`] of ReLU layers; the [`Actor`], a tanh-squashed Gaussian over
//! actions; the [`Critic`], `Q(s, a)`. Orthogonal initialisation (gain sqrt 2 on hidden layers,
//! 1e-2 on the last), zero biases, parameter ids from parameter paths (so optimizer state saved
//! by one process applies to the nets built by another), as CORL's CQL.

use std::f64::consts::{LN_2, PI};

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear};
use burn::prelude::*;
use burn::tensor::activation::{relu, softplus};

use crate::fused;
use crate::model::PathIds;

/// Log-std bounds of the actor's Gaussian (CORL's).
pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;

/// `layers` hidden ReLU layers of `hidden` units, then a linear output.
#[derive(Config, Debug, PartialEq)]
pub struct MlpConfig {
    pub d_in: usize,
    pub d_out: usize,
    #[config(default = 256)]
    pub hidden: usize,
    #[config(default = 3)]
    pub layers: usize,
}

#[derive(Module, Debug)]
pub struct Mlp {
    hidden: Vec<Linear>,
    out: Linear,
}

fn orthogonal(d_in: usize, d_out: usize, gain: f64, device: &Device) -> Linear {
    Linear {
        weight: Initializer::Orthogonal { gain }.init([d_in, d_out], device),
        bias: Some(Initializer::Zeros.init([d_out], device)),
    }
}

impl MlpConfig {
    pub fn init(&self, device: &Device) -> Mlp {
        let widths =
            std::iter::once(self.d_in).chain(std::iter::repeat_n(self.hidden, self.layers));
        let hidden = widths
            .clone()
            .zip(widths.skip(1))
            .map(|(i, o)| orthogonal(i, o, 2f64.sqrt(), device))
            .collect();
        let last = if self.layers == 0 {
            self.d_in
        } else {
            self.hidden
        };
        let mlp = Mlp {
            hidden,
            out: orthogonal(last, self.d_out, 1e-2, device),
        };
        mlp.map(&mut PathIds::default())
    }
}

impl Mlp {
    /// The layers in order, the output layer last.
    pub fn linears(&self) -> impl Iterator<Item = &Linear> {
        self.hidden.iter().chain(std::iter::once(&self.out))
    }

    /// The weights as plain buffers for [`fused::relu_mlp`]'s CPU pass; `None` off the CPU
    /// (Flex, float32) device.
    pub fn cpu(&self) -> Option<fused::relu_mlp::ReluMlp> {
        if !fused::fusable(&self.out.weight.val()) {
            return None;
        }
        let layers = self
            .linears()
            .map(fused::relu_mlp::Dense::of)
            .collect::<Option<_>>()?;
        Some(fused::relu_mlp::ReluMlp { layers })
    }

    /// `[..., d_in]` -> `[..., d_out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let x = self
            .hidden
            .iter()
            .fold(x, |x, layer| relu(fused::linear(layer, x))); // (..., hidden)
        fused::linear(&self.out, x) // (..., d_out)
    }
}

/// The policy: states -> a Gaussian over pre-squash actions, squashed by tanh.
#[derive(Config, Debug, PartialEq)]
pub struct ActorConfig {
    pub state_dim: usize,
    pub act_dim: usize,
    #[config(default = 256)]
    pub hidden: usize,
    #[config(default = 3)]
    pub layers: usize,
}

#[derive(Module, Debug)]
pub struct Actor {
    net: Mlp,
    act_dim: usize,
}

impl ActorConfig {
    pub fn init(&self, device: &Device) -> Actor {
        Actor {
            net: MlpConfig::new(self.state_dim, 2 * self.act_dim)
                .with_hidden(self.hidden)
                .with_layers(self.layers)
                .init(device),
            act_dim: self.act_dim,
        }
    }
}

impl Actor {
    /// The weights as plain buffers for acting on the CPU ([`CpuActor`]); `None` off the CPU.
    pub fn cpu(&self) -> Option<CpuActor> {
        Some(CpuActor {
            net: self.net.cpu()?,
            act_dim: self.act_dim,
        })
    }

    /// `[B, state_dim]` -> the Gaussian's mean and log-std, each `[B, act_dim]`.
    pub fn gaussian(&self, states: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.net.forward(states); // (B, 2 act)
        let [b, _] = out.dims();
        let a = self.act_dim;
        let mean = out.clone().slice(s![.., 0..a]); // (B, act)
        let log_std = out.slice(s![.., a..2 * a]).clamp(LOG_STD_MIN, LOG_STD_MAX); // (B, act)
        debug_assert_eq!(mean.dims(), [b, a]);
        (mean, log_std)
    }

    /// The evaluation action: `tanh(mean)`, `[B, act_dim]`.
    pub fn act(&self, states: Tensor<2>) -> Tensor<2> {
        self.gaussian(states).0.tanh() // (B, act)
    }

    /// `log pi(a|s)` of given actions in (-1, 1), `[B, act]` -> `[B]` (clipped just inside the
    /// interval, where atanh is finite): behaviour cloning's likelihood.
    pub fn log_prob(&self, states: Tensor<2>, actions: Tensor<2>) -> Tensor<1> {
        let (mean, log_std) = self.gaussian(states);
        let a = actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6); // (B, act)
        let u = ((a.clone() + 1.0) / (a.neg() + 1.0)).log() * 0.5; // (B, act): atanh(a)
        let eps = (u - mean.clone()) / log_std.clone().exp(); // (B, act)
        tanh_gaussian(mean, log_std, eps).1 // (B)
    }

    /// A reparameterised sample from standard normal noise `eps` (`[B, act_dim]`, drawn by the
    /// caller from its seeded stream) and its log-probability under the squashed Gaussian.
    pub fn sample(&self, states: Tensor<2>, eps: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        let (mean, log_std) = self.gaussian(states);
        tanh_gaussian(mean, log_std, eps)
    }
}

/// The actor on plain f32 buffers, one state at a time: the same mean, clamped log-std and
/// squashed sample as [`Actor`], for a behaviour policy stepping an env (and written as a
/// dataset's `metadata/policy`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CpuActor {
    pub net: fused::relu_mlp::ReluMlp,
    pub act_dim: usize,
}

impl CpuActor {
    /// `tanh(mean + exp(log_std) eps)` at one state; `eps = None` gives the evaluation action
    /// `tanh(mean)`.
    pub fn act(&self, state: &[f32], eps: Option<&[f32]>) -> Vec<f32> {
        let out = self.net.forward(state, 1); // (2 act)
        let (mean, log_std) = out.split_at(self.act_dim);
        (0..self.act_dim)
            .map(|i| {
                let noise = eps.map_or(0.0, |e| {
                    let ls = log_std[i].clamp(LOG_STD_MIN as f32, LOG_STD_MAX as f32);
                    ls.exp() * e[i]
                });
                (mean[i] + noise).tanh()
            })
            .collect()
    }
}

/// `a = tanh(mean + exp(log_std) eps)` and `log pi(a)`: the Gaussian's log-density at the
/// pre-squash sample minus the tanh's log-det, `log(1 - tanh(u)^2) = 2 (ln 2 - u - softplus(-2u))`
/// (the form that stays finite as `|u|` grows). Shapes `[B, d]` -> `[B, d]`, `[B]`.
pub fn tanh_gaussian(
    mean: Tensor<2>,
    log_std: Tensor<2>,
    eps: Tensor<2>,
) -> (Tensor<2>, Tensor<1>) {
    let [b, d] = mean.dims();
    let u = mean + log_std.clone().exp() * eps.clone(); // (B, d)
    let gauss = eps.powf_scalar(2.0) * -0.5 - log_std - 0.5 * (2.0 * PI).ln(); // (B, d)
    let log_det = (u.clone().neg() - softplus(u.clone() * -2.0, 1.0) + LN_2) * 2.0; // (B, d)
    let logp = (gauss - log_det).sum_dim(1).reshape([b]); // (B)
    debug_assert_eq!(u.dims(), [b, d]);
    (u.tanh(), logp)
}

/// `Q(s, a)`: the MLP over the concatenated state and action.
#[derive(Config, Debug, PartialEq)]
pub struct CriticConfig {
    pub state_dim: usize,
    pub act_dim: usize,
    #[config(default = 256)]
    pub hidden: usize,
    #[config(default = 3)]
    pub layers: usize,
}

#[derive(Module, Debug)]
pub struct Critic {
    net: Mlp,
}

impl CriticConfig {
    pub fn init(&self, device: &Device) -> Critic {
        Critic {
            net: MlpConfig::new(self.state_dim + self.act_dim, 1)
                .with_hidden(self.hidden)
                .with_layers(self.layers)
                .init(device),
        }
    }
}

impl Critic {
    /// The MLP over `[s, a]`.
    pub fn mlp(&self) -> &Mlp {
        &self.net
    }

    /// `[N, state_dim]`, `[N, act_dim]` -> `[N]`.
    pub fn forward(&self, states: Tensor<2>, actions: Tensor<2>) -> Tensor<1> {
        let [n, _] = states.dims();
        let x = Tensor::cat(vec![states, actions], 1); // (N, s + a)
        self.net.forward(x).reshape([n]) // (N)
    }
}

/// A scalar trained alongside the nets (SAC's `log alpha`).
#[derive(Module, Debug)]
pub struct TrainedScalar {
    pub value: Param<Tensor<1>>,
}

impl TrainedScalar {
    pub fn new(v: f32, device: &Device) -> TrainedScalar {
        let s = TrainedScalar {
            value: Param::from_tensor(Tensor::from_data(TensorData::new(vec![v], [1]), device)),
        };
        s.map(&mut PathIds::default())
    }

    /// `[1]`.
    pub fn get(&self) -> Tensor<1> {
        self.value.val()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_squashed_log_prob_is_the_direct_one() {
        let device = Device::flex();
        let (b, d) = (5, 3);
        let vals = |k: f32| {
            (0..b * d)
                .map(move |i| (i as f32 * 0.37 + k).sin() * 2.5)
                .collect::<Vec<f32>>()
        };
        let (mean, log_std, eps) = (
            vals(0.0),
            vals(1.0).iter().map(|x| x * 0.4).collect(),
            vals(2.0),
        );
        let t = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, d]), &device);
        let (a, logp) = tanh_gaussian(t(mean.clone()), t(log_std), t(eps.clone()));
        let log_std: Vec<f32> = vals(1.0).iter().map(|x| x * 0.4).collect();
        let a: Vec<f32> = a.into_data().try_to_vec().unwrap();
        let logp: Vec<f32> = logp.into_data().try_to_vec().unwrap();
        for (row, &got) in logp.iter().enumerate() {
            let mut want = 0.0f64;
            for j in 0..d {
                let i = row * d + j;
                let (m, ls, e) = (mean[i] as f64, log_std[i] as f64, eps[i] as f64);
                let u = m + ls.exp() * e;
                // N(u; m, s) and the change of variables a = tanh(u), written directly.
                let s = ls.exp();
                want += -((u - m) / s).powi(2) / 2.0 - s.ln() - (2.0 * PI).sqrt().ln();
                want -= (1.0 - u.tanh().powi(2)).ln();
                assert!((a[i] as f64 - u.tanh()).abs() < 1e-6);
            }
            assert!(
                (got as f64 - want).abs() < 1e-4 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }

    #[test]
    fn the_log_prob_of_a_sample_is_the_samples() {
        let _guard = crate::model::tests::RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let device = Device::flex();
        device.seed(2);
        let actor = ActorConfig::new(4, 2).with_hidden(8).init(&device);
        let s = Tensor::<2>::from_data(
            TensorData::new(
                (0..12).map(|i| i as f32 * 0.1).collect::<Vec<f32>>(),
                [3, 4],
            ),
            &device,
        );
        let eps = Tensor::<2>::from_data(
            TensorData::new(vec![0.3f32, -1.2, 0.8, 0.1, -0.4, 1.5], [3, 2]),
            &device,
        );
        let (a, logp) = actor.sample(s.clone(), eps);
        let again: Vec<f32> = actor.log_prob(s, a).into_data().try_to_vec().unwrap();
        let logp: Vec<f32> = logp.into_data().try_to_vec().unwrap();
        for (x, y) in logp.iter().zip(&again) {
            assert!((x - y).abs() < 1e-3, "{x} vs {y}");
        }
    }

    /// The CPU pass (blocks, handwritten backward) against burn's autodiff of `Mlp::forward`:
    /// outputs and every parameter's gradient, over several blocks and a short last one.
    #[test]
    fn the_cpu_pass_is_autodiffs_forward_and_backward() {
        use crate::fused::relu_mlp::Workspace;
        let _guard = crate::model::tests::RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let device = Device::flex().autodiff();
        device.seed(3);
        for (d_out, layers) in [(1, 3), (2, 1)] {
            let mlp = MlpConfig::new(7, d_out)
                .with_hidden(24)
                .with_layers(layers)
                .init(&device);
            let (rows, block) = (1300, 512);
            let wave = |n: usize, k: f32| -> Vec<f32> {
                (0..n).map(|i| ((i as f32 + k) * 0.731).sin()).collect()
            };
            let x = wave(rows * 7, 0.0);
            let dy = wave(rows * d_out, 5.0);
            let xt = Tensor::<2>::from_data(TensorData::new(x.clone(), [rows, 7]), &device);
            let dyt = Tensor::<2>::from_data(TensorData::new(dy.clone(), [rows, d_out]), &device);
            let y = mlp.forward(xt);
            let grads = (y.clone() * dyt).sum().backward();
            let want: Vec<f32> = y.into_data().try_to_vec().unwrap();

            let cpu = mlp.cpu().expect("on the CPU device");
            let mut ws = Workspace::default();
            let mut out = vec![0f32; rows * d_out];
            let mut pass = |out: &mut Vec<f32>| {
                cpu.train_pass(&x, rows, block, &mut ws, |r0, q, g| {
                    out[r0 * d_out..r0 * d_out + q.len()].copy_from_slice(q);
                    g.copy_from_slice(&dy[r0 * d_out..r0 * d_out + q.len()]);
                })
            };
            let got = pass(&mut out);
            let close = |a: &[f32], b: &[f32], what: &str| {
                let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
                assert_eq!(a.len(), b.len(), "{what}");
                for (i, (p, q)) in a.iter().zip(b).enumerate() {
                    assert!((p - q).abs() <= 1e-4 * scale, "{what}[{i}]: {p} vs {q}");
                }
            };
            close(&out, &want, "output");
            let grad = |t: Tensor<1>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
            for (l, (lin, g)) in mlp.linears().zip(&got).enumerate() {
                let dw = lin.weight.val().grad(&grads).unwrap();
                let db = lin.bias.as_ref().unwrap().val().grad(&grads).unwrap();
                close(&g.dw, &grad(dw.reshape([g.dw.len()])), &format!("dw{l}"));
                close(&g.db, &grad(db), &format!("db{l}"));
            }
            // A second pass on the same workspace (buffers reused) gives the same gradients.
            assert_eq!(pass(&mut out), got);
            close(&cpu.forward(&x, rows), &want, "forward alone");
        }
    }

    /// The actor on plain buffers acts as the burn one: its sample for the same noise, and
    /// `tanh(mean)` without noise.
    #[test]
    fn the_cpu_actor_acts_as_the_actor() {
        let _guard = crate::model::tests::RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let device = Device::flex();
        device.seed(4);
        let actor = ActorConfig::new(17, 6)
            .with_hidden(32)
            .with_layers(2)
            .init(&device);
        let cpu = actor.cpu().expect("on the CPU device");
        let s: Vec<f32> = (0..17).map(|i| (i as f32 * 0.61).sin() * 2.0).collect();
        let eps: Vec<f32> = (0..6).map(|i| (i as f32 * 1.3).cos()).collect();
        let t = |v: &[f32], d: usize| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), [1, d]), &device)
        };
        let (a, _) = actor.sample(t(&s, 17), t(&eps, 6));
        let want: Vec<f32> = a.into_data().try_to_vec().unwrap();
        let greedy: Vec<f32> = actor.act(t(&s, 17)).into_data().try_to_vec().unwrap();
        for (got, want) in [(cpu.act(&s, Some(&eps)), want), (cpu.act(&s, None), greedy)] {
            for (x, y) in got.iter().zip(&want) {
                assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            }
        }
    }

    #[test]
    fn nets_have_the_asked_shapes_and_stable_ids() {
        let device = Device::flex();
        let actor = ActorConfig::new(11, 3).with_hidden(16).init(&device);
        let s = Tensor::<2>::zeros([4, 11], &device);
        let (m, ls) = actor.gaussian(s.clone());
        assert_eq!((m.dims(), ls.dims()), ([4, 3], [4, 3]));
        let q = CriticConfig::new(11, 3).with_hidden(16).init(&device);
        assert_eq!(q.forward(s, Tensor::zeros([4, 3], &device)).dims(), [4]);
        let again = CriticConfig::new(11, 3).with_hidden(16).init(&device);
        assert_eq!(q.net.out.weight.id, again.net.out.weight.id);
        // Every parameter of one net has its own id.
        let mut ids = Vec::new();
        struct Ids<'a>(&'a mut Vec<burn::module::ParamId>);
        impl burn::module::ModuleVisitor for Ids<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.push(p.id);
            }
        }
        actor.visit(&mut Ids(&mut ids));
        let n = ids.len();
        ids.sort_by_key(|id| id.val());
        ids.dedup();
        assert_eq!(ids.len(), n);
    }
}
