//! What the service bounds and reports about itself, in process on loopback: open
//! connections, streams per connection, idle ingest streams, health while the learner
//! thread hangs, and train actors that are all gone. Each test takes about a second.

mod service_support;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use iqrl_common::proto::learner_client::LearnerClient;
use iqrl_common::proto::{HelloRequest, Role};
use iqrl_learner::service::health::Heartbeat;
use service_support::*;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

const SHORT: Duration = Duration::from_millis(700);

async fn hello(c: &mut LearnerClient<tonic::transport::Channel>) -> bool {
    let call = c.hello(HelloRequest {});
    matches!(tokio::time::timeout(SHORT, call).await, Ok(Ok(_)))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_limit_wait_until_one_closes() {
    let learner = Learner::start_with(Limits::default(), None, |s| s.limits.connections = 2).await;
    let mut a = learner.client().await;
    let mut b = learner.client().await;
    assert!(hello(&mut a).await && hello(&mut b).await);
    // The third connection is not accepted while two are open.
    let endpoint = tonic::transport::Endpoint::from_shared(learner.url.clone()).unwrap();
    let mut c = LearnerClient::new(endpoint.connect_lazy());
    assert!(!hello(&mut c).await, "a third connection was served");
    drop(a);
    let served = tokio::time::timeout(Duration::from_secs(5), c.hello(HelloRequest {})).await;
    assert!(matches!(served, Ok(Ok(_))), "served once a place was free: {served:?}");
    assert!(hello(&mut b).await);
    learner.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_beyond_the_per_connection_limit_wait() {
    let learner =
        Learner::start_with(Limits::default(), None, |s| s.limits.streams_per_connection = 2).await;
    let mut c = learner.client().await;
    let first = Stream::open(&mut c).await;
    let _second = Stream::open(&mut c).await;
    let third = tokio::time::timeout(SHORT, Stream::open(&mut c)).await;
    assert!(third.is_err(), "a third concurrent stream was opened on one connection");
    drop(first);
    let third = tokio::time::timeout(Duration::from_secs(5), Stream::open(&mut c)).await;
    assert!(third.is_ok(), "opened once a stream had closed");
    drop(third);
    drop(_second);
    learner.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_ingest_stream_is_closed_with_a_transient_status() {
    let learner = Learner::start_with(Limits::default(), None, |s| {
        s.limits.idle_stream = Some(Duration::from_millis(300))
    })
    .await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 0, 2, true, false)).await, 0);
    let e = s.next().await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    assert!(e.message().contains("distributed.idle_stream_timeout"), "{}", e.message());
    // The actor reconnects and goes on.
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 1, 2, false, false)).await, 1);
    s.close().await;
    learner.finish().await;
}

async fn health(url: &str) -> i32 {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string()).unwrap();
    let mut h = HealthClient::new(channel.connect().await.unwrap());
    let req = HealthCheckRequest { service: "iqrl.v1.Learner".into() };
    h.check(req).await.unwrap().into_inner().status
}

async fn wait_health(url: &str, want: ServingStatus) {
    let end = tokio::time::Instant::now() + Duration::from_secs(5);
    while health(url).await != want as i32 {
        assert!(tokio::time::Instant::now() < end, "health never became {want:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_not_serving_while_the_learner_thread_hangs() {
    let beat = Arc::new(Heartbeat::default());
    let b = beat.clone();
    let limits = Limits { allowed: u64::MAX, ..Default::default() };
    let learner = Learner::start_with(limits, None, move |s| {
        s.learner_loop.heartbeat = b;
        s.watch.stall_after = Duration::from_millis(300);
    })
    .await;
    wait_health(&learner.url, ServingStatus::Serving).await;
    learner.probe.hang.store(true, Ordering::SeqCst);
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    // Learning starts with the first chunk; the second owes updates, which hang.
    assert_eq!(s.acked(chunk(&me, 0, 3, true, false)).await, 0);
    assert_eq!(s.acked(chunk(&me, 1, 3, false, false)).await, 1);
    wait_health(&learner.url, ServingStatus::NotServing).await;
    assert_eq!(beat.report().0, 1, "one stall counted");
    learner.probe.hang.store(false, Ordering::SeqCst);
    wait_health(&learner.url, ServingStatus::Serving).await;
    assert_eq!(beat.report(), (1, false, false));
    s.close().await;
    learner.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_notices_when_every_train_actor_is_gone() {
    let beat = Arc::new(Heartbeat::default());
    let b = beat.clone();
    let learner = Learner::start_with(Limits::default(), None, move |s| {
        s.learner_loop.heartbeat = b;
        s.watch.actors_gone_after = Some(Duration::from_millis(300));
    })
    .await;
    tokio::time::sleep(SHORT).await;
    assert!(!beat.report().2, "no actor yet is not 'gone'");
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 0, 2, true, false)).await, 0);
    tokio::time::sleep(SHORT).await;
    assert!(!beat.report().2, "an actor streams");
    s.close().await;
    tokio::time::sleep(SHORT).await;
    assert!(beat.report().2, "the only actor left {SHORT:?} ago");
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 1, 2, false, false)).await, 1);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!beat.report().2, "it came back");
    s.close().await;
    learner.finish().await;
}
