//! `manifest.json`: what a converted dataset holds, readable without opening a shard.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::env::{EnvId, ReferenceScores};
use crate::error::{DataError, Result};
use crate::values::DType;

/// The file name of the manifest inside a dataset directory.
pub const MANIFEST: &str = "manifest.json";
/// The value of `format` in every manifest.
pub const FORMAT: &str = "pdt-dataset";
/// The version of the layout in docs/FORMAT.md this crate writes and reads.
pub const FORMAT_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub env: EnvId,
    /// File name of the HDF5 file this was converted from.
    pub source_file: String,
    /// sha256 of that file's bytes.
    pub source_sha256: String,
    /// sha256 of every trajectory message in order, then the metadata attachment: the data's
    /// identity, independent of the file it came from.
    pub content_sha256: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    pub truncated_trajectories: usize,
    pub max_trajectory_length: usize,
    pub has_next_observations: bool,
    pub infos: Vec<InfoSpec>,
    /// Names of the top-level `metadata/*` entries.
    pub metadata_keys: Vec<String>,
    #[serde(rename = "return")]
    pub returns: ReturnStats,
    pub reference: ReferenceScores,
    pub state_mean: Vec<f32>,
    /// Population std (ddof = 0), no epsilon.
    pub state_std: Vec<f32>,
    pub trajectory_lengths: Vec<usize>,
    pub shards: Vec<ShardEntry>,
    /// A kitchen dataset's reward labels (its rewards are these, computed at conversion).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitchen_reward: Option<crate::kitchen::KitchenReward>,
}

/// Undiscounted trajectory returns over the whole dataset.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReturnStats {
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InfoSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<u32>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub first_trajectory: usize,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    pub bytes: u64,
}

impl Manifest {
    /// Reads `DIR/manifest.json`, refusing other formats and newer versions.
    pub fn read(dir: &Path) -> Result<Manifest> {
        let path = dir.join(MANIFEST);
        let not = |detail: String| DataError::NotADataset {
            path: dir.to_path_buf(),
            detail,
        };
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(if dir.is_dir() {
                    not(format!(
                        "no {MANIFEST}; convert a D4RL file with `pdt convert` first"
                    ))
                } else if dir.exists() {
                    not("not a directory".into())
                } else {
                    DataError::io(dir, e)
                });
            }
            Err(e) => return Err(DataError::io(path, e)),
        };
        let m: Manifest =
            serde_json::from_str(&text).map_err(|e| not(format!("{MANIFEST}: {e}")))?;
        if m.format != FORMAT {
            return Err(not(format!("{MANIFEST} has format '{}'", m.format)));
        }
        if m.format_version != FORMAT_VERSION {
            return Err(not(format!(
                "format version {} (this pdt reads version {FORMAT_VERSION})",
                m.format_version
            )));
        }
        Ok(m)
    }

    pub fn to_json(&self) -> String {
        // Serializing plain data cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// The machine-readable summary of a dataset (`pdt inspect --json`).
#[derive(Serialize)]
pub struct ManifestSummary<'a> {
    pub env: EnvId,
    pub n_trajectories: usize,
    pub n_transitions: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    #[serde(rename = "return")]
    pub returns: ReturnStats,
    pub d4rl_normalized_return: ReturnStats,
    pub truncated_trajectories: usize,
    pub max_trajectory_length: usize,
    pub has_next_observations: bool,
    pub infos: &'a [InfoSpec],
    pub metadata_keys: &'a [String],
    pub reference: ReferenceScores,
    pub source_file: &'a str,
    pub source_sha256: &'a str,
    pub content_sha256: &'a str,
    pub shards: usize,
    pub shard_bytes: u64,
    pub memory: MemoryPlan,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kitchen_reward: Option<crate::kitchen::KitchenReward>,
}

/// The bytes a dataset's columns take once opened, from its manifest alone: what a user needs
/// before [`crate::Dataset::open`] (every column) or [`crate::RewardFreeDataset::open`]
/// (states, actions and flags: pre-training) loads it. Opening holds these plus a few shards
/// being decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct MemoryPlan {
    pub observations: u64,
    pub actions: u64,
    /// `terminals` and `timeouts`, a byte per step each.
    pub flags: u64,
    pub rewards: u64,
    pub next_observations: u64,
    pub infos: u64,
    /// Everything: what `Dataset::open` holds.
    pub dataset: u64,
    /// What `RewardFreeDataset::open` holds.
    pub reward_free: u64,
}

impl Manifest {
    /// What `pdt inspect --json` prints (and `pdt.Dataset.info` returns).
    pub fn summary(&self) -> ManifestSummary<'_> {
        let m = self;
        let norm = |x: f64| m.reference.normalize(x);
        ManifestSummary {
            env: m.env,
            n_trajectories: m.n_trajectories,
            n_transitions: m.n_transitions,
            obs_dim: m.obs_dim,
            act_dim: m.act_dim,
            returns: m.returns,
            d4rl_normalized_return: ReturnStats {
                min: norm(m.returns.min),
                mean: norm(m.returns.mean),
                max: norm(m.returns.max),
            },
            truncated_trajectories: m.truncated_trajectories,
            max_trajectory_length: m.max_trajectory_length,
            has_next_observations: m.has_next_observations,
            infos: &m.infos,
            metadata_keys: &m.metadata_keys,
            reference: m.reference,
            source_file: &m.source_file,
            source_sha256: &m.source_sha256,
            content_sha256: &m.content_sha256,
            shards: m.shards.len(),
            shard_bytes: m.shards.iter().map(|s| s.bytes).sum(),
            kitchen_reward: m.kitchen_reward,
            memory: m.memory_plan(),
        }
    }

    /// What opening this dataset will hold in memory.
    pub fn memory_plan(&self) -> MemoryPlan {
        let n = self.n_transitions as u64;
        let f32s = |dim: usize| n.saturating_mul(dim as u64).saturating_mul(4);
        let observations = f32s(self.obs_dim);
        let actions = f32s(self.act_dim);
        let flags = n.saturating_mul(2);
        let rewards = f32s(1);
        let next_observations = if self.has_next_observations {
            observations
        } else {
            0
        };
        let infos = self
            .infos
            .iter()
            .map(|i| {
                let per_step = i.shape.iter().fold(i.dtype.size() as u64, |p, &d| {
                    p.saturating_mul(u64::from(d))
                });
                n.saturating_mul(per_step)
            })
            .fold(0u64, u64::saturating_add);
        let reward_free = observations.saturating_add(actions).saturating_add(flags);
        MemoryPlan {
            observations,
            actions,
            flags,
            rewards,
            next_observations,
            infos,
            dataset: reward_free
                .saturating_add(rewards)
                .saturating_add(next_observations)
                .saturating_add(infos),
            reward_free,
        }
    }
}
