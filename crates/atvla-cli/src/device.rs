//! `--device cpu|cuda[:N]`: where the model's weights and activations live.

use std::fmt;
use std::str::FromStr;

use anyhow::Result;
use candle_core::Device;

/// A parsed `--device` value. Parsing never touches the hardware; [`DeviceArg::open`] does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceArg {
    /// The host CPU (candle's CPU backend).
    #[default]
    Cpu,
    /// CUDA device `N` (`cuda` alone is device 0).
    Cuda(usize),
}

impl FromStr for DeviceArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("unknown device {s:?} (expected cpu, cuda or cuda:N)");
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(DeviceArg::Cpu),
            "cuda" | "gpu" => Ok(DeviceArg::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                Some(n) => n.parse().map(DeviceArg::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

impl fmt::Display for DeviceArg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceArg::Cpu => write!(f, "cpu"),
            DeviceArg::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceArg {
    /// Opens the device. A CUDA device in a build without the `cuda` feature is an error that says
    /// how to build one, rather than candle's generic "not compiled with cuda support".
    pub fn open(self) -> Result<Device> {
        match self {
            DeviceArg::Cpu => Ok(Device::Cpu),
            DeviceArg::Cuda(n) => open_cuda(n),
        }
    }
}

#[cfg(feature = "cuda")]
fn open_cuda(n: usize) -> Result<Device> {
    use anyhow::Context;
    Device::new_cuda(n).with_context(|| format!("opening CUDA device {n}"))
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(n: usize) -> Result<Device> {
    anyhow::bail!(
        "--device cuda:{n}: this atvla was built without CUDA; rebuild with \
         `cargo build --release -p atvla-cli --features cuda` (needs the CUDA toolkit)"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_cpu_and_cuda_ordinals() {
        assert_eq!("cpu".parse::<DeviceArg>(), Ok(DeviceArg::Cpu));
        assert_eq!("CUDA".parse::<DeviceArg>(), Ok(DeviceArg::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceArg>(), Ok(DeviceArg::Cuda(3)));
        let e = "cuda:x".parse::<DeviceArg>().unwrap_err();
        assert!(e.contains("\"cuda:x\""), "{e}");
        assert!("metal".parse::<DeviceArg>().is_err());
        assert_eq!(DeviceArg::Cuda(1).to_string(), "cuda:1");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_build() {
        let e = DeviceArg::Cuda(0).open().unwrap_err().to_string();
        assert!(e.contains("--features cuda"), "{e}");
        assert!(DeviceArg::Cpu.open().is_ok());
    }
}
