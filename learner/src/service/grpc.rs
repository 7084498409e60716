//! The `iqrl.v1.Learner` service: a plain struct holding the channel to the learner
//! thread and the published weights, implementing the generated trait. Each handler
//! first checks the caller's actor secret ([`super::identity`]), then validates what it
//! can on its own (sizes against the limits, dims, finiteness, bounds) and only then
//! asks the learner thread, which alone owns the replay buffer and the counters.

use std::pin::Pin;
use std::sync::{mpsc, Arc};

use futures::Stream;
use iqrl_common::proto::learner_server::Learner;
use iqrl_common::proto::{
    Ack, EvalReply, EvalReport, HelloReply, HelloRequest, RegisterReply, RegisterRequest, Role,
    TransitionChunk, WeightsRequest, WeightsUpdate,
};
use tokio::sync::{oneshot, watch};
use tonic::{Request, Response, Status, Streaming};

use iqrl_common::TaskSpec;

use super::health::Heartbeat;
use super::identity::ActorKeys;
use super::prometheus::Observed;
use super::state::{Command, Published};
use super::validate::{self, Limits};

/// Writes one evaluation row: `(env_step, columns)`.
pub type EvalSink = Arc<dyn Fn(u64, &[(&str, f64)]) + Send + Sync>;

/// The service state the handlers share.
#[derive(Clone)]
pub struct LearnerService {
    cmd: mpsc::Sender<Command>,
    published: watch::Receiver<Published>,
    shape: Arc<TaskSpec>,
    eval_sink: EvalSink,
    /// Envs per registered actor id, for validating chunks without the thread.
    envs: Arc<std::sync::Mutex<std::collections::HashMap<u64, usize>>>,
    guards: Arc<Guards>,
}

/// What the handlers check callers against, and when they stop.
pub struct Guards {
    /// Actor secrets.
    pub keys: ActorKeys,
    /// Sizes of requests.
    pub limits: Limits,
    /// Turns true when the service stops: streams close even when clients keep them open.
    pub closing: watch::Receiver<bool>,
    /// Counts open ingest streams (for health's "every train actor gone").
    pub beat: Arc<Heartbeat>,
    /// What the metrics endpoint reports: acks, refusals, latencies, subscriptions.
    pub observed: Arc<Observed>,
}

impl LearnerService {
    /// A service in front of the learner loop, checking what actors send against `shape`.
    pub fn new(
        cmd: mpsc::Sender<Command>,
        published: watch::Receiver<Published>,
        shape: TaskSpec,
        eval_sink: EvalSink,
        guards: Guards,
    ) -> Self {
        let (shape, guards) = (Arc::new(shape), Arc::new(guards));
        Self { cmd, published, shape, eval_sink, envs: Default::default(), guards }
    }

    /// The limits requests are checked against.
    pub fn limits(&self) -> &Limits {
        &self.guards.limits
    }

    /// The checks of a chunk before the thread sees it: the sender's secret, then its
    /// registration, then every size and number.
    fn check_chunk(&self, chunk: &TransitionChunk) -> Result<(), Status> {
        let id = chunk.actor_id;
        self.guards.keys.check("Ingest", id, false, &chunk.actor_secret)?;
        let envs = self.envs.lock().expect("not poisoned").get(&id).copied();
        let Some(n) = envs else {
            return Err(Status::failed_precondition(format!(
                "actor_id: {id} is not registered with this learner; call Register first"
            )));
        };
        validate::chunk(chunk, &self.shape, n, &self.guards.limits)
    }

    async fn ask<T>(&self, make: impl FnOnce(oneshot::Sender<T>) -> Command) -> Result<T, Status> {
        let (tx, rx) = oneshot::channel();
        self.cmd.send(make(tx)).map_err(|_| Status::unavailable("the learner is shutting down"))?;
        rx.await.map_err(|_| Status::unavailable("the learner is shutting down"))
    }
}

fn to_update(p: &Published, with_weights: bool) -> WeightsUpdate {
    WeightsUpdate {
        version: p.version,
        safetensors: if with_weights { p.weights.clone() } else { Default::default() },
        counters: Some(p.counters),
        version_env_step: p.version_env_step,
        is_final: p.is_final,
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn hello(&self, _request: Request<HelloRequest>) -> Result<Response<HelloReply>, Status> {
        Ok(Response::new(HelloReply {
            protocol_version: iqrl_common::proto::PROTOCOL_VERSION,
            task: self.shape.task.clone(),
            action_repeat: self.shape.action_repeat,
        }))
    }

    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterReply>, Status> {
        let req = request.into_inner();
        validate::registration(&req, &self.shape, &self.guards.limits)?;
        let eval = req.role == Role::Eval as i32;
        if req.actor_id != 0 {
            self.guards.keys.check("Register", req.actor_id, eval, &req.actor_secret)?;
        }
        let mut reply = self
            .ask(|reply| Command::Register {
                eval,
                num_envs: req.num_envs,
                actor_id: req.actor_id,
                next_seq: req.next_seq,
                reply,
            })
            .await??;
        reply.actor_secret = self.guards.keys.secret(reply.actor_id, eval);
        self.envs.lock().expect("not poisoned").insert(reply.actor_id, req.num_envs as usize);
        Ok(Response::new(reply))
    }

    type IngestStream = BoxStream<Ack>;

    async fn ingest(
        &self,
        request: Request<Streaming<TransitionChunk>>,
    ) -> Result<Response<Self::IngestStream>, Status> {
        let mut inbound = request.into_inner();
        let this = self.clone();
        let mut closing = self.guards.closing.clone();
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<Ack, Status>>(16);
        let idle = self.guards.limits.idle_stream;
        tokio::spawn(async move {
            let _open = this.guards.beat.stream_opened();
            loop {
                let next = tokio::select! {
                    m = inbound.message() => Some(m),
                    // Stopping: end the stream even if the client keeps it open idle.
                    _ = closing.wait_for(|c| *c) => break,
                    _ = sleep_or_never(idle) => None,
                };
                let Some(next) = next else {
                    // Transient: an actor with something to send opens a new stream.
                    let why = "ingest: no chunk within distributed.idle_stream_timeout";
                    let _ = tx.send(Err(Status::deadline_exceeded(why))).await;
                    break;
                };
                let chunk = match next {
                    Ok(Some(c)) => c,
                    Ok(None) => break,
                    Err(e) => {
                        // A message over the size limit, or the client went away: tell
                        // it why (when it still listens).
                        if e.code() == tonic::Code::OutOfRange {
                            this.guards.observed.refused(&e);
                        }
                        tracing::debug!(error = %e, "ingest stream ended");
                        let _ = tx.send(Err(e)).await;
                        break;
                    }
                };
                let (arrived, acted_with) = (std::time::Instant::now(), chunk.weights_version);
                let answer = match this.check_chunk(&chunk) {
                    Err(s) => Err(s),
                    Ok(()) => match this.ask(|reply| Command::Insert { chunk, reply }).await {
                        Ok(r) => r,
                        Err(s) => Err(s),
                    },
                };
                match answer {
                    Ok(Some((acked_seq, counters))) => {
                        let newest = this.published.borrow().version;
                        let lag = (acted_with > 0).then(|| newest.saturating_sub(acted_with));
                        this.guards.observed.acked(arrived.elapsed(), lag);
                        let ack = Ack { acked_seq, counters: Some(counters) };
                        if tx.send(Ok(ack)).await.is_err() {
                            break;
                        }
                    }
                    // The budget is spent: the chunk is not stored and not acknowledged.
                    Ok(None) => {
                        this.guards.observed.refused_budget_spent();
                        break;
                    }
                    Err(s) => {
                        this.guards.observed.refused(&s);
                        tracing::warn!(code = ?s.code(), message = s.message(), "chunk refused");
                        let _ = tx.send(Err(s)).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    type WeightsStream = BoxStream<WeightsUpdate>;

    async fn weights(
        &self,
        request: Request<WeightsRequest>,
    ) -> Result<Response<Self::WeightsStream>, Status> {
        let req = request.into_inner();
        self.guards.keys.check_any("Weights", req.actor_id, &req.actor_secret)?;
        let mut rx = self.published.clone();
        let mut closing = self.guards.closing.clone();
        let observed = self.guards.observed.clone();
        let stream = async_stream_from(move |tx| async move {
            let _open = observed.weights_stream_opened();
            let mut sent_version = 0;
            loop {
                let update = {
                    let p = rx.borrow_and_update();
                    let fresh = p.version != sent_version;
                    sent_version = p.version;
                    to_update(&p, fresh)
                };
                if tx.send(Ok(update)).await.is_err() {
                    return;
                }
                tokio::select! {
                    r = rx.changed() => if r.is_err() { return },
                    _ = closing.wait_for(|c| *c) => return,
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn report_eval(
        &self,
        request: Request<EvalReport>,
    ) -> Result<Response<EvalReply>, Status> {
        let r = request.into_inner();
        self.guards.keys.check("ReportEval", r.actor_id, true, &r.actor_secret)?;
        let most = self.guards.limits.eval_returns;
        if r.returns.len() as u64 > most {
            return Err(validate::over("returns", r.returns.len(), most, "max_eval_returns"));
        }
        if r.returns.is_empty() {
            return Err(Status::invalid_argument("returns: empty; send at least one episode"));
        }
        if let Some(j) = r.returns.iter().position(|x| !x.is_finite()) {
            return Err(Status::invalid_argument(format!("returns[{j}]: not a finite number")));
        }
        let returns = iqrl_common::env::return_columns(&r.returns);
        tracing::info!(
            env_step = r.version_env_step,
            version = r.weights_version,
            return_mean = returns[0].1,
            "evaluation"
        );
        // The synchronous trainer's eval.csv columns, in its order, then the version.
        let extra = self.ask(|reply| Command::EvalColumns { reply }).await??;
        let mut cols: Vec<(String, f64)> = vec![("episode".into(), r.episodes as f64)];
        cols.extend(returns.map(|(k, v)| (k.to_string(), v)));
        cols.extend(extra);
        cols.push(("weights_version".into(), r.weights_version as f64));
        let sink = self.eval_sink.clone();
        tokio::task::spawn_blocking(move || {
            let refs: Vec<(&str, f64)> = cols.iter().map(|(n, v)| (n.as_str(), *v)).collect();
            sink(r.version_env_step, &refs)
        })
        .await
        .map_err(|e| Status::internal(format!("eval log: {e}")))?;
        Ok(Response::new(EvalReply {}))
    }
}

/// Sleeps for `d`, or for ever when `None`.
async fn sleep_or_never(d: Option<std::time::Duration>) {
    match d {
        Some(d) => tokio::time::sleep(d).await,
        None => std::future::pending().await,
    }
}

/// A stream fed by a task that gets the sending half of a small channel.
fn async_stream_from<T, F, Fut>(f: F) -> BoxStream<T>
where
    T: Send + 'static,
    F: FnOnce(tokio::sync::mpsc::Sender<Result<T, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tokio::spawn(f(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}
