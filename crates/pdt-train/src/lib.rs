//! # pdt-train
//!
//! Pre-training on a reward-free `pdt_data::RewardFreeDataset`, fine-tuning on a labelled
//! subset, the DT and BC baselines, and `.mpk` checkpoints (issue 3). Empty until that issue
//! lands; nothing here is used yet.
