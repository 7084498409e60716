//! The gRPC learner service (`iqrl.v1.Learner`, `proto/iqrl/v1/learner.proto`) and the
//! loop behind it, assembled by [`run`] from [`Settings`] (built from the config by
//! [`Settings::from_config`]).
//!
//! - [`learner_loop`]: the learner loop, sole owner of replay, agent and counters, on
//!   its own thread; dedupes chunks by sequence number, runs the rate limiter,
//!   publishes weights, checkpoints.
//! - [`state`]: its counters (saved in checkpoints), what it publishes, its commands.
//! - [`grpc`]: the handlers (register, ingest, weights, evaluation reports).
//! - [`identity`]: the secret each actor gets at registration, and its check.
//! - [`journal`]: the ingest journal that makes acknowledgements durable.
//! - [`health`]: the learner thread's heartbeat behind the health status.
//! - [`connections`]: the bound on open client connections.
//! - [`prometheus`]: the metrics the `/metrics` endpoint serves (when
//!   [`Settings::metrics`] gives it a listener).
//! - [`validate`]: what is refused, with which status, naming which field, and the
//!   size limits.
//! - [`backend`]: the [`learner_loop::Backend`]s: the real agent and replay buffer, and
//!   a replay buffer alone.
//!
//! [`serve`] puts the handlers, the standard `grpc.health.v1` service, the bearer-token
//! check and TLS on a bound listener until a shutdown future resolves; [`run`] gives
//! clients [`Settings::shutdown_grace`] to close their streams after that.

pub mod backend;
pub mod connections;
pub mod grpc;
pub mod health;
pub mod identity;
pub mod journal;
pub mod learner_loop;
pub mod prometheus;
pub mod state;
pub mod validate;

use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use iqrl_common::proto::learner_server::LearnerServer;
use iqrl_common::proto::{ExploreSettings, RegisterReply, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use iqrl_common::rundir::RunDir;
use iqrl_common::{Config, TaskSpec};
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};

pub use self::grpc::{Guards, LearnerService};
use self::identity::ActorKeys;
use self::learner_loop::{Backend, LearnerLoop, LoopSettings, TrainLog};
use self::state::{Command, Published, ServiceState};
pub use self::validate::Limits;
use crate::error::{LearnerError, Result};
use crate::metrics::RunLogger;
use crate::rate_limit::RateLimiter;

/// Everything [`run`] needs besides the backend.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The task that registrations and chunks are checked against.
    pub spec: TaskSpec,
    /// The learner loop's settings.
    pub learner_loop: LoopSettings,
    /// Token and TLS.
    pub security: Security,
    /// Where `eval.csv`, `train.csv` (and the loop's `status.json`) go; `None`: nowhere.
    pub run: Option<RunDir>,
    /// Once the budget is spent and the last update done, wait up to this long for an
    /// evaluation of the final weights before stopping.
    pub wait_final_eval: Duration,
    /// Sizes requests may have.
    pub limits: Limits,
    /// Once stopping, how long clients have to close their streams before the server
    /// drops them.
    pub shutdown_grace: Duration,
    /// When health turns NOT_SERVING, and when the learner says its actors are gone.
    pub watch: health::Watch,
    /// Serve the Prometheus metrics ([`prometheus`]) on this listener, plain HTTP.
    pub metrics: Option<Arc<std::net::TcpListener>>,
}

impl Settings {
    /// The settings of a run of `cfg` (its `[distributed]` section included) on the task
    /// `spec`, writing into `run` (`None`: writing nothing).
    pub fn from_config(
        cfg: &Config,
        spec: TaskSpec,
        run: Option<RunDir>,
        security: Security,
    ) -> Self {
        let (t, d) = (&cfg.train, &cfg.distributed);
        // The sync trainer's first round: the last random episode's steps.
        let first_round =
            if t.random_episodes > 0 { spec.episode_agent_steps().unwrap_or(1 << 20) } else { 0 };
        let learner_loop = LoopSettings {
            limiter: RateLimiter::new(
                t.utd,
                t.random_episodes as u64,
                d.tolerance_steps,
                first_round,
            ),
            action_repeat: t.action_repeat,
            env_step_budget: t.env_steps,
            publish_every_updates: d.publish_every_updates,
            checkpoint_every_episodes: t.checkpoint_every_episodes as u64,
            checkpoint_every_minutes: t.checkpoint_every_minutes,
            log_every_updates: cfg.system.log_every_updates,
            register_template: RegisterReply {
                run_seed: t.seed,
                explore: Some(ExploreSettings {
                    std_start: cfg.explore.std_start,
                    std_end: cfg.explore.std_end,
                    decay_episodes: cfg.explore.decay_episodes,
                    random_episodes: t.random_episodes,
                }),
                config_toml: cfg.to_toml_string(),
                protocol_version: PROTOCOL_VERSION,
                ..Default::default()
            },
            status_path: run.as_ref().map(RunDir::status_json),
            journal_dir: run.as_ref().filter(|_| d.durable_acks).map(RunDir::checkpoints_dir),
            max_actors: d.max_actors,
            heartbeat: Default::default(),
            observed: Default::default(),
        };
        Self {
            spec,
            learner_loop,
            security,
            run,
            wait_final_eval: Duration::from_secs(d.wait_final_eval),
            limits: Limits::from_config(d),
            shutdown_grace: Duration::from_secs(d.shutdown_grace),
            watch: health::Watch {
                stall_after: Duration::from_secs(d.stall_after),
                actors_gone_after: (d.actors_gone_after > 0)
                    .then(|| Duration::from_secs(d.actors_gone_after)),
            },
            metrics: None,
        }
    }
}

/// Serves the learner on `listener` until the run is done or `shutdown` resolves. It
/// starts the learner loop on its own thread over `backend` (continuing from `resumed`,
/// the counters of a checkpoint), serves the handlers beside the health service, and at
/// the end stops the loop, which writes a final checkpoint; returns the loop's final
/// counters. The run is done once the budget is spent, every owed update is done and,
/// within [`Settings::wait_final_eval`], the final weights have been evaluated. Once
/// stopping, open streams are ended and connections still open after
/// [`Settings::shutdown_grace`] are dropped, whatever clients do.
pub async fn run<B: Backend>(
    listener: tokio::net::TcpListener,
    settings: Settings,
    backend: B,
    resumed: Option<ServiceState>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<ServiceState> {
    let Settings {
        spec,
        learner_loop,
        security,
        run,
        wait_final_eval,
        limits,
        shutdown_grace,
        watch: watch_limits,
        metrics,
    } = settings;
    let beat = learner_loop.heartbeat.clone();
    let observed = learner_loop.observed.clone();
    // Stops when this function returns (dropped).
    let _metrics = match metrics {
        Some(l) => Some(serve_metrics(&l, observed.clone(), beat.clone())?),
        None => None,
    };
    let logger = run.as_ref().map(RunLogger::new).transpose()?.map(Arc::new);
    let reported_version = Arc::new(AtomicU64::new(0));
    let eval_sink: grpc::EvalSink = {
        let (logger, reported) = (logger.clone(), reported_version.clone());
        Arc::new(move |env_step, cols| {
            if let Some(Err(e)) = logger.as_ref().map(|l| l.eval(env_step, cols)) {
                tracing::error!(error = %e, "cannot write eval.csv");
            }
            let v = cols.iter().find(|c| c.0 == "weights_version").map_or(0, |c| c.1 as u64);
            reported.fetch_max(v, Ordering::SeqCst);
        })
    };
    let train_log: Option<TrainLog> = logger.map(|logger| -> TrainLog {
        Box::new(move |step, stats| {
            let cols: Vec<(&str, f64)> = stats.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            if let Err(e) = logger.train(step, &cols) {
                tracing::error!(error = %e, "cannot write train.csv");
            }
        })
    });
    let (pub_tx, pub_rx) = watch::channel(Published::default());
    let (cmd_tx, cmd_rx) = mpsc::channel::<Command>();
    let the_loop = LearnerLoop::new(backend, learner_loop, resumed, pub_tx, train_log);
    let keys = ActorKeys::from_hex(&the_loop.state().actor_key)?;
    let (closing_tx, closing) = watch::channel(false);
    let thread_beat = beat.clone();
    let loop_thread = std::thread::Builder::new()
        .name("learner".into())
        .spawn(move || {
            // Health turns NOT_SERVING however the thread ends, a panic included.
            let _stopped = health::StopOnDrop(thread_beat);
            the_loop.run(cmd_rx)
        })
        .map_err(|e| LearnerError::Service(format!("starting the learner thread: {e}")))?;
    let guards = Guards { keys, limits, closing: closing.clone(), beat: beat.clone(), observed };
    let service = LearnerService::new(cmd_tx.clone(), pub_rx.clone(), spec, eval_sink, guards);
    let stop = async move {
        tokio::select! {
            _ = shutdown => {},
            _ = run_done(pub_rx, reported_version, wait_final_eval) => {
                tracing::info!("run done");
            }
        }
        // The loop refuses what waits, checkpoints and exits; that closes the weights
        // and ingest streams so the server can finish.
        let _ = cmd_tx.send(Command::Shutdown);
        let _ = closing_tx.send(true);
    };
    let grace = async move {
        let mut closing = closing;
        let _ = closing.wait_for(|c| *c).await;
        tokio::time::sleep(shutdown_grace).await;
    };
    tracing::info!(tls = security.tls.is_some(), token = security.token.is_some(), "serving");
    let health_only = match &security.health_port {
        Some(l) => Some(
            l.try_clone()
                .and_then(|l| {
                    l.set_nonblocking(true)?;
                    tokio::net::TcpListener::from_std(l)
                })
                .map_err(|e| LearnerError::Service(format!("the health port: {e}")))?,
        ),
        None => None,
    };
    let served = tokio::select! {
        r = serve(listener, service, &security, (beat, watch_limits, health_only), stop) => r,
        _ = grace => {
            tracing::warn!(grace_s = shutdown_grace.as_secs_f64(), "connections still open: dropping them");
            Ok(())
        }
    };
    let state = tokio::task::spawn_blocking(move || loop_thread.join())
        .await
        .map_err(|e| LearnerError::Service(format!("joining the learner thread: {e}")))?
        .map_err(|_| LearnerError::Service("the learner thread panicked".into()))??;
    served.map_err(|e| LearnerError::Service(format!("serving: {e}")))?;
    tracing::info!(
        env_steps = state.env_steps,
        updates = state.updates,
        episodes = state.episodes,
        "learner stopped"
    );
    Ok(state)
}

/// One seed of [`run_group`]: its listener, settings, backend and resumed counters.
pub type GroupMember<B> = (tokio::net::TcpListener, Settings, B, Option<ServiceState>);

/// Serves several learners in one process, member `k` on its own listener exactly as
/// [`run`] serves one (for the seeds of a batched group: [`backend::SeedBackend`]),
/// until each member's run is done or `shutdown` resolves; returns each member's
/// outcome in order. A member that fails (a seed whose losses diverged) stops alone.
pub async fn run_group<B: Backend>(
    members: Vec<GroupMember<B>>,
    shutdown: impl Future<Output = ()> + Send,
) -> Vec<Result<ServiceState>> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let runs = members.into_iter().map(|(listener, settings, backend, resumed)| {
        let mut stop = stop_rx.clone();
        let stopped = async move {
            let _ = stop.wait_for(|s| *s).await;
        };
        run(listener, settings, backend, resumed, stopped)
    });
    let all = futures::future::join_all(runs);
    tokio::pin!(all);
    tokio::select! {
        outcomes = &mut all => return outcomes,
        _ = shutdown => {
            let _ = stop_tx.send(true);
        }
    }
    all.await
}

/// Starts the metrics endpoint on (a clone of) `listener`.
fn serve_metrics(
    listener: &std::net::TcpListener,
    observed: Arc<prometheus::Observed>,
    beat: Arc<health::Heartbeat>,
) -> Result<iqrl_common::prom::MetricsServer> {
    let l = listener
        .try_clone()
        .map_err(|e| LearnerError::Service(format!("the metrics listener: {e}")))?;
    let render = Arc::new(move || prometheus::render(&observed, &beat));
    let server = iqrl_common::prom::MetricsServer::start(l, render, Default::default())?;
    tracing::info!(addr = %server.local_addr(), "serving Prometheus metrics on /metrics");
    Ok(server)
}

/// Resolves once the final weights are published and then, within `wait_final_eval`,
/// an evaluation of them has been reported; or at once when the loop has stopped (on an
/// error, which the join then reports).
async fn run_done(
    mut published: watch::Receiver<Published>,
    reported: Arc<AtomicU64>,
    wait_final_eval: Duration,
) {
    let final_version = loop {
        {
            let p = published.borrow_and_update();
            if p.is_final {
                break p.version;
            }
        }
        if published.changed().await.is_err() {
            return;
        }
    };
    let end = tokio::time::Instant::now() + wait_final_eval;
    while tokio::time::Instant::now() < end && reported.load(Ordering::SeqCst) < final_version {
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Let actors read their last acks before the streams close.
    tokio::time::sleep(Duration::from_millis(500)).await;
}

/// Transport security of the service.
#[derive(Debug, Clone, Default)]
pub struct Security {
    /// Every RPC must carry `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM certificate chain and private key: serve TLS (rustls).
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// A second, plaintext listener that serves only the health service: for probes
    /// that can speak neither TLS nor send the token (Kubernetes' gRPC probes) when the
    /// learner's port serves TLS.
    pub health_port: Option<Arc<std::net::TcpListener>>,
}

/// The bearer-token check every learner RPC passes first. The standard health service
/// is exempt: it tells only whether the learner is serving, and Kubernetes' native gRPC
/// probe can send no metadata (deploy/k8s/base/learner-statefulset.yaml).
#[derive(Clone)]
pub struct TokenCheck {
    expected: Option<Arc<Vec<u8>>>,
}

impl TokenCheck {
    /// Checks for `token`, or lets everything through when `None`.
    pub fn new(token: Option<&str>) -> Self {
        Self { expected: token.map(|t| Arc::new(format!("Bearer {t}").into_bytes())) }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(req) };
        let got = req.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        if constant_time_eq(got, expected) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(
                "authorization: missing or wrong bearer token; pass the learner's --token-file",
            ))
        }
    }
}

/// Compares without an early exit, so the time taken does not tell how many leading
/// bytes of a guess were right (only the length may leak, which the token's fixed
/// format gives away anyway).
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

/// Serves `service` and the health service on `listener` until `shutdown` resolves,
/// at most [`Limits::connections`] connections at once and
/// [`Limits::streams_per_connection`] streams on each; health follows `beat`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: LearnerService,
    security: &Security,
    (beat, watch, health_only): HealthSettings,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let check = TokenCheck::new(security.token.as_deref());
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    let watcher = tokio::spawn(health::watch(health, beat, watch));
    // The plaintext health-only port ends with the task (aborted below).
    let health_server = health_only.map(|l| {
        let incoming = tokio_stream::wrappers::TcpListenerStream::new(l);
        let only_health = Server::builder().add_service(health_service.clone());
        tokio::spawn(only_health.serve_with_incoming(incoming))
    });
    let limits = service.limits().clone();
    let learner = LearnerServer::new(service)
        .max_decoding_message_size(limits.message_bytes)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    // HTTP/2 pings find peers that vanished without closing their connection.
    let mut builder = Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(limits.streams_per_connection);
    if let Some((cert, key)) = &security.tls {
        builder =
            builder.tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))?;
    }
    let incoming = connections::incoming(listener, limits.connections);
    let served = builder
        .add_service(health_service)
        .add_service(InterceptedService::new(learner, check))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await;
    watcher.abort();
    if let Some(h) = health_server {
        h.abort();
    }
    served
}

/// The heartbeat health follows, when it turns, and the plaintext health-only listener.
pub type HealthSettings = (Arc<health::Heartbeat>, health::Watch, Option<tokio::net::TcpListener>);

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    #[test]
    fn token_check() {
        let mut c = TokenCheck::new(Some("s3cret"));
        let mut req = Request::new(());
        req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(c.call(req).is_ok());
        let mut req = Request::new(());
        req.metadata_mut().insert("authorization", "Bearer s3creT".parse().unwrap());
        assert_eq!(c.call(req).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(c.call(Request::new(())).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert!(TokenCheck::new(None).call(Request::new(())).is_ok());
    }
}
