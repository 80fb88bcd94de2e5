//! The `Dataset` API the trainer and evaluator use: a converted directory loaded into memory
//! (random access to a trajectory is a slice lookup), returns-to-go, state statistics, seeded
//! labelled subsets, and [`RewardFreeDataset`], whose type has no way to hand out rewards.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::d4rl::{D4rlFile, Steps, hex};
use crate::env::EnvId;
use crate::error::{DataError, Result};
use crate::manifest::Manifest;
use crate::shard::{Decoded, Span, encode_trajectories, read_shard};
use crate::values::MetaNode;

/// One trajectory's states and actions: everything but rewards.
#[derive(Clone, Copy, Debug)]
pub struct StateActions<'a> {
    /// Index of the trajectory in its dataset.
    pub index: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[len, obs_dim]`.
    pub observations: &'a [f32],
    /// `[len, act_dim]`.
    pub actions: &'a [f32],
    pub terminals: &'a [bool],
    pub timeouts: &'a [bool],
    /// `[len, obs_dim]` when the source had them.
    pub next_observations: Option<&'a [f32]>,
    /// The source stream ended inside this trajectory.
    pub truncated: bool,
}

impl<'a> StateActions<'a> {
    fn new(steps: &'a Steps, index: usize, span: Span) -> Self {
        let (o, a, r) = (steps.obs_dim, steps.act_dim, span.range());
        StateActions {
            index,
            obs_dim: o,
            act_dim: a,
            observations: &steps.observations[r.start * o..r.end * o],
            actions: &steps.actions[r.start * a..r.end * a],
            terminals: &steps.terminals[r.clone()],
            timeouts: &steps.timeouts[r.clone()],
            next_observations: steps
                .next_observations
                .as_ref()
                .map(|n| &n[r.start * o..r.end * o]),
            truncated: span.truncated,
        }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.terminals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }

    /// The state at step `t`.
    pub fn observation(&self, t: usize) -> &'a [f32] {
        &self.observations[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    /// The action at step `t`.
    pub fn action(&self, t: usize) -> &'a [f32] {
        &self.actions[t * self.act_dim..(t + 1) * self.act_dim]
    }
}

/// One trajectory with its rewards.
#[derive(Clone, Copy, Debug)]
pub struct Trajectory<'a> {
    pub steps: StateActions<'a>,
    pub rewards: &'a [f32],
}

impl Trajectory<'_> {
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Undiscounted return, summed in f64.
    pub fn total_return(&self) -> f64 {
        self.rewards.iter().map(|&r| f64::from(r)).sum()
    }

    /// `R_t = sum_{t' >= t} r_t'` (the paper's returns-to-go), accumulated in f64.
    pub fn returns_to_go(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.rewards.len()];
        let mut acc = 0.0f64;
        for (o, &r) in out.iter_mut().zip(self.rewards).rev() {
            acc += f64::from(r);
            *o = acc as f32;
        }
        out
    }
}

/// How many labelled trajectories fine-tuning gets: `10`, `25`, ..., or `all` (the paper's
/// "full"; ordered by size, `all` last).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Subset {
    Count(usize),
    All,
}

impl FromStr for Subset {
    type Err = DataError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "all" | "full" => Ok(Subset::All),
            _ => match s.parse::<usize>() {
                Ok(n) if n > 0 => Ok(Subset::Count(n)),
                _ => Err(DataError::BadSubset(s.to_string())),
            },
        }
    }
}

// Written as its text (`"10"`, `"all"`), as configs and checkpoints have always held it; read
// from that text or from a bare number (`trajectories = 10` in TOML).
impl serde::Serialize for Subset {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Subset {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Text;
        impl serde::de::Visitor<'_> for Text {
            type Value = Subset;

            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number of trajectories or \"all\"")
            }

            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<Subset, E> {
                v.parse().map_err(E::custom)
            }

            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<Subset, E> {
                self.visit_str(&v.to_string())
            }

            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<Subset, E> {
                self.visit_str(&v.to_string())
            }
        }
        d.deserialize_any(Text)
    }
}

impl std::fmt::Display for Subset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Subset::Count(n) => write!(f, "{n}"),
            Subset::All => f.write_str("all"),
        }
    }
}

/// A converted dataset, loaded whole into memory.
#[derive(Debug)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
    steps: Steps,
    rewards: Vec<f32>,
    spans: Vec<Span>,
    metadata: BTreeMap<String, MetaNode>,
}

impl Dataset {
    /// Loads a directory written by `pdt convert`, checking every shard against the manifest.
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset> {
        let dir = dir.as_ref();
        let loaded = load(dir, true)?;
        let metadata = match &loaded.attachment {
            Some(bytes) => rmp_serde::from_slice(bytes).map_err(|e| DataError::CorruptShard {
                path: dir.join(&loaded.manifest.shards[0].file),
                detail: format!("metadata attachment: {e}"),
            })?,
            None => BTreeMap::new(),
        };
        Ok(Dataset {
            dir: dir.to_path_buf(),
            manifest: loaded.manifest,
            rewards: loaded.decoded.rewards.unwrap_or_default(),
            steps: loaded.decoded.steps,
            spans: loaded.spans,
            metadata,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// What this dataset holds in memory ([`Manifest::memory_plan`]).
    pub fn memory_plan(&self) -> crate::MemoryPlan {
        self.manifest.memory_plan()
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn env(&self) -> EnvId {
        self.manifest.env
    }

    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// Trajectory `i`.
    pub fn get(&self, i: usize) -> Option<Trajectory<'_>> {
        let span = *self.spans.get(i)?;
        Some(Trajectory {
            steps: StateActions::new(&self.steps, i, span),
            rewards: &self.rewards[span.range()],
        })
    }

    pub fn iter(&self) -> impl ExactSizeIterator<Item = Trajectory<'_>> + '_ {
        (0..self.len()).map(|i| self.get(i).expect("index in range"))
    }

    /// The rows of [`Dataset::steps`] trajectory `i` spans (to slice its infos).
    pub fn step_range(&self, i: usize) -> Option<std::ops::Range<usize>> {
        self.spans.get(i).map(|s| s.range())
    }

    /// Per-dimension mean and population std of the states.
    pub fn state_mean_std(&self) -> (&[f32], &[f32]) {
        (&self.manifest.state_mean, &self.manifest.state_std)
    }

    /// All steps' columns (infos included), without rewards.
    pub fn steps(&self) -> &Steps {
        &self.steps
    }

    /// The `metadata/*` tree of the source file.
    pub fn metadata(&self) -> &BTreeMap<String, MetaNode> {
        &self.metadata
    }

    /// A seeded, uniform sample of `subset` trajectories (without replacement), in dataset
    /// order. The same seed gives the same subset on every machine.
    pub fn labelled(&self, subset: Subset, seed: u64) -> Result<LabelledSubset<'_>> {
        let indices = match subset {
            Subset::All => (0..self.len()).collect(),
            Subset::Count(n) if n > self.len() => {
                return Err(DataError::SubsetTooLarge {
                    requested: n,
                    available: self.len(),
                });
            }
            Subset::Count(n) => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut idx = rand::seq::index::sample(&mut rng, self.len(), n).into_vec();
                idx.sort_unstable();
                idx
            }
        };
        Ok(LabelledSubset {
            dataset: self,
            indices,
        })
    }

    /// Drops the rewards for good: what pre-training gets.
    pub fn into_reward_free(self) -> RewardFreeDataset {
        RewardFreeDataset::from_parts(self.manifest, self.steps, self.spans)
    }

    /// Recomputes the content hash from the data in memory (re-encoding every trajectory), so a
    /// caller can check it against the manifest.
    pub fn content_sha256(&self) -> String {
        let mut h = Sha256::new();
        // A window of trajectories at a time, so the check holds a few megabytes, not a
        // second copy of the dataset.
        for window in self.spans.chunks(256) {
            for m in &encode_trajectories(&self.steps, &self.rewards, window) {
                h.update(m);
            }
        }
        content_sha256_of(h, &metadata_bytes(&self.metadata))
    }

    /// The data back in the D4RL layout (for `pdt export`).
    pub fn to_d4rl(&self) -> D4rlFile {
        D4rlFile {
            steps: self.steps.clone(),
            rewards: self.rewards.clone(),
            metadata: self.metadata.clone(),
            ignored_keys: Vec::new(),
        }
    }
}

/// The msgpack bytes of a metadata tree: empty for an empty tree.
pub(crate) fn metadata_bytes(tree: &BTreeMap<String, MetaNode>) -> Vec<u8> {
    if tree.is_empty() {
        Vec::new()
    } else {
        // Plain data with string keys always serializes.
        rmp_serde::to_vec_named(tree).unwrap_or_default()
    }
}

/// The content hash of a dataset (its manifest's `content_sha256`) from a hasher that has seen
/// every encoded trajectory in order, and the metadata attachment.
pub(crate) fn content_sha256_of(mut messages: Sha256, attachment: &[u8]) -> String {
    messages.update(attachment);
    hex(&messages.finalize())
}

/// A labelled subset of a [`Dataset`]: the trajectories whose rewards fine-tuning may read.
#[derive(Clone, Debug)]
pub struct LabelledSubset<'a> {
    dataset: &'a Dataset,
    indices: Vec<usize>,
}

impl<'a> LabelledSubset<'a> {
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Dataset indices of the chosen trajectories, ascending.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// The `k`-th chosen trajectory.
    pub fn get(&self, k: usize) -> Option<Trajectory<'a>> {
        self.dataset.get(*self.indices.get(k)?)
    }

    pub fn iter(&self) -> impl ExactSizeIterator<Item = Trajectory<'a>> + '_ {
        self.indices
            .iter()
            .map(|&i| self.dataset.get(i).expect("index in range"))
    }

    /// Smallest and largest return-to-go over every step of the subset (for the RTG bins).
    pub fn rtg_range(&self) -> (f32, f32) {
        self.iter()
            .flat_map(|t| t.returns_to_go())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), r| {
                (lo.min(r), hi.max(r))
            })
    }

    /// Largest trajectory return in the subset.
    pub fn max_return(&self) -> f64 {
        self.iter()
            .map(|t| t.total_return())
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// What a reward-free dataset may tell: no returns, no rewards.
#[derive(Clone, Debug, PartialEq)]
pub struct RewardFreeInfo {
    pub env: EnvId,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    pub max_trajectory_length: usize,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    /// Identity of the source file (a copy with other rewards has another).
    pub source_sha256: String,
}

/// A dataset of states and actions only. Built without ever decoding a reward, and with no
/// method that returns one: pre-training that reads through this type is reward-free by
/// construction.
#[derive(Debug)]
pub struct RewardFreeDataset {
    info: RewardFreeInfo,
    steps: Steps,
    spans: Vec<Span>,
}

impl RewardFreeDataset {
    /// Loads a converted directory, skipping the reward, next-observation and info columns of
    /// every message (it hands out states and actions only).
    pub fn open(dir: impl AsRef<Path>) -> Result<RewardFreeDataset> {
        let loaded = load(dir.as_ref(), false)?;
        Ok(Self::from_parts(
            loaded.manifest,
            loaded.decoded.steps,
            loaded.spans,
        ))
    }

    fn from_parts(m: Manifest, steps: Steps, spans: Vec<Span>) -> Self {
        RewardFreeDataset {
            info: RewardFreeInfo {
                env: m.env,
                obs_dim: m.obs_dim,
                act_dim: m.act_dim,
                n_trajectories: m.n_trajectories,
                n_transitions: m.n_transitions,
                max_trajectory_length: m.max_trajectory_length,
                state_mean: m.state_mean,
                state_std: m.state_std,
                source_sha256: m.source_sha256,
            },
            steps,
            spans,
        }
    }

    pub fn info(&self) -> &RewardFreeInfo {
        &self.info
    }

    pub fn len(&self) -> usize {
        self.spans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    pub fn get(&self, i: usize) -> Option<StateActions<'_>> {
        Some(StateActions::new(&self.steps, i, *self.spans.get(i)?))
    }

    pub fn iter(&self) -> impl ExactSizeIterator<Item = StateActions<'_>> + '_ {
        (0..self.len()).map(|i| self.get(i).expect("index in range"))
    }

    pub fn state_mean_std(&self) -> (&[f32], &[f32]) {
        (&self.info.state_mean, &self.info.state_std)
    }
}

struct Loaded {
    manifest: Manifest,
    decoded: Decoded,
    spans: Vec<Span>,
    attachment: Option<Vec<u8>>,
}

/// Reads every shard (a window in parallel) and checks it against the manifest.
fn load(dir: &Path, with_rewards: bool) -> Result<Loaded> {
    let manifest = Manifest::read(dir)?;
    // A window of shards is decoded in parallel and appended before the next is read, so
    // opening holds the columns and a few shards, never every shard decoded beside them.
    let mut decoded = Decoded::new(with_rewards);
    let mut attachment = None;
    for window in manifest.shards.chunks(crate::shard::shards_in_flight()) {
        let shards: Vec<_> = window
            .par_iter()
            .map(|entry| {
                let path = dir.join(&entry.file);
                let corrupt = |detail: String| DataError::CorruptShard {
                    path: path.clone(),
                    detail,
                };
                let bytes = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
                let shard = read_shard(&bytes, with_rewards).map_err(|err| DataError::Shard {
                    path: path.clone(),
                    err,
                })?;
                let d = &shard.decoded;
                if d.trajectories.len() != entry.n_trajectories
                    || d.steps.len() != entry.n_transitions
                {
                    return Err(corrupt(format!(
                        "holds {} trajectories / {} steps, the manifest says {} / {}",
                        d.trajectories.len(),
                        d.steps.len(),
                        entry.n_trajectories,
                        entry.n_transitions
                    )));
                }
                if entry.n_trajectories > 0 && shard.first != Some(entry.first_trajectory as u64) {
                    return Err(corrupt(format!(
                        "starts at trajectory {:?}, the manifest says {}",
                        shard.first, entry.first_trajectory
                    )));
                }
                if entry.n_trajectories > 0
                    && (d.steps.obs_dim != manifest.obs_dim || d.steps.act_dim != manifest.act_dim)
                {
                    return Err(corrupt("dims differ from the manifest".into()));
                }
                Ok(shard)
            })
            .collect::<Result<_>>()?;
        for (shard, entry) in shards.into_iter().zip(window) {
            attachment = attachment.or(shard.attachment);
            let first = decoded.trajectories.is_empty();
            decoded
                .append(shard.decoded)
                .map_err(|err| DataError::Shard {
                    path: dir.join(&entry.file),
                    err,
                })?;
            if first {
                decoded.reserve_steps(manifest.n_transitions);
            }
        }
    }
    let lengths: Vec<usize> = decoded.trajectories.iter().map(|&(len, _)| len).collect();
    if lengths != manifest.trajectory_lengths {
        return Err(DataError::NotADataset {
            path: dir.to_path_buf(),
            detail: "trajectory lengths in the shards differ from the manifest".into(),
        });
    }
    let mut start = 0;
    let spans = decoded
        .trajectories
        .iter()
        .map(|&(len, truncated)| {
            let span = Span {
                start,
                len,
                truncated,
            };
            start += len;
            span
        })
        .collect();
    Ok(Loaded {
        manifest,
        decoded,
        spans,
        attachment,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsets_parse_numbers_and_all() {
        assert_eq!("10".parse::<Subset>().unwrap(), Subset::Count(10));
        assert_eq!("all".parse::<Subset>().unwrap(), Subset::All);
        assert!("0".parse::<Subset>().is_err());
        assert!("ten".parse::<Subset>().is_err());
    }

    #[test]
    fn returns_to_go_sum_the_future() {
        let steps = Steps {
            obs_dim: 1,
            act_dim: 1,
            observations: vec![0.0; 4],
            actions: vec![0.0; 4],
            terminals: vec![false, false, false, true],
            timeouts: vec![false; 4],
            next_observations: None,
            infos: vec![],
        };
        let rewards = [1.0, 2.0, 3.0, 4.0];
        let t = Trajectory {
            steps: StateActions::new(
                &steps,
                0,
                Span {
                    start: 0,
                    len: 4,
                    truncated: false,
                },
            ),
            rewards: &rewards,
        };
        assert_eq!(t.returns_to_go(), vec![10.0, 9.0, 7.0, 4.0]);
        assert_eq!(t.total_return(), 10.0);
        assert_eq!(t.steps.observation(2), &[0.0]);
    }
}
