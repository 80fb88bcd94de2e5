//! Where the model runs, chosen at run time. The CPU (burn's Flex backend) is always there;
//! burn's CUDA and wgpu devices come with the `cuda` / `wgpu` cargo features, so a user with a
//! GPU rebuilds with a feature and passes `--device cuda`, without code changes.

use std::str::FromStr;

use burn::prelude::*;

/// A compute device by name.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// burn's Flex backend: pure Rust, every core (`--threads` sizes it).
    #[default]
    Cpu,
    /// The first CUDA GPU (needs the `cuda` feature).
    Cuda,
    /// The default wgpu adapter (needs the `wgpu` feature).
    Wgpu,
}

/// A device that is not there.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(transparent)]
    Unknown(#[from] crate::NameError),
    #[error(
        "this pdt was built without the {0} device; rebuild it with `cargo build --release -p pdt-cli --features {0}`"
    )]
    NotBuilt(&'static str),
}

impl FromStr for DeviceChoice {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, DeviceError> {
        Ok(crate::parse_name("device", s)?)
    }
}

impl DeviceChoice {
    /// The device, with autodiff for training.
    pub fn device(self, autodiff: bool) -> Result<Device, DeviceError> {
        let device = match self {
            DeviceChoice::Cpu => Device::flex(),
            #[cfg(feature = "cuda")]
            DeviceChoice::Cuda => Device::cuda(0),
            #[cfg(not(feature = "cuda"))]
            DeviceChoice::Cuda => return Err(DeviceError::NotBuilt("cuda")),
            #[cfg(feature = "wgpu")]
            DeviceChoice::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            #[cfg(not(feature = "wgpu"))]
            DeviceChoice::Wgpu => return Err(DeviceError::NotBuilt("wgpu")),
        };
        Ok(if autodiff { device.autodiff() } else { device })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_is_always_there_and_gpus_need_their_feature() {
        assert!(DeviceChoice::Cpu.device(true).unwrap().is_autodiff());
        assert!(!DeviceChoice::Cpu.device(false).unwrap().is_autodiff());
        assert_eq!(
            "tpu".parse::<DeviceChoice>().unwrap_err().to_string(),
            "unknown device 'tpu' (cpu, cuda, wgpu)"
        );
        #[cfg(not(feature = "cuda"))]
        assert!(
            DeviceChoice::Cuda
                .device(true)
                .unwrap_err()
                .to_string()
                .contains("built without the cuda device")
        );
    }
}
