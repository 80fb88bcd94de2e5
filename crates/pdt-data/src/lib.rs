//! # pdt-data
//!
//! D4RL datasets for pdt: read a D4RL HDF5 file (pure Rust, `hdf5-pure`), split it into
//! trajectories, store them as MCAP shards (docs/FORMAT.md), and load them back for training
//! and evaluation.
//!
//! ```no_run
//! use pdt_data::{Dataset, EnvId, ConvertOptions, Subset, convert};
//! # fn main() -> Result<(), pdt_data::DataError> {
//! convert("hopper-medium-replay-v2.hdf5".as_ref(), "hopper-mr".as_ref(),
//!         &ConvertOptions::new(EnvId::Hopper), &())?;
//! let data = Dataset::open("hopper-mr")?;
//! let labelled = data.labelled(Subset::Count(10), 0)?;   // fine-tuning's 10 trajectories
//! let rtg = labelled.get(0).unwrap().returns_to_go();
//! let pool = data.into_reward_free();                     // pre-training sees no rewards
//! # Ok(()) }
//! ```
//!
//! Memory: converting reads the HDF5 file where it lies and writes shards as they fill, so it
//! holds the source's columns once; [`Manifest::memory_plan`] says what opening a dataset will
//! hold before it is opened.
//!
//! The data flows one way: nothing here knows about models or environments. [`Cancel`], the
//! one stop request of every long operation in pdt, lives here so every crate can take it.

mod cancel;
mod convert;
mod d4rl;
mod dataset;
pub mod durable;
mod env;
mod error;
pub mod kitchen;
mod manifest;
mod minari;
mod shard;
pub mod synthetic;
mod values;

pub use cancel::Cancel;
pub use convert::{
    ConvertOptions, ConvertReport, DEFAULT_SHARD_MIB, ExportOptions, OutputGroup, convert, env_for,
    export, export_minari, lock_file, write_atomic, write_d4rl_atomic,
};
pub use d4rl::{D4rlFile, SourceFile, Steps, WriteOptions, hex, read_d4rl, write_d4rl};
pub use dataset::{
    Dataset, LabelledSubset, RewardFreeDataset, RewardFreeInfo, StateActions, Subset, Trajectory,
};
pub use env::{EnvId, ReferenceScores, UnknownEnv};
pub use error::{ChunkFault, DataError, Result, ShardError};
pub use manifest::{
    InfoSpec, MANIFEST, Manifest, ManifestSummary, MemoryPlan, ReturnStats, ShardEntry,
};
pub use minari::{MinariInfo, minari_data_dir, read_minari, read_minari_info, write_minari};
pub use shard::{ENCODING, METADATA_ATTACHMENT, Span, TOPIC, split_trajectories};
pub use values::{DType, InfoColumn, MetaArray, MetaNode, Values};

/// Progress reports from long operations; the CLI draws them as bars. `()` reports nothing.
pub trait Progress: Sync {
    /// A new stage of `total` units begins.
    fn stage(&self, _name: &str, _total: u64) {}
    /// `n` more units of the current stage are done.
    fn advance(&self, _n: u64) {}
}

impl Progress for () {}
