//! The progress line of `iqrl train` and `iqrl local`: env steps done/total, last eval
//! return, updates/s, env steps/s, ETA. On a terminal it is one live line on stderr,
//! redrawn at most 5 times a second; otherwise (a pipe, a log file, CI) it is an
//! `info` log line every `log_interval` (30 s by default).

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How the progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgressMode {
    /// A line redrawn in place (`\r`) on stderr.
    Live,
    /// A `tracing` info event every interval.
    Log(Duration),
    /// Nothing (tests, benchmarks).
    Quiet,
}

/// Tracks the run's counters and shows them. Methods take `&self` (a mutex inside) so
/// that one progress can be shared, e.g. updated by a learner's update loop and told the
/// eval return by the thread that receives evaluation reports.
#[derive(Debug)]
pub struct Progress {
    state: Mutex<State>,
}

#[derive(Debug)]
struct State {
    total_env_steps: u64,
    mode: ProgressMode,
    start: Instant,
    /// The counters at the previous display, for the rates.
    prev: Sample,
    /// Rates smoothed over displays (exponential moving average).
    env_rate: Option<f64>,
    update_rate: Option<f64>,
    /// The counters when updates were first seen: the ETA divides what is left by the
    /// average env-step rate since then. Random episodes before it run far faster, and
    /// a synchronous run collects a whole episode between bursts of updates, so a
    /// recent rate would swing between none and several times the real one.
    learning_from: Option<Sample>,
    last_eval: Option<f64>,
    env_steps: u64,
    updates: u64,
    last_shown: Option<Instant>,
    drawn: bool,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    at: Instant,
    env_steps: u64,
    updates: u64,
}

impl Progress {
    /// Live when stderr is a terminal, else a log line every 30 s.
    pub fn new(total_env_steps: u64) -> Self {
        let mode = if std::io::stderr().is_terminal() {
            ProgressMode::Live
        } else {
            ProgressMode::Log(Duration::from_secs(30))
        };
        Self::with_mode(total_env_steps, mode)
    }

    /// With an explicit mode.
    pub fn with_mode(total_env_steps: u64, mode: ProgressMode) -> Self {
        Self { state: Mutex::new(State::new(total_env_steps, mode)) }
    }

    /// Starts counting from these values (a resumed run) so the rates are not inflated.
    pub fn resume_from(&self, env_steps: u64, updates: u64) {
        self.lock().resume_from(env_steps, updates)
    }

    /// Records the mean return of the latest evaluation.
    pub fn set_eval_return(&self, ret: f64) {
        self.lock().last_eval = Some(ret);
    }

    /// Records the current totals (env steps collected, updates done) and shows the
    /// line when it is due.
    pub fn update(&self, env_steps: u64, updates: u64) {
        self.lock().update(env_steps, updates)
    }

    /// Ends the live line (a newline) and logs the final state once.
    pub fn finish(&self) {
        self.lock().finish()
    }

    /// Smoothed environment steps per second (`None` before two samples).
    pub fn env_steps_per_s(&self) -> Option<f64> {
        self.lock().env_rate
    }

    /// Smoothed updates per second (`None` before two samples).
    pub fn updates_per_s(&self) -> Option<f64> {
        self.lock().update_rate
    }

    /// Time since this progress started.
    pub fn elapsed(&self) -> Duration {
        self.lock().start.elapsed()
    }

    /// The text of the line, e.g.
    /// `env 120000/1000000 (12.0%) | eval 512.3 | 210 upd/s | 420 env/s | ETA 34m55s`.
    pub fn line(&self) -> String {
        self.lock().line()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl State {
    fn new(total_env_steps: u64, mode: ProgressMode) -> Self {
        let now = Instant::now();
        Self {
            total_env_steps,
            mode,
            start: now,
            prev: Sample { at: now, env_steps: 0, updates: 0 },
            env_rate: None,
            update_rate: None,
            learning_from: None,
            last_eval: None,
            env_steps: 0,
            updates: 0,
            last_shown: None,
            drawn: false,
        }
    }

    fn resume_from(&mut self, env_steps: u64, updates: u64) {
        self.env_steps = env_steps;
        self.updates = updates;
        self.prev = Sample { at: Instant::now(), env_steps, updates };
        self.learning_from = None;
    }

    fn update(&mut self, env_steps: u64, updates: u64) {
        self.env_steps = env_steps;
        self.updates = updates;
        let now = Instant::now();
        let due = match (self.mode, self.last_shown) {
            (ProgressMode::Quiet, _) => false,
            (_, None) => true,
            (ProgressMode::Live, Some(t)) => now - t >= Duration::from_millis(200),
            (ProgressMode::Log(every), Some(t)) => now - t >= every,
        };
        if due {
            self.refresh_rates(now);
            self.show();
            self.last_shown = Some(now);
        }
    }

    fn finish(&mut self) {
        self.refresh_rates(Instant::now());
        match self.mode {
            ProgressMode::Live => {
                self.show();
                eprintln!();
                self.drawn = false;
            }
            ProgressMode::Log(_) => self.show(),
            ProgressMode::Quiet => {}
        }
    }

    fn line(&self) -> String {
        let pct = if self.total_env_steps > 0 {
            100.0 * self.env_steps as f64 / self.total_env_steps as f64
        } else {
            0.0
        };
        let eval = self.last_eval.map_or("-".into(), |r| format!("{r:.1}"));
        let rate = |r: Option<f64>| r.map_or("-".into(), |r| format!("{r:.0}"));
        let eta = match self.eta_rate() {
            Some(r) if r > 0.0 => {
                let left = self.total_env_steps.saturating_sub(self.env_steps) as f64 / r;
                fmt_duration(left)
            }
            _ => "-".into(),
        };
        format!(
            "env {}/{} ({pct:.1}%) | eval {eval} | {} upd/s | {} env/s | ETA {eta}",
            self.env_steps,
            self.total_env_steps,
            rate(self.update_rate),
            rate(self.env_rate)
        )
    }

    /// Env steps/s for the ETA: the average since learning began once some env steps
    /// have followed it, else the smoothed recent rate.
    fn eta_rate(&self) -> Option<f64> {
        match self.learning_from {
            Some(from) if self.env_steps > from.env_steps => {
                let dt = (self.prev.at - from.at).as_secs_f64();
                (dt > 0.0).then(|| (self.env_steps - from.env_steps) as f64 / dt)
            }
            _ => self.env_rate,
        }
    }

    fn refresh_rates(&mut self, now: Instant) {
        let dt = (now - self.prev.at).as_secs_f64();
        if dt < 1e-3 {
            return;
        }
        let env = self.env_steps.saturating_sub(self.prev.env_steps) as f64 / dt;
        let upd = self.updates.saturating_sub(self.prev.updates) as f64 / dt;
        // Weight the newest interval by its length relative to a 10 s horizon.
        let w = (dt / 10.0).clamp(0.1, 1.0);
        let smooth = |old: Option<f64>, new: f64| Some(old.map_or(new, |o| o + w * (new - o)));
        if self.env_steps > self.prev.env_steps || self.env_rate.is_some() {
            self.env_rate = smooth(self.env_rate, env);
        }
        if self.updates > self.prev.updates || self.update_rate.is_some() {
            self.update_rate = smooth(self.update_rate, upd);
        }
        self.prev = Sample { at: now, env_steps: self.env_steps, updates: self.updates };
        if self.learning_from.is_none() && self.updates > 0 {
            self.learning_from = Some(self.prev);
        }
    }

    fn show(&mut self) {
        match self.mode {
            ProgressMode::Live => {
                let mut err = std::io::stderr().lock();
                // \r, clear to end of line, then the line; no newline so it is redrawn.
                let _ = write!(err, "\r\x1b[2K{}", self.line());
                let _ = err.flush();
                self.drawn = true;
            }
            ProgressMode::Log(_) => {
                tracing::info!(
                    env_steps = self.env_steps,
                    total = self.total_env_steps,
                    eval_return = self.last_eval,
                    updates_per_s = self.update_rate,
                    env_steps_per_s = self.env_rate,
                    "progress: {}",
                    self.line()
                );
            }
            ProgressMode::Quiet => {}
        }
    }
}

impl Drop for State {
    fn drop(&mut self) {
        if self.drawn {
            eprintln!();
        }
    }
}

/// `1h02m`, `34m55s`, `12s`.
fn fmt_duration(secs: f64) -> String {
    let s = secs.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_shows_counts_rates_and_eta() {
        let p = Progress::with_mode(1000, ProgressMode::Quiet);
        assert_eq!(p.line(), "env 0/1000 (0.0%) | eval - | - upd/s | - env/s | ETA -");
        std::thread::sleep(Duration::from_millis(50));
        p.update(500, 250);
        p.lock().refresh_rates(Instant::now());
        p.set_eval_return(123.45);
        let line = p.line();
        assert!(line.starts_with("env 500/1000 (50.0%) | eval 123.5 | "), "{line}");
        let env = p.env_steps_per_s().unwrap();
        let upd = p.updates_per_s().unwrap();
        assert!(env > 0.0 && (env / upd - 2.0).abs() < 1e-6, "{env} {upd}");
        assert!(!line.ends_with("ETA -"), "{line}");
    }

    #[test]
    fn a_resumed_run_counts_rates_from_its_restored_counts() {
        let p = Progress::with_mode(100_000, ProgressMode::Quiet);
        let t0 = Instant::now();
        let mut s = p.lock();
        s.resume_from(36_000, 13_000);
        s.prev.at = t0;
        s.env_steps = 36_600;
        s.updates = 13_300;
        s.refresh_rates(t0 + Duration::from_secs(30));
        let (upd, env) = (s.update_rate.unwrap(), s.env_rate.unwrap());
        // 300 updates and 600 env steps in 30 s, not 13,300 since the process began.
        assert!((upd - 10.0).abs() < 1e-9 && (env - 20.0).abs() < 1e-9, "{upd} {env}");
        s.env_steps = 37_200;
        s.updates = 13_600;
        s.refresh_rates(t0 + Duration::from_secs(60));
        // 62,800 env steps left at 20 per s.
        assert!(s.line().ends_with("ETA 52m20s"), "{}", s.line());
    }

    #[test]
    fn eta_uses_the_average_rate_since_learning_began() {
        let p = Progress::with_mode(100_000, ProgressMode::Quiet);
        let t0 = Instant::now();
        let mut s = p.lock();
        // Random episodes: 10k env steps in 4 s, no updates.
        s.prev.at = t0;
        s.env_steps = 10_000;
        s.refresh_rates(t0 + Duration::from_secs(4));
        assert!(s.learning_from.is_none());
        // Learning, shown every 30 s as in a log: an episode's 1000 env steps arrive
        // between bursts of updates, so one interval has them and the next none.
        s.updates = 300;
        s.refresh_rates(t0 + Duration::from_secs(34));
        s.env_steps = 11_000;
        s.updates = 650;
        s.refresh_rates(t0 + Duration::from_secs(64));
        s.updates = 950;
        s.refresh_rates(t0 + Duration::from_secs(94));
        let line = s.line();
        // 89k env steps left at 1000 per 60 s = 5340 s. The last interval's rate alone
        // is 0 (no ETA); the one before would have said 44m30s.
        assert!(line.ends_with("ETA 1h29m"), "{line}");
    }

    #[test]
    fn durations() {
        assert_eq!(fmt_duration(12.4), "12s");
        assert_eq!(fmt_duration(2095.0), "34m55s");
        assert_eq!(fmt_duration(3720.0), "1h02m");
    }
}
