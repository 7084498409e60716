//! `iqrl export`: the encoder and policy as one safetensors file for PyTorch users.
//!
//! # The file
//! Tensors (all `float32`), named by their parameter paths in [`ActingPolicy`]:
//! - `encoder.{i}.linear.weight [out, in]`, `encoder.{i}.linear.bias [out]`,
//!   `encoder.{i}.norm.weight [out]`, `encoder.{i}.norm.bias [out]` for each hidden
//!   layer `i = 0..k-1` (Linear -> LayerNorm(eps 1e-5) -> Mish), then
//!   `encoder.{k}.weight [d*c, in]`, `encoder.{k}.bias [d*c]` (plain Linear), followed by
//!   FSQ (no parameters; its levels are in the metadata). Absent when
//!   `encoder_enabled` is false (the policy then reads the observation directly).
//! - `actor.{i}....` the same layout from the latent `[d*c]` to `[action_dim]`, then
//!   `tanh`, scaled to the bounds: `a = tanh(y) * (high - low) / 2 + (high + low) / 2`.
//!
//! `__metadata__` (safetensors string map): `format` (`iqrl-policy/1`), `task`,
//! `obs_dim`, `action_dim`, `action_repeat`, `action_low`, `action_high` (JSON lists),
//! `encoder_enabled`, `quantize` (`true`/`false`), `latent_dim` (d), `fsq_levels`
//! (JSON list, c = its length), `fsq_eps` (`0.001`), `layer_norm_eps` (`1e-5`),
//! `encoder_mlp_dims`, `actor_mlp_dims` (JSON lists), `env_step` (of the checkpoint),
//! `observation` (how observations are flattened). README "Using an exported policy in
//! PyTorch" has the dozen lines of PyTorch that run it.
//!
//! [`ActingPolicy`]: iqrl_common::nets::ActingPolicy

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use safetensors::tensor::{Dtype, TensorView};
use tch::Kind;

use super::policy::LoadedPolicy;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The run directory.
    #[arg(value_name = "RUN_DIR")]
    run_dir: PathBuf,
    /// Output file (`.safetensors`).
    #[arg(long)]
    out: PathBuf,
    /// Which checkpoint (the N of checkpoints/ckpt-N, its update count); the latest when
    /// not given.
    #[arg(long, value_name = "N")]
    checkpoint: Option<u64>,
    /// Refuse the run unless it is of this task.
    #[arg(long)]
    task: Option<String>,
}

/// Runs the command.
pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let loaded = LoadedPolicy::load(&a.run_dir, a.checkpoint, a.task.as_deref())?;
    let bytes = to_safetensors(&loaded)?;
    let tmp = a.out.with_extension("safetensors.tmp");
    std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &a.out).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {} ({} tensors, task {}, {} at env step {})",
        a.out.display(),
        loaded.vs.variables().len(),
        loaded.spec.task,
        loaded.checkpoint.display(),
        loaded.env_step
    );
    Ok(())
}

/// The exported file's metadata (module doc lists the keys).
pub fn metadata(p: &LoadedPolicy) -> HashMap<String, String> {
    let cfg = &p.cfg;
    let mut m = HashMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("format", "iqrl-policy/1".into());
    put("task", p.spec.task.clone());
    put("obs_dim", p.spec.obs_dim.to_string());
    put("action_dim", p.spec.action_dim.to_string());
    put("action_repeat", p.spec.action_repeat.to_string());
    put("action_low", json(&p.spec.action_low));
    put("action_high", json(&p.spec.action_high));
    put("encoder_enabled", cfg.encoder.enabled.to_string());
    put("quantize", cfg.encoder.quantize.to_string());
    put("latent_dim", cfg.encoder.latent_dim.to_string());
    put("fsq_levels", json(&cfg.encoder.fsq_levels));
    put("fsq_eps", "0.001".into());
    put("layer_norm_eps", "1e-5".into());
    put("encoder_mlp_dims", json(&cfg.encoder.mlp_dims));
    put("actor_mlp_dims", json(&cfg.td3.mlp_dims));
    put("env_step", p.env_step.to_string());
    put(
        "observation",
        "dm_control observation dict flattened in key order, each value raveled (C order), \
         float32; `iqrl tasks --json` lists the keys"
            .into(),
    );
    m
}

/// Serialises the policy's variables with [`metadata`].
pub fn to_safetensors(p: &LoadedPolicy) -> anyhow::Result<Vec<u8>> {
    let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut vars: Vec<(String, tch::Tensor)> = p.vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in vars {
        let t = t.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous();
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let n = t.numel();
        let mut data = vec![0f32; n];
        t.f_copy_data(&mut data, n)?;
        bufs.push((name, shape, data.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }
    let views = bufs
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| anyhow::anyhow!("tensor {name}: {e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(safetensors::tensor::serialize(views, Some(metadata(p)))?)
}

/// A list as JSON, e.g. `[-1.0,1.0]`.
fn json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("plain lists serialise")
}
