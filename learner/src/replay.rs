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
//! reaches `capacity x (obs + act + 2) x 4` bytes plus 17 bytes of bookkeeping a slot.

use std::collections::{HashMap, VecDeque};

use rand::Rng;
use tch::{Device, Kind, Tensor};

use crate::error::{LearnerError, Result};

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
    /// A copy in new device memory.
    pub fn deep_clone(&self) -> Self {
        let c = |t: &Tensor| t.copy();
        Self {
            obs: c(&self.obs),
            action: c(&self.action),
            reward: c(&self.reward),
            valid: c(&self.valid),
            nstep_return: c(&self.nstep_return),
            bootstrap_discount: c(&self.bootstrap_discount),
            bootstrap_index: c(&self.bootstrap_index),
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
        let move_to = |t: Tensor| match device {
            Device::Cuda(_) => crate::torch_ext::pin_memory(&t)
                .expect("pinned host memory")
                .to_device_(device, t.kind(), true, false),
            _ => t.to_device(device),
        };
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
        }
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
        } else {
            let f = self.flags[slot];
            if f & READY != 0 {
                self.ready -= 1;
            }
            if f & HAS_TRANSITION != 0 {
                self.transitions -= 1;
            }
            self.obs[slot * self.obs_dim..(slot + 1) * self.obs_dim].copy_from_slice(obs);
            self.flags[slot] = 0;
            self.stamp[slot] = stamp;
        }
        (slot, stamp)
    }

    fn mark_ready(&mut self, slot: usize, stamp: u64) {
        if self.stamp[slot] == stamp && self.flags[slot] & READY == 0 {
            self.flags[slot] |= READY;
            self.ready += 1;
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
        if n_step > self.window {
            return Err(LearnerError::Replay(format!(
                "n_step {n_step} is longer than the replay window {}",
                self.window
            )));
        }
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
        let held = self.flags.len();
        let mut ends: Vec<Option<bool>> = vec![None; l];
        for b in 0..batch_size {
            // Rejection sampling: almost every slot is ready (all but the last L of
            // each open episode and the final observation of each episode).
            let start = loop {
                let s = rng.random_range(0..held);
                if self.flags[s] & READY != 0 {
                    break s;
                }
            };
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

    /// Writes the whole buffer (little-endian, a JSON header line first).
    pub fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let streams: Vec<serde_json::Value> = self
            .streams
            .iter()
            .map(|(id, s)| {
                serde_json::json!({
                    "id": id, "current": s.current, "current_stamp": s.current_stamp,
                    "pending": s.pending.iter().map(|&(a, b)| [a as u64, b]).collect::<Vec<_>>(),
                })
            })
            .collect();
        let header = serde_json::json!({
            "format": "iqrl-replay-1", "obs_dim": self.obs_dim, "action_dim": self.action_dim,
            "capacity": self.capacity, "window": self.window, "written": self.written,
            "ready": self.ready, "transitions": self.transitions, "slots": self.flags.len(),
            "streams": streams,
        });
        writeln!(w, "{header}")?;
        for v in [&self.obs, &self.action, &self.reward] {
            for x in v.iter() {
                w.write_all(&x.to_le_bytes())?;
            }
        }
        w.write_all(&self.flags)?;
        for x in &self.next {
            w.write_all(&x.to_le_bytes())?;
        }
        for x in &self.stamp {
            w.write_all(&x.to_le_bytes())?;
        }
        Ok(())
    }

    /// Reads a buffer written by [`Self::write_to`].
    pub fn read_from(r: &mut impl std::io::BufRead) -> std::io::Result<Self> {
        let bad = |m: String| std::io::Error::new(std::io::ErrorKind::InvalidData, m);
        let mut line = String::new();
        r.read_line(&mut line)?;
        let h: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| bad(format!("replay header: {e}")))?;
        if h["format"] != "iqrl-replay-1" {
            return Err(bad("not an iqrl replay file".into()));
        }
        let u = |k: &str| h[k].as_u64().ok_or_else(|| bad(format!("replay header lacks `{k}`")));
        let mut b = Self::new(
            u("capacity")? as usize,
            u("obs_dim")? as usize,
            u("action_dim")? as usize,
            u("window")? as usize,
        );
        let slots = u("slots")? as usize;
        let mut f32s = |n: usize| -> std::io::Result<Vec<f32>> {
            let mut buf = vec![0u8; n * 4];
            r.read_exact(&mut buf)?;
            Ok(buf.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        };
        b.obs = f32s(slots * b.obs_dim)?;
        b.action = f32s(slots * b.action_dim)?;
        b.reward = f32s(slots)?;
        b.flags = vec![0u8; slots];
        r.read_exact(&mut b.flags)?;
        let mut buf = vec![0u8; slots * 4];
        r.read_exact(&mut buf)?;
        b.next =
            buf.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let mut buf = vec![0u8; slots * 8];
        r.read_exact(&mut buf)?;
        b.stamp = buf.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap())).collect();
        b.written = u("written")?;
        b.ready = u("ready")? as usize;
        b.transitions = u("transitions")? as usize;
        for s in h["streams"].as_array().cloned().unwrap_or_default() {
            let g =
                |k: &str| s[k].as_u64().ok_or_else(|| bad(format!("replay stream lacks `{k}`")));
            let pending = s["pending"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| Some((p[0].as_u64()? as usize, p[1].as_u64()?)))
                        .collect()
                })
                .unwrap_or_default();
            b.streams.insert(
                g("id")?,
                Stream {
                    current: g("current")? as usize,
                    current_stamp: g("current_stamp")?,
                    pending,
                },
            );
        }
        Ok(b)
    }
}
