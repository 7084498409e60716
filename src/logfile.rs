//! The run's log file: every tracing event also goes, without colours, to the file
//! that a command names once it knows its run directory (`RUN_DIR/logs/<name>.log`).
//! Before [`attach`] (and in commands that never call it) the file sink drops events.

// The learner-only build (`--no-default-features`) compiles this module without the
// parts that step dm_control.
#![cfg_attr(not(feature = "python"), allow(unused_imports, dead_code))]

use std::io::Write;
use std::path::Path;
use std::sync::{Mutex, OnceLock};

static FILE: OnceLock<Mutex<std::fs::File>> = OnceLock::new();

/// Sends this process's log events to `path` as well (appending). Once per process.
pub fn attach(path: &Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| anyhow::anyhow!("log file {}: {e}", path.display()))?;
    FILE.set(Mutex::new(f)).map_err(|_| anyhow::anyhow!("a log file is already attached"))
}

/// The tracing writer of the file sink.
pub fn writer() -> FileSink {
    FileSink
}

/// Writes to the attached file, or nowhere.
pub struct FileSink;

impl Write for FileSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match FILE.get() {
            Some(f) => f.lock().unwrap_or_else(|p| p.into_inner()).write(buf),
            None => Ok(buf.len()),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match FILE.get() {
            Some(f) => f.lock().unwrap_or_else(|p| p.into_inner()).flush(),
            None => Ok(()),
        }
    }
}
