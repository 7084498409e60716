//! The log of what changed in a [`ReplayBuffer`] since its device copy
//! ([`super::DeviceReplay`]) last synced, and the dense list of READY slots that the copy
//! draws window starts from.

use super::{ReplayBuffer, READY};

/// The changes a device mirror has not copied yet, and the list of READY slots that it
/// draws window starts from (uniform over a dense list needs no rejection loop, which a
/// device cannot run without syncing).
#[derive(Debug, Clone, Default)]
pub(super) struct MirrorLog {
    /// The [`DeviceReplay`] this log is kept for (its id); another copy that asks gets a
    /// full copy and the log from then on, so two copies never miss changes silently.
    owner: u64,
    /// Slots whose contents changed (with repeats).
    slots: Vec<u32>,
    /// The READY slots, in no order.
    ready_list: Vec<u32>,
    /// Each held slot's position in `ready_list` (`u32::MAX`: not in it).
    ready_pos: Vec<u32>,
    /// Positions of `ready_list` that changed (with repeats).
    positions: Vec<u32>,
    /// Everything is to be copied (the log outgrew the ring).
    full: bool,
}

impl MirrorLog {
    /// A log that starts now (its owner copies everything once: [`Changes::All`]).
    pub(super) fn from_flags(flags: &[u8], owner: u64) -> Self {
        let ready_pos = vec![u32::MAX; flags.len()];
        let mut log = Self { owner, ready_pos, ..Self::default() };
        for (slot, f) in flags.iter().enumerate() {
            if f & READY != 0 {
                log.ready_pos[slot] = log.ready_list.len() as u32;
                log.ready_list.push(slot as u32);
            }
        }
        log
    }

    /// A changed slot; past `capacity` logged changes a full copy is cheaper.
    pub(super) fn touch(&mut self, slot: usize, capacity: usize) {
        if self.full {
            return;
        }
        self.slots.push(slot as u32);
        if self.slots.len() > capacity {
            self.full = true;
            self.slots.clear();
            self.positions.clear();
        }
    }

    /// The ring grew by one slot (not READY yet).
    pub(super) fn add_slot(&mut self) {
        self.ready_pos.push(u32::MAX);
    }

    /// Bytes its vectors hold.
    pub(super) fn bytes(&self) -> usize {
        (self.ready_list.capacity() + self.ready_pos.capacity()) * 4
            + (self.slots.capacity() + self.positions.capacity()) * 4
    }

    pub(super) fn add_ready(&mut self, slot: usize) {
        let p = self.ready_list.len();
        self.ready_list.push(slot as u32);
        self.ready_pos[slot] = p as u32;
        if !self.full {
            self.positions.push(p as u32);
        }
    }

    /// Swap-removes `slot` from the list (the last entry takes its place).
    pub(super) fn remove_ready(&mut self, slot: usize) {
        let p = self.ready_pos[slot] as usize;
        self.ready_pos[slot] = u32::MAX;
        let last = self.ready_list.pop().expect("a READY slot is listed");
        if last as usize != slot {
            self.ready_list[p] = last;
            self.ready_pos[last as usize] = p as u32;
            if !self.full {
                self.positions.push(p as u32);
            }
        }
    }
}

/// What a device mirror has to copy, from [`ReplayBuffer::take_changes`].
#[derive(Debug)]
pub(crate) enum Changes {
    /// Every held slot and the whole READY list.
    All,
    /// Only these.
    Some {
        /// Changed slots, sorted, without repeats.
        slots: Vec<u32>,
        /// Changed positions of the READY list below its length, sorted.
        positions: Vec<u32>,
    },
}

impl ReplayBuffer {
    /// The changes since the last call by the device copy `owner`; its first call (and
    /// the first after a buffer was read from a file, or another copy asked) asks for a
    /// full copy and starts the log.
    pub(crate) fn take_changes(&mut self, owner: u64) -> Changes {
        let log = match self.mirror.as_mut() {
            Some(log) if log.owner == owner => log,
            _ => {
                self.mirror = Some(MirrorLog::from_flags(&self.flags, owner));
                return Changes::All;
            }
        };
        let mut slots = std::mem::take(&mut log.slots);
        let mut positions = std::mem::take(&mut log.positions);
        if std::mem::take(&mut log.full) {
            return Changes::All;
        }
        slots.sort_unstable();
        slots.dedup();
        let listed = log.ready_list.len() as u32;
        positions.retain(|&p| p < listed);
        positions.sort_unstable();
        positions.dedup();
        Changes::Some { slots, positions }
    }

    /// The READY slots in the order a device mirror lists them (after [`Self::take_changes`]).
    pub(crate) fn ready_list(&self) -> &[u32] {
        self.mirror.as_ref().map_or(&[], |m| &m.ready_list)
    }
}
