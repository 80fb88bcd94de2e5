//! Where the model runs, chosen at run time. The CPU (burn's Flex backend) is always there;
//! burn's CUDA and wgpu devices come with the `cuda` / `wgpu` cargo features, so a user with a
//! GPU rebuilds with a feature and passes `--device cuda`, without code changes.
//!
//! The device is a placement choice, nothing more: [`init_seeded`] draws every fresh model's
//! weights on the CPU, and dropout masks are pdt's own hash (`model.rs`), so one seed is one
//! run on every device, up to float rounding.

use std::str::FromStr;

use burn::module::Module;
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
    #[error(
        "--device wgpu found no Vulkan device (nor Metal or DX12); install the Vulkan loader and a driver: on Debian or Ubuntu `apt install libvulkan1 mesa-vulkan-drivers` (lavapipe, which runs on any CPU), or your GPU vendor's driver"
    )]
    NoAdapter,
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
            DeviceChoice::Wgpu => wgpu_device()?,
            #[cfg(not(feature = "wgpu"))]
            DeviceChoice::Wgpu => return Err(DeviceError::NotBuilt("wgpu")),
        };
        Ok(if autodiff { device.autodiff() } else { device })
    }
}

/// burn's wgpu device, once an adapter is known to be there: burn's runtime panics on its first
/// tensor without one. Vulkan, Metal and DX12 only: wgpu's fallback, OpenGL, is not a path pdt
/// is tested on.
#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device, DeviceError> {
    let backends = wgpu::Backends::PRIMARY;
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    });
    let adapters = futures_lite::future::block_on(instance.enumerate_adapters(backends));
    if adapters.is_empty() {
        return Err(DeviceError::NoAdapter);
    }
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

/// `init(device)`'s module, its weights drawn on the CPU from `seed` and then moved to `device`.
/// burn's initialisers draw from the device's own generator, whose stream differs by backend,
/// so a model initialised on a GPU would start elsewhere than the CPU's from the same seed.
/// Gradients stay enabled where `device` has autodiff.
pub fn init_seeded<M: Module>(device: &Device, seed: u64, init: impl FnOnce(&Device) -> M) -> M {
    let cpu = match device.is_autodiff() {
        true => Device::flex().autodiff(),
        false => Device::flex(),
    };
    cpu.seed(seed);
    let module = init(&cpu);
    match cpu == *device {
        true => module,
        false => module.fork(device),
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
