//! The gRPC client of the learner service, as an actor uses it: a [`Link`] runs on a
//! small tokio runtime of its own beside the (blocking) environment loop and keeps
//!
//! - an **outbox** of transition chunks, each kept until the learner acknowledges its
//!   sequence number; the environment loop blocks when `window` chunks are pending
//!   (that is how the learner's rate limiter holds actors back);
//! - the **ingest session**: register, stream every pending chunk, drop acknowledged
//!   ones; on any transport failure it reconnects with capped exponential backoff,
//!   re-registers with its actor id and lowest pending sequence number, and resends
//!   what was not acknowledged (the learner drops what it already stored);
//! - the **weights subscription**: the newest weights and counters, reconnecting too.
//!
//! Refusals that retrying cannot fix (INVALID_ARGUMENT, FAILED_PRECONDITION,
//! UNAUTHENTICATED, PERMISSION_DENIED) stop the link and are reported by
//! [`Link::failure`].

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use iqrl_common::proto::learner_client::LearnerClient;
use iqrl_common::proto::{
    Counters, EvalReport, HelloReply, HelloRequest, RegisterReply, RegisterRequest,
    TransitionChunk, WeightsRequest, MAX_MESSAGE_BYTES,
};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};

use crate::error::{ActorError, Result};

/// Where the learner is and how to talk to it.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// `http://127.0.0.1:50051`, or `https://...` with TLS.
    pub url: String,
    /// Bearer token sent with every RPC.
    pub token: Option<String>,
    /// PEM of the CA that signed the learner's certificate: use TLS.
    pub tls_ca: Option<Vec<u8>>,
    /// Name the learner's certificate is for (default: the URL's host).
    pub tls_domain: Option<String>,
    /// Give up when no connection succeeds for this long.
    pub give_up_after: Duration,
    /// Chunks that may wait unacknowledged before the environment loop blocks.
    pub window: usize,
    /// Fault injection for tests: tear the ingest session down after every this many
    /// acks read and resend all unacknowledged ones, ignoring what the learner says
    /// it has stored (so the learner's duplicate dropping is exercised).
    pub chaos_reconnect_every: Option<u64>,
    /// Set by a signal handler: blocking calls return instead of waiting on.
    pub interrupt: Arc<AtomicBool>,
}

/// Adds the bearer token to every request.
#[derive(Clone)]
pub struct AddToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for AddToken {
    fn call(&mut self, mut req: Request<()>) -> std::result::Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The generated client with the token interceptor.
pub type Client = LearnerClient<InterceptedService<Channel, AddToken>>;

/// Opens one connection (no retry).
pub async fn connect(o: &ClientOptions) -> Result<Client> {
    let net = |e: tonic::transport::Error| ActorError::Net(format!("{}: {e:?}", o.url));
    let mut ep = Endpoint::from_shared(o.url.clone())
        .map_err(|e| ActorError::Net(format!("learner URL `{}`: {e}", o.url)))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20));
    if let Some(ca) = &o.tls_ca {
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some(d) = &o.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep.tls_config(tls).map_err(net)?;
    }
    let channel = ep.connect().await.map_err(net)?;
    let token = match &o.token {
        Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| {
            ActorError::Net("the token has characters not allowed in a header".into())
        })?),
        None => None,
    };
    Ok(LearnerClient::with_interceptor(channel, AddToken(token))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Asks the learner what it trains (retrying with backoff until `give_up_after`).
pub fn hello(o: &ClientOptions) -> Result<HelloReply> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| ActorError::Net(format!("tokio runtime: {e}")))?;
    rt.block_on(async {
        let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
        let start = Instant::now();
        loop {
            let err = match connect(o).await {
                Ok(mut c) => match c.hello(HelloRequest {}).await {
                    Ok(r) => return Ok(r.into_inner()),
                    Err(s) if is_permanent(&s) => return Err(ActorError::Net(status_text(&s))),
                    Err(s) => status_text(&s),
                },
                Err(e) => e.to_string(),
            };
            if start.elapsed() > o.give_up_after {
                return Err(ActorError::Net(format!(
                    "no learner at {} for {:?}: {err}",
                    o.url, o.give_up_after
                )));
            }
            let d = backoff.delay();
            tracing::info!(error = %err, retry_in_ms = d.as_millis() as u64, "learner not reachable");
            tokio::time::sleep(d).await;
        }
    })
}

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
}

/// Whether retrying cannot help.
pub fn is_permanent(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::InvalidArgument
            | Code::FailedPrecondition
            | Code::Unauthenticated
            | Code::PermissionDenied
            | Code::Unimplemented
    )
}

/// The newest weights the link has received.
#[derive(Debug, Clone)]
pub struct Weights {
    /// Version.
    pub version: u64,
    /// Safetensors of encoder and actor.
    pub bytes: bytes::Bytes,
    /// Env steps stored when it was made.
    pub version_env_step: u64,
    /// No newer version will come.
    pub is_final: bool,
}

#[derive(Debug, Default)]
struct Outbox {
    pending: VecDeque<TransitionChunk>,
    next_seq: u64,
    acked_chunks: u64,
    acked_transitions: u64,
}

struct Shared {
    opts: ClientOptions,
    request: Mutex<RegisterRequest>,
    outbox: Mutex<Outbox>,
    room: Condvar,
    more: tokio::sync::Notify,
    counters: Mutex<Counters>,
    weights: Mutex<Option<Weights>>,
    failure: Mutex<Option<String>>,
    stop: AtomicBool,
    reconnects: std::sync::atomic::AtomicU64,
}

/// A live connection to the learner; see the module doc.
pub struct Link {
    shared: Arc<Shared>,
    rt: Option<tokio::runtime::Runtime>,
    client: Client,
}

fn transitions(c: &TransitionChunk) -> u64 {
    c.segments.iter().map(|s| s.rewards.len() as u64).sum()
}

impl Link {
    /// Connects and registers (retrying with backoff until `give_up_after`), then starts
    /// the ingest session (train role) and the weights subscription.
    pub fn start(
        opts: ClientOptions,
        request: RegisterRequest,
        ingest: bool,
    ) -> Result<(Self, RegisterReply)> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| ActorError::Net(format!("tokio runtime: {e}")))?;
        let shared = Arc::new(Shared {
            opts,
            request: Mutex::new(request),
            outbox: Mutex::new(Outbox::default()),
            room: Condvar::new(),
            more: tokio::sync::Notify::new(),
            counters: Mutex::new(Counters::default()),
            weights: Mutex::new(None),
            failure: Mutex::new(None),
            stop: AtomicBool::new(false),
            reconnects: Default::default(),
        });
        let (client, reply) = rt.block_on(register_with_retry(&shared))?;
        {
            let mut ob = shared.outbox.lock().expect("not poisoned");
            ob.next_seq = reply.next_seq;
        }
        shared.request.lock().expect("not poisoned").actor_id = reply.actor_id;
        if ingest {
            rt.spawn(ingest_loop(shared.clone(), client.clone()));
        }
        rt.spawn(weights_loop(shared.clone(), client.clone()));
        Ok((Self { shared, rt: Some(rt), client }, reply))
    }

    /// Queues a chunk (its `seq` and `actor_id` are filled in here); blocks while the
    /// window is full. Returns the sequence number given.
    pub fn push(&self, mut chunk: TransitionChunk) -> Result<u64> {
        let mut ob = self.shared.outbox.lock().expect("not poisoned");
        while ob.pending.len() >= self.shared.opts.window.max(1) {
            self.check()?;
            if self.counters().done || self.shared.opts.interrupt.load(Ordering::SeqCst) {
                return Ok(ob.next_seq);
            }
            ob = self.shared.room.wait_timeout(ob, Duration::from_millis(200)).expect("ok").0;
        }
        self.check()?;
        chunk.seq = ob.next_seq;
        chunk.actor_id = self.shared.request.lock().expect("not poisoned").actor_id;
        ob.next_seq += 1;
        let seq = chunk.seq;
        ob.pending.push_back(chunk);
        drop(ob);
        self.shared.more.notify_one();
        Ok(seq)
    }

    /// Waits up to `timeout` until every queued chunk is acknowledged. It keeps waiting
    /// after the run is done: the learner answers every chunk it received (the one that
    /// completed the budget included), and an actor that left early would miscount what
    /// was stored.
    pub fn flush(&self, timeout: Duration) -> Result<bool> {
        let end = Instant::now() + timeout;
        let mut ob = self.shared.outbox.lock().expect("not poisoned");
        while !ob.pending.is_empty()
            && Instant::now() < end
            && !self.shared.opts.interrupt.load(Ordering::SeqCst)
        {
            self.check()?;
            ob = self.shared.room.wait_timeout(ob, Duration::from_millis(100)).expect("ok").0;
        }
        Ok(ob.pending.is_empty())
    }

    /// The failure that stopped the link, as an error.
    pub fn check(&self) -> Result<()> {
        match self.failure() {
            Some(f) => Err(ActorError::Net(f)),
            None => Ok(()),
        }
    }

    /// The failure that stopped the link, if any.
    pub fn failure(&self) -> Option<String> {
        self.shared.failure.lock().expect("not poisoned").clone()
    }

    /// The newest counters (from acks and the weights stream).
    pub fn counters(&self) -> Counters {
        *self.shared.counters.lock().expect("not poisoned")
    }

    /// The newest weights if newer than `have`.
    pub fn weights_newer_than(&self, have: u64) -> Option<Weights> {
        self.shared
            .weights
            .lock()
            .expect("not poisoned")
            .as_ref()
            .filter(|w| w.version > have)
            .cloned()
    }

    /// `(chunks, transitions)` acknowledged so far.
    pub fn acked(&self) -> (u64, u64) {
        let ob = self.shared.outbox.lock().expect("not poisoned");
        (ob.acked_chunks, ob.acked_transitions)
    }

    /// Ingest sessions opened after the first.
    pub fn reconnects(&self) -> u64 {
        self.shared.reconnects.load(Ordering::Relaxed)
    }

    /// Sends an evaluation report (retrying on transport errors).
    pub fn report_eval(&self, report: EvalReport) -> Result<()> {
        let mut client = self.client.clone();
        let shared = self.shared.clone();
        self.rt.as_ref().expect("running").block_on(async move {
            let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
            let start = Instant::now();
            loop {
                match client.report_eval(report.clone()).await {
                    Ok(_) => return Ok(()),
                    Err(s) if is_permanent(&s) => return Err(ActorError::Net(status_text(&s))),
                    Err(s) if start.elapsed() > shared.opts.give_up_after => {
                        return Err(ActorError::Net(status_text(&s)))
                    }
                    Err(_) => {
                        tokio::time::sleep(backoff.delay()).await;
                        if let Ok((c, _)) = register_with_retry(&shared).await {
                            client = c;
                        }
                    }
                }
            }
        })
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.more.notify_waiters();
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

fn status_text(s: &Status) -> String {
    format!("the learner refused: {:?}: {}", s.code(), s.message())
}

fn fail(shared: &Shared, why: String) {
    tracing::error!(error = %why, "link to the learner stopped");
    *shared.failure.lock().expect("not poisoned") = Some(why);
    shared.stop.store(true, Ordering::SeqCst);
    shared.room.notify_all();
}

/// Connects and registers, with backoff, until it works or `give_up_after` passes.
async fn register_with_retry(shared: &Shared) -> Result<(Client, RegisterReply)> {
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
    let start = Instant::now();
    loop {
        let req = {
            let mut r = shared.request.lock().expect("not poisoned").clone();
            let ob = shared.outbox.lock().expect("not poisoned");
            r.next_seq = ob.pending.front().map_or(ob.next_seq, |c| c.seq);
            r
        };
        let err = match connect(&shared.opts).await {
            Ok(mut c) => match c.register(req).await {
                Ok(reply) => return Ok((c, reply.into_inner())),
                Err(s) if is_permanent(&s) => return Err(ActorError::Net(status_text(&s))),
                Err(s) => status_text(&s),
            },
            Err(e) => e.to_string(),
        };
        if start.elapsed() > shared.opts.give_up_after {
            return Err(ActorError::Net(format!(
                "no learner at {} for {:?}: {err}",
                shared.opts.url, shared.opts.give_up_after
            )));
        }
        if shared.stop.load(Ordering::SeqCst) {
            return Err(ActorError::Net("stopped".into()));
        }
        let d = backoff.delay();
        tracing::info!(error = %err, retry_in_ms = d.as_millis() as u64, "learner not reachable");
        tokio::time::sleep(d).await;
    }
}

/// Streams pending chunks and takes acks, reconnecting as needed.
async fn ingest_loop(shared: Arc<Shared>, first: Client) {
    let mut client = Some(first);
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
    let mut first_session = true;
    while !shared.stop.load(Ordering::SeqCst) {
        let mut c = match client.take() {
            Some(c) => c,
            None => match register_with_retry(&shared).await {
                Ok((c, reply)) => {
                    if shared.opts.chaos_reconnect_every.is_none() {
                        let mut ob = shared.outbox.lock().expect("not poisoned");
                        while ob.pending.front().is_some_and(|p| p.seq < reply.next_seq) {
                            // Stored by the learner before the connection broke.
                            let p = ob.pending.pop_front().expect("some");
                            ob.acked_chunks += 1;
                            ob.acked_transitions += transitions(&p);
                        }
                        ob.next_seq = ob.next_seq.max(reply.next_seq);
                        shared.room.notify_all();
                    }
                    c
                }
                Err(e) => return fail(&shared, e.to_string()),
            },
        };
        if !first_session {
            shared.reconnects.fetch_add(1, Ordering::Relaxed);
        }
        first_session = false;
        match session(&shared, &mut c).await {
            Ok(()) => return,
            Err(s) if is_permanent(&s) => return fail(&shared, status_text(&s)),
            Err(s) => {
                // Done and nothing unacknowledged: no reason to reconnect. With chunks
                // still pending (a session lost after the last insert), reconnect so that
                // the learner acknowledges them (it answers resends of stored chunks);
                // `Link::flush` bounds how long the actor waits for that.
                let done = shared.counters.lock().expect("not poisoned").done;
                if done && shared.outbox.lock().expect("not poisoned").pending.is_empty() {
                    return;
                }
                let d = backoff.delay();
                tracing::info!(error = %s.message(), retry_in_ms = d.as_millis() as u64, "ingest session lost");
                tokio::time::sleep(d).await;
            }
        }
        if backoff.next > Duration::from_secs(1) && shared.opts.chaos_reconnect_every.is_some() {
            backoff.reset();
        }
    }
}

/// One ingest stream: send from the oldest pending chunk on, take acks.
async fn session(shared: &Arc<Shared>, client: &mut Client) -> std::result::Result<(), Status> {
    let (tx, rx) = tokio::sync::mpsc::channel::<TransitionChunk>(4);
    let sender_shared = shared.clone();
    let chaos = shared.opts.chaos_reconnect_every;
    let sender = tokio::spawn(async move {
        let s = sender_shared;
        let mut next = s.outbox.lock().expect("not poisoned").pending.front().map(|c| c.seq);
        loop {
            if s.stop.load(Ordering::SeqCst) {
                return;
            }
            let notified = s.more.notified();
            let chunk = {
                let ob = s.outbox.lock().expect("not poisoned");
                let from = next.unwrap_or(ob.next_seq);
                ob.pending.iter().find(|c| c.seq >= from).cloned()
            };
            match chunk {
                Some(c) => {
                    next = Some(c.seq + 1);
                    if tx.send(c).await.is_err() {
                        return;
                    }
                }
                None => {
                    if next.is_none() {
                        next = Some(s.outbox.lock().expect("not poisoned").next_seq);
                    }
                    let _ = tokio::time::timeout(Duration::from_millis(500), notified).await;
                }
            }
        }
    });
    let outbound = tokio_stream::wrappers::ReceiverStream::new(rx);
    let result = async {
        let mut acks = client.ingest(outbound).await?.into_inner();
        let mut seen = 0u64;
        loop {
            if chaos.is_some_and(|n| seen >= n) {
                // Chunks sent after the last ack read are (likely) stored but not
                // acknowledged here: they will be resent.
                return Err(Status::unavailable("chaos: session torn down on purpose"));
            }
            let msg = acks.message().await?;
            seen += 1;
            let Some(ack) = msg else {
                // The learner closed the stream: the run is done, or it is shutting down.
                if shared.counters.lock().expect("not poisoned").done {
                    return Ok(());
                }
                return Err(Status::unavailable("the learner closed the ingest stream"));
            };
            let mut ob = shared.outbox.lock().expect("not poisoned");
            while ob.pending.front().is_some_and(|p| p.seq <= ack.acked_seq) {
                let p = ob.pending.pop_front().expect("some");
                ob.acked_chunks += 1;
                ob.acked_transitions += transitions(&p);
            }
            drop(ob);
            shared.room.notify_all();
            if let Some(c) = ack.counters {
                *shared.counters.lock().expect("not poisoned") = c;
                if c.done {
                    shared.room.notify_all();
                }
            }
        }
    }
    .await;
    sender.abort();
    result
}

/// Keeps the newest weights and counters, resubscribing after failures.
async fn weights_loop(shared: Arc<Shared>, first: Client) {
    let mut client = first;
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
    while !shared.stop.load(Ordering::SeqCst) {
        let actor_id = shared.request.lock().expect("not poisoned").actor_id;
        let r = async {
            let mut s = client.weights(WeightsRequest { actor_id }).await?.into_inner();
            while let Some(u) = s.message().await? {
                backoff.reset();
                if let Some(c) = u.counters {
                    let mut mine = shared.counters.lock().expect("not poisoned");
                    if c.env_steps >= mine.env_steps {
                        *mine = c;
                    }
                }
                if !u.safetensors.is_empty() {
                    *shared.weights.lock().expect("not poisoned") = Some(Weights {
                        version: u.version,
                        bytes: u.safetensors,
                        version_env_step: u.version_env_step,
                        is_final: u.is_final,
                    });
                }
            }
            Ok::<(), Status>(())
        }
        .await;
        if shared.counters.lock().expect("not poisoned").done {
            return;
        }
        if let Err(s) = &r {
            if is_permanent(s) {
                return fail(&shared, status_text(s));
            }
        }
        tokio::time::sleep(backoff.delay()).await;
        // Reconnect through registration so a restarted learner knows the id.
        match register_with_retry(&shared).await {
            Ok((c, _)) => client = c,
            Err(e) => return fail(&shared, e.to_string()),
        }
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
}
