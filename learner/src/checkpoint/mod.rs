//! Atomic checkpoints of everything a run needs to resume: every network (online and
//! target), the optimiser moments and step counts, the update counter, the sampling
//! RNG, the caller's counters (`extra`, e.g. env steps and episodes), optionally the
//! replay buffer.
//!
//! Layout of one checkpoint `CKPT_DIR/ckpt-<updates>/` (`ckpt-<updates>-<n>/` for the
//! n-th one written at an update count that already has one, e.g. every checkpoint
//! before learning starts): `networks.safetensors` (tensor names `<role>/<parameter>`,
//! roles as [`crate::agent::Agent::stores`]), `optimisers.safetensors`
//! (`<role>/m.<param>`, `<role>/v.<param>`), `state.json`, and `replay.bin` when asked
//! for. It is written to a temporary folder, every file fsynced, then renamed to a name
//! no existing checkpoint has; then `CKPT_DIR/latest` (replaced by rename too) names it.
//! So nothing `latest` names is ever removed or overwritten: a crash at any point leaves
//! `latest` naming a whole checkpoint. Then retention ([`files`]) keeps the newest
//! `keep` checkpoints and the replay in the newest only.
//!
//! libtorch's own RNG (exploration and smoothing noise) is saved too (its CPU generator,
//! and the CUDA one when the agent runs there), so a resumed agent continues the same
//! noise stream; a checkpoint written before these were saved reseeds it with
//! `seed + updates` instead.

mod files;

pub use files::{latest, list, remove_stale_temporaries, Cadence, Entry};

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use iqrl_common::weights;

use crate::agent::Agent;
use crate::error::{LearnerError, Result};
use crate::replay::ReplayBuffer;
use crate::torch_ext;

#[derive(Debug, Serialize, Deserialize)]
struct State {
    updates: u64,
    optimiser_steps: HashMap<String, u64>,
    rng_seed: [u8; 32],
    rng_stream: u64,
    rng_word_pos: String,
    config: String,
    extra: serde_json::Value,
    /// libtorch's CPU generator state, hex (absent in older checkpoints).
    #[serde(default)]
    torch_rng_cpu: String,
    /// libtorch's CUDA generator state for the agent's device, hex (empty on CPU).
    #[serde(default)]
    torch_rng_cuda: String,
}

/// A ChaCha8 generator's position, as checkpoints store it (the word position is a
/// decimal string: JSON numbers do not hold 128 bits).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RngState {
    /// The seed.
    pub seed: [u8; 32],
    /// The stream.
    pub stream: u64,
    /// The word position, decimal.
    pub word_pos: String,
}

impl RngState {
    /// Where `rng` stands.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// A generator at this position.
    pub fn restore(&self) -> Result<ChaCha8Rng> {
        use rand::SeedableRng;
        let mut r = ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|e| LearnerError::Checkpoint(format!("rng_word_pos: {e}")))?;
        r.set_word_pos(pos);
        Ok(r)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Result<Vec<u8>> {
    let bad = || LearnerError::Checkpoint("torch_rng: not a hex string".into());
    if !s.len().is_multiple_of(2) {
        return Err(bad());
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2).ok_or_else(bad)?, 16).map_err(|_| bad()))
        .collect()
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io { path: path.display().to_string(), source }
}

pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

pub(crate) fn sync_dir(path: &Path) -> Result<()> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Writes a checkpoint of `agent` (and `replay` if given) under `dir`, points `latest`
/// at it, then keeps the newest `keep` checkpoints (0: all) and the replay only in the
/// newest; returns its path.
pub fn save(
    dir: &Path,
    agent: &mut Agent,
    extra: &serde_json::Value,
    replay: Option<&ReplayBuffer>,
    keep: usize,
) -> Result<PathBuf> {
    fs::create_dir_all(dir).map_err(io(dir))?;
    let tmp = dir.join(format!(".tmp-ckpt-{:010}-{}", agent.updates(), std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;

    let mut nets: Vec<(String, Tensor)> = Vec::new();
    for (role, vs) in agent.stores() {
        for (n, t) in vs.variables() {
            nets.push((format!("{role}/{n}"), t));
        }
    }
    write_synced(&tmp.join("networks.safetensors"), &weights::encode_named(&nets)?)?;
    let mut opt_tensors = Vec::new();
    let mut steps = HashMap::new();
    for (role, opt) in agent.optimisers_mut() {
        let (tensors, step) = opt.state();
        steps.insert(role.to_string(), step);
        opt_tensors.extend(tensors.into_iter().map(|(n, t)| (format!("{role}/{n}"), t)));
    }
    write_synced(&tmp.join("optimisers.safetensors"), &weights::encode_named(&opt_tensors)?)?;
    if let Some(r) = replay {
        let path = tmp.join("replay.bin");
        let mut f = std::io::BufWriter::new(fs::File::create(&path).map_err(io(&path))?);
        r.write_to(&mut f).map_err(io(&path))?;
        let f = f.into_inner().map_err(|e| LearnerError::Io {
            path: path.display().to_string(),
            source: e.into_error(),
        })?;
        f.sync_all().map_err(io(&path))?;
    }
    let updates = agent.updates();
    let config = agent.config().to_toml_string();
    let torch_rng_cpu = hex(&torch_ext::rng_state(Device::Cpu)?);
    let torch_rng_cuda = match agent.device() {
        d @ Device::Cuda(_) => hex(&torch_ext::rng_state(d)?),
        _ => String::new(),
    };
    let rng = RngState::of(agent.rng_mut());
    let state = State {
        updates,
        optimiser_steps: steps,
        rng_seed: rng.seed,
        rng_stream: rng.stream,
        rng_word_pos: rng.word_pos,
        config,
        extra: extra.clone(),
        torch_rng_cpu,
        torch_rng_cuda,
    };
    let json = serde_json::to_vec_pretty(&state).expect("state serialises");
    write_synced(&tmp.join("state.json"), &json)?;
    sync_dir(&tmp)?;
    let fin = files::install(dir, &tmp, updates)?;
    files::point_latest(dir, &fin)?;
    files::retain(dir, keep)?;
    Ok(fin)
}

/// The tensors named `<role>/<name>`, by `<name>`.
fn of_role(all: &HashMap<String, Tensor>, role: &str) -> HashMap<String, Tensor> {
    let prefix = format!("{role}/");
    all.iter()
        .filter_map(|(n, t)| n.strip_prefix(&prefix).map(|s| (s.to_string(), t.shallow_clone())))
        .collect()
}

fn read_state(path: &Path) -> Result<State> {
    let sp = path.join("state.json");
    let text = fs::read(&sp).map_err(io(&sp))?;
    serde_json::from_slice(&text)
        .map_err(|e| LearnerError::Checkpoint(format!("{}: {e}", sp.display())))
}

/// The caller's `extra` of the checkpoint at `path`, without loading anything else.
pub fn read_extra(path: &Path) -> Result<serde_json::Value> {
    Ok(read_state(path)?.extra)
}

/// Restores `agent` from the checkpoint at `path`; returns the caller's `extra` and the
/// replay buffer if the checkpoint holds one. The agent must have been built with the
/// same network settings (a mismatch is an error naming the tensor).
pub fn load(path: &Path, agent: &mut Agent) -> Result<(serde_json::Value, Option<ReplayBuffer>)> {
    let state = read_state(path)?;
    let np = path.join("networks.safetensors");
    let nets = weights::decode(&fs::read(&np).map_err(io(&np))?)?;
    for (role, vs) in agent.stores() {
        weights::copy_into(vs, &of_role(&nets, role))?;
    }
    let op = path.join("optimisers.safetensors");
    let opts = weights::decode(&fs::read(&op).map_err(io(&op))?)?;
    for (role, opt) in agent.optimisers_mut() {
        let mine = of_role(&opts, role);
        let step = state.optimiser_steps.get(role).copied().unwrap_or(0);
        opt.load_state(&mine, step).map_err(LearnerError::Checkpoint)?;
    }
    agent.set_updates(state.updates);
    *agent.rng_mut() = RngState {
        seed: state.rng_seed,
        stream: state.rng_stream,
        word_pos: state.rng_word_pos.clone(),
    }
    .restore()?;
    tch::manual_seed((agent.config().train.seed + state.updates) as i64);
    if !state.torch_rng_cpu.is_empty() {
        torch_ext::set_rng_state(Device::Cpu, &unhex(&state.torch_rng_cpu)?)?;
    }
    if let (d @ Device::Cuda(_), false) = (agent.device(), state.torch_rng_cuda.is_empty()) {
        torch_ext::set_rng_state(d, &unhex(&state.torch_rng_cuda)?)?;
    }
    let rp = path.join("replay.bin");
    let replay = if rp.exists() {
        let mut f = std::io::BufReader::new(fs::File::open(&rp).map_err(io(&rp))?);
        Some(ReplayBuffer::read_from(&mut f).map_err(io(&rp))?)
    } else {
        None
    };
    Ok((state.extra, replay))
}
