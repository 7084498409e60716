//! [`Link`]: the live connection of one actor to the learner (see the module doc of
//! [`crate::client`]).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use iqrl_common::proto::{
    Counters, EvalReport, RegisterReply, RegisterRequest, TransitionChunk, WeightsRequest,
};
use tonic::Status;

use super::retry::{is_permanent, retry, status_text, Backoff};
use super::{connect, Client, ClientOptions};
use crate::error::{ActorError, Result};
use crate::metrics::{ActorMetrics, LinkView};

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
    /// Chunks that may wait unacknowledged (starts as `opts.window`).
    window: AtomicUsize,
    /// What the metrics endpoint reports beyond the outbox.
    metrics: Arc<ActorMetrics>,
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
            window: AtomicUsize::new(opts.window),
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
            metrics: Default::default(),
        });
        let (client, reply) = rt.block_on(register_with_retry(&shared))?;
        {
            let mut ob = shared.outbox.lock().expect("not poisoned");
            ob.next_seq = reply.next_seq;
        }
        {
            // Kept for every later call, across reconnects and learner restarts.
            let mut r = shared.request.lock().expect("not poisoned");
            r.actor_id = reply.actor_id;
            r.actor_secret = reply.actor_secret.clone();
        }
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
        let waited = Instant::now();
        let blocked = |m: &ActorMetrics| {
            let ns = waited.elapsed().as_nanos() as u64;
            m.blocked_nanos.fetch_add(ns, Ordering::Relaxed);
        };
        if ob.pending.len() >= self.shared.window.load(Ordering::Relaxed).max(1) {
            while ob.pending.len() >= self.shared.window.load(Ordering::Relaxed).max(1) {
                self.check()?;
                if self.counters().done || self.shared.opts.interrupt.load(Ordering::SeqCst) {
                    blocked(&self.shared.metrics);
                    return Ok(ob.next_seq);
                }
                ob = self.shared.room.wait_timeout(ob, Duration::from_millis(200)).expect("ok").0;
            }
            blocked(&self.shared.metrics);
        }
        self.check()?;
        self.shared.metrics.chunks_queued.fetch_add(1, Ordering::Relaxed);
        chunk.seq = ob.next_seq;
        (chunk.actor_id, chunk.actor_secret) = self.shared.identity();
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

    /// Sets how many chunks may wait unacknowledged (the learner's
    /// `distributed.window`, known only once registered).
    pub fn set_window(&self, window: usize) {
        self.shared.window.store(window, Ordering::Relaxed);
        self.shared.room.notify_all();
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

    /// The counters the rollout adds to for the metrics endpoint.
    pub fn metrics(&self) -> &ActorMetrics {
        &self.shared.metrics
    }

    /// Renders this actor's metrics at each call (for the metrics endpoint, which may
    /// outlive nothing but the process: it holds the link's shared state only).
    pub fn metrics_render(&self, role: &'static str) -> iqrl_common::prom::http::Render {
        let shared = self.shared.clone();
        std::sync::Arc::new(move || {
            let (acked_chunks, acked_transitions, pending) = {
                let ob = shared.outbox.lock().expect("not poisoned");
                (ob.acked_chunks, ob.acked_transitions, ob.pending.len() as u64)
            };
            let received_version =
                shared.weights.lock().expect("not poisoned").as_ref().map_or(0, |w| w.version);
            let view = LinkView {
                role,
                actor_id: shared.identity().0,
                acked_chunks,
                acked_transitions,
                pending,
                reconnects: shared.reconnects.load(Ordering::Relaxed),
                received_version,
                counters: *shared.counters.lock().expect("not poisoned"),
            };
            crate::metrics::render(&shared.metrics, &view)
        })
    }

    /// Sends an evaluation report (retrying on transport errors, re-registering before
    /// each new attempt); its actor id and secret are filled in here.
    pub fn report_eval(&self, mut report: EvalReport) -> Result<()> {
        (report.actor_id, report.actor_secret) = self.shared.identity();
        let shared = self.shared.clone();
        let mut client = Some(self.client.clone());
        self.rt.as_ref().expect("running").block_on(async move {
            let o = &shared.opts;
            retry(&o.url, o.give_up_after, &shared.stop, || {
                let (shared, report, first) = (shared.clone(), report.clone(), client.take());
                async move {
                    let mut c = match first {
                        Some(c) => c,
                        None => register_once(&shared).await?.0,
                    };
                    c.report_eval(report).await?;
                    Ok(())
                }
            })
            .await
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

impl Shared {
    /// The actor id and secret registration answered.
    fn identity(&self) -> (u64, Vec<u8>) {
        let r = self.request.lock().expect("not poisoned");
        (r.actor_id, r.actor_secret.clone())
    }
}

fn fail(shared: &Shared, why: String) {
    tracing::error!(error = %why, "link to the learner stopped");
    *shared.failure.lock().expect("not poisoned") = Some(why);
    shared.stop.store(true, Ordering::SeqCst);
    shared.room.notify_all();
}

/// One connection and registration, stating the lowest pending sequence number.
async fn register_once(
    shared: &Shared,
) -> std::result::Result<(Client, RegisterReply), super::retry::Failure> {
    let req = {
        let mut r = shared.request.lock().expect("not poisoned").clone();
        let ob = shared.outbox.lock().expect("not poisoned");
        r.next_seq = ob.pending.front().map_or(ob.next_seq, |c| c.seq);
        r
    };
    let mut c = connect(&shared.opts).await?;
    let reply = c.register(req).await?.into_inner();
    Ok((c, reply))
}

/// Connects and registers, with backoff, until it works or `give_up_after` passes.
async fn register_with_retry(shared: &Shared) -> Result<(Client, RegisterReply)> {
    let o = &shared.opts;
    retry(&o.url, o.give_up_after, &shared.stop, || register_once(shared)).await
}

/// Streams pending chunks and takes acks, reconnecting as needed.
async fn ingest_loop(shared: Arc<Shared>, first: Client) {
    let mut client = Some(first);
    let mut backoff = Backoff::to_learner();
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
        let ended = session(&shared, &mut c).await;
        if let Err(s) = &ended {
            shared.metrics.ingest_errors.add(s.code());
        }
        match ended {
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
        if backoff.next_base() > Duration::from_secs(1)
            && shared.opts.chaos_reconnect_every.is_some()
        {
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
                    s.metrics.chunks_sent.fetch_add(1, Ordering::Relaxed);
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
    let mut backoff = Backoff::to_learner();
    while !shared.stop.load(Ordering::SeqCst) {
        let (actor_id, actor_secret) = shared.identity();
        let r = async {
            let req = WeightsRequest { actor_id, actor_secret };
            let mut s = client.weights(req).await?.into_inner();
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
            shared.metrics.weights_errors.add(s.code());
            if is_permanent(s) {
                return fail(&shared, status_text(s));
            }
        }
        tokio::time::sleep(backoff.delay()).await;
        // Reconnect through registration so a restarted learner knows the id.
        match register_with_retry(&shared).await {
            Ok((c, _)) => {
                client = c;
                shared.metrics.weights_reconnects.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => return fail(&shared, e.to_string()),
        }
    }
}
