//! Retrying: the capped exponential [`Backoff`] and [`retry`], the one loop that every
//! client call which must reach the learner (hello, registration, evaluation reports)
//! runs its attempts in.

use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tonic::{Code, Status};

use crate::error::{ActorError, Result};

/// Capped exponential backoff: 100 ms, 200 ms, ... up to `max`, with jitter.
#[derive(Debug, Clone)]
pub struct Backoff {
    next: Duration,
    initial: Duration,
    max: Duration,
}

impl Backoff {
    /// Starts at `initial`, doubles, never above `max`.
    pub fn new(initial: Duration, max: Duration) -> Self {
        Self { next: initial, initial, max }
    }

    /// The backoff of every reconnect to the learner: 0.1 s doubling to 5 s.
    pub fn to_learner() -> Self {
        Self::new(Duration::from_millis(100), Duration::from_secs(5))
    }

    /// The delay before the next attempt (and doubles the one after).
    pub fn delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        // Up to 25% jitter so actors that lost the learner together do not return in step.
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|t| t.subsec_nanos())
            .unwrap_or(0);
        d + d.mul_f64((nanos % 1000) as f64 / 4000.0)
    }

    /// After a success.
    pub fn reset(&mut self) {
        self.next = self.initial;
    }

    /// The delay the next [`Self::delay`] starts from (before jitter).
    pub fn next_base(&self) -> Duration {
        self.next
    }
}

/// Whether retrying cannot help: the learner refused what was sent (a malformed or
/// oversized request: OUT_OF_RANGE is tonic's code for a message over the size
/// limit; a wrong secret or token), as opposed to not answering or
/// shutting down (UNAVAILABLE), which a resend after a reconnect may get past.
pub fn is_permanent(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::InvalidArgument
            | Code::FailedPrecondition
            | Code::Unauthenticated
            | Code::PermissionDenied
            | Code::ResourceExhausted
            | Code::OutOfRange
            | Code::Unimplemented
    )
}

/// A refusal as the actor reports it.
pub fn status_text(s: &Status) -> String {
    format!("the learner refused: {:?}: {}", s.code(), s.message())
}

/// Why one attempt failed.
#[derive(Debug)]
pub enum Failure {
    /// Retrying cannot help (a refusal, see [`is_permanent`]).
    Permanent(String),
    /// The learner could not be reached or did not answer; try again.
    Transient(String),
}

impl From<Status> for Failure {
    fn from(s: Status) -> Self {
        if is_permanent(&s) {
            Failure::Permanent(status_text(&s))
        } else {
            Failure::Transient(status_text(&s))
        }
    }
}

impl From<ActorError> for Failure {
    /// Connection errors: the learner may come (back) later.
    fn from(e: ActorError) -> Self {
        Failure::Transient(e.to_string())
    }
}

/// Runs `attempt` until it succeeds, fails permanently, `stop` is set, or `give_up_after`
/// has passed since the first attempt; waits with [`Backoff::to_learner`] between
/// attempts and logs each failure. `url` names the learner in the final error.
pub async fn retry<T, F, Fut>(
    url: &str,
    give_up_after: Duration,
    stop: &AtomicBool,
    mut attempt: F,
) -> Result<T>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = std::result::Result<T, Failure>>,
{
    let mut backoff = Backoff::to_learner();
    let start = Instant::now();
    loop {
        let err = match attempt().await {
            Ok(v) => return Ok(v),
            Err(Failure::Permanent(why)) => return Err(ActorError::Net(why)),
            Err(Failure::Transient(why)) => why,
        };
        if start.elapsed() > give_up_after {
            return Err(ActorError::Net(format!(
                "no learner at {url} for {give_up_after:?}: {err}"
            )));
        }
        if stop.load(Ordering::SeqCst) {
            return Err(ActorError::Net(format!("stopped while retrying: {err}")));
        }
        let d = backoff.delay();
        tracing::info!(error = %err, retry_in_ms = d.as_millis() as u64, "learner not reachable");
        tokio::time::sleep(d).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_caps() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_secs(1));
        let ds: Vec<Duration> = (0..6).map(|_| b.delay()).collect();
        for (d, base) in ds.iter().zip([100u64, 200, 400, 800, 1000, 1000]) {
            let base = Duration::from_millis(base);
            assert!(*d >= base && *d <= base.mul_f64(1.25), "{d:?} vs {base:?}");
        }
        b.reset();
        assert!(b.delay() < Duration::from_millis(130));
    }

    #[test]
    fn refusals_are_permanent_and_unavailability_is_not() {
        for code in [
            Code::InvalidArgument,
            Code::FailedPrecondition,
            Code::PermissionDenied,
            Code::ResourceExhausted,
            Code::OutOfRange,
            Code::Unauthenticated,
        ] {
            assert!(is_permanent(&Status::new(code, "")), "{code:?}");
        }
        for code in [Code::Unavailable, Code::Internal, Code::Cancelled, Code::DeadlineExceeded] {
            assert!(!is_permanent(&Status::new(code, "")), "{code:?}");
        }
    }

    #[test]
    fn retry_stops_at_a_refusal_and_gives_up_after_the_deadline() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let stop = AtomicBool::new(false);
        let mut tries = 0;
        let r: Result<()> = rt.block_on(retry("u", Duration::from_secs(60), &stop, || {
            tries += 1;
            let n = tries;
            async move {
                if n < 3 {
                    Err(Failure::Transient("down".into()))
                } else {
                    Err(Status::invalid_argument("obs_dim: wrong").into())
                }
            }
        }));
        assert_eq!(tries, 3, "two transient failures retried, the refusal not");
        assert!(r.unwrap_err().to_string().contains("InvalidArgument"));
        let r: Result<()> = rt.block_on(retry("http://x", Duration::ZERO, &stop, || async {
            Err(Failure::Transient("connection refused".into()))
        }));
        let e = r.unwrap_err().to_string();
        assert!(e.contains("no learner at http://x") && e.contains("refused"), "{e}");
    }
}
