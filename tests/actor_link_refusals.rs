//! The actor's link to the learner (`iqrl_actor::client::Link`) against the real
//! service in process (a replay-only backend, loopback): its secret carries it across
//! a learner restart (a transient failure it retries through), and a chunk the learner
//! refuses permanently stops it with the learner's message instead of being resent.

use std::time::{Duration, Instant};

use iqrl_actor::client::{ClientOptions, Link};
use iqrl_common::proto::{EnvSegment, RegisterRequest, Role, TransitionChunk, PROTOCOL_VERSION};
use iqrl_common::{Config, TaskSpec};
use iqrl_learner::rate_limit::RateLimiter;
use iqrl_learner::replay::ReplayBuffer;
use iqrl_learner::service::backend::ReplayOnly;
use iqrl_learner::service::state::ServiceState;
use iqrl_learner::service::{self, Security, Settings};

const TASK: &str = "cartpole-balance";

/// A learner serving on `addr` until `stop` is sent.
fn serve(
    rt: &tokio::runtime::Runtime,
    addr: std::net::SocketAddr,
    resumed: Option<ServiceState>,
) -> (tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<iqrl_learner::Result<ServiceState>>)
{
    let cfg = Config::resolve(Some(TASK), None, &[]).unwrap();
    let spec = TaskSpec::of(TASK, 2).unwrap();
    let backend = ReplayOnly {
        replay: ReplayBuffer::new(10_000, spec.obs_dim, spec.action_dim, 1),
        weights: vec![0; 8],
        on_publish: None,
    };
    let mut settings = Settings::from_config(&cfg, spec, None, Security::default());
    settings.learner_loop.limiter = RateLimiter::new(1.0, 0, 1_000_000, 0);
    settings.learner_loop.checkpoint_every_episodes = 0;
    let listener = rt.block_on(tokio::net::TcpListener::bind(addr)).unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let served = rt.spawn(service::run(listener, settings, backend, resumed, async {
        let _ = rx.await;
    }));
    (tx, served)
}

fn stop(
    rt: &tokio::runtime::Runtime,
    (tx, served): (
        tokio::sync::oneshot::Sender<()>,
        tokio::task::JoinHandle<iqrl_learner::Result<ServiceState>>,
    ),
) -> ServiceState {
    let _ = tx.send(());
    rt.block_on(async { tokio::time::timeout(Duration::from_secs(10), served).await })
        .expect("the learner stops")
        .unwrap()
        .unwrap()
}

/// `steps` agent steps of env 0 (a new episode when `reset`).
fn chunk(steps: usize, reset: bool) -> TransitionChunk {
    let od = TaskSpec::of(TASK, 2).unwrap().obs_dim;
    TransitionChunk {
        segments: vec![EnvSegment {
            env_index: 0,
            reset_obs: if reset { vec![0.1; od] } else { Vec::new() },
            actions: vec![0.5; steps],
            rewards: vec![1.0; steps],
            next_obs: vec![0.2; steps * od],
            terminated: vec![false; steps],
            truncated: vec![false; steps],
        }],
        ..Default::default()
    }
}

#[test]
fn the_link_retries_through_a_restart_and_stops_at_a_refusal() {
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let addr =
        rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap().local_addr().unwrap();
    let first = serve(&rt, addr, None);
    let opts = ClientOptions {
        url: format!("http://{addr}"),
        token: None,
        tls_ca: None,
        tls_domain: None,
        give_up_after: Duration::from_secs(20),
        window: 4,
        chaos_reconnect_every: None,
        interrupt: Default::default(),
    };
    let spec = TaskSpec::of(TASK, 2).unwrap();
    let request = RegisterRequest {
        protocol_version: PROTOCOL_VERSION,
        task: TASK.into(),
        obs_dim: spec.obs_dim as u32,
        action_dim: spec.action_dim as u32,
        action_repeat: 2,
        role: Role::Train as i32,
        num_envs: 1,
        ..Default::default()
    };
    let (link, reply) = Link::start(opts, request, true).unwrap();
    assert_eq!(reply.actor_secret.len(), 16);
    link.push(chunk(3, true)).unwrap();
    assert!(link.flush(Duration::from_secs(5)).unwrap(), "acknowledged");

    // The learner stops and comes back from its state: the link retries meanwhile
    // (connection refused is transient), re-registers with its secret and resends.
    let st = stop(&rt, first);
    assert_eq!(st.agent_steps, 3);
    link.push(chunk(2, false)).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(link.failure().is_none(), "{:?}", link.failure());
    let second = serve(&rt, addr, Some(st));
    assert!(link.flush(Duration::from_secs(15)).unwrap(), "acknowledged by the resumed learner");
    assert_eq!(link.acked().0, 2);

    // A chunk refused for what it holds stops the link; it is not resent.
    let mut bad = chunk(2, true);
    bad.segments[0].rewards[1] = f32::NAN;
    link.push(bad).unwrap();
    let end = Instant::now() + Duration::from_secs(10);
    while link.failure().is_none() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(50));
    }
    let why = link.failure().expect("the link stopped");
    assert!(why.contains("InvalidArgument") && why.contains("segments[0].rewards[1]"), "{why}");
    assert!(link.push(chunk(1, true)).is_err(), "a stopped link takes no more chunks");
    drop(link);
    let st = stop(&rt, second);
    // The resent chunk continued an episode the resumed learner never saw the start of:
    // acknowledged and dropped; the refused chunk stored nothing.
    assert_eq!((st.agent_steps, st.dropped_transitions), (3, 2), "{st:?}");
    assert_eq!(st.actors.len(), 1, "the same actor, not a new one: {st:?}");
    assert_eq!(st.actors.values().next().unwrap().next_seq, 2);
}
