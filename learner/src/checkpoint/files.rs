//! The checkpoint folder as a whole: unique names, the `latest` pointer, retention,
//! leftovers of a killed writer, and when the next checkpoint is due.
//!
//! Order of a save (see [`super::save`]): write `.tmp-…`, rename it to a name that no
//! folder has ([`install`]), replace `latest` ([`point_latest`]), then prune
//! ([`retain`]). Nothing is removed before `latest` names its replacement, and retention
//! never touches what `latest` names, so a crash anywhere leaves `latest` naming a whole
//! checkpoint. Folders are removed by renaming them to `.tmp-…` first, so a crash during
//! a removal leaves a temporary folder (cleaned at the next start), never half a
//! checkpoint under a checkpoint's name.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{io, sync_dir, write_synced};
use crate::error::Result;

/// Prefix of every temporary entry of a checkpoint folder.
const TMP_PREFIX: &str = ".tmp-";
/// The temporary file `latest` is written to before its rename.
const LATEST_TMP: &str = ".latest.tmp";

/// One checkpoint folder, `ckpt-<updates>` or `ckpt-<updates>-<serial>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    /// The folder.
    pub path: PathBuf,
    /// Updates of the agent it holds.
    pub updates: u64,
    /// 1 for `ckpt-<updates>`, n for `ckpt-<updates>-<n>` (written later).
    pub serial: u64,
}

/// `(updates, serial)` of a checkpoint folder name.
fn parse(name: &str) -> Option<(u64, u64)> {
    let rest = name.strip_prefix("ckpt-")?;
    let (u, serial) = match rest.split_once('-') {
        Some((u, n)) => (u, n.parse::<u64>().ok().filter(|&n| n >= 2)?),
        None => (rest, 1),
    };
    if u.len() != 10 || !u.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((u.parse().ok()?, serial))
}

fn name_of(updates: u64, serial: u64) -> String {
    match serial {
        1 => format!("ckpt-{updates:010}"),
        n => format!("ckpt-{updates:010}-{n}"),
    }
}

/// Every checkpoint folder under `dir` (complete or not), oldest first: in the order
/// written, since a run's update count never goes back.
fn folders(dir: &Path) -> Result<Vec<Entry>> {
    let mut out = Vec::new();
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(io(dir)(e)),
    };
    for e in rd {
        let e = e.map_err(io(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some((updates, serial)) = parse(&name) {
            out.push(Entry { path: e.path(), updates, serial });
        }
    }
    out.sort_by_key(|e| (e.updates, e.serial));
    Ok(out)
}

/// The complete checkpoints under `dir` (those with a `state.json`), oldest first.
pub fn list(dir: &Path) -> Result<Vec<Entry>> {
    Ok(folders(dir)?.into_iter().filter(|e| e.path.join("state.json").is_file()).collect())
}

/// Renames the finished temporary folder `tmp` to a checkpoint name for `updates` that
/// no folder under `dir` has (the next serial after the highest at that update count).
pub(super) fn install(dir: &Path, tmp: &Path, updates: u64) -> Result<PathBuf> {
    let serial = folders(dir)?
        .iter()
        .filter(|e| e.updates == updates)
        .map(|e| e.serial)
        .max()
        .map_or(1, |s| s + 1);
    let fin = dir.join(name_of(updates, serial));
    fs::rename(tmp, &fin).map_err(io(&fin))?;
    Ok(fin)
}

/// Makes `dir/latest` name the checkpoint folder `fin` (by an atomic rename).
pub(super) fn point_latest(dir: &Path, fin: &Path) -> Result<()> {
    let name = fin.file_name().expect("a checkpoint folder has a name").to_string_lossy();
    let latest_tmp = dir.join(LATEST_TMP);
    write_synced(&latest_tmp, name.as_bytes())?;
    fs::rename(&latest_tmp, dir.join("latest")).map_err(io(dir))?;
    sync_dir(dir)
}

/// The checkpoint `dir/latest` names, if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    let p = dir.join("latest");
    if !p.exists() {
        return Ok(None);
    }
    let name = fs::read_to_string(&p).map_err(io(&p))?;
    Ok(Some(dir.join(name.trim())))
}

/// Keeps the newest `keep` complete checkpoints (0: all) and removes `replay.bin` from
/// every one but the newest; what `latest` names is left whole either way.
pub(super) fn retain(dir: &Path, keep: usize) -> Result<()> {
    let named = latest(dir)?;
    let all = list(dir)?;
    let Some(newest) = all.last().map(|e| e.path.clone()) else { return Ok(()) };
    let drop_before = if keep == 0 { 0 } else { all.len().saturating_sub(keep) };
    for (i, e) in all.iter().enumerate() {
        if Some(&e.path) == named.as_ref() || e.path == newest {
            continue;
        }
        if i < drop_before {
            let trash = dir.join(format!(
                "{TMP_PREFIX}removing-{}",
                e.path.file_name().expect("named").to_string_lossy()
            ));
            fs::rename(&e.path, &trash).map_err(io(&e.path))?;
            fs::remove_dir_all(&trash).map_err(io(&trash))?;
            tracing::debug!(checkpoint = %e.path.display(), "older checkpoint removed");
        } else {
            let replay = e.path.join("replay.bin");
            if replay.exists() {
                fs::remove_file(&replay).map_err(io(&replay))?;
            }
        }
    }
    Ok(())
}

/// Removes what a killed writer left in `dir` (`.tmp-*` folders, `.latest.tmp`), never a
/// checkpoint; returns how many entries went. Call it before a run writes there.
pub fn remove_stale_temporaries(dir: &Path) -> Result<usize> {
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io(dir)(e)),
    };
    let mut n = 0;
    for e in rd {
        let e = e.map_err(io(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if !(name.starts_with(TMP_PREFIX) || name == LATEST_TMP) {
            continue;
        }
        let p = e.path();
        let kind = e.file_type().map_err(io(&p))?;
        if kind.is_dir() { fs::remove_dir_all(&p) } else { fs::remove_file(&p) }.map_err(io(&p))?;
        tracing::info!(path = %p.display(), "removed a temporary a killed checkpoint left");
        n += 1;
    }
    Ok(n)
}

/// When the next checkpoint is due: every `every_episodes` training episodes and every
/// `every` of wall time (each off when zero), counted from the last checkpoint. Only
/// asked at episode ends, where a checkpoint is consistent.
#[derive(Debug, Clone)]
pub struct Cadence {
    every_episodes: u64,
    every: Option<Duration>,
    last_episodes: u64,
    last_at: Instant,
}

impl Cadence {
    /// `train.checkpoint_every_episodes` and `train.checkpoint_every_minutes`, counting
    /// from `episodes` done (those of a resumed checkpoint) and now.
    pub fn new(every_episodes: u64, every_minutes: f64, episodes: u64) -> Self {
        Self {
            every_episodes,
            every: (every_minutes > 0.0).then(|| Duration::from_secs_f64(every_minutes * 60.0)),
            last_episodes: episodes,
            last_at: Instant::now(),
        }
    }

    /// Whether a checkpoint is due with `episodes` done at `now`.
    pub fn due(&self, episodes: u64, now: Instant) -> bool {
        let by_episodes =
            self.every_episodes > 0 && episodes >= self.last_episodes + self.every_episodes;
        let by_time = self.every.is_some_and(|d| now.duration_since(self.last_at) >= d);
        by_episodes || by_time
    }

    /// A checkpoint was written with `episodes` done.
    pub fn mark(&mut self, episodes: u64) {
        self.last_episodes = episodes;
        self.last_at = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_order_by_updates_then_serial() {
        assert_eq!(parse(&name_of(0, 1)), Some((0, 1)));
        assert_eq!(parse(&name_of(42, 3)), Some((42, 3)));
        assert_eq!(parse("ckpt-0000000042-1"), None, "serial 1 has no suffix");
        assert_eq!(parse("ckpt-42"), None);
        assert_eq!(parse(".tmp-ckpt-0000000001-77"), None);
        let tmp = tempfile::tempdir().unwrap();
        for n in ["ckpt-0000000010", "ckpt-0000000000-2", "ckpt-0000000000", "ckpt-0000000000-10"] {
            fs::create_dir(tmp.path().join(n)).unwrap();
        }
        let order: Vec<(u64, u64)> =
            folders(tmp.path()).unwrap().iter().map(|e| (e.updates, e.serial)).collect();
        assert_eq!(order, [(0, 1), (0, 2), (0, 10), (10, 1)]);
    }

    /// A finished temporary folder as `save` leaves it before [`install`], holding `tag`.
    fn written(dir: &Path, tag: &str) -> PathBuf {
        let tmp = dir.join(format!("{TMP_PREFIX}ckpt-{tag}"));
        fs::create_dir_all(&tmp).unwrap();
        fs::write(tmp.join("state.json"), tag).unwrap();
        fs::write(tmp.join("replay.bin"), tag).unwrap();
        tmp
    }

    /// What `latest` names, if that is a whole checkpoint.
    fn named_by_latest(dir: &Path) -> Option<String> {
        fs::read_to_string(latest(dir).unwrap()?.join("state.json")).ok()
    }

    /// The order `save` used to commit in: the name from the update count alone, and a
    /// folder of that name removed before the new one was renamed there. `crash` stops it
    /// after the removal, as a kill there would.
    fn old_commit(dir: &Path, tmp: &Path, updates: u64, crash: bool) {
        let fin = dir.join(format!("ckpt-{updates:010}"));
        if fin.exists() {
            fs::remove_dir_all(&fin).unwrap();
        }
        if crash {
            return;
        }
        fs::rename(tmp, &fin).unwrap();
        point_latest(dir, &fin).unwrap();
    }

    #[test]
    fn the_old_commit_order_loses_the_checkpoint_latest_names_when_killed() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        old_commit(dir, &written(dir, "first"), 0, false);
        assert_eq!(named_by_latest(dir).as_deref(), Some("first"));
        // Before learning starts every checkpoint has updates = 0: the same name.
        old_commit(dir, &written(dir, "second"), 0, true);
        assert_eq!(named_by_latest(dir), None, "latest names a folder that is gone");
    }

    #[test]
    fn a_kill_at_any_step_of_a_commit_leaves_latest_naming_a_whole_checkpoint() {
        // Each prefix of the steps `save` runs after writing its temporary folder.
        for crash_after in 0..=3 {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path();
            for (i, tag) in ["first", "second"].iter().enumerate() {
                let t = written(dir, tag);
                let fin = install(dir, &t, 0).unwrap();
                point_latest(dir, &fin).unwrap();
                retain(dir, 1).unwrap();
                assert_eq!(named_by_latest(dir).as_deref(), Some(*tag), "checkpoint {i}");
            }
            let t = written(dir, "third");
            let steps_done = (|| {
                if crash_after == 0 {
                    return 0;
                }
                let fin = install(dir, &t, 0).unwrap();
                if crash_after == 1 {
                    return 1;
                }
                point_latest(dir, &fin).unwrap();
                if crash_after == 2 {
                    return 2;
                }
                retain(dir, 1).unwrap();
                3
            })();
            let want = if steps_done >= 2 { "third" } else { "second" };
            assert_eq!(named_by_latest(dir).as_deref(), Some(want), "killed after {steps_done}");
            // The next start cleans the temporaries and keeps every checkpoint.
            let before = list(dir).unwrap();
            remove_stale_temporaries(dir).unwrap();
            assert_eq!(list(dir).unwrap(), before);
            assert!(!dir.join(format!("{TMP_PREFIX}ckpt-third")).exists());
            assert_eq!(named_by_latest(dir).as_deref(), Some(want));
            // And its next checkpoint takes a fresh name again.
            let fin = install(dir, &written(dir, "fourth"), 0).unwrap();
            point_latest(dir, &fin).unwrap();
            retain(dir, 1).unwrap();
            assert_eq!(named_by_latest(dir).as_deref(), Some("fourth"));
            assert_eq!(list(dir).unwrap().len(), 1, "keep = 1");
        }
    }

    #[test]
    fn retention_keeps_the_newest_k_and_the_replay_in_the_newest_only() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        for (updates, tag) in [(0, "a"), (0, "b"), (5, "c"), (9, "d")] {
            let fin = install(dir, &written(dir, tag), updates).unwrap();
            point_latest(dir, &fin).unwrap();
            retain(dir, 3).unwrap();
        }
        let kept: Vec<String> = list(dir)
            .unwrap()
            .iter()
            .map(|e| e.path.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(kept, ["ckpt-0000000000-2", "ckpt-0000000005", "ckpt-0000000009"]);
        let replays: Vec<bool> =
            list(dir).unwrap().iter().map(|e| e.path.join("replay.bin").exists()).collect();
        assert_eq!(replays, [false, false, true]);
        // What latest names is never removed, even when it is not the newest.
        point_latest(dir, &dir.join("ckpt-0000000000-2")).unwrap();
        retain(dir, 1).unwrap();
        assert_eq!(list(dir).unwrap().len(), 2);
        assert_eq!(named_by_latest(dir).as_deref(), Some("b"));
        // keep = 0 keeps all; the replay still only in the newest.
        let fin = install(dir, &written(dir, "e"), 12).unwrap();
        point_latest(dir, &fin).unwrap();
        retain(dir, 0).unwrap();
        assert_eq!(list(dir).unwrap().len(), 3);
        assert!(!dir.join("ckpt-0000000009").join("replay.bin").exists());
        assert!(fin.join("replay.bin").exists());
    }

    #[test]
    fn cadence_by_episodes_and_by_time() {
        let mut c = Cadence::new(3, 0.0, 4);
        let now = Instant::now();
        assert!(!c.due(6, now) && c.due(7, now));
        c.mark(7);
        assert!(!c.due(9, now + Duration::from_secs(86_400)), "time is off");
        let c = Cadence::new(0, 0.5, 0);
        assert!(!c.due(1000, Instant::now()), "episodes are off");
        assert!(c.due(0, Instant::now() + Duration::from_secs(30)));
        assert!(!Cadence::new(0, 0.0, 0).due(u64::MAX, now + Duration::from_secs(1 << 30)));
    }
}
