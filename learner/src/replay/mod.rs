//! The replay buffer: interleaved episode streams, each observation stored once, window
//! sampling that respects episode boundaries.
//!
//! Storage is a ring of *slots*; a slot holds one observation `o_t` and, once the agent
//! has acted from it, the transition out of it (`a_t`, `r_{t+1}`, terminated,
//! truncated) and the slot of `o_{t+1}`. An episode's slots need not be adjacent, since
//! many streams (one per actor environment) write into the ring in any interleaving;
//! the `next` link chains them. Because the ring overwrites its oldest slot first and
//! links only point forward in time, a chain that starts at a live slot stays live.
//!
//! A *window* is `L = max(H, n)` consecutive transitions of one episode starting at a
//! uniformly drawn slot, cut at the episode's end: the transitions after the end are
//! masked (`valid = 0`) and their observations repeat the final one. From the window the
//! sampler also computes the n-step return target parts (paper Eq. 6): the discounted
//! reward sum over at most n steps, cut at the end; the bootstrap observation index and
//! its discount `gamma^k`, which is 0 after a terminal and kept after a truncation
//! (a time limit is not a terminal state).
//!
//! Capacity counts slots (about one per transition). Memory grows with what is held and
//! reaches `capacity x (obs + act + 2) x 4` bytes plus 17 bytes of bookkeeping a slot,
//! and 8 bytes more a slot once a [`DeviceReplay`] mirrors the buffer (the READY list
//! it samples from), plus the log of slots changed between two syncs.

use std::collections::{HashMap, VecDeque};

use rand::Rng;

use crate::error::{LearnerError, Result};

mod batch;
mod change_log;
mod device;
mod file;

pub use batch::{Batch, HostBatch};
pub(crate) use change_log::Changes;
use change_log::MirrorLog;
pub use device::DeviceReplay;

const HAS_TRANSITION: u8 = 1;
const TERMINATED: u8 = 2;
const TRUNCATED: u8 = 4;
/// A full window (or the episode's end) follows this slot: it can start a sample.
const READY: u8 = 8;

/// Where one stream (one environment of one actor) is inside its current episode.
#[derive(Debug, Clone)]
struct Stream {
    /// Slot of the latest observation (where the next transition is written).
    current: usize,
    /// Stamp of `current` when it was written (detects an overwrite).
    current_stamp: u64,
    /// Slots (with stamps) that still wait for `L` transitions after them.
    pending: VecDeque<(usize, u64)>,
}

/// The n-step parts of one window: `(return, bootstrap discount, bootstrap index)`.
/// `reward[k]`, `ends[k]` = `Some(terminated)` when transition `k` ends the episode.
pub fn n_step_target(
    reward: &[f32],
    ends: &[Option<bool>],
    n: usize,
    gamma: f64,
) -> (f32, f32, i64) {
    let mut ret = 0.0f64;
    let mut disc = 1.0f64;
    for k in 0..n {
        ret += disc * reward[k] as f64;
        disc *= gamma;
        if let Some(terminated) = ends[k] {
            let d = if terminated { 0.0 } else { disc };
            return (ret as f32, d as f32, k as i64 + 1);
        }
    }
    (ret as f32, disc as f32, n as i64)
}

/// Replay of interleaved episode streams; see the module docs.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    obs_dim: usize,
    action_dim: usize,
    capacity: usize,
    window: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    flags: Vec<u8>,
    next: Vec<u32>,
    stamp: Vec<u64>,
    /// Slots written so far (the ring's head is `written % capacity`).
    written: u64,
    ready: usize,
    transitions: usize,
    streams: HashMap<u64, Stream>,
    /// What changed since a [`DeviceReplay`] last copied the buffer (`None` until one
    /// asks: a host-only run keeps no log).
    mirror: Option<MirrorLog>,
}

impl ReplayBuffer {
    /// A buffer of `capacity` slots for windows of `window` = max(H, n) transitions.
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize, window: usize) -> Self {
        assert!(capacity >= 2 && window >= 1, "replay needs capacity >= 2 and window >= 1");
        assert!(capacity < u32::MAX as usize, "replay capacity must fit in u32");
        Self {
            obs_dim,
            action_dim,
            capacity,
            window,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            flags: Vec::new(),
            next: Vec::new(),
            stamp: Vec::new(),
            written: 0,
            ready: 0,
            transitions: 0,
            streams: HashMap::new(),
            mirror: None,
        }
    }

    /// Slots the ring holds at most.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Whether `slot` can start a window now.
    pub fn is_ready(&self, slot: usize) -> bool {
        self.flags.get(slot).is_some_and(|f| f & READY != 0)
    }

    /// Transitions held (slots with an action out of them).
    pub fn len(&self) -> usize {
        self.transitions
    }

    /// No transition held yet.
    pub fn is_empty(&self) -> bool {
        self.transitions == 0
    }

    /// Windows that can start a sample now.
    pub fn sampleable(&self) -> usize {
        self.ready
    }

    /// Window length `L` the buffer was built for.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Observation size.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action size.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Bytes held by the storage vectors (what a long run's memory is made of).
    pub fn bytes(&self) -> usize {
        self.obs.capacity() * 4
            + self.action.capacity() * 4
            + self.reward.capacity() * 4
            + self.flags.capacity()
            + self.next.capacity() * 4
            + self.stamp.capacity() * 8
            + self.mirror.as_ref().map_or(0, MirrorLog::bytes)
    }

    /// Writes one observation into the next slot, overwriting the oldest when full.
    fn alloc(&mut self, obs: &[f32]) -> (usize, u64) {
        let slot = (self.written % self.capacity as u64) as usize;
        let stamp = self.written;
        self.written += 1;
        if slot == self.flags.len() {
            // Growing: vectors reach exactly `capacity` entries, never more.
            let grow = |v: usize| (v.max(1024)).min(self.capacity - slot);
            let g = grow(slot);
            self.obs.reserve_exact(g * self.obs_dim);
            self.action.reserve_exact(g * self.action_dim);
            self.reward.reserve_exact(g);
            self.flags.reserve_exact(g);
            self.next.reserve_exact(g);
            self.stamp.reserve_exact(g);
            self.obs.extend_from_slice(obs);
            self.action.extend(std::iter::repeat_n(0.0, self.action_dim));
            self.reward.push(0.0);
            self.flags.push(0);
            self.next.push(0);
            self.stamp.push(stamp);
            if let Some(log) = self.mirror.as_mut() {
                log.add_slot();
            }
        } else {
            let f = self.flags[slot];
            if f & READY != 0 {
                self.ready -= 1;
                if let Some(log) = self.mirror.as_mut() {
                    log.remove_ready(slot);
                }
            }
            if f & HAS_TRANSITION != 0 {
                self.transitions -= 1;
            }
            self.obs[slot * self.obs_dim..(slot + 1) * self.obs_dim].copy_from_slice(obs);
            self.flags[slot] = 0;
            self.stamp[slot] = stamp;
        }
        if let Some(log) = self.mirror.as_mut() {
            log.touch(slot, self.capacity);
        }
        (slot, stamp)
    }

    fn mark_ready(&mut self, slot: usize, stamp: u64) {
        if self.stamp[slot] == stamp && self.flags[slot] & READY == 0 {
            self.flags[slot] |= READY;
            self.ready += 1;
            if let Some(log) = self.mirror.as_mut() {
                log.add_ready(slot);
            }
        }
    }

    fn check_len(&self, what: &str, got: usize, want: usize) -> Result<()> {
        if got != want {
            return Err(LearnerError::Replay(format!("{what} has {got} values, expected {want}")));
        }
        Ok(())
    }

    /// Starts an episode on `stream` with its first observation. A stream that was
    /// inside an episode drops that episode's unfinished tail (it cannot be sampled).
    pub fn begin_episode(&mut self, stream: u64, obs: &[f32]) -> Result<()> {
        self.check_len("observation", obs.len(), self.obs_dim)?;
        let (slot, stamp) = self.alloc(obs);
        self.streams.insert(
            stream,
            Stream { current: slot, current_stamp: stamp, pending: VecDeque::new() },
        );
        Ok(())
    }

    /// Whether [`Self::push`] to `stream` works after `allocs` more slots are written:
    /// the stream has an open episode whose latest observation is not overwritten by
    /// then. The learner asks before it stores a chunk, so that a chunk is stored whole.
    pub fn can_continue(&self, stream: u64, allocs: u64) -> bool {
        self.streams.get(&stream).is_some_and(|st| {
            self.stamp[st.current] == st.current_stamp
                && st.current_stamp + self.capacity as u64 > self.written + allocs
        })
    }

    /// Appends one transition to `stream`: the action taken from its latest observation,
    /// the reward, the next observation and how the episode ended (if it did). After an
    /// end the stream needs [`Self::begin_episode`] again.
    pub fn push(
        &mut self,
        stream: u64,
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
        truncated: bool,
    ) -> Result<()> {
        self.check_len("action", action.len(), self.action_dim)?;
        self.check_len("next observation", next_obs.len(), self.obs_dim)?;
        let Some(st) = self.streams.get(&stream) else {
            return Err(LearnerError::Replay(format!(
                "stream {stream} has no open episode; call begin_episode first"
            )));
        };
        let (cur, cur_stamp) = (st.current, st.current_stamp);
        if self.stamp[cur] != cur_stamp {
            return Err(LearnerError::Replay(format!(
                "stream {stream}: its current observation was overwritten; replay capacity \
                 {} is too small for the number of open episodes",
                self.capacity
            )));
        }
        let (next, next_stamp) = self.alloc(next_obs);
        let a = cur * self.action_dim;
        self.action[a..a + self.action_dim].copy_from_slice(action);
        self.reward[cur] = reward;
        self.next[cur] = next as u32;
        let mut f = HAS_TRANSITION;
        if terminated {
            f |= TERMINATED;
        }
        if truncated {
            f |= TRUNCATED;
        }
        self.flags[cur] = f;
        self.transitions += 1;
        if let Some(log) = self.mirror.as_mut() {
            log.touch(cur, self.capacity);
        }
        let window = self.window;
        let st = self.streams.get_mut(&stream).expect("checked above");
        st.pending.push_back((cur, cur_stamp));
        st.current = next;
        st.current_stamp = next_stamp;
        let mut done: Vec<(usize, u64)> = Vec::new();
        if terminated || truncated {
            done.extend(st.pending.drain(..));
            self.streams.remove(&stream);
        } else if st.pending.len() >= window {
            done.push(st.pending.pop_front().expect("non-empty"));
        }
        for (s, t) in done {
            self.mark_ready(s, t);
        }
        Ok(())
    }

    /// Samples `batch_size` windows uniformly over the slots that can start one, and the
    /// n-step target parts for `n_step` (at most the window length) and `gamma`.
    pub fn sample(
        &self,
        batch_size: usize,
        n_step: usize,
        gamma: f64,
        rng: &mut impl Rng,
    ) -> Result<HostBatch> {
        if self.ready == 0 {
            return Err(LearnerError::Replay(
                "nothing to sample yet: no window of complete transitions".into(),
            ));
        }
        let held = self.flags.len();
        // Rejection sampling: almost every slot is ready (all but the last L of each open
        // episode and the final observation of each episode).
        let starts: Vec<usize> = (0..batch_size)
            .map(|_| loop {
                let s = rng.random_range(0..held);
                if self.flags[s] & READY != 0 {
                    break s;
                }
            })
            .collect();
        self.sample_at(&starts, n_step, gamma)
    }

    /// The windows that start at `starts` (each a READY slot), as [`Self::sample`] fills
    /// them.
    pub fn sample_at(&self, starts: &[usize], n_step: usize, gamma: f64) -> Result<HostBatch> {
        if n_step > self.window {
            return Err(LearnerError::Replay(format!(
                "n_step {n_step} is longer than the replay window {}",
                self.window
            )));
        }
        if let Some(s) = starts.iter().find(|&&s| !self.is_ready(s)) {
            return Err(LearnerError::Replay(format!("slot {s} cannot start a window")));
        }
        let batch_size = starts.len();
        let (l, od, ad) = (self.window, self.obs_dim, self.action_dim);
        let mut out = HostBatch {
            batch_size,
            window: l,
            obs: Vec::with_capacity(batch_size * (l + 1) * od),
            action: vec![0.0; batch_size * l * ad],
            reward: vec![0.0; batch_size * l],
            valid: vec![0.0; batch_size * l],
            nstep_return: Vec::with_capacity(batch_size),
            bootstrap_discount: Vec::with_capacity(batch_size),
            bootstrap_index: Vec::with_capacity(batch_size),
        };
        let mut ends: Vec<Option<bool>> = vec![None; l];
        for (b, &start) in starts.iter().enumerate() {
            let mut slot = start;
            let mut ended = false;
            ends.iter_mut().for_each(|e| *e = None);
            out.obs.extend_from_slice(&self.obs[slot * od..(slot + 1) * od]);
            for (j, end) in ends.iter_mut().enumerate() {
                if !ended {
                    let f = self.flags[slot];
                    debug_assert!(f & HAS_TRANSITION != 0, "ready window without transition");
                    let row = b * l + j;
                    out.action[row * ad..(row + 1) * ad]
                        .copy_from_slice(&self.action[slot * ad..(slot + 1) * ad]);
                    out.reward[row] = self.reward[slot];
                    out.valid[row] = 1.0;
                    if f & (TERMINATED | TRUNCATED) != 0 {
                        *end = Some(f & TERMINATED != 0);
                        ended = true;
                    }
                    slot = self.next[slot] as usize;
                }
                // After the end the final observation repeats (masked by `valid`).
                out.obs.extend_from_slice(&self.obs[slot * od..(slot + 1) * od]);
            }
            let r = &out.reward[b * l..(b + 1) * l];
            let (ret, disc, idx) = n_step_target(r, &ends, n_step, gamma);
            out.nstep_return.push(ret);
            out.bootstrap_discount.push(disc);
            out.bootstrap_index.push(idx);
        }
        Ok(out)
    }
}
