//! The rate limiter: keeps the learner's updates per inserted agent step at `train.utd`
//! however many actors stream, so learning per env step matches the synchronous trainer.
//!
//! Rules, with `s` agent steps stored, `u` updates done, `r = train.utd`:
//! - Learning starts once `train.random_episodes` training episodes have been completed,
//!   counted across all actors. Before that the target is 0 updates.
//! - From then on the target is `T(s) = floor(r * (s - s0 + e))`, `s0` the steps stored
//!   when learning started and `e` one episode's agent steps: like the synchronous
//!   trainer, which after its last random episode does `r x` that episode's steps of
//!   updates and then `r` per new step, the random steps before do not count.
//! - The learner never runs ahead: it updates only while `u < T(s)` ([`Self::owed`]).
//! - Actors never run ahead by more than the tolerance: a chunk is stored only while
//!   `T(s) - u <= r * tolerance_steps` ([`Self::may_insert`]); otherwise the learner
//!   first pays off updates and the chunk's ack waits, which holds the actor back
//!   (it sends at most a few unacknowledged chunks).
//!
//! Stated tolerance: apart from the first round of `r * e` updates (during which actors
//! wait), at every moment `0 <= T(s) - u <= r * (tolerance_steps + c)` where
//! `c` is the largest chunk in agent steps, i.e. the UTD seen over a run of `S` steps is
//! `r` within `(tolerance_steps + c) / S`.

/// Counters the limiter decides from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Agent steps stored, all actors.
    pub agent_steps: u64,
    /// Completed training episodes, all actors.
    pub episodes: u64,
    /// Updates done.
    pub updates: u64,
    /// Agent steps stored when learning started (`None`: not yet).
    pub start_steps: Option<u64>,
}

/// Updates-per-step control; see the module doc for the rules and the tolerance.
#[derive(Debug, Clone, PartialEq)]
pub struct RateLimiter {
    utd: f64,
    random_episodes: u64,
    tolerance_steps: u64,
    first_round_steps: u64,
}

impl RateLimiter {
    /// `utd` updates per agent step after `random_episodes` episodes; actors may lead
    /// the learner by `tolerance_steps` agent steps before they are held back.
    /// The first round counts `first_round_steps` (one episode's agent steps).
    pub fn new(
        utd: f64,
        random_episodes: u64,
        tolerance_steps: u64,
        first_round_steps: u64,
    ) -> Self {
        assert!(utd > 0.0 && utd.is_finite(), "utd must be a positive number");
        Self { utd, random_episodes, tolerance_steps, first_round_steps }
    }

    /// Whether learning has started (the random episodes are done).
    pub fn learning_started(&self, c: &Counts) -> bool {
        c.episodes >= self.random_episodes
    }

    /// Updates that should have been done by now.
    pub fn target(&self, c: &Counts) -> u64 {
        match c.start_steps {
            Some(s0) if self.learning_started(c) => {
                let counted = c.agent_steps.saturating_sub(s0) + self.first_round_steps;
                (self.utd * counted.min(c.agent_steps) as f64).floor() as u64
            }
            _ => 0,
        }
    }

    /// Updates the learner owes now (0 when it must wait for data).
    pub fn owed(&self, c: &Counts) -> u64 {
        self.target(c).saturating_sub(c.updates)
    }

    /// Whether a chunk may be stored now; false holds the actor until updates catch up.
    pub fn may_insert(&self, c: &Counts) -> bool {
        self.owed(c) as f64 <= self.utd * self.tolerance_steps as f64
    }

    /// The configured updates per agent step.
    pub fn utd(&self) -> f64 {
        self.utd
    }

    /// Agent steps actors may lead by.
    pub fn tolerance_steps(&self) -> u64 {
        self.tolerance_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drives the limiter the way the learner loop does: store a chunk when allowed,
    /// otherwise update once; checks the stated bound at every step.
    fn simulate(utd: f64, tol: u64, chunk: u64, episode: u64, total_steps: u64) -> Counts {
        let rl = RateLimiter::new(utd, 2, tol, episode);
        let mut c = Counts::default();
        let bound = utd * (tol + chunk) as f64 + 1.0;
        let mut burst_paid = false;
        while c.agent_steps < total_steps {
            if rl.may_insert(&c) {
                c.agent_steps += chunk;
                c.episodes = c.agent_steps / episode;
                if rl.learning_started(&c) && c.start_steps.is_none() {
                    c.start_steps = Some(c.agent_steps);
                }
            } else {
                c.updates += 1;
            }
            let lag = rl.target(&c) as f64 - c.updates as f64;
            assert!(lag >= 0.0, "learner ran ahead: {c:?}");
            // Once the burst at the learning start is paid, the lag stays in the bound.
            burst_paid |= rl.learning_started(&c) && lag <= bound;
            assert!(!burst_paid || lag <= bound, "actors ran ahead: {c:?}");
        }
        while rl.owed(&c) > 0 {
            c.updates += 1;
        }
        c
    }

    #[test]
    fn nothing_is_owed_before_the_random_episodes() {
        let rl = RateLimiter::new(1.0, 10, 100, 500);
        let c = Counts { agent_steps: 4_999, episodes: 9, updates: 0, start_steps: None };
        assert!(!rl.learning_started(&c));
        assert_eq!(rl.owed(&c), 0);
        assert!(rl.may_insert(&c));
        let c = Counts { episodes: 10, agent_steps: 5_000, updates: 0, start_steps: Some(5_000) };
        assert_eq!(rl.owed(&c), 500, "the last random episode's steps, as the sync trainer");
        assert!(!rl.may_insert(&c), "actors wait while the first round is paid");
        let c = Counts { agent_steps: 5_100, updates: 500, ..c };
        assert_eq!(rl.owed(&c), 100);
    }

    #[test]
    fn utd_one_holds_within_the_stated_tolerance() {
        let c = simulate(1.0, 100, 50, 500, 20_000);
        // Sync trainer: one update per step from the last random episode (the 2nd) on.
        assert_eq!(c.updates, c.agent_steps - 500);
    }

    #[test]
    fn fractional_and_large_utd() {
        let c = simulate(0.5, 64, 25, 500, 10_000);
        assert_eq!(c.updates, (c.agent_steps - 500) / 2);
        let c = simulate(4.0, 10, 25, 500, 5_000);
        assert_eq!(c.updates, 4 * (c.agent_steps - 500));
    }

    #[test]
    fn learner_never_runs_ahead() {
        let rl = RateLimiter::new(1.0, 0, 0, 0);
        let c = Counts { agent_steps: 10, episodes: 0, updates: 10, start_steps: Some(0) };
        assert_eq!(rl.owed(&c), 0);
        assert!(rl.may_insert(&c));
        let c = Counts { updates: 9, ..c };
        assert_eq!(rl.owed(&c), 1);
        assert!(!rl.may_insert(&c), "zero tolerance: one owed update holds actors");
    }
}
