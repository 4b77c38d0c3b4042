//! Compute-device selection (`--device auto|cpu|cuda`).

use crate::error::{DiceError, Result};
use serde::{Deserialize, Serialize};
use tch::Device;

/// Which device the engine computes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a GPU, else CPU.
    Auto,
    /// Always CPU (the default: the reference machines have no GPU).
    #[default]
    Cpu,
    /// GPU 0; an error when CUDA is not available.
    Cuda,
}

impl DeviceChoice {
    /// Resolves the choice to a `tch::Device`.
    pub fn resolve(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Auto => Ok(Device::cuda_if_available()),
            Self::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            Self::Cuda => Err(DiceError::FailedPrecondition(
                "--device cuda requested but libtorch reports no CUDA device".into(),
            )),
        }
    }
}

/// Human-readable description of a device, for logs and manifests.
pub fn describe(device: Device) -> String {
    match device {
        Device::Cpu => format!("cpu ({} threads)", tch::get_num_threads()),
        other => name(other),
    }
}

/// The device's name: `cpu`, `cuda:0`, ...
pub fn name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}
