//! Health that tells the truth: the learner thread beats a [`Heartbeat`] at every turn
//! of its loop (at least every 200 ms when idle); [`watch`] turns the standard
//! `grpc.health.v1` status to NOT_SERVING while the thread is stopped or has not beaten
//! for `stall_after`, and back when it beats again, counting the stalls. It also notices
//! when every train actor has been gone (no open ingest stream) for `actors_gone_after`,
//! having had one before: the run cannot go on by itself then, and says so.
//!
//! The counters land in `status.json` (`stalls`, `stalled`, `actors_gone`), written by
//! the learner thread, so a stall shows there once the thread is back; health and the
//! log show it at once.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iqrl_common::proto::learner_server::LearnerServer;
use tonic_health::server::HealthReporter;

use super::grpc::LearnerService;

/// What the learner thread and the handlers report, and the watcher reads.
#[derive(Debug)]
pub struct Heartbeat {
    start: Instant,
    /// Milliseconds after `start` of the thread's last beat.
    last_beat_ms: AtomicU64,
    /// The thread has ended (finished or failed).
    stopped: AtomicBool,
    /// Times the thread was seen stalled.
    stalls: AtomicU64,
    stalled: AtomicBool,
    /// Open ingest streams of train actors, and whether there ever was one.
    train_streams: AtomicU64,
    had_train_stream: AtomicBool,
    actors_gone: AtomicBool,
}

impl Default for Heartbeat {
    fn default() -> Self {
        Self {
            start: Instant::now(),
            last_beat_ms: AtomicU64::new(0),
            stopped: AtomicBool::new(false),
            stalls: AtomicU64::new(0),
            stalled: AtomicBool::new(false),
            train_streams: AtomicU64::new(0),
            had_train_stream: AtomicBool::new(false),
            actors_gone: AtomicBool::new(false),
        }
    }
}

/// Marks the heartbeat stopped when dropped (the learner thread holds it).
pub struct StopOnDrop(pub Arc<Heartbeat>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.stop();
    }
}

/// Counts one open ingest stream for as long as it lives.
pub struct StreamGuard(Arc<Heartbeat>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.train_streams.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Heartbeat {
    /// The learner thread is alive and turning.
    pub fn beat(&self) {
        self.last_beat_ms.store(self.start.elapsed().as_millis() as u64, Ordering::SeqCst);
    }

    /// The learner thread has ended.
    pub fn stop(&self) {
        self.stopped.store(true, Ordering::SeqCst);
    }

    /// An ingest stream opened; it counts until the guard is dropped.
    pub fn stream_opened(self: &Arc<Self>) -> StreamGuard {
        self.train_streams.fetch_add(1, Ordering::SeqCst);
        self.had_train_stream.store(true, Ordering::SeqCst);
        StreamGuard(self.clone())
    }

    /// Time since the thread's last beat.
    pub fn since_beat(&self) -> Duration {
        let last = self.last_beat_ms.load(Ordering::SeqCst);
        self.start.elapsed().saturating_sub(Duration::from_millis(last))
    }

    /// Ingest streams of train actors open now.
    pub fn train_streams(&self) -> u64 {
        self.train_streams.load(Ordering::SeqCst)
    }

    /// `(stalls, stalled now, every train actor gone)`, for `status.json`.
    pub fn report(&self) -> (u64, bool, bool) {
        (
            self.stalls.load(Ordering::SeqCst),
            self.stalled.load(Ordering::SeqCst),
            self.actors_gone.load(Ordering::SeqCst),
        )
    }
}

/// Limits the watcher applies.
#[derive(Debug, Clone, Copy)]
pub struct Watch {
    /// NOT_SERVING once the thread has not beaten for this long.
    pub stall_after: Duration,
    /// Say so once no train actor has had a stream open for this long (`None`: never).
    pub actors_gone_after: Option<Duration>,
}

/// Keeps `reporter`'s status of the learner service true to `beat`, checking every
/// 200 ms, until the task is dropped.
pub async fn watch(reporter: HealthReporter, beat: Arc<Heartbeat>, w: Watch) {
    let mut serving = true;
    let mut gone_since: Option<Instant> = None;
    loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let stopped = beat.stopped.load(Ordering::SeqCst);
        let stalled = !stopped && beat.since_beat() > w.stall_after;
        if stalled && !beat.stalled.swap(true, Ordering::SeqCst) {
            beat.stalls.fetch_add(1, Ordering::SeqCst);
            tracing::warn!(
                stalled_s = beat.since_beat().as_secs_f64(),
                "the learner thread is stalled: health is NOT_SERVING"
            );
        }
        if !stalled && beat.stalled.swap(false, Ordering::SeqCst) {
            tracing::info!("the learner thread turns again: health is SERVING");
        }
        let healthy = !stopped && !stalled;
        if healthy != serving {
            serving = healthy;
            if healthy {
                reporter.set_serving::<LearnerServer<LearnerService>>().await;
            } else {
                reporter.set_not_serving::<LearnerServer<LearnerService>>().await;
            }
        }
        let none_open = beat.had_train_stream.load(Ordering::SeqCst)
            && beat.train_streams.load(Ordering::SeqCst) == 0;
        gone_since = if none_open { gone_since.or(Some(Instant::now())) } else { None };
        let gone = match (gone_since, w.actors_gone_after) {
            (Some(t), Some(after)) => t.elapsed() >= after,
            _ => false,
        };
        if gone != beat.actors_gone.swap(gone, Ordering::SeqCst) && gone {
            tracing::warn!(
                gone_s = gone_since.map_or(0.0, |t| t.elapsed().as_secs_f64()),
                "every train actor is gone: nothing more comes in until one reconnects"
            );
        }
    }
}
