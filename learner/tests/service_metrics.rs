//! The service's metrics endpoint in process on loopback: refusals are counted by cause
//! and field as the handlers give them, acks and weights subscriptions are counted, the
//! counters follow the loop's, and while the learner thread hangs the endpoint still
//! answers and shows the stall (health's view, live).

mod service_support;

use std::io::{Read, Write};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use iqrl_common::proto::{Role, WeightsRequest};
use iqrl_learner::service::health::Heartbeat;
use service_support::*;
use tonic::Code;

/// The body of `GET /metrics` from `addr`.
fn scrape(addr: std::net::SocketAddr) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.0\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(out.starts_with("HTTP/1.1 200 OK\r\n"), "{out}");
    out.split_once("\r\n\r\n").unwrap().1.to_string()
}

/// The value of the sample written exactly as `series` (name and labels).
fn value(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

/// Scrapes until `series` has a value passing `ok` (the loop's counters come about
/// once a second).
async fn wait(addr: std::net::SocketAddr, series: &str, ok: impl Fn(f64) -> bool) -> String {
    let end = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        let text = tokio::task::spawn_blocking(move || scrape(addr)).await.unwrap();
        if value(&text, series).is_some_and(&ok) {
            return text;
        }
        assert!(
            tokio::time::Instant::now() < end,
            "{series}: {:?} in\n{text}",
            value(&text, series)
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_acks_and_a_stall_show_in_the_metrics() {
    let beat = Arc::new(Heartbeat::default());
    let b = beat.clone();
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let limits = Limits { allowed: u64::MAX, ..Default::default() };
    let learner = Learner::start_with(limits, None, move |s| {
        s.learner_loop.heartbeat = b;
        s.watch.stall_after = Duration::from_millis(300);
        s.metrics = Some(Arc::new(listener));
    })
    .await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 0, 3, true, false)).await, 0);
    assert_eq!(s.acked(chunk(&me, 1, 3, false, false)).await, 1);
    let weights = WeightsRequest { actor_id: me.id, actor_secret: me.secret.clone() };
    let _subscribed = c.weights(weights).await.unwrap().into_inner();
    let text = wait(addr, "iqrl_agent_steps_total", |v| v == 6.0).await;
    assert_eq!(value(&text, "iqrl_env_steps_total"), Some(12.0), "{text}");
    assert_eq!(value(&text, "iqrl_ingest_chunks_acked_total"), Some(2.0), "{text}");
    assert_eq!(value(&text, "iqrl_ingest_ack_latency_seconds_count"), Some(2.0), "{text}");
    assert_eq!(value(&text, "iqrl_actors_registered{role=\"train\"}"), Some(1.0), "{text}");
    assert_eq!(value(&text, "iqrl_actors_connected{stream=\"ingest\"}"), Some(1.0), "{text}");
    wait(addr, "iqrl_actors_connected{stream=\"weights\"}", |v| v == 1.0).await;

    // Refusals: a NaN reward, a chunk out of order, a wrong secret; each ends its stream.
    let mut nan = chunk(&me, 2, 1, false, false);
    nan.segments[0].rewards[0] = f32::NAN;
    let mut skip = chunk(&me, 9, 1, false, false);
    skip.segments[0].rewards[0] = 0.5;
    let mut forged = chunk(&me, 2, 1, false, false);
    forged.actor_secret = vec![0; 16];
    for (bad, code) in [
        (nan, Code::InvalidArgument),
        (skip, Code::FailedPrecondition),
        (forged, Code::PermissionDenied),
    ] {
        let mut s = Stream::open(&mut c).await;
        s.send(bad).await;
        assert_eq!(s.next().await.unwrap_err().code(), code);
    }
    let text = wait(
        addr,
        "iqrl_ingest_chunks_refused_total{cause=\"permission_denied\",field=\"actor_secret\"}",
        |v| v == 1.0,
    )
    .await;
    for series in [
        "iqrl_ingest_chunks_refused_total{cause=\"invalid_argument\",field=\"segments.rewards\"}",
        "iqrl_ingest_chunks_refused_total{cause=\"failed_precondition\",field=\"seq\"}",
    ] {
        assert_eq!(value(&text, series), Some(1.0), "{series} in\n{text}");
    }

    // The learner thread hangs in an update: the endpoint answers and says so.
    learner.probe.hang.store(true, Ordering::SeqCst);
    assert_eq!(s.acked(chunk(&me, 2, 3, false, false)).await, 2);
    wait(addr, "iqrl_learner_stalled", |v| v == 1.0).await;
    let text = wait(addr, "iqrl_learner_stalls_total", |v| v == 1.0).await;
    assert!(value(&text, "iqrl_learner_seconds_since_beat").unwrap() > 0.3, "{text}");
    learner.probe.hang.store(false, Ordering::SeqCst);
    wait(addr, "iqrl_learner_stalled", |v| v == 0.0).await;
    s.close().await;
    learner.finish().await;
    // Stopped with the service.
    assert!(std::net::TcpStream::connect(addr).is_err(), "the endpoint outlived the service");
}
