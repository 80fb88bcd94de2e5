//! Where the model runs, chosen at run time. The CPU (burn's Flex backend) is always there;
//! burn's CUDA and wgpu devices come with the `cuda` / `wgpu` cargo features, so a user with a
//! GPU rebuilds with a feature and passes `--device cuda`, without code changes.

use std::str::FromStr;

use burn::prelude::*;

/// A compute device by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    /// burn's Flex backend: pure Rust, every core (`--threads` sizes it).
    Cpu,
    /// The first CUDA GPU (needs the `cuda` feature).
    Cuda,
    /// The default wgpu adapter (needs the `wgpu` feature).
    Wgpu,
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda),
            "wgpu" => Ok(DeviceChoice::Wgpu),
            _ => Err(format!("unknown device '{s}' (cpu, cuda, wgpu)")),
        }
    }
}

impl DeviceChoice {
    /// The device, with autodiff for training.
    pub fn device(self, autodiff: bool) -> Result<Device, String> {
        let device = match self {
            DeviceChoice::Cpu => Device::flex(),
            #[cfg(feature = "cuda")]
            DeviceChoice::Cuda => Device::cuda(0),
            #[cfg(not(feature = "cuda"))]
            DeviceChoice::Cuda => return Err(missing("cuda")),
            #[cfg(feature = "wgpu")]
            DeviceChoice::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            #[cfg(not(feature = "wgpu"))]
            DeviceChoice::Wgpu => return Err(missing("wgpu")),
        };
        Ok(if autodiff { device.autodiff() } else { device })
    }
}

#[cfg(not(all(feature = "cuda", feature = "wgpu")))]
fn missing(feature: &str) -> String {
    format!(
        "this pdt was built without the {feature} device; rebuild it with `cargo build --release -p pdt-cli --features {feature}`"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_is_always_there_and_gpus_need_their_feature() {
        assert!(DeviceChoice::Cpu.device(true).unwrap().is_autodiff());
        assert!(!DeviceChoice::Cpu.device(false).unwrap().is_autodiff());
        assert!("tpu".parse::<DeviceChoice>().is_err());
        #[cfg(not(feature = "cuda"))]
        assert!(
            DeviceChoice::Cuda
                .device(true)
                .unwrap_err()
                .contains("--features cuda")
        );
    }
}
