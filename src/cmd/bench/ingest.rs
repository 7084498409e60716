//! `iqrl bench ingest`: transitions/s the learner service stores into a real replay
//! buffer from M concurrent synthetic actors over gRPC on loopback (each a real
//! [`Link`] on its own thread, with acks and back-pressure), and the latency of a
//! weights broadcast (dog-size acting weights) from publication to arrival at a
//! subscriber. The learner thread does no learning updates here (no-op updates keep
//! the rate limiter's accounting and trigger weight publication).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use iqrl_actor::client::{ClientOptions, Link};
use iqrl_common::proto::{
    EnvSegment, RegisterReply, RegisterRequest, Role, TransitionChunk, WeightsRequest,
    PROTOCOL_VERSION,
};
use iqrl_learner::rate_limit::RateLimiter;
use iqrl_learner::replay::ReplayBuffer;
use iqrl_learner::service::core::{Backend, Command, Core, CoreSettings, Published};
use iqrl_learner::service::validate::TaskShape;
use iqrl_learner::service::{LearnerService, Security};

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
}

/// Dims of the bench's task (dm_control specs; fixed here so no Python is needed).
fn dims(task: &str) -> anyhow::Result<(usize, usize)> {
    Ok(match task {
        "dog-run" | "dog-walk" | "dog-trot" | "dog-stand" => (223, 38),
        "walker-walk" | "walker-run" | "walker-stand" => (24, 6),
        "cartpole-balance" | "cartpole-swingup" => (5, 1),
        "humanoid-run" | "humanoid-walk" | "humanoid-stand" => (67, 21),
        other => anyhow::bail!("bench ingest knows the sizes of dog-*, walker-*, humanoid-*, cartpole-balance|swingup, not {other}"),
    })
}

/// Replay plus a record of when each weights version was made.
struct Timed {
    replay: ReplayBuffer,
    weights: Vec<u8>,
    made: Arc<Mutex<HashMap<u64, Instant>>>,
    version: u64,
}

impl Backend for Timed {
    fn replay(&mut self) -> &mut ReplayBuffer {
        &mut self.replay
    }
    fn can_update(&self) -> bool {
        true
    }
    fn update(&mut self, _want_stats: bool) -> iqrl_learner::Result<Option<Vec<(String, f64)>>> {
        Ok(None)
    }
    fn acting_weights(&mut self) -> iqrl_learner::Result<Vec<u8>> {
        self.version += 1;
        self.made.lock().expect("ok").insert(self.version, Instant::now());
        Ok(self.weights.clone())
    }
    fn noise_std(&self, _e: u64) -> f64 {
        0.1
    }
    fn checkpoint(&mut self, _s: &str) -> iqrl_learner::Result<()> {
        Ok(())
    }
}

/// Runs the command.
pub fn run(a: BenchIngestArgs) -> anyhow::Result<()> {
    let (od, ad) = dims(&a.task)?;
    anyhow::ensure!(
        a.chunk_steps > 0 && 500 % a.chunk_steps == 0,
        "--chunk-steps must divide the 500-step synthetic episodes (e.g. 25, 50, 100)"
    );
    let cfg = iqrl_common::Config::resolve(Some(&a.task), None, &[])?;
    let weights = {
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let low = vec![-1f32; ad];
        let high = vec![1f32; ad];
        let _p = iqrl_common::nets::ActingPolicy::new(&vs.root(), &cfg, od, ad, &low, &high);
        iqrl_common::weights::encode(&vs, &["encoder", "actor"])?
    };
    let made = Arc::new(Mutex::new(HashMap::new()));
    let backend = Timed {
        replay: ReplayBuffer::new(1_000_000, od, ad, 5),
        weights: weights.clone(),
        made: made.clone(),
        version: 0,
    };
    let shape = TaskShape {
        task: a.task.clone(),
        obs_dim: od,
        action_dim: ad,
        action_low: vec![-1.0; ad],
        action_high: vec![1.0; ad],
        action_repeat: 2,
    };
    let settings = CoreSettings {
        limiter: RateLimiter::new(1.0, 0, 1_000_000, 0),
        action_repeat: 2,
        env_step_budget: u64::MAX,
        publish_every_updates: a.publish_every,
        checkpoint_every_episodes: 0,
        log_every_updates: 0,
        register_template: RegisterReply {
            config_toml: cfg.to_toml_string(),
            protocol_version: PROTOCOL_VERSION,
            ..Default::default()
        },
        status_path: None,
    };
    let (pub_tx, pub_rx) = tokio::sync::watch::channel(Published::default());
    let (cmd_tx, cmd_rx) = mpsc::channel::<Command>();
    let core = Core::new(backend, settings, None, pub_tx, None);
    let core_thread = std::thread::spawn(move || core.run(cmd_rx));
    let service = LearnerService::new(cmd_tx.clone(), pub_rx, shape, Arc::new(|_, _| {}));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let url = format!("http://{}", listener.local_addr()?);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = rt.spawn(async move {
        iqrl_learner::service::serve(listener, service, &Security::default(), async {
            let _ = stop_rx.await;
        })
        .await
    });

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
    // Weights subscriber: arrival time minus the time the version was made.
    let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
    {
        let (opts, made, lat) = (opts.clone(), made.clone(), latencies.clone());
        rt.spawn(async move {
            let Ok(mut c) = iqrl_actor::client::connect(&opts).await else { return };
            let Ok(s) = c.weights(WeightsRequest { actor_id: 0 }).await else { return };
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
    for i in 0..a.actors {
        let (opts, stop, acked) = (opts.clone(), stop.clone(), acked.clone());
        let (task, envs, steps) = (a.task.clone(), a.envs, a.chunk_steps);
        actors.push(std::thread::spawn(move || -> anyhow::Result<u64> {
            let req = RegisterRequest {
                protocol_version: PROTOCOL_VERSION,
                task,
                obs_dim: od as u32,
                action_dim: ad as u32,
                action_repeat: 2,
                role: Role::Train as i32,
                num_envs: envs as u32,
                ..Default::default()
            };
            let (link, _) = Link::start(opts, req, true)?;
            let mut t = 0usize;
            while !stop.load(Ordering::Relaxed) {
                let segments =
                    (0..envs).map(|e| synthetic_segment(e as u32, steps, t, od, ad, i)).collect();
                link.push(TransitionChunk { segments, ..Default::default() })?;
                acked[i].store(link.acked().1, Ordering::SeqCst);
                // Episodes of 500 agent steps, as dm_control's at action repeat 2.
                t = (t + steps) % 500;
            }
            Ok(link.acked().1)
        }));
    }
    std::thread::sleep(Duration::from_secs(2));
    let count = || acked.iter().map(|c| c.load(Ordering::SeqCst)).sum::<u64>();
    let s0 = count();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs(a.seconds));
    let s1 = count();
    let dt = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::SeqCst);
    let _ = cmd_tx.send(Command::Shutdown);
    let _ = core_thread.join();
    let _ = stop_tx.send(());
    for h in actors {
        let _ = h.join();
    }
    let _ = rt.block_on(server);
    let rate = (s1 - s0) as f64 / dt;
    let mut lat = latencies.lock().expect("ok").clone();
    lat.sort_by(f64::total_cmp);
    let median = lat.get(lat.len() / 2).copied().unwrap_or(f64::NAN);
    let max = lat.last().copied().unwrap_or(f64::NAN);
    println!(
        "bench ingest: task {} (obs {od}, act {ad}), {} actors x {} envs, chunks of {} steps",
        a.task, a.actors, a.envs, a.chunk_steps
    );
    println!("stored transitions/s: {rate:.0} ({} in {dt:.1} s)", s1 - s0);
    println!(
        "weights broadcast ({:.2} MiB): {} versions, latency median {median:.1} ms, max {max:.1} ms",
        weights.len() as f64 / (1 << 20) as f64,
        lat.len()
    );
    Ok(())
}

fn synthetic_segment(
    env: u32,
    n: usize,
    t: usize,
    od: usize,
    ad: usize,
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
        truncated: (0..n).map(|k| (t + k + 1).is_multiple_of(500)).collect(),
    }
}
