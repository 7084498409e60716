//! `iqrl bench learner`: updates/s of the iQRL update at the paper configuration
//! (replay sampling included), at walker-walk and dog-run sizes, optionally side by side
//! with the plain PyTorch update of `bench/torch_update.py` (`--peer PYTHON`).
//!
//! The replay is filled with synthetic episodes of the task's sizes (random
//! observations, actions and rewards: the arithmetic of an update does not depend on
//! the values), and one more transition arrives before each update, as at UTD 1 (so a
//! device replay copies what changed each time, as in a run). After `--warmup` untimed
//! updates, `--rounds` rounds each time `--updates` updates of ours and then, with
//! `--peer`, as many of the peer (a child process kept alive across rounds, `--serve`
//! mode), so that both see the same machine load; the ratio is reported of the best
//! rounds and of the medians.
//!
//! Mixed precision side by side: `--precision fp32,bf16` times one agent per precision
//! in the same rounds, and `--peer-autocast` adds a second peer, the same plain update
//! under `torch.autocast(.., torch.bfloat16)`, so that every ratio is also given against
//! PyTorch's own mixed precision.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use iqrl_common::config::{Config, Precision};
use iqrl_common::TaskSpec;
use iqrl_learner::agent::{replay_window, Agent};
use iqrl_learner::replay::{DeviceReplay, ReplayBuffer};
use rand::{Rng, SeedableRng};

use super::super::ConfigFlags;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchLearnerArgs {
    #[command(flatten)]
    config: ConfigFlags,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Timed updates per round.
    #[arg(long, default_value_t = 50)]
    updates: u64,
    /// Untimed updates first (allocator and kernel warm-up).
    #[arg(long, default_value_t = 5)]
    warmup: u64,
    /// Timed rounds (alternating with the peer when there is one).
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Only the given task's sizes (skip the dog-run sizes).
    #[arg(long)]
    only_task: bool,
    /// A Python with torch: runs `--peer-script` side by side and prints the ratio.
    #[arg(long)]
    peer: Option<String>,
    /// The plain PyTorch update the peer runs.
    #[arg(long, default_value = "bench/torch_update.py")]
    peer_script: String,
    /// With `--peer`: also the peer under `torch.autocast` in bf16, as a second peer.
    #[arg(long, requires = "peer")]
    peer_autocast: bool,
    /// The precisions of ours to time side by side, comma separated (fp32, bf16, auto);
    /// without it, the config's `system.precision` (so `--set system.precision=bf16` times
    /// bf16, as in a run).
    #[arg(long, value_delimiter = ',')]
    precision: Vec<String>,
}

/// Runs the command.
pub fn run(a: BenchLearnerArgs) -> anyhow::Result<()> {
    let task = a.config.task.clone().unwrap_or_else(|| "walker-walk".into());
    let mut tasks = vec![task.clone()];
    if !a.only_task && !task.starts_with("dog") {
        tasks.push("dog-run".into());
    }
    // Every name is checked before anything is built.
    let named: Vec<Precision> =
        a.precision.iter().map(|n| parse_precision(n)).collect::<anyhow::Result<_>>()?;
    for (i, t) in tasks.into_iter().enumerate() {
        let cfg = super::config_on(&a.config, &t, &a.device)?;
        let precisions = if named.is_empty() { vec![cfg.system.precision] } else { named.clone() };
        if i == 0 {
            // As in a run: `system.torch_threads` (0: libtorch's default), the peer alike.
            if cfg.system.torch_threads > 0 {
                tch::set_num_threads(cfg.system.torch_threads);
            }
            println!("threads: {}", tch::get_num_threads());
        }
        bench_task(&a, &cfg, &TaskSpec::of(&t, cfg.train.action_repeat)?, &precisions)?;
    }
    Ok(())
}

fn bench_task(
    a: &BenchLearnerArgs,
    cfg: &Config,
    spec: &TaskSpec,
    precisions: &[Precision],
) -> anyhow::Result<()> {
    let (task, obs, act) = (&spec.task, spec.obs_dim, spec.action_dim);
    let e = &cfg.encoder;
    println!(
        "task {task}: obs {obs} act {act} latent {}x{} batch {} horizon {} n-step {} critics {} device {} cuda_graphs {} replay_sampling {:?}",
        e.latent_dim,
        e.fsq_levels.len(),
        cfg.td3.batch_size,
        e.horizon,
        cfg.td3.n_step,
        cfg.td3.num_critics,
        a.device,
        cfg.system.cuda_graphs,
        cfg.system.replay_sampling,
    );
    let mut ours = Vec::new();
    for &p in precisions {
        let mut c = cfg.clone();
        c.system.precision = p;
        let o = Ours::new(&c, spec)?;
        let label = format!("iqrl[{}]", o.agent.compute().name());
        ours.push((label, o, Vec::new()));
    }
    let device = ours[0].1.agent.device();
    let mut peers = Vec::new();
    if let Some(python) = &a.peer {
        let start = |autocast| Peer::start(python, &a.peer_script, a, cfg, device, spec, autocast);
        peers.push(("torch".to_string(), start("none")?, Vec::new()));
        if a.peer_autocast {
            peers.push(("torch[bf16-autocast]".to_string(), start("bf16")?, Vec::new()));
        }
    }
    for (_, o, _) in ours.iter_mut() {
        o.run(a.warmup)?;
    }
    let first = &mut ours[0].1;
    println!(
        "replay sampled on the {}; one batch takes {:.0} us on the host, {:.0} us on the device \
         (sync and sample, eager)",
        if first.agent.samples_on_device() { "device" } else { "host" },
        first.sample_micros(200)?,
        first.device_sample_micros(200)?
    );
    for round in 1..=a.rounds {
        let mut line = format!("round {round}:");
        for (label, o, times) in ours.iter_mut() {
            let u = o.timed(a.updates)?;
            times.push(u);
            line += &format!(" {label} updates_per_s={u:.2}");
        }
        for (label, p, times) in peers.iter_mut() {
            let v = p.timed(a.updates)?;
            times.push(v);
            line += &format!(" {label} updates_per_s={v:.2}");
        }
        println!("{line}");
    }
    // The first line keeps the single-precision format that scripts read.
    for (i, (label, o, mine)) in ours.iter().enumerate() {
        let who = if i == 0 { String::new() } else { format!(" {label}") };
        let mut summary = format!(
            "result {task}{who}: updates_per_s={:.2} (best of {}; median {:.2}) precision={}{}",
            best(mine),
            mine.len(),
            median(mine),
            o.agent.compute().name(),
            o.gpu_memory()
        );
        for (peer, p, theirs) in &peers {
            summary += &format!(
                "; {peer} updates_per_s={:.2} (median {:.2}){} ratio_best={:.3} ratio_median={:.3}",
                best(theirs),
                median(theirs),
                p.memory,
                best(mine) / best(theirs),
                median(mine) / median(theirs)
            );
        }
        println!("{summary}");
    }
    Ok(())
}

fn parse_precision(name: &str) -> anyhow::Result<Precision> {
    let v = toml::Value::String(name.trim().to_string());
    v.try_into().map_err(|_| anyhow::anyhow!("--precision {name:?}: expected fp32, bf16 or auto"))
}

pub(super) fn best(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

pub(super) fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        (s[m - 1] + s[m]) / 2.0
    }
}

/// Our agent on a replay of synthetic episodes.
pub(super) struct Ours {
    pub(super) agent: Agent,
    pub(super) replay: ReplayBuffer,
    /// The transitions that arrive between updates.
    pub(super) arrivals: Arrivals,
}

/// Synthetic transitions into stream 1 of a replay (episodes of 500 steps, truncated).
pub(super) struct Arrivals {
    rng: rand_chacha::ChaCha8Rng,
    /// Steps into the open episode (`None`: none open).
    step: Option<u32>,
}

impl Arrivals {
    pub(super) fn push(&mut self, replay: &mut ReplayBuffer) -> anyhow::Result<()> {
        let (obs, act) = (replay.obs_dim(), replay.action_dim());
        let rng = &mut self.rng;
        let mut v =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let t = match self.step {
            Some(t) => t,
            None => {
                replay.begin_episode(1, &v(obs))?;
                0
            }
        };
        let (a, o) = (v(act), v(obs));
        replay.push(1, &a, 0.5, &o, false, t == 499)?;
        self.step = (t < 499).then_some(t + 1);
        Ok(())
    }
}

impl Ours {
    pub(super) fn new(cfg: &Config, spec: &TaskSpec) -> anyhow::Result<Self> {
        let (obs, act) = (spec.obs_dim, spec.action_dim);
        let device = iqrl_learner::device::device_of(cfg)?;
        let agent = Agent::new(cfg, spec, device)?;
        let mut replay =
            ReplayBuffer::new(cfg.td3.buffer_size.min(100_000), obs, act, replay_window(cfg));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut o: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _episode in 0..20 {
            replay.begin_episode(0, &o)?;
            for t in 0..500 {
                let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
                o = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
                replay.push(0, &a, rng.random_range(0.0..1.0), &o, false, t == 499)?;
            }
        }
        Ok(Self { agent, replay, arrivals: Arrivals { rng, step: None } })
    }

    /// `n` updates (each after one new transition), then waits for the device (reads one
    /// loss).
    pub(super) fn run(&mut self, n: u64) -> anyhow::Result<()> {
        let mut last = None;
        for _ in 0..n {
            self.arrivals.push(&mut self.replay)?;
            last = Some(self.agent.update(&mut self.replay)?);
        }
        if let Some(s) = &last {
            let _ = f64::try_from(&s.critic_loss);
        }
        Ok(())
    }

    pub(super) fn timed(&mut self, n: u64) -> anyhow::Result<f64> {
        let start = Instant::now();
        self.run(n)?;
        Ok(n as f64 / start.elapsed().as_secs_f64())
    }

    /// Mean microseconds of sampling one batch on the host (what the device waits for
    /// only if the update is faster than it).
    fn sample_micros(&mut self, n: u32) -> anyhow::Result<f64> {
        let cfg = self.agent.config().clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let start = Instant::now();
        for _ in 0..n {
            let b =
                self.replay.sample(cfg.td3.batch_size, cfg.td3.n_step, cfg.td3.gamma, &mut rng)?;
            std::hint::black_box(b);
        }
        Ok(start.elapsed().as_secs_f64() * 1e6 / n as f64)
    }

    /// Mean microseconds of syncing a device copy of the replay after one new transition
    /// and sampling one batch from it, eagerly (with `cuda_graphs` the sampling is
    /// captured instead), waiting for the device at the end.
    fn device_sample_micros(&mut self, n: u32) -> anyhow::Result<f64> {
        let cfg = self.agent.config().clone();
        let device = self.agent.device();
        // A copy of the buffer, so that the agent's own device copy stays in step.
        let mut replay = self.replay.clone();
        let mut arrivals = Arrivals { rng: rand_chacha::ChaCha8Rng::seed_from_u64(2), step: None };
        let mut copy = DeviceReplay::new(&replay, cfg.td3.gamma, device);
        copy.sync(&mut replay)?;
        let start = Instant::now();
        let mut last = None;
        for _ in 0..n {
            arrivals.push(&mut replay)?;
            copy.sync(&mut replay)?;
            last = Some(copy.sample(cfg.td3.batch_size, cfg.td3.n_step)?);
        }
        if let Some(b) = last {
            let _ = f64::try_from(b.nstep_return.sum(tch::Kind::Float));
        }
        Ok(start.elapsed().as_secs_f64() * 1e6 / n as f64)
    }

    /// ` gpu_mem_mib=<peak allocated>` on CUDA, empty on CPU.
    fn gpu_memory(&self) -> String {
        match self.agent.device() {
            tch::Device::Cuda(i) => match iqrl_learner::torch_ext::cuda_peak_memory(i) {
                Ok((alloc, reserved)) => format!(
                    " gpu_mem_mib={:.0} gpu_reserved_mib={:.0}",
                    alloc as f64 / 1048576.0,
                    reserved as f64 / 1048576.0
                ),
                Err(e) => format!(" gpu_mem_mib=? ({e})"),
            },
            _ => String::new(),
        }
    }
}

/// `bench/torch_update.py --serve` as a child process.
struct Peer {
    _child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    /// ` gpu_mem_mib=..` from its last line (empty on CPU).
    memory: String,
}

impl Peer {
    fn start(
        python: &str,
        script: &str,
        a: &BenchLearnerArgs,
        cfg: &Config,
        device: tch::Device,
        spec: &TaskSpec,
        autocast: &str,
    ) -> anyhow::Result<Self> {
        let (obs, act) = (spec.obs_dim, spec.action_dim);
        let sizes = |v: &[i64]| v.iter().map(i64::to_string).collect::<Vec<_>>().join(",");
        if !std::path::Path::new(script).exists() {
            bail!("peer script {script} not found; run from the repository root or pass --peer-script");
        }
        // The device ours resolved to, so that `auto` means the same on both sides.
        let device = match device {
            tch::Device::Cuda(i) => format!("cuda:{i}"),
            _ => "cpu".to_string(),
        };
        let mut child = Command::new(python)
            .arg(script)
            .arg("--serve")
            .args(["--device", &device])
            .args(["--obs", &obs.to_string(), "--act", &act.to_string()])
            .args(["--latent", &cfg.encoder.latent_dim.to_string()])
            .args(["--batch", &cfg.td3.batch_size.to_string()])
            .args(["--horizon", &cfg.encoder.horizon.to_string()])
            .args(["--n-step", &cfg.td3.n_step.to_string()])
            .args(["--warmup", &a.warmup.to_string()])
            .args(["--threads", &tch::get_num_threads().to_string()])
            .args(["--hidden", &sizes(&cfg.td3.mlp_dims)])
            .args(["--enc-hidden", &sizes(&cfg.encoder.mlp_dims)])
            .args(["--autocast", autocast])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the peer `{python} {script}`"))?;
        let stdin = child.stdin.take().expect("piped");
        let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
        let mut line = String::new();
        stdout.read_line(&mut line).context("reading the peer's ready line")?;
        if line.trim() != "ready" {
            bail!("the peer did not start (it printed {line:?}); see its error above");
        }
        Ok(Self { _child: child, stdin, stdout, memory: String::new() })
    }

    fn timed(&mut self, n: u64) -> anyhow::Result<f64> {
        writeln!(self.stdin, "{n}").context("writing to the peer")?;
        self.stdin.flush()?;
        let mut line = String::new();
        self.stdout.read_line(&mut line).context("reading the peer")?;
        let field = |name: &str| {
            line.split_whitespace().find_map(|w| w.strip_prefix(name)).map(str::to_string)
        };
        if let Some(m) = field("gpu_mem_mib=").filter(|m| m != "0") {
            self.memory = format!(" gpu_mem_mib={m}");
        }
        field("updates_per_s=")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| anyhow::anyhow!("unexpected line from the peer: {line:?}"))
    }
}
