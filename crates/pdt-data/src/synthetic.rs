//! A small synthetic dataset in the D4RL layout, for tests and examples of the crates above
//! this one. Its actions are a fixed function of its states, so a model can learn them, and
//! its rewards depend on the actions, so returns-to-go carry information. Real data comes from
//! D4RL files or `pdt collect`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::convert::{ConvertOptions, convert};
use crate::d4rl::{D4rlFile, Steps, WriteOptions, write_d4rl};
use crate::env::EnvId;
use crate::error::Result;
use crate::values::{InfoColumn, MetaArray, MetaNode, Values};

/// `n_traj` trajectories of 5..=40 steps with `obs` / `act` dims; trajectories end alternately
/// by `terminals` and `timeouts`, and the last one runs off the end (truncated).
pub fn d4rl_like(n_traj: usize, obs: usize, act: usize, seed: u32) -> D4rlFile {
    let lens: Vec<usize> = (0..n_traj)
        .map(|i| 5 + (i * 7 + seed as usize) % 36)
        .collect();
    let n: usize = lens.iter().sum();
    let mut terminals = vec![false; n];
    let mut timeouts = vec![false; n];
    let mut end = 0;
    for (i, len) in lens.iter().enumerate() {
        end += len;
        if i + 1 < lens.len() {
            if i % 3 == 0 {
                terminals[end - 1] = true;
            } else {
                timeouts[end - 1] = true;
            }
        }
    }
    let wave = |i: usize, k: f32| ((i as f32 * 0.37 + k + seed as f32).sin() * 3.0).round() / 4.0;
    let observations: Vec<f32> = (0..n * obs).map(|i| wave(i, 0.0)).collect();
    // a_j = tanh(sum_i w_ij s_i): learnable from the state alone.
    let actions: Vec<f32> = (0..n)
        .flat_map(|t| {
            let s = &observations[t * obs..(t + 1) * obs];
            (0..act)
                .map(|j| {
                    let z: f32 = s
                        .iter()
                        .enumerate()
                        .map(|(i, &x)| x * (((i + 2 * j) % 5) as f32 - 2.0) * 0.4)
                        .sum();
                    z.tanh()
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let rewards = (0..n)
        .map(|t| 1.0 + actions[t * act] - 0.1 * observations[t * obs].abs())
        .collect();
    D4rlFile {
        steps: Steps {
            obs_dim: obs,
            act_dim: act,
            observations,
            actions,
            terminals,
            timeouts,
            next_observations: None,
            infos: vec![InfoColumn {
                name: "qpos".into(),
                step_shape: vec![2],
                values: Values::F32((0..n * 2).map(|i| wave(i, 2.0)).collect()),
            }],
        },
        rewards,
        metadata: BTreeMap::from([(
            "algorithm".to_string(),
            MetaNode::Array(MetaArray {
                shape: vec![],
                values: Values::Str(vec!["synthetic".into()]),
            }),
        )]),
        ignored_keys: vec![],
    }
}

/// Writes `data` as `DIR/NAME.hdf5` and converts it to the dataset directory `DIR/NAME`.
pub fn write_dataset(
    dir: &Path,
    name: &str,
    data: &D4rlFile,
    env: EnvId,
    shard_bytes: u64,
) -> Result<PathBuf> {
    let h5 = dir.join(format!("{name}.hdf5"));
    write_d4rl(&h5, data, WriteOptions { gzip: 1 })?;
    let out = dir.join(name);
    let opts = ConvertOptions {
        shard_bytes,
        ..ConvertOptions::new(env)
    };
    convert(&h5, &out, &opts, &())?;
    Ok(out)
}
