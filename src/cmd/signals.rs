//! SIGINT and SIGTERM, with their handlers installed when asked for rather than when a
//! future is first polled. A supervisor (Slurm, Kubernetes, `deploy/bin/learner-start`)
//! may send SIGTERM as soon as the learner has published its address; a handler installed
//! later would leave that signal to the default action, which kills the process without
//! its final checkpoint (exit 143).

#[cfg(feature = "python")]
use std::sync::{
    atomic::{AtomicBool, AtomicUsize, Ordering},
    Arc,
};
use tokio::signal::unix::{signal, Signal, SignalKind};

/// Both stop signals, caught from the moment [`StopSignals::install`] returns.
pub struct StopSignals {
    interrupt: Signal,
    terminate: Signal,
}

impl StopSignals {
    /// Installs the handlers; must run inside a tokio runtime with I/O enabled.
    pub fn install() -> std::io::Result<Self> {
        Ok(Self {
            interrupt: signal(SignalKind::interrupt())?,
            terminate: signal(SignalKind::terminate())?,
        })
    }

    /// Resolves on the next SIGINT or SIGTERM, with its name.
    pub async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.interrupt.recv() => "SIGINT",
            _ = self.terminate.recv() => "SIGTERM",
        }
    }
}

/// Sets `stop` on SIGINT or SIGTERM, from a thread of its own; returns once the handlers
/// are installed, so a signal sent after this call is never fatal. For the commands that
/// step environments on their own thread (`actor`, `local`); later signals are ignored.
#[cfg(feature = "python")]
pub fn watch(stop: Arc<AtomicBool>) -> std::io::Result<()> {
    watch_each(move |n, _| {
        if n == 1 {
            stop.store(true, Ordering::SeqCst);
        }
    })
}

/// [`watch`], and a second SIGINT or SIGTERM ends the process at once (exit status 128
/// plus the signal's number), for `train`, whose graceful stop waits for an episode end
/// that may be minutes away: Ctrl-C twice does not wait.
#[cfg(feature = "python")]
pub fn watch_twice(stop: Arc<AtomicBool>) -> std::io::Result<()> {
    watch_each(move |n, name| match n {
        1 => stop.store(true, Ordering::SeqCst),
        2 => {
            let code = if name == "SIGINT" { 128 + libc::SIGINT } else { 128 + libc::SIGTERM };
            tracing::warn!(
                signal = name,
                "a second stop signal: exiting now, without a checkpoint"
            );
            eprintln!("{name} again: exiting now; the latest checkpoint is the one before");
            std::process::exit(code);
        }
        _ => {}
    })
}

/// Counts SIGINTs and SIGTERMs into `count`, for a command that acts on each (`sweep`).
#[cfg(feature = "python")]
pub fn watch_count(count: Arc<AtomicUsize>) -> std::io::Result<()> {
    watch_each(move |_, _| {
        count.fetch_add(1, Ordering::SeqCst);
    })
}

/// Calls `on_signal(n, name)` for the n-th SIGINT or SIGTERM (from 1), from a thread of
/// its own; returns once the handlers are installed.
#[cfg(feature = "python")]
fn watch_each(
    mut on_signal: impl FnMut(usize, &'static str) + Send + 'static,
) -> std::io::Result<()> {
    let (ready, installed) = std::sync::mpsc::channel();
    std::thread::Builder::new().name("stop-signals".into()).spawn(move || {
        let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
            Ok(rt) => rt,
            Err(e) => return ready.send(Err(e)).unwrap_or(()),
        };
        let mut signals = match rt.block_on(async { StopSignals::install() }) {
            Ok(s) => s,
            Err(e) => return ready.send(Err(e)).unwrap_or(()),
        };
        let _ = ready.send(Ok(()));
        for n in 1.. {
            let name = rt.block_on(signals.recv());
            if n == 1 {
                tracing::info!(signal = name, "stopping");
            }
            on_signal(n, name);
        }
    })?;
    installed.recv().map_err(|_| std::io::Error::other("the signal thread ended early"))?
}
