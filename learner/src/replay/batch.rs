//! Sampled batches: [`HostBatch`] as the host sampler fills it, [`Batch`] as tensors on
//! the learner's device.

use tch::{Device, Kind, Tensor};

/// A sampled batch on the host, before it moves to the device. `L` = window length.
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    /// Windows in the batch, `B`.
    pub batch_size: usize,
    /// Window length `L`.
    pub window: usize,
    /// `[B, L + 1, obs]` observations `o_t .. o_{t+L}`.
    pub obs: Vec<f32>,
    /// `[B, L, act]` actions `a_t .. a_{t+L-1}` (zero after the end).
    pub action: Vec<f32>,
    /// `[B, L]` rewards `r_{t+1} .. r_{t+L}` (zero after the end).
    pub reward: Vec<f32>,
    /// `[B, L]` 1 where the transition belongs to the episode, 0 after its end.
    pub valid: Vec<f32>,
    /// `[B]` `sum_{k<n, not past the end} gamma^k r_{t+k+1}`.
    pub nstep_return: Vec<f32>,
    /// `[B]` `gamma^k` of the bootstrap term, 0 when the episode terminated first.
    pub bootstrap_discount: Vec<f32>,
    /// `[B]` index `k` in `0..=L` of the bootstrap observation `o_{t+k}` in the window.
    pub bootstrap_index: Vec<i64>,
}

/// A sampled batch as tensors on the learner's device (shapes as in [`HostBatch`]).
#[derive(Debug)]
pub struct Batch {
    /// `[B, L + 1, obs]`.
    pub obs: Tensor,
    /// `[B, L, act]`.
    pub action: Tensor,
    /// `[B, L]`.
    pub reward: Tensor,
    /// `[B, L]` transition mask.
    pub valid: Tensor,
    /// `[B]`.
    pub nstep_return: Tensor,
    /// `[B]`.
    pub bootstrap_discount: Tensor,
    /// `[B]` i64.
    pub bootstrap_index: Tensor,
}

impl Batch {
    /// The same tensors (no copy).
    pub fn shallow_clone(&self) -> Self {
        self.map(Tensor::shallow_clone)
    }

    /// A copy in new device memory.
    pub fn deep_clone(&self) -> Self {
        self.map(Tensor::copy)
    }

    /// The batch of `f` applied to each tensor.
    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> Self {
        Self {
            obs: f(&self.obs),
            action: f(&self.action),
            reward: f(&self.reward),
            valid: f(&self.valid),
            nstep_return: f(&self.nstep_return),
            bootstrap_discount: f(&self.bootstrap_discount),
            bootstrap_index: f(&self.bootstrap_index),
        }
    }

    /// Copies `other` (same shapes) into this batch's tensors, which keep their memory
    /// (the static inputs of a CUDA graph).
    pub fn copy_from(&mut self, other: &Batch) {
        tch::no_grad(|| {
            self.obs.copy_(&other.obs);
            self.action.copy_(&other.action);
            self.reward.copy_(&other.reward);
            self.valid.copy_(&other.valid);
            self.nstep_return.copy_(&other.nstep_return);
            self.bootstrap_discount.copy_(&other.bootstrap_discount);
            self.bootstrap_index.copy_(&other.bootstrap_index);
        });
    }
}

impl HostBatch {
    /// The batch as tensors on `device` (one host-to-device copy per field). On CUDA the
    /// fields go through pinned memory and the copies are asynchronous, so the host can
    /// sample the next batch while the device still runs this update (a copy from
    /// pageable memory would wait for the stream).
    pub fn to_device(&self, device: Device, obs_dim: usize, action_dim: usize) -> Batch {
        let (b, l) = (self.batch_size as i64, self.window as i64);
        let move_to = |t: Tensor| upload(t, device);
        let t = |v: &[f32], shape: &[i64]| move_to(Tensor::from_slice(v).view(shape));
        Batch {
            obs: t(&self.obs, &[b, l + 1, obs_dim as i64]),
            action: t(&self.action, &[b, l, action_dim as i64]),
            reward: t(&self.reward, &[b, l]),
            valid: t(&self.valid, &[b, l]),
            nstep_return: t(&self.nstep_return, &[b]),
            bootstrap_discount: t(&self.bootstrap_discount, &[b]),
            bootstrap_index: move_to(
                Tensor::from_slice(&self.bootstrap_index).to_kind(Kind::Int64),
            ),
        }
    }
}

/// Moves a host tensor to `device`. On CUDA it goes through pinned memory and the copy is
/// asynchronous: the host goes on while the stream copies (PyTorch's pinned-memory cache
/// keeps the buffer until the copy is done).
pub(crate) fn upload(t: Tensor, device: Device) -> Tensor {
    match device {
        Device::Cuda(_) => crate::torch_ext::pin_memory(&t)
            .expect("pinned host memory")
            .to_device_(device, t.kind(), true, false),
        _ => t.to_device(device),
    }
}
