//! `iqrl actor`: one actor process (train or eval role). Asks the learner what it
//! trains, loads that task, registers, then runs the loop of `iqrl_actor::rollout`
//! with the chunk size and window of the learner's `[distributed]` config (unless the
//! flags say otherwise). Prints one JSON summary line on stdout when it stops.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, ValueEnum};
use iqrl_actor::client::{ClientOptions, Link};
use iqrl_actor::rollout::{self, RolloutOptions};
use iqrl_common::prom::MetricsServer;
use iqrl_common::proto::{RegisterRequest, Role as ProtoRole, PROTOCOL_VERSION};

/// What the actor does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Role {
    /// Explore and stream transitions.
    Train,
    /// Evaluate the newest weights deterministically and report returns.
    Eval,
}

/// Flags of this command.
#[derive(Debug, Args)]
pub struct ActorArgs {
    /// The learner's URL (`https://` with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub learner: String,
    /// Environments stepped together (default: 1 to train, train.eval_episodes = 10 to
    /// evaluate).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Train or eval.
    #[arg(long, value_enum, default_value_t = Role::Train)]
    pub role: Role,
    /// A file holding the learner's bearer token.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM of the CA that signed the learner's certificate: connect with TLS.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// Name on the learner's certificate (default: the URL's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
    /// Agent steps per env in one chunk (default: the learner's
    /// `distributed.chunk_steps`, 50 unless configured).
    #[arg(long)]
    pub chunk_steps: Option<usize>,
    /// Chunks that may wait unacknowledged before the actor pauses (default: the
    /// learner's `distributed.window`, 4 unless configured).
    #[arg(long)]
    pub window: Option<usize>,
    /// Stop after this many env steps of this actor (0: until the learner is done).
    #[arg(long, default_value_t = 0)]
    pub max_env_steps: u64,
    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP) on this address, e.g.
    /// `0.0.0.0:9465`; off unless given. README.md, "Metrics", lists them.
    #[arg(long, value_name = "ADDR")]
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Give up when the learner cannot be reached for this many seconds.
    #[arg(long, default_value_t = 120)]
    pub give_up_after: u64,
    /// Test fault injection: break the ingest stream after every N acks and resend
    /// everything unacknowledged.
    #[arg(long, hide = true)]
    pub chaos_reconnect_every: Option<u64>,
    /// Override the task stated at registration (normally the learner's).
    #[arg(long, hide = true)]
    pub task: Option<String>,
    /// Override the protocol version stated at registration (tests).
    #[arg(long, hide = true)]
    pub protocol_version: Option<u32>,
}

/// Runs the command.
pub fn run(a: ActorArgs) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    super::signals::watch(stop.clone()).context("installing SIGINT/SIGTERM")?;
    // Bound first, so that a taken port fails before anything else happens.
    let metrics_listener = super::learner::bind_metrics(a.metrics_listen)?;
    let opts = ClientOptions {
        url: a.learner.clone(),
        token: super::learner::read_token(a.token_file.as_deref())?,
        tls_ca: match &a.tls_ca {
            Some(p) => Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
            None => None,
        },
        tls_domain: a.tls_domain.clone(),
        give_up_after: Duration::from_secs(a.give_up_after),
        // Set again once registration tells the learner's `distributed.window`.
        window: a.window.unwrap_or(iqrl_common::config::DistributedConfig::default().window),
        chaos_reconnect_every: a.chaos_reconnect_every,
        interrupt: stop.clone(),
    };
    // One thread for the policy: the machine's cores belong to the envs and the learner.
    tch::set_num_threads(1);
    let hello = iqrl_actor::client::hello(&opts)?;
    let task = a.task.clone().unwrap_or(hello.task.clone());
    let spec = iqrl_actor::env::probe(&task, hello.action_repeat)
        .with_context(|| format!("loading the learner's task {task}"))?;
    let num_envs = a.envs.unwrap_or(match a.role {
        Role::Train => 1,
        Role::Eval => 10,
    });
    let request = RegisterRequest {
        protocol_version: a.protocol_version.unwrap_or(PROTOCOL_VERSION),
        task,
        obs_dim: spec.obs_dim as u32,
        action_dim: spec.action_dim as u32,
        action_repeat: hello.action_repeat,
        role: match a.role {
            Role::Train => ProtoRole::Train,
            Role::Eval => ProtoRole::Eval,
        } as i32,
        num_envs: num_envs as u32,
        actor_id: 0,
        next_seq: 0,
        // A new actor: registration answers the secret, which the link keeps.
        actor_secret: Vec::new(),
    };
    let (link, reply) = Link::start(opts, request, a.role == Role::Train)?;
    let cfg = iqrl_common::Config::from_toml_str(&reply.config_toml)
        .context("the learner sent a config this actor cannot read")?;
    let d = &cfg.distributed;
    let (chunk_steps, window) =
        (a.chunk_steps.unwrap_or(d.chunk_steps), a.window.unwrap_or(d.window));
    link.set_window(window);
    let role = match a.role {
        Role::Train => "train",
        Role::Eval => "eval",
    };
    // Serves until this function returns (dropped).
    let _metrics = match metrics_listener {
        Some(l) => {
            let m = MetricsServer::start(l, link.metrics_render(role), Default::default())?;
            tracing::info!(addr = %m.local_addr(), "serving Prometheus metrics on /metrics");
            Some(m)
        }
        None => None,
    };
    tracing::info!(actor = reply.actor_id, role = ?a.role, envs = num_envs, chunk_steps, window, "registered");
    let summary = match a.role {
        Role::Train => {
            let o =
                RolloutOptions { chunk_steps: chunk_steps.max(1), max_env_steps: a.max_env_steps };
            rollout::train(&link, &reply, &cfg, &o, &stop)?
        }
        Role::Eval => rollout::eval(&link, &reply, &cfg, &stop)?,
    };
    println!("{}", serde_json::to_string(&summary)?);
    if stop.load(Ordering::SeqCst) {
        tracing::info!("stopped by signal");
    }
    Ok(())
}
