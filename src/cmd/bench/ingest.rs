//! `iqrl bench ingest`: transitions/s the learner service stores into a real replay
//! buffer from M concurrent synthetic actors over gRPC on loopback (each a real
//! [`Link`] on its own thread, with acks and back-pressure), and the latency of a
//! weights broadcast (dog-size acting weights) from publication to arrival at a
//! subscriber. The learner thread does no learning updates here (no-op updates keep
//! the rate limiter's accounting and trigger weight publication). Acks are durable as
//! in a real run (the ingest journal, fsynced, in a temporary directory; rotated every
//! 64 episodes, as checkpoints would) unless `--no-journal`. For a soak run it also
//! reports the process's resident memory over time and each chunk's ack latency (push
//! to acknowledgement, seen by the pushing thread: an upper bound).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use iqrl_actor::client::{ClientOptions, Link};
use iqrl_common::proto::{EnvSegment, RegisterRequest, Role, TransitionChunk, WeightsRequest};
use iqrl_common::TaskSpec;
use iqrl_learner::rate_limit::RateLimiter;
use iqrl_learner::replay::ReplayBuffer;
use iqrl_learner::service::backend::ReplayOnly;
use iqrl_learner::service::{self, Security, Settings};

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchIngestArgs {
    /// Concurrent synthetic actors.
    #[arg(long, default_value_t = 4)]
    pub actors: usize,
    /// Seconds to measure (after 2 s of warm-up).
    #[arg(long, default_value_t = 10)]
    pub seconds: u64,
    /// Environments per actor.
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Agent steps per env in one chunk.
    #[arg(long, default_value_t = 50)]
    pub chunk_steps: usize,
    /// Task whose sizes the synthetic data has (its preset sizes the weights too).
    #[arg(long, default_value = "dog-run")]
    pub task: String,
    /// Publish weights every this many (no-op) updates, i.e. stored agent steps.
    #[arg(long, default_value_t = 20_000)]
    pub publish_every: u64,
    /// Acknowledge at receipt, without the ingest journal.
    #[arg(long)]
    pub no_journal: bool,
    /// Print the resident memory every this many seconds of the measurement (0: never).
    #[arg(long, default_value_t = 0)]
    pub rss_every: u64,
}

/// Runs the command.
pub fn run(a: BenchIngestArgs) -> anyhow::Result<()> {
    let cfg = iqrl_common::Config::resolve(Some(&a.task), None, &[])?;
    let spec = TaskSpec::of(&a.task, cfg.train.action_repeat)?;
    let (od, ad) = (spec.obs_dim, spec.action_dim);
    let episode = spec.episode_agent_steps().unwrap_or(500) as usize;
    anyhow::ensure!(
        a.chunk_steps > 0 && episode.is_multiple_of(a.chunk_steps),
        "--chunk-steps must divide the {episode}-step episodes (e.g. 25, 50, 100)"
    );
    let weights = {
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let (low, high) = (&spec.action_low, &spec.action_high);
        let _p = iqrl_common::nets::ActingPolicy::new(&vs.root(), &cfg, od, ad, low, high);
        iqrl_common::weights::encode(&vs, &["encoder", "actor"])?
    };
    // When each weights version was made, for the broadcast latency.
    let made = Arc::new(Mutex::new(HashMap::new()));
    let on_publish = {
        let (made, mut version) = (made.clone(), 0u64);
        Box::new(move || {
            version += 1;
            made.lock().expect("ok").insert(version, Instant::now());
        })
    };
    let backend = ReplayOnly {
        replay: ReplayBuffer::new(1_000_000, od, ad, 5),
        weights: weights.clone(),
        on_publish: Some(on_publish),
    };
    // The task's settings without a run directory, with no budget and no checkpoints, and
    // a limiter that never holds the actors back (the no-op updates only trigger weight
    // publication).
    let mut settings = Settings::from_config(&cfg, spec, None, Security::default());
    let l = &mut settings.learner_loop;
    l.limiter = RateLimiter::new(1.0, 0, 1_000_000, 0);
    l.env_step_budget = u64::MAX;
    l.publish_every_updates = a.publish_every;
    l.log_every_updates = 0;
    let journal = tempfile::tempdir()?;
    if a.no_journal {
        l.checkpoint_every_episodes = 0;
    } else {
        l.journal_dir = Some(journal.path().to_path_buf());
        l.checkpoint_every_episodes = 64;
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let url = format!("http://{}", listener.local_addr()?);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = rt.spawn(service::run(listener, settings, backend, None, async {
        let _ = stop_rx.await;
    }));

    let opts = ClientOptions {
        url: url.clone(),
        token: None,
        tls_ca: None,
        tls_domain: None,
        give_up_after: Duration::from_secs(10),
        window: 4,
        chaos_reconnect_every: None,
        interrupt: Default::default(),
    };
    let register_request = |role: Role, envs: usize| RegisterRequest {
        protocol_version: iqrl_common::proto::PROTOCOL_VERSION,
        task: a.task.clone(),
        obs_dim: od as u32,
        action_dim: ad as u32,
        action_repeat: cfg.train.action_repeat,
        role: role as i32,
        num_envs: envs as u32,
        ..Default::default()
    };
    // Weights subscriber: arrival time minus the time the version was made.
    let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
    {
        let (opts, made, lat) = (opts.clone(), made.clone(), latencies.clone());
        let subscriber = register_request(Role::Eval, 1);
        rt.spawn(async move {
            let Ok(mut c) = iqrl_actor::client::connect(&opts).await else { return };
            // The weights stream is for registered actors: this one evaluates nothing.
            let Ok(r) = c.register(subscriber).await else { return };
            let r = r.into_inner();
            let req = WeightsRequest { actor_id: r.actor_id, actor_secret: r.actor_secret };
            let Ok(s) = c.weights(req).await else { return };
            let mut s = s.into_inner();
            while let Ok(Some(u)) = s.message().await {
                if u.safetensors.is_empty() {
                    continue;
                }
                if let Some(t) = made.lock().expect("ok").get(&u.version) {
                    lat.lock().expect("ok").push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        });
    }
    let stop = Arc::new(AtomicBool::new(false));
    let mut actors = Vec::new();
    let acked: Arc<Vec<std::sync::atomic::AtomicU64>> =
        Arc::new((0..a.actors).map(|_| Default::default()).collect());
    // Ack latencies (ms) of chunks pushed during the measurement.
    let measuring = Arc::new(AtomicBool::new(false));
    let ack_ms = Arc::new(Mutex::new(Vec::<f64>::new()));
    for i in 0..a.actors {
        let (opts, stop, acked) = (opts.clone(), stop.clone(), acked.clone());
        let (measuring, ack_ms) = (measuring.clone(), ack_ms.clone());
        let (envs, steps) = (a.envs, a.chunk_steps);
        let req = register_request(Role::Train, envs);
        actors.push(std::thread::spawn(move || -> anyhow::Result<u64> {
            let (link, _) = Link::start(opts, req, true)?;
            let mut t = 0usize;
            let (mut pushed, mut sent_at) = (0u64, std::collections::VecDeque::new());
            while !stop.load(Ordering::Relaxed) {
                let segments = (0..envs)
                    .map(|e| synthetic_segment(e as u32, steps, t, episode, (od, ad), i))
                    .collect();
                link.push(TransitionChunk { segments, ..Default::default() })?;
                sent_at.push_back(Instant::now());
                pushed += 1;
                let (chunks, transitions) = link.acked();
                while pushed - (sent_at.len() as u64) < chunks {
                    let sent: Instant = sent_at.pop_front().expect("pushed before acked");
                    if measuring.load(Ordering::Relaxed) {
                        ack_ms.lock().expect("ok").push(sent.elapsed().as_secs_f64() * 1e3);
                    }
                }
                acked[i].store(transitions, Ordering::SeqCst);
                // Episodes of the task's length (500 agent steps at action repeat 2).
                t = (t + steps) % episode;
            }
            Ok(link.acked().1)
        }));
    }
    std::thread::sleep(Duration::from_secs(2));
    let count = || acked.iter().map(|c| c.load(Ordering::SeqCst)).sum::<u64>();
    let s0 = count();
    let t0 = Instant::now();
    measuring.store(true, Ordering::SeqCst);
    let mut rss = vec![(0.0, rss_mib())];
    while t0.elapsed() < Duration::from_secs(a.seconds) {
        let next = if a.rss_every > 0 { a.rss_every } else { a.seconds };
        let left = Duration::from_secs(a.seconds).saturating_sub(t0.elapsed());
        std::thread::sleep(Duration::from_secs(next).min(left));
        rss.push((t0.elapsed().as_secs_f64(), rss_mib()));
    }
    measuring.store(false, Ordering::SeqCst);
    let s1 = count();
    let dt = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::SeqCst);
    let _ = stop_tx.send(());
    for h in actors {
        let _ = h.join();
    }
    rt.block_on(server)??;
    let rate = (s1 - s0) as f64 / dt;
    let mut lat = latencies.lock().expect("ok").clone();
    lat.sort_by(f64::total_cmp);
    let median = lat.get(lat.len() / 2).copied().unwrap_or(f64::NAN);
    let max = lat.last().copied().unwrap_or(f64::NAN);
    println!(
        "bench ingest: task {} (obs {od}, act {ad}), {} actors x {} envs, chunks of {} steps",
        a.task, a.actors, a.envs, a.chunk_steps
    );
    println!(
        "stored transitions/s: {rate:.0} ({} in {dt:.1} s), acks {}",
        s1 - s0,
        if a.no_journal { "at receipt" } else { "durable (journal fsynced)" }
    );
    let mut acks = ack_ms.lock().expect("ok").clone();
    acks.sort_by(f64::total_cmp);
    let q = |p: f64| acks.get(((acks.len() as f64 * p) as usize).min(acks.len().max(1) - 1));
    if let (Some(p50), Some(p99), Some(max)) = (q(0.5), q(0.99), acks.last()) {
        println!(
            "ack latency of {} chunks: median {p50:.1} ms, p99 {p99:.1} ms, max {max:.1} ms",
            acks.len()
        );
    }
    if a.rss_every > 0 {
        let series: Vec<String> = rss.iter().map(|(t, m)| format!("{t:.0}s {m:.0}")).collect();
        println!("resident memory (MiB) over the measurement: {}", series.join(", "));
    }
    println!(
        "weights broadcast ({:.2} MiB): {} versions, latency median {median:.1} ms, max {max:.1} ms",
        weights.len() as f64 / (1 << 20) as f64,
        lat.len()
    );
    Ok(())
}

/// This process's resident memory in MiB (`VmRSS` of /proc/self/status; NaN elsewhere).
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with("VmRSS:"))?.to_string();
            line.split_whitespace().nth(1)?.parse::<f64>().ok()
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// `n` steps of env `env` from step `t` of an `episode`-step episode; sizes `(obs, act)`.
fn synthetic_segment(
    env: u32,
    n: usize,
    t: usize,
    episode: usize,
    (od, ad): (usize, usize),
    actor: usize,
) -> EnvSegment {
    let x = |k: usize| ((k * 31 + actor * 7) % 97) as f32 / 97.0;
    EnvSegment {
        env_index: env,
        reset_obs: if t == 0 { (0..od).map(x).collect() } else { Vec::new() },
        actions: (0..n * ad).map(|k| x(k) * 2.0 - 1.0).collect(),
        rewards: (0..n).map(x).collect(),
        next_obs: (0..n * od).map(|k| x(k + t)).collect(),
        terminated: vec![false; n],
        truncated: (0..n).map(|k| (t + k + 1).is_multiple_of(episode)).collect(),
    }
}
