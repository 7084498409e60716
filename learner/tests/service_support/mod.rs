//! What the service tests share: [`iqrl_learner::service::run`] on a loopback port with
//! a fake learning backend (a real replay buffer; updates that the test allows one by
//! one, counted instead of computed), and the generated gRPC client's calls as an
//! actor makes them.

#![allow(dead_code)] // each test binary uses its own part

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use iqrl_common::proto::learner_client::LearnerClient;
use iqrl_common::proto::{
    Ack, EnvSegment, RegisterReply, RegisterRequest, Role, TransitionChunk, PROTOCOL_VERSION,
};
use iqrl_common::{Config, TaskSpec};
use iqrl_learner::rate_limit::RateLimiter;
use iqrl_learner::replay::ReplayBuffer;
use iqrl_learner::service::learner_loop::Backend;
use iqrl_learner::service::state::ServiceState;
use iqrl_learner::service::{self, Security, Settings};
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Status, Streaming};

pub const TASK: &str = "cartpole-balance";

/// The task's observation size (its action has one dimension).
pub fn obs_dim() -> usize {
    TaskSpec::of(TASK, 2).unwrap().obs_dim
}

/// What the fake backend lets the test see and steer.
#[derive(Default)]
pub struct Probe {
    /// Updates the loop may do in all (the test raises it to let updates happen).
    pub allowed: AtomicU64,
    /// Updates done.
    pub updates: AtomicU64,
    /// Checkpoints written, and the service state of the last one.
    pub checkpoints: AtomicU64,
    pub last_checkpoint: Mutex<String>,
    /// Evaluation rows the service asked columns for (one per accepted report).
    pub eval_rows: AtomicU64,
    /// While set, an update does not return (a learner thread that hangs).
    pub hang: AtomicBool,
}

/// A real replay buffer with counted updates.
pub struct Fake {
    pub replay: ReplayBuffer,
    pub probe: Arc<Probe>,
}

impl Backend for Fake {
    fn replay(&mut self) -> &mut ReplayBuffer {
        &mut self.replay
    }
    fn can_update(&self) -> bool {
        self.replay.sampleable() > 0
            && self.probe.updates.load(Ordering::SeqCst) < self.probe.allowed.load(Ordering::SeqCst)
    }
    fn update(&mut self, _want_stats: bool) -> iqrl_learner::Result<Option<Vec<(String, f64)>>> {
        while self.probe.hang.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.probe.updates.fetch_add(1, Ordering::SeqCst);
        Ok(None)
    }
    fn acting_weights(&mut self) -> iqrl_learner::Result<Vec<u8>> {
        Ok(vec![7; 16])
    }
    fn noise_std(&self, _episodes: u64) -> f64 {
        0.3
    }
    fn eval_columns(&mut self) -> iqrl_learner::Result<Vec<(String, f64)>> {
        self.probe.eval_rows.fetch_add(1, Ordering::SeqCst);
        Ok(Vec::new())
    }
    fn checkpoint(&mut self, service: &str) -> iqrl_learner::Result<()> {
        self.probe.checkpoints.fetch_add(1, Ordering::SeqCst);
        *self.probe.last_checkpoint.lock().unwrap() = service.to_string();
        Ok(())
    }
}

/// The limits a test runs under.
pub struct Limits {
    /// Env-step budget.
    pub budget: u64,
    /// Random episodes before learning, and the first round's agent steps.
    pub random_episodes: u64,
    pub first_round: u64,
    /// Agent steps actors may lead by.
    pub tolerance: u64,
    /// Updates allowed from the start.
    pub allowed: u64,
    /// Publish weights every this many updates.
    pub publish_every: u64,
    /// Replay slots.
    pub replay_capacity: usize,
    /// Transitions a replay window spans (a stream shorter than this cannot be sampled).
    pub replay_window: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            budget: 1_000_000,
            random_episodes: 0,
            first_round: 0,
            tolerance: 1000,
            allowed: 0,
            publish_every: 100,
            replay_capacity: 10_000,
            replay_window: 1,
        }
    }
}

/// A learner serving on loopback.
pub struct Learner {
    pub url: String,
    pub probe: Arc<Probe>,
    pub stop: Option<oneshot::Sender<()>>,
    pub served: tokio::task::JoinHandle<iqrl_learner::Result<ServiceState>>,
}

impl Learner {
    pub async fn start(limits: Limits, resumed: Option<ServiceState>) -> Self {
        Self::start_with(limits, resumed, |_| {}).await
    }

    /// As [`Self::start`], with the settings changed by `adjust` last.
    pub async fn start_with(
        limits: Limits,
        resumed: Option<ServiceState>,
        adjust: impl FnOnce(&mut Settings),
    ) -> Self {
        let cfg = Config::resolve(Some(TASK), None, &[]).unwrap();
        let spec = TaskSpec::of(TASK, 2).unwrap();
        let mut settings = Settings::from_config(&cfg, spec, None, Security::default());
        let l = &mut settings.learner_loop;
        l.limiter =
            RateLimiter::new(1.0, limits.random_episodes, limits.tolerance, limits.first_round);
        l.env_step_budget = limits.budget;
        l.checkpoint_every_episodes = 0;
        l.publish_every_updates = limits.publish_every;
        let probe = Arc::new(Probe::default());
        probe.allowed.store(limits.allowed, Ordering::SeqCst);
        let replay = ReplayBuffer::new(limits.replay_capacity, obs_dim(), 1, limits.replay_window);
        let backend = Fake { replay, probe: probe.clone() };
        adjust(&mut settings);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = oneshot::channel::<()>();
        let served = tokio::spawn(service::run(listener, settings, backend, resumed, async {
            let _ = rx.await;
        }));
        Self { url, probe, stop: Some(tx), served }
    }

    pub async fn client(&self) -> LearnerClient<Channel> {
        LearnerClient::connect(self.url.clone()).await.unwrap()
    }

    /// Stops the service (unless the run ended by itself) and returns its final counters.
    pub async fn finish(mut self) -> ServiceState {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let served = tokio::time::timeout(Duration::from_secs(10), self.served);
        served.await.expect("the service stops").unwrap().unwrap()
    }

    pub fn allow_updates(&self, n: u64) {
        self.probe.allowed.fetch_add(n, Ordering::SeqCst);
    }
}

pub fn request(role: Role, actor_id: u64, next_seq: u64) -> RegisterRequest {
    RegisterRequest {
        protocol_version: PROTOCOL_VERSION,
        task: TASK.into(),
        obs_dim: obs_dim() as u32,
        action_dim: 1,
        action_repeat: 2,
        role: role as i32,
        num_envs: 1,
        actor_id,
        next_seq,
        actor_secret: Vec::new(),
    }
}

pub async fn register(c: &mut LearnerClient<Channel>, req: RegisterRequest) -> RegisterReply {
    c.register(req).await.unwrap().into_inner()
}

/// An actor as the learner knows it: its id and the secret registration answered.
#[derive(Clone)]
pub struct Who {
    pub id: u64,
    pub secret: Vec<u8>,
}

impl Who {
    pub fn of(reply: &RegisterReply) -> Self {
        Self { id: reply.actor_id, secret: reply.actor_secret.clone() }
    }

    /// Its re-registration stating `next_seq`.
    pub fn again(&self, role: Role, next_seq: u64) -> RegisterRequest {
        RegisterRequest { actor_secret: self.secret.clone(), ..request(role, self.id, next_seq) }
    }
}

/// A chunk of `steps` agent steps of env 0, starting an episode when `reset`, ending it
/// (time limit) at its last step when `end`.
pub fn chunk(who: &Who, seq: u64, steps: usize, reset: bool, end: bool) -> TransitionChunk {
    TransitionChunk {
        actor_id: who.id,
        actor_secret: who.secret.clone(),
        seq,
        weights_version: 0,
        segments: vec![EnvSegment {
            env_index: 0,
            reset_obs: if reset { vec![0.1; obs_dim()] } else { Vec::new() },
            actions: vec![0.5; steps],
            rewards: vec![1.0; steps],
            next_obs: vec![0.2; steps * obs_dim()],
            terminated: vec![false; steps],
            truncated: (0..steps).map(|i| end && i + 1 == steps).collect(),
        }],
    }
}

/// One ingest stream: chunks go in one at a time, acks come back.
pub struct Stream {
    pub tx: mpsc::Sender<TransitionChunk>,
    pub acks: Streaming<Ack>,
}

impl Stream {
    pub async fn open(c: &mut LearnerClient<Channel>) -> Self {
        let (tx, rx) = mpsc::channel(8);
        let acks = c.ingest(ReceiverStream::new(rx)).await.unwrap().into_inner();
        Self { tx, acks }
    }

    pub async fn send(&mut self, c: TransitionChunk) {
        self.tx.send(c).await.unwrap();
    }

    /// The next ack (`Ok(None)`: the learner closed the stream).
    pub async fn next(&mut self) -> Result<Option<Ack>, Status> {
        tokio::time::timeout(Duration::from_secs(5), self.acks.message()).await.expect("an answer")
    }

    /// Ends the stream as an actor that stops does; the learner answers with its end.
    /// (The service stops only once every open ingest stream has ended.)
    pub async fn close(mut self) {
        drop(self.tx);
        assert!(self.acks.message().await.unwrap().is_none());
    }

    /// Sends `c` and returns the sequence number its ack acknowledges.
    pub async fn acked(&mut self, c: TransitionChunk) -> u64 {
        self.send(c).await;
        self.next().await.unwrap().expect("an ack").acked_seq
    }
}
