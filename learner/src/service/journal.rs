//! The ingest journal: what makes an acknowledgement durable. Every registration and
//! every stored chunk is appended to `CKPT_DIR/journal-<epoch>.bin` and the file is
//! fsynced before the handler answers; a checkpoint covers everything journalled before
//! it and starts the next epoch. After a crash, `--resume` loads the latest checkpoint
//! (epoch `E` in its service state) and replays `journal-E.bin` on top, so the learner
//! holds every chunk it acknowledged, exactly once (resends of those chunks are then
//! dropped by sequence number, as after any reconnect).
//!
//! Record layout: `len: u32 LE | crc32(payload): u32 LE | payload`, where the payload
//! is a tag byte and then either a registration (`eval: u8, num_envs: u32, actor_id:
//! u64, next_seq: u64`, little-endian; `actor_id` is the id that was handed out) or a
//! prost-encoded `TransitionChunk`. A record cut short by a crash (or one whose
//! checksum fails) ends the journal: it was never acknowledged, so it is dropped and the
//! file is truncated there.

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use iqrl_common::proto::TransitionChunk;
use prost::Message;

use crate::error::{LearnerError, Result};

const TAG_REGISTER: u8 = 1;
const TAG_CHUNK: u8 = 2;
/// A record longer than this is corrupt (the largest gRPC message is far smaller).
const MAX_RECORD: usize = 1 << 30;

/// One state change the learner acknowledged.
#[derive(Debug, Clone, PartialEq)]
pub enum Entry {
    /// A registration, with the id it was given.
    Register {
        /// Eval role.
        eval: bool,
        /// Environments it steps.
        num_envs: u32,
        /// The id it registered under (handed out, or the one it had).
        actor_id: u64,
        /// The lowest sequence number it still held.
        next_seq: u64,
    },
    /// A stored chunk.
    Chunk(TransitionChunk),
}

impl Entry {
    fn encode(&self) -> Vec<u8> {
        match self {
            Entry::Register { eval, num_envs, actor_id, next_seq } => {
                let mut p = vec![TAG_REGISTER, u8::from(*eval)];
                p.extend_from_slice(&num_envs.to_le_bytes());
                p.extend_from_slice(&actor_id.to_le_bytes());
                p.extend_from_slice(&next_seq.to_le_bytes());
                p
            }
            Entry::Chunk(c) => {
                let mut p = Vec::with_capacity(1 + c.encoded_len());
                p.push(TAG_CHUNK);
                c.encode(&mut p).expect("a Vec grows");
                p
            }
        }
    }

    fn decode(p: &[u8]) -> Option<Self> {
        match *p.first()? {
            TAG_REGISTER if p.len() == 22 => Some(Entry::Register {
                eval: p[1] != 0,
                num_envs: u32::from_le_bytes(p[2..6].try_into().ok()?),
                actor_id: u64::from_le_bytes(p[6..14].try_into().ok()?),
                next_seq: u64::from_le_bytes(p[14..22].try_into().ok()?),
            }),
            TAG_CHUNK => TransitionChunk::decode(&p[1..]).ok().map(Entry::Chunk),
            _ => None,
        }
    }
}

/// The open journal of the current epoch.
pub struct Journal {
    dir: PathBuf,
    epoch: u64,
    file: File,
    /// Records appended since the last [`Self::commit`].
    pending: Vec<u8>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io { path: path.display().to_string(), source }
}

/// The journal file of `epoch` under `dir`.
pub fn path(dir: &Path, epoch: u64) -> PathBuf {
    dir.join(format!("journal-{epoch:06}.bin"))
}

impl Journal {
    /// Opens the journal of `epoch` under `dir`: returns it with the entries it already
    /// holds (to be replayed), having cut off a torn last record and removed the
    /// journals of other epochs (older ones are covered by the checkpoint; a newer one
    /// cannot hold anything the checkpoint lacks and would be replaced anyway).
    pub fn open(dir: &Path, epoch: u64) -> Result<(Self, Vec<Entry>)> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        let p = path(dir, epoch);
        let mut bytes = Vec::new();
        if p.exists() {
            File::open(&p).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io(&p))?;
        }
        let (entries, good) = parse(&bytes);
        if good < bytes.len() {
            tracing::warn!(
                journal = %p.display(),
                dropped_bytes = bytes.len() - good,
                "the journal ends in a record cut short by a crash (never acknowledged): dropping it"
            );
        }
        let file = OpenOptions::new().create(true).append(true).open(&p).map_err(io(&p))?;
        file.set_len(good as u64).map_err(io(&p))?;
        file.sync_all().map_err(io(&p))?;
        remove_others(dir, epoch)?;
        Ok((Self { dir: dir.to_path_buf(), epoch, file, pending: Vec::new() }, entries))
    }

    /// The epoch being written.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Adds `entry`; it is durable after the next [`Self::commit`].
    pub fn append(&mut self, entry: &Entry) {
        let payload = entry.encode();
        self.pending.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        self.pending.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        self.pending.extend_from_slice(&payload);
    }

    /// Writes what was appended and waits until it is on disk.
    pub fn commit(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let p = path(&self.dir, self.epoch);
        self.file.write_all(&self.pending).map_err(io(&p))?;
        self.file.sync_data().map_err(io(&p))?;
        self.pending.clear();
        Ok(())
    }

    /// Starts `epoch` after a checkpoint that covers everything so far (appended but
    /// uncommitted entries included, which the checkpoint holds): a fresh file, and the
    /// older ones removed.
    pub fn rotate(&mut self, epoch: u64) -> Result<()> {
        self.pending.clear();
        let p = path(&self.dir, epoch);
        let file = File::create(&p).map_err(io(&p))?;
        file.sync_all().map_err(io(&p))?;
        File::open(&self.dir).and_then(|d| d.sync_all()).map_err(io(&self.dir))?;
        self.file = file;
        self.epoch = epoch;
        remove_others(&self.dir, epoch)
    }
}

/// The entries of `bytes` up to the first incomplete or corrupt record, and where that
/// record starts.
fn parse(bytes: &[u8]) -> (Vec<Entry>, usize) {
    let mut entries = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= 8 {
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4 bytes"));
        if len > MAX_RECORD || bytes.len() - at - 8 < len {
            break;
        }
        let payload = &bytes[at + 8..at + 8 + len];
        if crc32fast::hash(payload) != crc {
            break;
        }
        let Some(e) = Entry::decode(payload) else { break };
        entries.push(e);
        at += 8 + len;
    }
    (entries, at)
}

fn remove_others(dir: &Path, keep: u64) -> Result<()> {
    let keep_name = path(dir, keep);
    for e in fs::read_dir(dir).map_err(io(dir))? {
        let p = e.map_err(io(dir))?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name.starts_with("journal-") && name.ends_with(".bin") && p != keep_name {
            fs::remove_file(&p).map_err(io(&p))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use iqrl_common::proto::EnvSegment;

    fn chunk(seq: u64) -> TransitionChunk {
        TransitionChunk {
            actor_id: 3,
            seq,
            segments: vec![EnvSegment {
                env_index: 1,
                rewards: vec![0.5, 1.0],
                ..Default::default()
            }],
            ..Default::default()
        }
    }

    #[test]
    fn entries_survive_reopening_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let reg = Entry::Register { eval: false, num_envs: 2, actor_id: 3, next_seq: 0 };
        {
            let (mut j, old) = Journal::open(dir.path(), 4).unwrap();
            assert!(old.is_empty());
            j.append(&reg);
            j.append(&Entry::Chunk(chunk(0)));
            j.commit().unwrap();
            j.append(&Entry::Chunk(chunk(1)));
            j.commit().unwrap();
            j.append(&Entry::Chunk(chunk(2))); // never committed: not acknowledged
        }
        let p = path(dir.path(), 4);
        let full = fs::read(&p).unwrap();
        // A crash in the middle of writing the third record's bytes.
        let mut torn = full.clone();
        torn.extend_from_slice(&full[full.len() - 10..]);
        fs::write(&p, &torn).unwrap();
        let (mut j, got) = Journal::open(dir.path(), 4).unwrap();
        assert_eq!(got, vec![reg.clone(), Entry::Chunk(chunk(0)), Entry::Chunk(chunk(1))]);
        assert_eq!(fs::read(&p).unwrap(), full, "the torn record is cut off");
        // A flipped bit ends the journal at that record.
        let mut bad = full.clone();
        let n = bad.len();
        bad[n - 1] ^= 1;
        j.commit().unwrap();
        drop(j);
        fs::write(&p, &bad).unwrap();
        let (_, got) = Journal::open(dir.path(), 4).unwrap();
        assert_eq!(got, vec![reg, Entry::Chunk(chunk(0))]);
    }

    #[test]
    fn rotation_starts_empty_and_removes_older_epochs() {
        let dir = tempfile::tempdir().unwrap();
        let (mut j, _) = Journal::open(dir.path(), 0).unwrap();
        j.append(&Entry::Chunk(chunk(0)));
        j.commit().unwrap();
        j.append(&Entry::Chunk(chunk(1)));
        j.rotate(1).unwrap();
        assert!(!path(dir.path(), 0).exists());
        j.commit().unwrap();
        assert_eq!(fs::read(path(dir.path(), 1)).unwrap().len(), 0, "covered by the checkpoint");
        j.append(&Entry::Chunk(chunk(2)));
        j.commit().unwrap();
        drop(j);
        // Resuming from the checkpoint of epoch 1 replays only what came after it.
        let (_, got) = Journal::open(dir.path(), 1).unwrap();
        assert_eq!(got, vec![Entry::Chunk(chunk(2))]);
    }
}
