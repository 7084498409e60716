//! A copy of the replay in device memory that samples batches there (`system.
//! replay_sampling`): window starts, the walk along each episode's `next` links, the
//! gathers and the n-step target parts (Eq. 6) are all tensor ops, so a sampled batch
//! needs no host work and no host-to-device copy, and a CUDA graph can capture the
//! sampling together with the update (one launch for both).
//!
//! The host [`ReplayBuffer`] stays the source of truth (ingest, checkpoints); before
//! each sample [`DeviceReplay::sync`] copies what changed since the last one: at UTD 1
//! that is about two slots and two entries of the READY list. The buffer logs changes
//! for one copy at a time: a second copy that syncs takes the log over (a full copy),
//! and the first then makes a full copy at its next sync. The tensors are allocated
//! at the ring's full capacity up front so that their addresses never change (a
//! captured graph reads them in place): `capacity x (obs + act + 1) x 4` bytes plus
//! 24 bytes a slot (end code, next link, READY list entry), e.g. 148 MB at walker-walk
//! sizes and 1.07 GB at dog-run sizes for the paper's 1M slots.
//!
//! Starts are drawn uniformly from the dense list of READY slots: a double-precision
//! uniform times its length, floored (single precision would favour some entries by
//! up to `len / 2^24`). The draw uses libtorch's generator of the device, which
//! checkpoints save.

use std::sync::atomic::{AtomicU64, Ordering};

use tch::{Device, IndexOp, Kind, Tensor};

use super::batch::upload;
use super::{Batch, Changes, ReplayBuffer, TERMINATED, TRUNCATED};
use crate::error::{LearnerError, Result};

/// Slot end codes in [`DeviceReplay`]: the episode goes on, was truncated, terminated.
const GOES_ON: i64 = 0;
const ENDS_TRUNCATED: i64 = 1;
const ENDS_TERMINATED: i64 = 2;

/// Rows copied per host-to-device transfer in a full copy (bounds the staging memory).
const FULL_COPY_ROWS: usize = 1 << 16;

/// The device copy of one [`ReplayBuffer`]; see the module docs.
#[derive(Debug)]
pub struct DeviceReplay {
    /// Names this copy to the buffer's change log.
    id: u64,
    device: Device,
    capacity: usize,
    obs_dim: usize,
    action_dim: usize,
    window: usize,
    /// `[capacity, obs]`.
    obs: Tensor,
    /// `[capacity, act]`.
    action: Tensor,
    /// `[capacity]` `r_{t+1}` of the transition out of each slot.
    reward: Tensor,
    /// `[capacity]` i64: [`GOES_ON`], [`ENDS_TRUNCATED`], [`ENDS_TERMINATED`].
    end: Tensor,
    /// `[capacity]` i64: slot of the next observation.
    next: Tensor,
    /// `[capacity]` i64: the READY slots, the first `ready` of them live.
    ready_list: Tensor,
    /// `[]` f64: how many entries of `ready_list` are live (a device scalar, so that a
    /// captured graph reads the current count).
    ready_len: Tensor,
    /// `[]` i64: `ready - 1`, the last valid position.
    ready_last: Tensor,
    /// `[window + 1]` `gamma^k`, for the gamma it was built with.
    gamma_pow: Tensor,
    gamma: f64,
    /// READY slots at the last sync (host-side, no device read).
    ready: usize,
}

impl DeviceReplay {
    /// An empty copy on `device` for buffers shaped like `replay`, and discount `gamma`
    /// (its first sync copies everything).
    pub fn new(replay: &ReplayBuffer, gamma: f64, device: Device) -> Self {
        static NEXT_ID: AtomicU64 = AtomicU64::new(1);
        let cap = replay.capacity as i64;
        let f = (Kind::Float, device);
        let i = (Kind::Int64, device);
        let gamma_pow: Vec<f32> =
            (0..=replay.window).map(|k| gamma.powi(k as i32) as f32).collect();
        Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            device,
            capacity: replay.capacity,
            obs_dim: replay.obs_dim,
            action_dim: replay.action_dim,
            window: replay.window,
            obs: Tensor::zeros([cap, replay.obs_dim as i64], f),
            action: Tensor::zeros([cap, replay.action_dim as i64], f),
            reward: Tensor::zeros([cap], f),
            end: Tensor::zeros([cap], i),
            next: Tensor::zeros([cap], i),
            ready_list: Tensor::zeros([cap], i),
            ready_len: Tensor::zeros([], (Kind::Double, device)),
            ready_last: Tensor::zeros([], i),
            gamma_pow: Tensor::from_slice(&gamma_pow).to_device(device),
            gamma,
            ready: 0,
        }
    }

    /// Whether this copy can mirror `replay` (same ring shape) at discount `gamma`.
    pub fn fits(&self, replay: &ReplayBuffer, gamma: f64) -> bool {
        self.capacity == replay.capacity
            && self.obs_dim == replay.obs_dim
            && self.action_dim == replay.action_dim
            && self.window == replay.window
            && self.gamma == gamma
    }

    /// Device bytes held (allocated at full capacity).
    pub fn bytes(&self) -> usize {
        [&self.obs, &self.action, &self.reward, &self.end, &self.next, &self.ready_list]
            .iter()
            .map(|t| t.numel() * t.kind().elt_size_in_bytes())
            .sum()
    }

    /// READY slots at the last sync.
    pub fn sampleable(&self) -> usize {
        self.ready
    }

    /// Copies what changed in `replay` since the last sync (everything the first time).
    /// Asynchronous on CUDA: the copies queue behind the device's earlier work.
    pub fn sync(&mut self, replay: &mut ReplayBuffer) -> Result<()> {
        if !self.fits(replay, self.gamma) {
            return Err(LearnerError::Replay(format!(
                "device replay built for capacity {} obs {} act {} window {}, but the buffer \
                 has {} {} {} {}",
                self.capacity,
                self.obs_dim,
                self.action_dim,
                self.window,
                replay.capacity,
                replay.obs_dim,
                replay.action_dim,
                replay.window
            )));
        }
        let changes = replay.take_changes(self.id);
        tch::no_grad(|| match changes {
            Changes::All => {
                let held = replay.flags.len();
                for first in (0..held).step_by(FULL_COPY_ROWS) {
                    let slots: Vec<u32> =
                        (first..held.min(first + FULL_COPY_ROWS)).map(|s| s as u32).collect();
                    self.copy_slots(replay, &slots);
                }
                let list = replay.ready_list();
                let positions: Vec<u32> = (0..list.len() as u32).collect();
                for chunk in positions.chunks(FULL_COPY_ROWS) {
                    self.copy_positions(list, chunk);
                }
            }
            Changes::Some { slots, positions } => {
                self.copy_slots(replay, &slots);
                self.copy_positions(replay.ready_list(), &positions);
            }
        });
        let ready = replay.ready_list().len();
        debug_assert_eq!(ready, replay.sampleable());
        if ready != self.ready {
            let _ = self.ready_len.fill_(ready as f64);
            let _ = self.ready_last.fill_(ready as i64 - 1);
            self.ready = ready;
        }
        Ok(())
    }

    fn copy_slots(&mut self, replay: &ReplayBuffer, slots: &[u32]) {
        if slots.is_empty() {
            return;
        }
        let (od, ad) = (self.obs_dim, self.action_dim);
        let mut obs = Vec::with_capacity(slots.len() * od);
        let mut action = Vec::with_capacity(slots.len() * ad);
        let mut reward = Vec::with_capacity(slots.len());
        let mut end = Vec::with_capacity(slots.len());
        let mut next = Vec::with_capacity(slots.len());
        for &s in slots {
            let s = s as usize;
            obs.extend_from_slice(&replay.obs[s * od..(s + 1) * od]);
            action.extend_from_slice(&replay.action[s * ad..(s + 1) * ad]);
            reward.push(replay.reward[s]);
            let f = replay.flags[s];
            end.push(if f & TERMINATED != 0 {
                ENDS_TERMINATED
            } else if f & TRUNCATED != 0 {
                ENDS_TRUNCATED
            } else {
                GOES_ON
            });
            next.push(replay.next[s] as i64);
        }
        let n = slots.len() as i64;
        let index: Vec<i64> = slots.iter().map(|&s| s as i64).collect();
        let index = upload(Tensor::from_slice(&index), self.device);
        let put = |dst: &mut Tensor, src: Tensor| {
            let _ = dst.index_copy_(0, &index, &upload(src, self.device));
        };
        put(&mut self.obs, Tensor::from_slice(&obs).view([n, od as i64]));
        put(&mut self.action, Tensor::from_slice(&action).view([n, ad as i64]));
        put(&mut self.reward, Tensor::from_slice(&reward));
        put(&mut self.end, Tensor::from_slice(&end));
        put(&mut self.next, Tensor::from_slice(&next));
    }

    fn copy_positions(&mut self, list: &[u32], positions: &[u32]) {
        if positions.is_empty() {
            return;
        }
        let index: Vec<i64> = positions.iter().map(|&p| p as i64).collect();
        let slots: Vec<i64> = positions.iter().map(|&p| list[p as usize] as i64).collect();
        let index = upload(Tensor::from_slice(&index), self.device);
        let slots = upload(Tensor::from_slice(&slots), self.device);
        let _ = self.ready_list.index_copy_(0, &index, &slots);
    }

    /// `batch_size` window starts drawn uniformly from the READY slots, `[B]` i64.
    pub fn draw_starts(&self, batch_size: usize) -> Tensor {
        let u = Tensor::rand([batch_size as i64], (Kind::Double, self.device));
        let pos = (u * &self.ready_len).floor().to_kind(Kind::Int64).minimum(&self.ready_last);
        self.ready_list.index_select(0, &pos)
    }

    /// Samples `batch_size` windows and their n-step target parts (as
    /// [`ReplayBuffer::sample`], on the device). No host-device sync.
    pub fn sample(&self, batch_size: usize, n_step: usize) -> Result<Batch> {
        if self.ready == 0 {
            return Err(LearnerError::Replay(
                "nothing to sample yet: no window of complete transitions".into(),
            ));
        }
        Ok(self.sample_at(&self.draw_starts(batch_size), n_step))
    }

    /// The windows that start at `starts` (`[B]` i64 READY slots on the device): the same
    /// batch as [`ReplayBuffer::sample_at`] builds on the host.
    pub fn sample_at(&self, starts: &Tensor, n_step: usize) -> Batch {
        assert!(n_step >= 1 && n_step <= self.window, "n_step must be in 1..=window");
        tch::no_grad(|| {
            let b = starts.size()[0];
            let l = self.window as i64;
            let mut slot = starts.shallow_clone();
            // Still inside the episode before transition j (j = 0 always is).
            let mut inside = Tensor::ones([b], (Kind::Bool, self.device));
            let (mut obs_slots, mut act_slots) = (vec![slot.shallow_clone()], Vec::new());
            let (mut valid, mut terminal) = (Vec::new(), Vec::new());
            for _ in 0..l {
                let end = self.end.index_select(0, &slot);
                valid.push(inside.shallow_clone());
                terminal.push(inside.logical_and(&end.eq(ENDS_TERMINATED)));
                act_slots.push(slot.shallow_clone());
                // After the end the walk stays on the final observation.
                slot = self.next.index_select(0, &slot).where_self(&inside, &slot);
                inside = inside.logical_and(&end.eq(GOES_ON));
                obs_slots.push(slot.shallow_clone());
            }
            let obs_slots = Tensor::stack(&obs_slots, 1).view([-1]);
            let act_slots = Tensor::stack(&act_slots, 1).view([-1]);
            let valid = Tensor::stack(&valid, 1).to_kind(Kind::Float);
            let obs = self.obs.index_select(0, &obs_slots).view([b, l + 1, self.obs_dim as i64]);
            let action =
                self.action.index_select(0, &act_slots).view([b, l, self.action_dim as i64])
                    * valid.unsqueeze(-1);
            let reward = self.reward.index_select(0, &act_slots).view([b, l]) * &valid;
            // Eq. 6: sum_{k<n} gamma^k r_{t+k+1} up to the end; bootstrap from o_{t+k},
            // k = the transitions taken (n, or fewer at an end), gamma^k, 0 at a terminal.
            let n = n_step as i64;
            let nstep_return =
                (reward.narrow(1, 0, n) * self.gamma_pow.i(0..n)).sum_dim_intlist(1, false, None);
            let bootstrap_index =
                valid.narrow(1, 0, n).sum_dim_intlist(1, false, None).to_kind(Kind::Int64);
            let terminated = Tensor::stack(&terminal, 1).narrow(1, 0, n).any_dim(1, false);
            let bootstrap_discount = self.gamma_pow.index_select(0, &bootstrap_index)
                * terminated.logical_not().to_kind(Kind::Float);
            Batch { obs, action, reward, valid, nstep_return, bootstrap_discount, bootstrap_index }
        })
    }
}
