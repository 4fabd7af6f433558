//! Which implementation an op runs: this CPU's fast paths (the MKL GEMMs and packed bf16
//! weights, the fused attention, the vectorised activations, per-block recomputation) or the
//! device-generic candle ops that every other device (CUDA) runs.
//!
//! `ATVLA_GENERIC_PATHS=1` makes the CPU take the generic paths too, so that the CPU tests
//! exercise the code a GPU runs: `scripts/test.sh` runs the golden parity and the gradient
//! parity with LeRobot a second time that way.

use std::sync::OnceLock;

use candle_core::Device;

/// The environment variable that forces the device-generic paths on the CPU.
pub const GENERIC_PATHS_ENV: &str = "ATVLA_GENERIC_PATHS";

/// Whether `ATVLA_GENERIC_PATHS` asks for the generic paths (read once; the first call logs it).
pub fn generic_forced() -> bool {
    static FORCED: OnceLock<bool> = OnceLock::new();
    *FORCED.get_or_init(|| {
        let on = std::env::var(GENERIC_PATHS_ENV).is_ok_and(|v| parse_flag(&v));
        if on {
            tracing::info!(
                "{GENERIC_PATHS_ENV}: the CPU runs the device-generic paths (candle ops, no \
                 recomputation), as other devices do"
            );
        }
        on
    })
}

fn parse_flag(v: &str) -> bool {
    matches!(v.trim(), "1" | "true" | "yes" | "on")
}

/// Whether an op on `device` takes this CPU's fast path: on the CPU, unless the generic paths
/// are forced.
pub fn fast_cpu(device: &Device) -> bool {
    device.is_cpu() && !generic_forced()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Under `ATVLA_GENERIC_PATHS=1` (scripts/test.sh's second run) the CPU takes no fast path;
    /// otherwise it does.
    #[test]
    fn the_environment_decides_the_cpu_path() {
        let forced = std::env::var(GENERIC_PATHS_ENV).is_ok_and(|v| parse_flag(&v));
        assert_eq!(generic_forced(), forced);
        assert_eq!(fast_cpu(&Device::Cpu), !forced);
    }

    #[test]
    fn the_flag_reads_the_usual_spellings() {
        for on in ["1", "true", " yes", "on"] {
            assert!(parse_flag(on), "{on}");
        }
        for off in ["0", "", "false", "no", "2"] {
            assert!(!parse_flag(off), "{off}");
        }
    }
}
