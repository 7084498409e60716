//! `iqrl learner`: the gRPC learner service. Parses flags, resolves (or, resuming,
//! reads) the run's config, opens the agent and its replay buffer, binds, and hands the
//! rest to [`iqrl_learner::service::run`], which serves until the env-step budget is
//! spent or SIGINT/SIGTERM; either way the learner loop writes a final checkpoint and
//! the streams close. Needs no Python: the task's sizes come from the static table
//! ([`TaskSpec::of`]).
//!
//! `--seeds 1,2,3` serves several seeds in one process, their updates batched (`seeds`).

mod seeds;

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use iqrl_common::config::{Config, Override};
use iqrl_common::rundir::RunDir;
use iqrl_common::TaskSpec;
use iqrl_learner::service::backend::AgentBackend;
use iqrl_learner::service::{self, Security, Settings};

use super::{ConfigFlags, RESUME_KEYS};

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
    /// Run seed (same as `--set train.seed=S`).
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Serve these seeds in one process, their updates batched over the seeds (e.g.
    /// `--seeds 1,2,3`): seed k listens on the --listen port + k (all on free ports with
    /// port 0; --addr-file gets one `SEED ADDR` line each; its --metrics-listen and
    /// --health-listen ports are those ports + k too) and writes the run directory
    /// `s<seed>/` under the group's directory (`--run-dir`, or
    /// `runs/<task>-seeds1-2-3-<time>/`). `--resume GROUP_DIR` continues a group.
    #[arg(
        long,
        value_delimiter = ',',
        conflicts_with_all = ["seed", "resume"]
    )]
    pub seeds: Vec<u64>,
    /// Environment steps to train for (same as `--set train.env_steps=N`; with
    /// `--resume`, a larger budget continues the run).
    #[arg(long)]
    pub env_steps: Option<u64>,
    /// Run directory to create (default: under system.runs_dir).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in RUN_DIR from its latest checkpoint, with the config stored
    /// there (the `distributed.*` flags below still override it).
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
    /// Also serve the standard health service alone, in plain text and without the token,
    /// on this address: for probes that speak no TLS (Kubernetes' gRPC probes) when the
    /// learner serves TLS.
    #[arg(long, value_name = "ADDR")]
    pub health_listen: Option<SocketAddr>,
    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP, no token) on this address,
    /// e.g. `0.0.0.0:9464`; off unless given. README.md, "Metrics", lists them.
    #[arg(long, value_name = "ADDR", value_parser = boxed_addr)]
    pub metrics_listen: Option<Box<SocketAddr>>,
    /// Serve a --token-file without TLS on a non-loopback address: anyone on the network
    /// path can then read the token and the actors' secrets (only for a network you
    /// trust).
    #[arg(long)]
    pub allow_plaintext_token: bool,
    /// Publish new weights every this many updates (`distributed.publish_every_updates`,
    /// default 100).
    #[arg(long)]
    pub publish_every_updates: Option<u64>,
    /// Agent steps actors may run ahead of the UTD before they are held back
    /// (`distributed.tolerance_steps`, default 250).
    #[arg(long)]
    pub tolerance_steps: Option<u64>,
    /// After the budget is spent, wait up to this many seconds for an evaluation of the
    /// final weights before stopping (`distributed.wait_final_eval`, default 0: stop at
    /// once).
    #[arg(long)]
    pub wait_final_eval: Option<u64>,
    /// Log the run to Weights & Biases (offline unless logged in; README, "Weights &
    /// Biases"); a learner resumed with --resume continues the same W&B run.
    #[arg(long)]
    pub wandb: bool,
}

/// The `distributed.*` keys `--set` may change on `--resume` besides [`RESUME_KEYS`]: how
/// often weights are published, how far actors may run ahead and the final-evaluation
/// wait shape the service, not what the checkpoint learned.
const LEARNER_RESUME_KEYS: &[&str] = &[
    "distributed.publish_every_updates",
    "distributed.tolerance_steps",
    "distributed.wait_final_eval",
];

impl LearnerArgs {
    /// The overrides the flags give, applied last: on `--resume`, the `--set` flags
    /// (only [`RESUME_KEYS`] and [`LEARNER_RESUME_KEYS`]), then the `distributed.*` and
    /// `--env-steps` flags; `--task` and `--config` are refused there, since the run keeps
    /// its own config.toml.
    fn overrides(&self) -> anyhow::Result<Vec<Override>> {
        let mut flags = Vec::new();
        if self.resume.is_some() {
            if self.cfg.task.is_some() || self.cfg.config.is_some() {
                anyhow::bail!("--resume takes the run's own config.toml; drop --task and --config");
            }
            let allowed = |k: &str| RESUME_KEYS.contains(&k) || LEARNER_RESUME_KEYS.contains(&k);
            if let Some(o) = self.cfg.set.iter().find(|o| !allowed(&o.key)) {
                anyhow::bail!(
                    "`{}` cannot change on --resume: the checkpoint was trained with the run's \
                     config.toml, and a continued run must be the same run; keys that may \
                     change: {}, {}",
                    o.key,
                    RESUME_KEYS.join(", "),
                    LEARNER_RESUME_KEYS.join(", ")
                );
            }
            flags.extend(self.cfg.set.iter().cloned());
        }
        flags.extend(self.distributed_overrides());
        flags.extend(self.env_steps.map(|n| integer_override("train.env_steps", n)));
        Ok(flags)
    }

    /// The `distributed.*` keys the flags set.
    fn distributed_overrides(&self) -> Vec<Override> {
        [
            ("distributed.publish_every_updates", self.publish_every_updates),
            ("distributed.tolerance_steps", self.tolerance_steps),
            ("distributed.wait_final_eval", self.wait_final_eval),
        ]
        .into_iter()
        .filter_map(|(key, v)| v.map(|v| integer_override(key, v)))
        .collect()
    }
}

/// `--set KEY=V` for an integer.
pub fn integer_override(key: &str, v: u64) -> Override {
    Override { key: key.into(), value: toml::Value::Integer(v as i64) }
}

/// Runs the command.
pub fn run(a: LearnerArgs) -> anyhow::Result<()> {
    if a.wandb {
        crate::wandb::check()?;
    }
    anyhow::ensure!(
        a.token_file.is_none()
            || a.tls_cert.is_some()
            || a.listen.ip().is_loopback()
            || a.allow_plaintext_token,
        "--token-file without --tls-cert on {}: the token would cross the network in plain \
         text, readable by anyone on the path. Serve TLS (--tls-cert, --tls-key), listen on \
         loopback, or pass --allow-plaintext-token on a network you trust",
        a.listen
    );
    if !a.seeds.is_empty() || a.resume.as_deref().is_some_and(iqrl_common::rundir::is_group) {
        return seeds::run(&a);
    }
    // Bound first, so that a taken port fails before anything else happens.
    let metrics = bind_metrics(a.metrics_listen.as_deref().copied())?;
    let flags = a.overrides()?;
    let (cfg, run, resumed) = match &a.resume {
        Some(dir) => {
            let run = RunDir::open(dir)?;
            let cfg = with_resume_overrides(run.read_config()?, &flags)?;
            (cfg, run, true)
        }
        None => {
            let mut extra = flags;
            extra.extend(a.seed.map(|s| integer_override("train.seed", s)));
            let cfg = a.cfg.resolve(&extra)?;
            let run = RunDir::create(&cfg, a.run_dir.as_deref())?;
            (cfg, run, false)
        }
    };
    let spec = TaskSpec::of_config(&cfg)?;
    let (backend, state) = AgentBackend::open(&cfg, &spec, &run, resumed)?;
    let wandb = a.wandb.then(|| crate::wandb::Sidecar::start(&run)).transpose()?;
    let security = security(&a, a.health_listen)?;
    let d = &cfg.distributed;
    tracing::info!(
        run = %run.root().display(), task = %cfg.train.task, resumed,
        publish_every_updates = d.publish_every_updates, tolerance_steps = d.tolerance_steps,
        wait_final_eval = d.wait_final_eval, "learner starting"
    );
    let mut settings = Settings::from_config(&cfg, spec, Some(run), security);
    settings.metrics = metrics.map(std::sync::Arc::new);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let served = rt.block_on(async {
        // Caught from here on: the address file below tells supervisors they may signal.
        let mut signals =
            super::signals::StopSignals::install().context("installing SIGINT/SIGTERM")?;
        let stop = async {
            let name = signals.recv().await;
            tracing::info!(signal = name, "checkpointing and stopping");
        };
        let listener = tokio::net::TcpListener::bind(a.listen)
            .await
            .with_context(|| format!("binding {}", a.listen))?;
        let bound = listener.local_addr()?;
        if let Some(f) = &a.addr_file {
            let tmp = f.with_extension("tmp");
            std::fs::write(&tmp, bound.to_string()).and_then(|_| std::fs::rename(&tmp, f))?;
        }
        tracing::info!(addr = %bound, "listening");
        service::run(listener, settings, backend, state, stop).await?;
        anyhow::Ok(())
    });
    rt.shutdown_timeout(std::time::Duration::from_secs(2));
    crate::wandb::finish(wandb, served)
}

/// Token and TLS of the flags, and the health-only port on `health_listen`.
fn security(a: &LearnerArgs, health_listen: Option<SocketAddr>) -> anyhow::Result<Security> {
    Ok(Security {
        token: read_token(a.token_file.as_deref())?,
        tls: match (&a.tls_cert, &a.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        },
        health_port: match health_listen {
            Some(addr) => {
                let l = std::net::TcpListener::bind(addr)
                    .with_context(|| format!("binding the health port {addr}"))?;
                tracing::info!(addr = %l.local_addr()?, "health service alone, plain text");
                Some(std::sync::Arc::new(l))
            }
            None => None,
        },
    })
}

/// The run's stored config with the flags given on `--resume` applied; each flag that
/// changes a stored value says so.
fn with_resume_overrides(stored: Config, flags: &[Override]) -> anyhow::Result<Config> {
    if flags.is_empty() {
        return Ok(stored);
    }
    let mut value = toml::Value::try_from(&stored).context("the stored config")?;
    for o in flags {
        let (section, key) = o.key.split_once('.').expect("flags name section.key");
        let slot = &mut value[section][key];
        if *slot != o.value {
            tracing::warn!(
                key = %o.key, stored = %slot, flag = %o.value,
                "a flag given on --resume overrides the run's config.toml (which keeps its value)"
            );
        }
        *slot = o.value.clone();
    }
    Ok(Config::from_toml_str(&toml::to_string(&value)?)?)
}

/// An address, boxed: the command's flags stay small beside the other subcommands'.
fn boxed_addr(s: &str) -> Result<Box<SocketAddr>, String> {
    s.parse().map(Box::new).map_err(|e| format!("{e}; give HOST:PORT, e.g. 0.0.0.0:9464"))
}

/// The metrics endpoint's listener, when `--metrics-listen` asks for one.
pub fn bind_metrics(addr: Option<SocketAddr>) -> anyhow::Result<Option<std::net::TcpListener>> {
    let Some(addr) = addr else { return Ok(None) };
    let l = std::net::TcpListener::bind(addr).with_context(|| {
        format!("binding the metrics address {addr} (--metrics-listen): is the port taken?")
    })?;
    Ok(Some(l))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_on_resume_override_only_their_keys() {
        let mut stored = Config::default();
        stored.distributed.tolerance_steps = 100;
        stored.distributed.publish_every_updates = 7;
        assert_eq!(with_resume_overrides(stored.clone(), &[]).unwrap(), stored);
        let flags = [integer_override("distributed.tolerance_steps", 300)];
        let cfg = with_resume_overrides(stored.clone(), &flags).unwrap();
        assert_eq!(
            (cfg.distributed.tolerance_steps, cfg.distributed.publish_every_updates),
            (300, 7)
        );
        assert_eq!(cfg.train, stored.train);
    }
}
