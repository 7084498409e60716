//! The libtorch device a run's `system.device` names.

use tch::Device;

use iqrl_common::config::Config;

use crate::error::{LearnerError, Result};

/// The device `system.device` names ("auto": CUDA when present); an error that says what
/// to do when it names a CUDA device libtorch cannot see.
pub fn device_of(cfg: &Config) -> Result<Device> {
    parse_device(&cfg.system.device)
}

/// `auto`, `cpu`, `cuda` or `cuda:N` as a device (see [`device_of`]).
pub fn parse_device(s: &str) -> Result<Device> {
    let device = match s {
        "auto" => return Ok(Device::cuda_if_available()),
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => other.strip_prefix("cuda:").and_then(|n| n.parse().ok()).ok_or_else(|| {
            LearnerError::Device(format!(
                "system.device: `{other}` is not auto, cpu, cuda or cuda:N"
            ))
        })?,
    };
    let visible = tch::Cuda::device_count() as usize;
    if device >= visible {
        return Err(LearnerError::Device(format!(
            "system.device = \"{s}\" but libtorch sees {visible} CUDA device(s) (no GPU, no \
             driver, or a CPU-only libtorch); use `--set system.device=cpu` or `auto`"
        )));
    }
    Ok(Device::Cuda(device))
}
