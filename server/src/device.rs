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

/// How a device runs bfloat16 matmuls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Support {
    /// x86 AMX tiles (`amx_bf16`): the fastest CPU path.
    Amx,
    /// AVX-512 BF16 dot products (`avx512_bf16`), without AMX.
    Avx512Bf16,
    /// A CUDA device (tensor cores on Ampere and later).
    Cuda,
    /// No native bf16: libtorch would emulate it, slower than f32.
    Emulated,
}

impl Bf16Support {
    /// Whether bf16 compute is worth running (not emulated).
    pub fn native(self) -> bool {
        self != Self::Emulated
    }
}

/// bf16 support of `device`, from the CPU flags of `/proc/cpuinfo` on x86 (Linux; read
/// once per process).
pub fn bf16_support(device: Device) -> Bf16Support {
    static CPU: std::sync::OnceLock<Bf16Support> = std::sync::OnceLock::new();
    match device {
        Device::Cuda(_) => Bf16Support::Cuda,
        _ => *CPU.get_or_init(|| {
            cpu_bf16_support(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default())
        }),
    }
}

/// bf16 support named by the `flags` lines of a `/proc/cpuinfo` text.
pub fn cpu_bf16_support(cpuinfo: &str) -> Bf16Support {
    let flags: std::collections::HashSet<&str> = cpuinfo
        .lines()
        .filter(|l| l.starts_with("flags"))
        .flat_map(|l| l.split_whitespace())
        .collect();
    if flags.contains("amx_bf16") {
        Bf16Support::Amx
    } else if flags.contains("avx512_bf16") {
        Bf16Support::Avx512Bf16
    } else {
        Bf16Support::Emulated
    }
}

/// The precision to run for a requested one: bf16 only where the device has native bf16
/// (logged once per call when it falls back to f32).
pub fn effective_precision(
    requested: crate::config::Precision,
    device: Device,
    what: &str,
) -> crate::config::Precision {
    let runs = runs_precision(requested, device);
    if runs != requested {
        tracing::warn!(
            "{what} = \"bf16\" asked, but {} has no native bf16 (no AMX or AVX512-BF16): \
             running f32, which is faster than emulated bf16",
            name(device)
        );
    }
    runs
}

/// [`effective_precision`] without the log line.
pub fn runs_precision(
    requested: crate::config::Precision,
    device: Device,
) -> crate::config::Precision {
    use crate::config::Precision;
    if requested == Precision::Bf16 && !bf16_support(device).native() {
        Precision::F32
    } else {
        requested
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_support_is_read_from_the_cpu_flags() {
        let amx = "processor : 0\nflags : fpu sse avx512f avx512_bf16 amx_bf16 amx_tile\n";
        assert_eq!(cpu_bf16_support(amx), Bf16Support::Amx);
        let avx = "flags\t\t: fpu avx512f avx512_bf16\n";
        assert_eq!(cpu_bf16_support(avx), Bf16Support::Avx512Bf16);
        assert_eq!(
            cpu_bf16_support("flags : fpu avx2 fma\n"),
            Bf16Support::Emulated
        );
        assert_eq!(cpu_bf16_support(""), Bf16Support::Emulated);
        assert!(!Bf16Support::Emulated.native() && Bf16Support::Cuda.native());
    }
}
