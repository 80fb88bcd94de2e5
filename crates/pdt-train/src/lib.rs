//! # pdt-train
//!
//! Pre-training on reward-free data, fine-tuning on a labelled subset, the DT and BC baselines
//! (same model, same data path), their config, and `.mpk` checkpoints: pdt-model's policy
//! artifact plus the training state `--resume` needs. Training knows nothing of environments:
//! an [`Observer`] may evaluate each epoch (pdt-job's protocol does). The run plumbing (where a
//! run writes, its held directory, the resume rules) is every trainer's: pdt-rl's CQL uses it too.
//!
//! ```no_run
//! use burn::prelude::*;
//! use pdt_data::{Dataset, RewardFreeDataset};
//! use pdt_train::{Checkpoint, Kind, RunOptions, TrainConfig, finetune, pretrain};
//! # fn main() -> Result<(), pdt_train::TrainError> {
//! let device = Device::flex().autodiff();
//! let cfg = TrainConfig::default();
//! let pool = RewardFreeDataset::open("data/hopper-mr")?;          // no rewards, by type
//! pretrain(&pool, &cfg, Kind::Pretrain, &RunOptions::new("pre.mpk"), &device, &())?;
//! let pre = Checkpoint::read("pre.mpk".as_ref())?;
//! let labelled = Dataset::open("data/hopper-mr")?;
//! finetune(&labelled, Some((&pre, "pre.mpk".as_ref())), &cfg, &RunOptions::new("ft.mpk"), &device, &())?;
//! # Ok(()) }
//! ```

mod batch;
mod checkpoint;
mod config;
mod error;
mod run;
mod train;

pub use batch::{BatchShape, HostBatch, Pool};
pub use checkpoint::{Checkpoint, weights_bytes};
// The kinds of run this crate trains, and what a checkpoint records of its data.
pub use config::{
    FinetuneSection, Freeze, ModelSection, RtgGradient, TrainConfig, TrainSection, overlay,
    overlay_toml, parse_steps, read_toml, set_field, thread_count,
};
pub use error::{BadSteps, Result, TrainError};
pub use pdt_model::{DatasetIdentity, Kind};
pub use run::{
    EpochError, LogSync, Observer, RunLock, RunLog, RunOptions, Snapshot, check_pending_epoch,
    check_resume, earlier_epochs, median_rate, stopped_epoch,
};
pub use train::{StepMetrics, Summary, finetune, pretrain};
