//! The learners' own error: saving and restoring their state. A run's errors are pdt-train's
//! (`TrainError`), which names the checkpoint file.

use burn::store::RecordError;

/// Saving or restoring a learner's state (weights, optimizers); the caller names the file.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("{0}")]
    Weights(#[from] pdt_model::WeightsError),
    #[error("{0}")]
    Optimizer(RecordError),
    /// Saved weights that do not load into the learner's networks.
    #[error("{0}")]
    LoadWeights(#[from] pdt_model::ArtifactError),
    #[error("optimizer state: {0}")]
    LoadOptimizer(RecordError),
}
