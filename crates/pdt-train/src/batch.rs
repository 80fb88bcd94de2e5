//! Contexts sampled from trajectories, as the Decision Transformer samples them: a trajectory
//! with probability proportional to its length, a uniform start inside it, K steps from there,
//! left-padded with zeros when the trajectory ends sooner (SPEC.md §1, "Context").

use burn::prelude::*;
use pdt_data::{LabelledSubset, RewardFreeDataset, StateActions};
use pdt_model::{DropoutKey, Inputs, Normalizer, RtgBins};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// The trajectories a run samples from.
pub struct Pool<'a> {
    trajs: Vec<StateActions<'a>>,
    /// Raw returns-to-go per trajectory; `None` for reward-free data.
    rtg: Option<Vec<Vec<f32>>>,
    /// `cum[i]` = steps before trajectory i.
    cum: Vec<usize>,
}

impl<'a> Pool<'a> {
    /// Every trajectory, no rewards: pre-training and behavioural cloning.
    pub fn reward_free(data: &'a RewardFreeDataset) -> Self {
        Self::new(data.iter().collect(), None)
    }

    /// The labelled subset, with its returns-to-go: fine-tuning and the DT baseline.
    pub fn labelled(subset: &LabelledSubset<'a>) -> Self {
        let rtg = subset.iter().map(|t| t.returns_to_go()).collect();
        Self::new(subset.iter().map(|t| t.steps).collect(), Some(rtg))
    }

    fn new(trajs: Vec<StateActions<'a>>, rtg: Option<Vec<Vec<f32>>>) -> Self {
        let mut cum = Vec::with_capacity(trajs.len() + 1);
        let mut acc = 0;
        for t in &trajs {
            cum.push(acc);
            acc += t.len();
        }
        cum.push(acc);
        Pool { trajs, rtg, cum }
    }

    pub fn n_steps(&self) -> usize {
        *self.cum.last().unwrap_or(&0)
    }

    /// Smallest and largest raw return-to-go (for the bins); `None` without rewards.
    pub fn rtg_range(&self) -> Option<(f32, f32)> {
        let rtg = self.rtg.as_ref()?;
        let (lo, hi) = rtg
            .iter()
            .flatten()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &r| {
                (lo.min(r), hi.max(r))
            });
        Some((lo, hi))
    }

    /// Samples `b` contexts of `k` steps.
    pub fn sample(&self, rng: &mut ChaCha8Rng, shape: &BatchShape, norm: &Normalizer) -> HostBatch {
        let BatchShape {
            b,
            k,
            obs,
            act,
            max_ep_len,
            rtg_scale,
            bins,
        } = *shape;
        let mut out = HostBatch::zeros(shape);
        for row in 0..b {
            // A uniform step of the pool is a trajectory chosen by length and a uniform start.
            let g = rng.random_range(0..self.n_steps());
            let ti = self.cum.partition_point(|&c| c <= g) - 1;
            let traj = &self.trajs[ti];
            let si = g - self.cum[ti];
            let tlen = k.min(traj.len() - si);
            let pad = k - tlen;
            for j in 0..tlen {
                let (t, slot) = (si + j, row * k + pad + j);
                norm.apply(
                    traj.observation(t),
                    &mut out.states[slot * obs..(slot + 1) * obs],
                );
                out.actions[slot * act..(slot + 1) * act].copy_from_slice(traj.action(t));
                out.timesteps[slot] = t.min(max_ep_len - 1) as i64;
                out.real[slot] = true;
                if let Some(rtg) = &self.rtg {
                    let r = rtg[ti][t];
                    out.rtg[slot] = r / rtg_scale;
                    if let Some(bins) = &bins {
                        out.rtg_bin[slot] = bins.bin_of(r) as i64;
                    }
                }
            }
        }
        out
    }
}

/// The sizes a batch is built for.
#[derive(Clone, Copy, Debug)]
pub struct BatchShape {
    pub b: usize,
    pub k: usize,
    pub obs: usize,
    pub act: usize,
    pub max_ep_len: usize,
    pub rtg_scale: f32,
    pub bins: Option<RtgBins>,
}

/// A batch on the host, row-major `[B, K, ...]`.
#[derive(Clone, Debug, PartialEq)]
pub struct HostBatch {
    pub b: usize,
    pub k: usize,
    pub obs: usize,
    pub act: usize,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    /// Scaled returns-to-go (zero for reward-free data).
    pub rtg: Vec<f32>,
    /// Target bin of each step's return-to-go (0 where unknown or padded).
    pub rtg_bin: Vec<i64>,
    pub timesteps: Vec<i64>,
    pub real: Vec<bool>,
}

impl HostBatch {
    fn zeros(s: &BatchShape) -> Self {
        let n = s.b * s.k;
        HostBatch {
            b: s.b,
            k: s.k,
            obs: s.obs,
            act: s.act,
            states: vec![0.0; n * s.obs],
            actions: vec![0.0; n * s.act],
            rtg: vec![0.0; n],
            rtg_bin: vec![0; n],
            timesteps: vec![0; n],
            real: vec![false; n],
        }
    }

    /// Up to `parts` contiguous slices of the batch's contexts (fewer when the batch is smaller).
    pub fn split(&self, parts: usize) -> Vec<HostBatch> {
        let parts = parts.clamp(1, self.b.max(1));
        let per = self.b.div_ceil(parts);
        (0..self.b)
            .step_by(per)
            .map(|from| {
                let to = (from + per).min(self.b);
                let rows = |v: &[f32], w: usize| v[from * self.k * w..to * self.k * w].to_vec();
                HostBatch {
                    b: to - from,
                    k: self.k,
                    obs: self.obs,
                    act: self.act,
                    states: rows(&self.states, self.obs),
                    actions: rows(&self.actions, self.act),
                    rtg: rows(&self.rtg, 1),
                    rtg_bin: self.rtg_bin[from * self.k..to * self.k].to_vec(),
                    timesteps: self.timesteps[from * self.k..to * self.k].to_vec(),
                    real: self.real[from * self.k..to * self.k].to_vec(),
                }
            })
            .collect()
    }

    /// The model's inputs on `device`, with dropout keyed by `dropout` (training) or off.
    pub fn inputs(&self, device: &Device, dropout: Option<DropoutKey>) -> Inputs {
        let (b, k) = (self.b, self.k);
        Inputs {
            states: Tensor::from_data(
                TensorData::new(self.states.clone(), [b, k, self.obs]),
                device,
            ),
            actions: Tensor::from_data(
                TensorData::new(self.actions.clone(), [b, k, self.act]),
                device,
            ),
            rtg: Tensor::from_data(TensorData::new(self.rtg.clone(), [b, k, 1]), device),
            timesteps: Tensor::from_data(TensorData::new(self.timesteps.clone(), [b, k]), device),
            real: Tensor::from_data(TensorData::new(self.real.clone(), [b, k]), device),
            dropout,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn bins_are_uniform_and_nearest() {
        let bins = RtgBins {
            lo: 0.0,
            hi: 10.0,
            n: 5,
        };
        assert_eq!(bins.centres(), vec![1.0, 3.0, 5.0, 7.0, 9.0]);
        assert_eq!(bins.bin_of(0.0), 0);
        assert_eq!(bins.bin_of(3.9), 1);
        assert_eq!(bins.bin_of(10.0), 4);
        assert_eq!(bins.bin_of(-5.0), 0);
        assert_eq!(bins.bin_of(99.0), 4);
        let flat = RtgBins {
            lo: 2.0,
            hi: 2.0,
            n: 4,
        };
        assert_eq!(flat.bin_of(2.0), 0);
    }

    #[test]
    fn contexts_are_left_padded_windows_of_one_trajectory() {
        // Two trajectories, obs 1 = step value, act 1 = -step value.
        let obs: Vec<f32> = (0..7).map(|i| i as f32).collect();
        let act: Vec<f32> = (0..7).map(|i| -(i as f32)).collect();
        let flags = [false; 7];
        let t0 = StateActions {
            index: 0,
            obs_dim: 1,
            act_dim: 1,
            observations: &obs[0..3],
            actions: &act[0..3],
            terminals: &flags[0..3],
            timeouts: &flags[0..3],
            next_observations: None,
            truncated: false,
        };
        let t1 = StateActions {
            index: 1,
            observations: &obs[3..7],
            actions: &act[3..7],
            terminals: &flags[3..7],
            timeouts: &flags[3..7],
            ..t0
        };
        let rtg = vec![vec![3.0, 2.0, 1.0], vec![40.0, 30.0, 20.0, 10.0]];
        let pool = Pool::new(vec![t0, t1], Some(rtg));
        let shape = BatchShape {
            b: 64,
            k: 3,
            obs: 1,
            act: 1,
            max_ep_len: 100,
            rtg_scale: 10.0,
            bins: Some(RtgBins {
                lo: 0.0,
                hi: 40.0,
                n: 4,
            }),
        };
        let norm = Normalizer {
            mean: vec![0.0],
            std: vec![1.0],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = pool.sample(&mut rng, &shape, &norm);
        for row in 0..64 {
            let r = &batch.real[row * 3..row * 3 + 3];
            let n_real = r.iter().filter(|&&x| x).count();
            assert!(
                r[3 - n_real..].iter().all(|&x| x),
                "padding is on the left: {r:?}"
            );
            // States come back divided by (1 + eps): round to recover the step value.
            let s: Vec<f32> = batch.states[row * 3..row * 3 + 3]
                .iter()
                .map(|x| x.round())
                .collect();
            let ts = &batch.timesteps[row * 3..row * 3 + 3];
            for j in 3 - n_real..3 {
                // Consecutive steps of one trajectory, timesteps counted from its start.
                let v = s[j] as usize;
                assert_eq!(batch.actions[row * 3 + j], -s[j]);
                let (start, rtg) = if v < 3 {
                    (0, [3.0, 2.0, 1.0].as_slice())
                } else {
                    (3, [40.0, 30.0, 20.0, 10.0].as_slice())
                };
                assert_eq!(ts[j] as usize, v - start);
                assert_eq!(batch.rtg[row * 3 + j], rtg[v - start] / 10.0);
                if j > 3 - n_real {
                    assert_eq!(s[j], s[j - 1] + 1.0);
                }
            }
        }
        // Every step is a possible start: 7 starts, all reached.
        let starts: std::collections::BTreeSet<i64> = (0..64)
            .map(|row| {
                let r = &batch.real[row * 3..row * 3 + 3];
                let first = r.iter().position(|&x| x).unwrap();
                batch.states[row * 3 + first].round() as i64
            })
            .collect();
        assert_eq!(starts.len(), 7);
        // The same seed gives the same batch.
        let again = pool.sample(&mut ChaCha8Rng::seed_from_u64(0), &shape, &norm);
        assert_eq!(again, batch);
    }
}
