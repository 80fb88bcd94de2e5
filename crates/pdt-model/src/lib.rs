//! # pdt-model
//!
//! The masked-causal Decision Transformer of PDT on burn (SPEC.md §1), in one file read
//! top-down: [`model`]; and the *policy artifact* every consumer of a checkpoint reads
//! ([`artifact`]: the model's config and weights, the state normalizer, the RTG bins and scale,
//! what kind of run made it and on which data). pdt-model depends on no other pdt crate. The device is a run-time choice (`Device::flex()` on CPU; burn's CUDA or
//! wgpu devices with the `cuda` / `wgpu` features), so nothing here names a backend.
//! On the CPU the model's pieces run as pdt's own fused ops with handwritten backwards
//! ([`fused`]); every other device runs burn's.
//!
//! ```no_run
//! use burn::prelude::*;
//! use pdt_model::{PdtConfig, RtgMode};
//! let device = Device::flex();
//! let model = PdtConfig::new(11, 3).init(&device);
//! # let inputs: pdt_model::Inputs = unimplemented!();
//! let out = model.forward(inputs, RtgMode::Masked); // pre-training: rewards invisible
//! ```

pub mod artifact;
pub mod device;
pub mod fused;
pub mod mlp;
pub mod model;
pub mod names;

pub use artifact::{
    ActorShape, Artifact, ArtifactError, BadTarget, ConfigView, DatasetIdentity, DtTarget, Kind,
    ModelSection, Normalizer, PolicyConfig, RtgBins, STATE_STD_EPS, WeightsError, weights_bytes,
};
pub use device::{DeviceChoice, DeviceError, init_seeded};
pub use names::{NameError, names, parse_name};

pub use model::{
    DropoutKey, Inputs, Outputs, Pdt, PdtConfig, QkvInit, RtgMode, TokenOrder, attention_mask,
    with_path_ids,
};
