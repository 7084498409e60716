//! `iqrl learner`: the gRPC learner service. Parses flags, builds (or resumes) the agent
//! and its replay buffer, starts the learner thread, binds, and serves until the
//! env-step budget is spent or SIGINT/SIGTERM; either way the learner thread writes a
//! final checkpoint and the streams close.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use iqrl_common::config::Override;
use iqrl_common::proto::RegisterReply;
use iqrl_common::rundir::RunDir;
use iqrl_learner::rate_limit::RateLimiter;
use iqrl_learner::service::core::{Backend, Command, Core, CoreSettings, Published, ServiceState};
use iqrl_learner::service::validate::TaskShape;
use iqrl_learner::service::{self, LearnerService, Security};

use super::ConfigFlags;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub cfg: ConfigFlags,
    /// Address to listen on; loopback unless told otherwise (port 0: any free port).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Write the address actually bound to this file (for `--listen 127.0.0.1:0`).
    #[arg(long, value_name = "FILE")]
    pub addr_file: Option<PathBuf>,
    /// Shorthand for `--set train.env_steps=N`.
    #[arg(long)]
    pub env_steps: Option<u64>,
    /// Run directory to create (default: under system.runs_dir).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in RUN_DIR from its latest checkpoint.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// A file holding the bearer token every RPC must carry.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM certificate chain: serve TLS (needs --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Publish new weights every this many updates.
    #[arg(long, default_value_t = 100)]
    pub publish_every_updates: u64,
    /// Agent steps actors may run ahead of the UTD before they are held back.
    #[arg(long, default_value_t = 250)]
    pub tolerance_steps: u64,
    /// After the budget is spent, wait up to this many seconds for an evaluation of the
    /// final weights before stopping (0: stop at once).
    #[arg(long, default_value_t = 0)]
    pub wait_final_eval: u64,
}

/// Runs the command.
pub fn run(a: LearnerArgs) -> anyhow::Result<()> {
    let (cfg, run, resumed) = match &a.resume {
        Some(dir) => {
            let run = RunDir::open(dir)?;
            let cfg = run.read_config()?;
            (cfg, run, true)
        }
        None => {
            let extra: Vec<Override> = a
                .env_steps
                .map(|n| format!("train.env_steps={n}").parse())
                .transpose()?
                .into_iter()
                .collect();
            let cfg = a.cfg.resolve(&extra)?;
            let run = RunDir::create(&cfg, a.run_dir.as_deref())?;
            (cfg, run, false)
        }
    };
    let spec = iqrl_actor::env::probe(&cfg.train.task, cfg.train.action_repeat)
        .with_context(|| format!("reading the spec of {}", cfg.train.task))?;
    let (backend, state) =
        iqrl_learner::service::backend::AgentBackend::open(&cfg, &spec, &run, resumed)?;
    let security = Security {
        token: read_token(a.token_file.as_deref())?,
        tls: match (&a.tls_cert, &a.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        },
    };
    let shape = TaskShape {
        task: spec.task.clone(),
        obs_dim: spec.obs_dim,
        action_dim: spec.action_dim,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        action_repeat: cfg.train.action_repeat,
    };
    tracing::info!(run = %run.root().display(), task = %cfg.train.task, resumed, "learner starting");
    let episode_steps = spec.episode_agent_steps.min(1 << 20) as u64;
    serve(a, cfg, run, backend, state, Served { shape, security, episode_steps })
}

fn read(p: &std::path::Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(p).with_context(|| format!("reading {}", p.display()))
}

/// The token in `path` (surrounding whitespace removed), if a path is given.
pub fn read_token(path: Option<&std::path::Path>) -> anyhow::Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = String::from_utf8(read(p)?).context("the token file is not UTF-8")?.trim().to_string();
    anyhow::ensure!(!t.is_empty(), "the token file {} is empty", p.display());
    Ok(Some(t))
}

/// What is served and to whom.
pub struct Served {
    /// The task the chunks are checked against.
    pub shape: TaskShape,
    /// Token and TLS.
    pub security: Security,
    /// Agent steps of one episode (the rate limiter's first round).
    pub episode_steps: u64,
}

/// Starts the learner thread and serves until done or a signal.
pub fn serve<B: Backend>(
    a: LearnerArgs,
    cfg: iqrl_common::Config,
    run: RunDir,
    backend: B,
    state: Option<ServiceState>,
    served: Served,
) -> anyhow::Result<()> {
    let Served { shape, security, episode_steps } = served;
    let logger = Arc::new(iqrl_learner::metrics::RunLogger::new(&run)?);
    let reported_version = Arc::new(AtomicU64::new(0));
    let eval_sink: service::grpc::EvalSink = {
        let logger = logger.clone();
        let reported = reported_version.clone();
        Arc::new(move |env_step, cols| {
            if let Err(e) = logger.eval(env_step, cols) {
                tracing::error!(error = %e, "cannot write eval.csv");
            }
            let v = cols.iter().find(|c| c.0 == "weights_version").map_or(0, |c| c.1 as u64);
            reported.fetch_max(v, Ordering::SeqCst);
        })
    };
    let settings = CoreSettings {
        limiter: RateLimiter::new(
            cfg.train.utd,
            cfg.train.random_episodes as u64,
            a.tolerance_steps,
            // The sync trainer's first round: the last random episode's steps.
            if cfg.train.random_episodes > 0 { episode_steps } else { 0 },
        ),
        action_repeat: cfg.train.action_repeat,
        env_step_budget: cfg.train.env_steps,
        publish_every_updates: a.publish_every_updates,
        checkpoint_every_episodes: cfg.train.checkpoint_every_episodes as u64,
        log_every_updates: cfg.system.log_every_updates,
        register_template: RegisterReply {
            run_seed: cfg.train.seed,
            explore: Some(iqrl_common::proto::ExploreSettings {
                std_start: cfg.explore.std_start,
                std_end: cfg.explore.std_end,
                decay_episodes: cfg.explore.decay_episodes,
                random_episodes: cfg.train.random_episodes,
            }),
            config_toml: cfg.to_toml_string(),
            protocol_version: iqrl_common::proto::PROTOCOL_VERSION,
            ..Default::default()
        },
        status_path: Some(run.root().join("status.json")),
    };
    let (pub_tx, pub_rx) = tokio::sync::watch::channel(Published::default());
    let (cmd_tx, cmd_rx) = mpsc::channel::<Command>();
    let train_log: iqrl_learner::service::core::TrainLog = {
        let logger = logger.clone();
        Box::new(move |step, stats| {
            let cols: Vec<(&str, f64)> = stats.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            if let Err(e) = logger.train(step, &cols) {
                tracing::error!(error = %e, "cannot write train.csv");
            }
        })
    };
    let core = Core::new(backend, settings, state, pub_tx, Some(train_log));
    let core_thread = std::thread::Builder::new()
        .name("learner".into())
        .spawn(move || core.run(cmd_rx))
        .context("starting the learner thread")?;
    let service = LearnerService::new(cmd_tx.clone(), pub_rx.clone(), shape, eval_sink);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let result: anyhow::Result<()> = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.listen)
            .await
            .with_context(|| format!("binding {}", a.listen))?;
        let bound = listener.local_addr()?;
        if let Some(f) = &a.addr_file {
            let tmp = f.with_extension("tmp");
            std::fs::write(&tmp, bound.to_string()).and_then(|_| std::fs::rename(&tmp, f))?;
        }
        tracing::info!(addr = %bound, tls = security.tls.is_some(), token = security.token.is_some(), "listening");
        let stop = stop_signal(pub_rx, reported_version, a.wait_final_eval);
        let shutdown = async move {
            stop.await;
            // The learner thread refuses what waits, checkpoints and exits; that closes
            // the weights and ingest streams so the server can finish.
            let _ = cmd_tx.send(Command::Shutdown);
        };
        let server = service::serve(listener, service, &security, shutdown);
        tokio::pin!(server);
        server.await.context("serving")?;
        Ok(())
    });
    let state =
        core_thread.join().map_err(|_| anyhow::anyhow!("the learner thread panicked"))??;
    rt.shutdown_timeout(Duration::from_secs(2));
    result?;
    tracing::info!(
        env_steps = state.env_steps,
        updates = state.updates,
        episodes = state.episodes,
        "learner stopped"
    );
    Ok(())
}

/// Resolves on SIGINT/SIGTERM, or when the run is done (after the final evaluation when
/// `wait_final_eval` > 0).
async fn stop_signal(
    mut published: tokio::sync::watch::Receiver<Published>,
    reported: Arc<AtomicU64>,
    wait_final_eval: u64,
) {
    let done = async move {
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
        let end = tokio::time::Instant::now() + Duration::from_secs(wait_final_eval);
        while tokio::time::Instant::now() < end && reported.load(Ordering::SeqCst) < final_version {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        // Let actors read their last acks before the streams close.
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: checkpointing and stopping"),
        _ = term => tracing::info!("SIGTERM: checkpointing and stopping"),
        _ = done => tracing::info!("run done"),
    }
}
