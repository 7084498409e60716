//! The update as CUDA graphs (`system.cuda_graphs`): on a GPU one eager update launches
//! hundreds of small kernels and the launches, not the arithmetic, bound its speed at
//! batch 256. Capturing the whole update (forward, backward, fused Adam, EMA and Polyak
//! steps) once and replaying it costs one launch per update.
//!
//! How, following PyTorch's whole-network capture recipe:
//! 1. all update work runs on a side stream of this thread (capture cannot use the
//!    default stream), and [`WARMUP_UPDATES`] eager updates run there first so that
//!    cuBLAS workspaces, autograd's device thread and every gradient tensor exist;
//! 2. two graphs are captured, one update without and one with the actor step (TD3's
//!    delayed policy update). With host sampling they read a static batch whose tensors
//!    never move; with a [`crate::replay::DeviceReplay`] the sampling itself is captured
//!    (it reads the replay's tensors in place, and its draw advances the generator);
//! 3. each update then copies the sampled batch into the static one (or only syncs the
//!    device replay) and replays the graph of its phase. Everything a replay depends on
//!    lives on the device: Adam's step counts, the random noise and window starts (the
//!    generator's offsets advance per replay), the statistics (overwritten by each
//!    replay, read when logged).
//!
//! Gradients are zeroed in place inside the graphs instead of dropped (the eager
//! default), so they keep the buffers the warm-up made.
//! Capture records kernels without running them, so the host counters it advanced
//! (updates, optimiser steps) are put back, and the captured updates happen on replay.
//! Needs libtorch with CUDA ([`crate::torch_ext::has_cuda`]) and no more critics than
//! `td3.critic_subset` (the random draw from larger ensembles uses `randperm`, which
//! syncs).

use tch::Device;

use super::{Agent, UpdateStats};
use crate::error::{LearnerError, Result};
use crate::replay::Batch;
use crate::torch_ext::{self, CudaGraph};

/// Eager updates on the side stream before capturing (at least `actor_update_freq`).
pub const WARMUP_UPDATES: u32 = 3;

/// One captured update and the statistics tensors it writes.
#[derive(Debug)]
struct Captured {
    graph: CudaGraph,
    stats: UpdateStats,
}

/// Where a graphed update's batch comes from.
#[derive(Debug, Clone, Copy)]
pub enum BatchSource<'a> {
    /// Sampled already (on the host, then uploaded): copied into the static batch.
    Given(&'a Batch),
    /// Sampled inside the graph from the agent's synced device replay.
    DeviceReplay,
}

/// The graphed-update state of an agent.
#[derive(Debug, Default)]
pub(super) struct Graphs {
    /// Whether this thread's current stream is the side stream.
    side_stream: bool,
    warmup_done: u32,
    /// `(static batch of a given source, without actor step, with actor step)` once
    /// captured.
    captured: Option<(Option<Batch>, Captured, Captured)>,
}

impl Graphs {
    /// Drops the captured graphs (their inputs moved); the next update captures anew.
    pub(super) fn forget_captures(&mut self) {
        self.captured = None;
    }
}

fn graph_error(what: &str, e: tch::TchError) -> LearnerError {
    LearnerError::Torch(tch::TchError::Torch(format!(
        "CUDA graph {what} failed: {e}; run with `--set system.cuda_graphs=false`"
    )))
}

impl Agent {
    /// Whether [`Agent::update`] uses CUDA graphs: asked for, on CUDA, and no critics
    /// drawn at random (every critic takes part).
    pub fn uses_cuda_graphs(&self) -> bool {
        self.cfg.system.cuda_graphs
            && matches!(self.device, Device::Cuda(_))
            && !self.draws_critics()
    }

    /// One update on `batch` through the captured graphs; see [`Agent::update_graphed`].
    pub fn update_graphed_on(&mut self, batch: &Batch) -> Result<UpdateStats> {
        self.update_graphed(BatchSource::Given(batch))
    }

    /// One update through the captured graphs (capturing them first, after the warm-up
    /// updates), on a batch from `source`. Only on CUDA; see the module docs.
    pub fn update_graphed(&mut self, source: BatchSource<'_>) -> Result<UpdateStats> {
        // The capture records the kernels of the current compute kind.
        iqrl_common::fused::compute_scope(self.compute, self.kernels, || {
            self.graphed_update(source)
        })
    }

    fn graphed_update(&mut self, source: BatchSource<'_>) -> Result<UpdateStats> {
        let Device::Cuda(index) = self.device else {
            return Err(LearnerError::Torch(tch::TchError::Torch(
                "CUDA graphs need a CUDA device (system.device)".into(),
            )));
        };
        if !self.graphs.side_stream {
            torch_ext::use_side_stream(index).map_err(|e| graph_error("set-up", e))?;
            self.graphs.side_stream = true;
        }
        if self.graphs.captured.is_none() {
            // Both phases run eagerly before capture, so every gradient tensor exists.
            let warmup = WARMUP_UPDATES.max(self.cfg.td3.actor_update_freq);
            if self.graphs.warmup_done < warmup {
                self.graphs.warmup_done += 1;
                return match source {
                    BatchSource::Given(batch) => Ok(self.update_on(batch)),
                    BatchSource::DeviceReplay => {
                        let batch = self.sample_device_replay()?;
                        Ok(self.update_on(&batch))
                    }
                };
            }
            let captured = self.capture(source)?;
            self.graphs.captured = Some(captured);
        }
        let actor_step = self.next_update_steps_actor();
        let (fixed, without, with) = self.graphs.captured.as_mut().expect("captured above");
        match (fixed.as_mut(), source) {
            // A device-to-device copy behind the batch's asynchronous upload; copying
            // from host memory straight into `fixed` would block unless done the same way.
            (Some(fixed), BatchSource::Given(batch)) => fixed.copy_from(batch),
            (None, BatchSource::DeviceReplay) => {}
            _ => {
                return Err(LearnerError::Torch(tch::TchError::Torch(
                    "CUDA graphs were captured for another batch source".into(),
                )))
            }
        }
        let run = if actor_step { with } else { without };
        run.graph.replay().map_err(|e| graph_error("replay", e))?;
        let stats = run.stats.shallow_clone();
        self.updates += 1;
        self.count_replayed_optimiser_steps(actor_step);
        Ok(UpdateStats { updates: self.updates, ..stats })
    }

    /// Captures the update without and with the actor step, on a static copy of a given
    /// batch or sampling inside the graph, then restores the host counters the captures
    /// advanced.
    fn capture(&mut self, source: BatchSource<'_>) -> Result<(Option<Batch>, Captured, Captured)> {
        for (_, o) in self.optimisers_mut() {
            o.keep_gradient_buffers();
        }
        let fixed = match source {
            BatchSource::Given(batch) => Some(batch.deep_clone()),
            BatchSource::DeviceReplay => None,
        };
        let updates = self.updates;
        let steps: Vec<u64> = self.optimisers_mut().iter().map(|(_, o)| o.steps()).collect();
        let one = |agent: &mut Self, actor_step: bool| -> Result<Captured> {
            let mut graph = CudaGraph::new().map_err(|e| graph_error("creation", e))?;
            graph.capture_begin().map_err(|e| graph_error("capture", e))?;
            // tch panics when an op fails, and an op that cannot be captured (one that
            // synchronises) fails here: end the capture and report it as an error.
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match &fixed {
                Some(batch) => Ok(agent.fast_update(batch, actor_step)),
                None => {
                    agent.sample_device_replay().map(|batch| agent.fast_update(&batch, actor_step))
                }
            }));
            let ended = graph.capture_end();
            let stats = run.map_err(|p| {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "an op panicked".into());
                graph_error("capture", tch::TchError::Torch(msg))
            })??;
            ended.map_err(|e| graph_error("capture", e))?;
            Ok(Captured { graph, stats })
        };
        let without = one(self, false)?;
        let with = one(self, true)?;
        self.updates = updates;
        for ((_, o), s) in self.optimisers_mut().into_iter().zip(steps) {
            o.set_steps(s);
        }
        Ok((fixed, without, with))
    }

    fn count_replayed_optimiser_steps(&mut self, actor_step: bool) {
        for (role, o) in self.optimisers_mut() {
            if role != "actor" || actor_step {
                o.count_replayed_steps(1);
            }
        }
    }
}
