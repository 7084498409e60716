//! An actor's Prometheus metrics (`iqrl actor --metrics-listen ADDR`, served by
//! [`iqrl_common::prom`]): what it stepped, what it sent and the learner acknowledged,
//! how often its streams failed and why, and the weights it acts with.
//!
//! The link keeps its outbox counts (acknowledged chunks, reconnects) as it always did;
//! they are read at each scrape. What exists for the metrics alone sits in
//! [`ActorMetrics`], atomics the rollout and the link add to as they go.

use std::sync::atomic::{AtomicU64, Ordering};

use iqrl_common::prom::text::Kind;
use iqrl_common::prom::{CodeCounts, Exposition};
use iqrl_common::proto::Counters;

/// Counters of one actor process that only the metrics read.
#[derive(Debug, Default)]
pub struct ActorMetrics {
    /// Env steps stepped (K environments x action repeat per step).
    pub env_steps: AtomicU64,
    /// Episodes finished (train: per environment; eval: evaluation episodes).
    pub episodes: AtomicU64,
    /// Evaluation rounds reported (eval role).
    pub evaluations: AtomicU64,
    /// The weights version the policy acts with (0: none yet).
    pub weights_version: AtomicU64,
    /// Weights versions loaded into the policy.
    pub weights_loaded: AtomicU64,
    /// Chunks handed to the link.
    pub chunks_queued: AtomicU64,
    /// Chunks put on an ingest stream, resends included.
    pub chunks_sent: AtomicU64,
    /// Nanoseconds the rollout waited because the window of unacknowledged chunks was
    /// full (the learner's rate limiter holding this actor back).
    pub blocked_nanos: AtomicU64,
    /// Weights subscriptions opened again after the first.
    pub weights_reconnects: AtomicU64,
    /// Ingest sessions that ended with a gRPC status, by code.
    pub ingest_errors: CodeCounts,
    /// Weights subscriptions that ended with a gRPC status, by code.
    pub weights_errors: CodeCounts,
}

/// What the link knows at the moment of a scrape.
#[derive(Debug, Clone, Default)]
pub struct LinkView {
    /// `train` or `eval`.
    pub role: &'static str,
    /// The id registration gave.
    pub actor_id: u64,
    /// Chunks and transitions acknowledged.
    pub acked_chunks: u64,
    /// Transitions in them.
    pub acked_transitions: u64,
    /// Chunks waiting for an acknowledgement.
    pub pending: u64,
    /// Ingest sessions opened again after the first.
    pub reconnects: u64,
    /// The newest weights version received.
    pub received_version: u64,
    /// The learner's counters as last heard.
    pub counters: Counters,
}

/// The text of one scrape.
pub fn render(m: &ActorMetrics, v: &LinkView) -> String {
    let n = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64;
    let id = v.actor_id.to_string();
    let mut e = Exposition::new();
    e.header("iqrl_actor_info", "This actor: its role and the id the learner gave.", Kind::Gauge)
        .sample("iqrl_actor_info", &[("role", v.role), ("actor_id", &id)], 1.0)
        .counter("iqrl_actor_env_steps_total", "Env steps this actor stepped.", n(&m.env_steps))
        .counter("iqrl_actor_episodes_total", "Episodes this actor finished.", n(&m.episodes))
        .counter(
            "iqrl_actor_evaluations_total",
            "Evaluation rounds reported (eval role).",
            n(&m.evaluations),
        )
        .counter("iqrl_actor_chunks_queued_total", "Chunks made.", n(&m.chunks_queued))
        .counter(
            "iqrl_actor_chunks_sent_total",
            "Chunks sent on an ingest stream, resends included.",
            n(&m.chunks_sent),
        )
        .counter(
            "iqrl_actor_chunks_acked_total",
            "Chunks the learner acknowledged.",
            v.acked_chunks as f64,
        )
        .counter(
            "iqrl_actor_transitions_acked_total",
            "Transitions in acknowledged chunks.",
            v.acked_transitions as f64,
        )
        .gauge(
            "iqrl_actor_chunks_pending",
            "Chunks waiting for an acknowledgement.",
            v.pending as f64,
        )
        .counter(
            "iqrl_actor_window_blocked_seconds_total",
            "Seconds the rollout waited for acknowledgements (held back by the learner).",
            m.blocked_nanos.load(Ordering::Relaxed) as f64 / 1e9,
        )
        .header(
            "iqrl_actor_reconnects_total",
            "Streams opened again after the first.",
            Kind::Counter,
        )
        .sample("iqrl_actor_reconnects_total", &[("stream", "ingest")], v.reconnects as f64)
        .sample("iqrl_actor_reconnects_total", &[("stream", "weights")], n(&m.weights_reconnects))
        .header(
            "iqrl_actor_stream_errors_total",
            "Streams to the learner that ended with a gRPC status, by stream and code.",
            Kind::Counter,
        );
    for (stream, counts) in [("ingest", &m.ingest_errors), ("weights", &m.weights_errors)] {
        for (code, k) in counts.nonzero() {
            let labels = [("stream", stream), ("code", code)];
            e.sample("iqrl_actor_stream_errors_total", &labels, k as f64);
        }
    }
    e.gauge(
        "iqrl_actor_weights_version",
        "The weights version the policy acts with (0: none yet).",
        n(&m.weights_version),
    )
    .gauge(
        "iqrl_actor_weights_received_version",
        "The newest weights version received from the learner.",
        v.received_version as f64,
    )
    .counter("iqrl_actor_weights_loaded_total", "Weights versions loaded.", n(&m.weights_loaded))
    .gauge(
        "iqrl_actor_run_env_steps",
        "The run's env steps stored, as the learner last said.",
        v.counters.env_steps as f64,
    )
    .gauge(
        "iqrl_actor_run_done",
        "1 once the learner said the budget is spent.",
        if v.counters.done { 1.0 } else { 0.0 },
    );
    e.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counts_and_labels() {
        let m = ActorMetrics::default();
        m.env_steps.store(2000, Ordering::Relaxed);
        m.blocked_nanos.store(1_500_000_000, Ordering::Relaxed);
        m.ingest_errors.add(tonic::Code::Unavailable);
        let v = LinkView { role: "train", actor_id: 7, acked_chunks: 9, ..Default::default() };
        let text = render(&m, &v);
        for line in [
            "iqrl_actor_info{role=\"train\",actor_id=\"7\"} 1",
            "iqrl_actor_env_steps_total 2000",
            "iqrl_actor_chunks_acked_total 9",
            "iqrl_actor_window_blocked_seconds_total 1.5",
            "iqrl_actor_stream_errors_total{stream=\"ingest\",code=\"unavailable\"} 1",
        ] {
            assert!(text.lines().any(|l| l == line), "no `{line}` in\n{text}");
        }
    }
}
