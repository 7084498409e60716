//! The learner's Prometheus metrics (`iqrl learner --metrics-listen ADDR`, served by
//! [`iqrl_common::prom`]).
//!
//! Most of them are the learner loop's own counters, the ones `status.json` shows: the
//! loop hands a [`Snapshot`] of them to [`Observed`] each time it writes that file
//! (about once a second), so a scrape reads a copy and never waits on the loop, and the
//! two always agree. Health's counters (stalls, open ingest streams) are read live from
//! the [`Heartbeat`], so a stall shows while it lasts. What exists only for metrics is
//! recorded here: refusals by cause, ack latency (its count is that of acknowledged
//! chunks), the weights lag of arriving chunks, open weights subscriptions and
//! checkpoint durations.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iqrl_common::prom::text::Kind;
use iqrl_common::prom::{code_name, Exposition, Histogram};
use iqrl_common::proto::Counters;
use tonic::Status;

use super::health::Heartbeat;
use super::state::ServiceState;

/// Seconds from a chunk's arrival to its acknowledgement (the rate limiter's hold and,
/// with durable acks, the journal's fsync included).
static ACK_SECONDS: [f64; 15] =
    [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];
/// Weights versions between the one a chunk was acted with and the newest.
static LAG_VERSIONS: [f64; 9] = [0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0];
/// Seconds a checkpoint takes (replay included).
static CHECKPOINT_SECONDS: [f64; 12] =
    [0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0];
/// Rates are taken over this much of the loop's recent snapshots.
const RATE_WINDOW: Duration = Duration::from_secs(10);
/// Distinct (cause, field) pairs of refusals kept apart; more are counted as `other`.
const MOST_CAUSES: usize = 64;

/// The loop's counters as it last wrote them to `status.json`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// The service counters (without the actor key).
    pub state: ServiceState,
    /// What actors are told: learning started, done, noise.
    pub counters: Counters,
    /// Transitions held by the replay buffer, and its capacity.
    pub replay_len: u64,
    /// Transitions it can hold.
    pub replay_capacity: u64,
    /// `train.env_steps`.
    pub env_step_budget: u64,
}

/// What the handlers and the loop record for the metrics, and the loop's last snapshot.
#[derive(Debug)]
pub struct Observed {
    snapshot: Mutex<Snapshot>,
    /// `(when, updates, env steps)` of recent snapshots, for the rates.
    recent: Mutex<VecDeque<(Instant, u64, u64)>>,
    /// `(cause, field)`: chunks refused.
    refused: Mutex<BTreeMap<(&'static str, String), u64>>,
    ack_latency: Histogram,
    chunk_lag: Histogram,
    checkpoint: Histogram,
    last_checkpoint_bits: AtomicU64,
    weights_streams: Arc<AtomicU64>,
}

impl Default for Observed {
    fn default() -> Self {
        Self {
            snapshot: Default::default(),
            recent: Default::default(),
            refused: Default::default(),
            ack_latency: Histogram::new(&ACK_SECONDS),
            chunk_lag: Histogram::new(&LAG_VERSIONS),
            checkpoint: Histogram::new(&CHECKPOINT_SECONDS),
            last_checkpoint_bits: AtomicU64::new(f64::NAN.to_bits()),
            weights_streams: Default::default(),
        }
    }
}

/// Counts one open weights subscription for as long as it lives.
pub struct WeightsStreamGuard(Arc<AtomicU64>);

impl Drop for WeightsStreamGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Observed {
    /// The loop's counters now (called where it writes `status.json`).
    pub fn publish(&self, mut s: Snapshot) {
        s.state.actor_key.clear();
        let now = Instant::now();
        {
            let mut r = self.recent.lock().expect("not poisoned");
            r.push_back((now, s.state.updates, s.state.env_steps));
            while r.len() > 2 && r.front().is_some_and(|f| now - f.0 > RATE_WINDOW) {
                r.pop_front();
            }
        }
        *self.snapshot.lock().expect("not poisoned") = s;
    }

    /// The last snapshot.
    pub fn snapshot(&self) -> Snapshot {
        self.snapshot.lock().expect("not poisoned").clone()
    }

    /// A chunk acknowledged `latency` after it arrived, acted with weights `lag` versions
    /// older than the newest (`None`: acted without the learner's weights).
    /// (The latency histogram's count is the count of acknowledged chunks.)
    pub fn acked(&self, latency: Duration, lag: Option<u64>) {
        self.ack_latency.observe(latency.as_secs_f64());
        if let Some(l) = lag {
            self.chunk_lag.observe(l as f64);
        }
    }

    /// A chunk refused with `status`; the cause is its code, the field the one its
    /// message names first (`segments[2].rewards[7]: ...` gives `segments.rewards`).
    pub fn refused(&self, status: &Status) {
        self.refused_as(code_name(status.code()), field_of(status.message()));
    }

    /// A chunk not stored because the env-step budget is spent.
    pub fn refused_budget_spent(&self) {
        self.refused_as("budget_spent", None);
    }

    fn refused_as(&self, cause: &'static str, field: Option<String>) {
        let mut m = self.refused.lock().expect("not poisoned");
        let mut key = (cause, field.unwrap_or_default());
        if !m.contains_key(&key) && m.len() >= MOST_CAUSES {
            key.1 = "other".into();
        }
        *m.entry(key).or_insert(0) += 1;
    }

    /// Chunks refused with this cause (a gRPC code name, or `budget_spent`).
    pub fn refused_count(&self, cause: &str) -> u64 {
        let m = self.refused.lock().expect("not poisoned");
        m.iter().filter(|((c, _), _)| *c == cause).map(|(_, n)| n).sum()
    }

    /// A checkpoint took `d`.
    pub fn checkpoint_took(&self, d: Duration) {
        self.checkpoint.observe(d.as_secs_f64());
        self.last_checkpoint_bits.store(d.as_secs_f64().to_bits(), Ordering::Relaxed);
    }

    /// A weights subscription opened; it counts until the guard is dropped.
    pub fn weights_stream_opened(&self) -> WeightsStreamGuard {
        self.weights_streams.fetch_add(1, Ordering::Relaxed);
        WeightsStreamGuard(self.weights_streams.clone())
    }

    /// `(updates/s, env steps/s)` over the recent snapshots (0 before there are two).
    fn rates(&self) -> (f64, f64) {
        let r = self.recent.lock().expect("not poisoned");
        match (r.front(), r.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => {
                let dt = (b.0 - a.0).as_secs_f64();
                ((b.1 - a.1) as f64 / dt, (b.2 - a.2) as f64 / dt)
            }
            _ => (0.0, 0.0),
        }
    }
}

/// The field a refusal's message names first, without indices; `None` when the
/// message does not start with one.
fn field_of(message: &str) -> Option<String> {
    let (head, _) = message.split_once(':')?;
    let mut field = String::new();
    let mut depth = 0u32;
    for c in head.chars() {
        match c {
            '[' => depth += 1,
            ']' => depth = depth.saturating_sub(1),
            _ if depth > 0 => {}
            c if c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '.' => {
                field.push(c)
            }
            _ => return None,
        }
    }
    let named = field.starts_with(|c: char| c.is_ascii_lowercase()) && field.len() <= 48;
    named.then_some(field)
}

/// The text of one scrape.
pub fn render(o: &Observed, beat: &Heartbeat) -> String {
    let s = o.snapshot();
    let st = &s.state;
    let (updates_s, steps_s) = o.rates();
    let (stalls, stalled, gone) = beat.report();
    let eval = st.actors.values().filter(|a| a.eval).count();
    let train = st.actors.len() - eval;
    let b = |v: bool| if v { 1.0 } else { 0.0 };
    let mut e = Exposition::new();
    e.counter("iqrl_updates_total", "Learning updates done.", st.updates as f64)
        .gauge("iqrl_updates_per_second", "Updates per second over the last 10 s.", updates_s)
        .counter(
            "iqrl_env_steps_total",
            "Env steps stored in the replay buffer.",
            st.env_steps as f64,
        )
        .gauge(
            "iqrl_env_steps_per_second",
            "Env steps stored per second over the last 10 s.",
            steps_s,
        )
        .counter(
            "iqrl_agent_steps_total",
            "Agent steps (transitions) stored.",
            st.agent_steps as f64,
        )
        .counter("iqrl_episodes_total", "Training episodes completed.", st.episodes as f64)
        .gauge(
            "iqrl_env_step_budget",
            "The run's env-step budget (train.env_steps).",
            s.env_step_budget as f64,
        )
        .gauge("iqrl_replay_size", "Transitions in the replay buffer.", s.replay_len as f64)
        .gauge(
            "iqrl_replay_capacity",
            "Transitions the replay buffer holds at most.",
            s.replay_capacity as f64,
        )
        .header("iqrl_actors_registered", "Actors registered with this run, by role.", Kind::Gauge)
        .sample("iqrl_actors_registered", &[("role", "train")], train as f64)
        .sample("iqrl_actors_registered", &[("role", "eval")], eval as f64)
        .header(
            "iqrl_actors_connected",
            "Open streams: ingest (train actors) and weights (every actor).",
            Kind::Gauge,
        )
        .sample("iqrl_actors_connected", &[("stream", "ingest")], beat.train_streams() as f64)
        .sample(
            "iqrl_actors_connected",
            &[("stream", "weights")],
            o.weights_streams.load(Ordering::Relaxed) as f64,
        )
        .counter(
            "iqrl_ingest_chunks_acked_total",
            "Chunks acknowledged (stored, or resends of stored ones).",
            o.ack_latency.count() as f64,
        )
        .counter(
            "iqrl_ingest_chunks_duplicate_total",
            "Chunks received again after a reconnect and dropped as stored.",
            st.duplicate_chunks as f64,
        )
        .counter(
            "iqrl_ingest_dropped_transitions_total",
            "Transitions dropped because their stream had lost continuity.",
            st.dropped_transitions as f64,
        );
    e.header(
        "iqrl_ingest_chunks_refused_total",
        "Chunks not stored, by cause (the gRPC status, or budget_spent) and the field named.",
        Kind::Counter,
    );
    for ((cause, field), n) in o.refused.lock().expect("not poisoned").iter() {
        let name = "iqrl_ingest_chunks_refused_total";
        if field.is_empty() {
            e.sample(name, &[("cause", cause)], *n as f64);
        } else {
            e.sample(name, &[("cause", cause), ("field", field)], *n as f64);
        }
    }
    e.histogram(
        "iqrl_ingest_ack_latency_seconds",
        "Seconds from a chunk's arrival to its acknowledgement.",
        &o.ack_latency,
    )
    .histogram(
        "iqrl_ingest_weights_lag_versions",
        "Weights versions between those a chunk was acted with and the newest, at its arrival.",
        &o.chunk_lag,
    )
    .gauge(
        "iqrl_weights_version",
        "The newest published weights version.",
        st.weights_version as f64,
    )
    .gauge(
        "iqrl_weights_env_steps_since_publish",
        "Env steps stored since the newest weights were published.",
        st.env_steps.saturating_sub(st.version_env_step) as f64,
    )
    .histogram("iqrl_checkpoint_duration_seconds", "Seconds a checkpoint took.", &o.checkpoint)
    .gauge(
        "iqrl_checkpoint_last_duration_seconds",
        "Seconds the last checkpoint took (NaN before the first).",
        f64::from_bits(o.last_checkpoint_bits.load(Ordering::Relaxed)),
    )
    .counter(
        "iqrl_learner_stalls_total",
        "Times the learner thread was seen stalled (health NOT_SERVING).",
        stalls as f64,
    )
    .gauge("iqrl_learner_stalled", "1 while the learner thread is stalled.", b(stalled))
    .gauge(
        "iqrl_learner_seconds_since_beat",
        "Seconds since the learner thread last turned.",
        beat.since_beat().as_secs_f64(),
    )
    .gauge(
        "iqrl_actors_gone",
        "1 while every train actor has been gone for distributed.actors_gone_after.",
        b(gone),
    )
    .gauge(
        "iqrl_learning_started",
        "1 once the random episodes are done and updates run.",
        b(s.counters.learning_started),
    )
    .gauge("iqrl_run_done", "1 once the env-step budget is spent.", b(s.counters.done))
    .gauge(
        "iqrl_explore_noise_std",
        "Exploration noise std actors are told.",
        s.counters.noise_std,
    );
    e.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusal_fields_are_taken_from_the_message_without_indices() {
        let f = |m: &str| field_of(m);
        assert_eq!(
            f("segments[2].rewards[7]: NaN is not a finite number").as_deref(),
            Some("segments.rewards")
        );
        assert_eq!(f("actor_id: 3 is not registered").as_deref(), Some("actor_id"));
        assert_eq!(f("the learner is shutting down"), None);
        assert_eq!(f("Error, decoded message length too large: found 9 bytes"), None);
    }

    #[test]
    fn rendered_metrics_follow_the_snapshot_and_the_records() {
        let o = Observed::default();
        let beat = Heartbeat::default();
        let mut st = ServiceState {
            env_steps: 1200,
            updates: 40,
            weights_version: 3,
            version_env_step: 1000,
            ..Default::default()
        };
        st.actors.insert(1, Default::default());
        st.actors.insert(2, super::super::state::ActorRecord { eval: true, ..Default::default() });
        st.actor_key = "secret".into();
        o.publish(Snapshot {
            state: st,
            replay_len: 600,
            replay_capacity: 1000,
            env_step_budget: 5000,
            ..Default::default()
        });
        o.acked(Duration::from_millis(3), Some(1));
        o.refused(&Status::invalid_argument("segments[0].rewards[1]: NaN is not a finite number"));
        o.refused(&Status::unavailable("the learner is shutting down"));
        o.refused_budget_spent();
        o.checkpoint_took(Duration::from_millis(1500));
        let _w = o.weights_stream_opened();
        let text = render(&o, &beat);
        for line in [
            "iqrl_updates_total 40",
            "iqrl_env_steps_total 1200",
            "iqrl_replay_size 600",
            "iqrl_replay_capacity 1000",
            "iqrl_actors_registered{role=\"train\"} 1",
            "iqrl_actors_registered{role=\"eval\"} 1",
            "iqrl_actors_connected{stream=\"weights\"} 1",
            "iqrl_ingest_chunks_acked_total 1",
            "iqrl_ingest_chunks_refused_total{cause=\"invalid_argument\",field=\"segments.rewards\"} 1",
            "iqrl_ingest_chunks_refused_total{cause=\"unavailable\"} 1",
            "iqrl_ingest_chunks_refused_total{cause=\"budget_spent\"} 1",
            "iqrl_ingest_ack_latency_seconds_bucket{le=\"0.005\"} 1",
            "iqrl_ingest_weights_lag_versions_bucket{le=\"1\"} 1",
            "iqrl_weights_version 3",
            "iqrl_weights_env_steps_since_publish 200",
            "iqrl_checkpoint_last_duration_seconds 1.5",
            "iqrl_learner_stalls_total 0",
        ] {
            assert!(text.lines().any(|l| l == line), "no line `{line}` in\n{text}");
        }
        assert!(!text.contains("secret"));
        assert_eq!(o.refused_count("invalid_argument"), 1);
    }
}
