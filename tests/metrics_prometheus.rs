//! A real Prometheus server (Debian's `prometheus`) scrapes a live `iqrl learner` and a
//! live `iqrl actor`, real processes on loopback, every second; the test reads what it
//! stored through its HTTP API: the series exist with their types, they agree with
//! `status.json`, updates go up, a refused chunk is counted by cause. A scrape job aimed
//! at a port where nothing serves is the negative control: it must come out `up == 0`
//! with no series, as the learner's would without `--metrics-listen`. Then the endpoint
//! is attacked (wrong method, wrong path, an oversized request, every connection held
//! open) while the gRPC service goes on serving and the endpoint recovers; `promtool
//! check metrics` lints a scrape of each process.

mod distributed_support;

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use distributed_support::*;
use iqrl_actor::client::{connect, ClientOptions};
use iqrl_common::proto::{EnvSegment, TransitionChunk};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `(status code, body)` of `request` sent raw to `addr` (empty on a reset).
fn http(addr: &str, request: &[u8]) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    if s.write_all(request).is_err() {
        return (0, String::new());
    }
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    (code, body)
}

fn get(addr: &str, path: &str) -> (u16, String) {
    // HTTP/1.0: the answer comes whole, never chunked.
    http(addr, format!("GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())
}

fn encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// A Prometheus server scraping `jobs` (name, address) every second.
struct Prometheus {
    _proc: Proc,
    addr: String,
}

impl Prometheus {
    fn start(dir: &Path, jobs: &[(&str, &str)]) -> Self {
        let mut cfg =
            String::from("global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\nscrape_configs:\n");
        for (job, addr) in jobs {
            cfg +=
                &format!("  - job_name: {job}\n    static_configs:\n      - targets: ['{addr}']\n");
        }
        std::fs::write(dir.join("prometheus.yml"), cfg).unwrap();
        let addr = format!("127.0.0.1:{}", free_port());
        let args: Vec<String> = vec![
            format!("--config.file={}", dir.join("prometheus.yml").display()),
            format!("--storage.tsdb.path={}", dir.join("tsdb").display()),
            format!("--web.listen-address={addr}"),
            "--log.level=warn".into(),
        ];
        let mut proc = spawn_bin(Path::new("prometheus"), dir, "prometheus", &args);
        let end = Instant::now() + Duration::from_secs(60);
        loop {
            if TcpStream::connect(&addr).is_ok() && get(&addr, "/-/ready").0 == 200 {
                break;
            }
            assert!(proc.running(), "prometheus exited:\n{}", proc.log_tail());
            assert!(Instant::now() < end, "prometheus not ready:\n{}", proc.log_tail());
            std::thread::sleep(Duration::from_millis(200));
        }
        Self { _proc: proc, addr }
    }

    /// The instant vector of `q`: `(labels, value)` per series.
    fn query(&self, q: &str) -> Vec<(serde_json::Value, f64)> {
        let (code, body) = get(&self.addr, &format!("/api/v1/query?query={}", encode(q)));
        assert_eq!(code, 200, "query {q}: {body}");
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["status"], "success", "{q}: {v}");
        let r = v["data"]["result"].as_array().cloned().unwrap_or_default();
        r.into_iter()
            .map(|s| {
                let x = s["value"][1].as_str().unwrap().parse::<f64>().unwrap();
                (s["metric"].clone(), x)
            })
            .collect()
    }

    /// The value of the one series `q` gives, if there is one.
    fn value(&self, q: &str) -> Option<f64> {
        let r = self.query(q);
        assert!(r.len() <= 1, "{q} gave several series: {r:?}");
        r.first().map(|s| s.1)
    }

    /// Waits until `q` has one series whose value passes `ok`; returns that value.
    fn wait(&self, q: &str, what: &str, ok: impl Fn(f64) -> bool) -> f64 {
        let end = Instant::now() + Duration::from_secs(240);
        loop {
            if let Some(v) = self.value(q).filter(|v| ok(*v)) {
                return v;
            }
            assert!(
                Instant::now() < end,
                "timed out waiting for {what} ({q} = {:?})",
                self.value(q)
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// The type Prometheus recorded for metric `name` from its `# TYPE` line.
    fn kind(&self, name: &str) -> String {
        let (_, body) = get(&self.addr, &format!("/api/v1/metadata?metric={name}"));
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        v["data"][name][0]["type"].as_str().unwrap_or("none").to_string()
    }
}

/// `promtool check metrics` on a scrape of `addr` (it parses and lints the format).
fn promtool_accepts(addr: &str) {
    let (code, text) = get(addr, "/metrics");
    assert_eq!(code, 200);
    let mut p = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool (Debian package prometheus: scripts/setup --test)");
    p.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = p.wait_with_output().unwrap();
    let said =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "promtool check metrics on {addr}: {said}\n{text}");
}

const LEARNER_SERIES: &[&str] = &[
    "iqrl_updates_total",
    "iqrl_updates_per_second",
    "iqrl_env_steps_total",
    "iqrl_env_steps_per_second",
    "iqrl_agent_steps_total",
    "iqrl_episodes_total",
    "iqrl_replay_size",
    "iqrl_replay_capacity",
    "iqrl_actors_registered",
    "iqrl_actors_connected",
    "iqrl_ingest_chunks_acked_total",
    "iqrl_ingest_ack_latency_seconds_bucket",
    "iqrl_ingest_ack_latency_seconds_count",
    "iqrl_ingest_weights_lag_versions_bucket",
    "iqrl_weights_version",
    "iqrl_weights_env_steps_since_publish",
    "iqrl_checkpoint_duration_seconds_count",
    "iqrl_checkpoint_last_duration_seconds",
    "iqrl_learner_stalls_total",
    "iqrl_learner_stalled",
    "iqrl_learning_started",
];

const ACTOR_SERIES: &[&str] = &[
    "iqrl_actor_info",
    "iqrl_actor_env_steps_total",
    "iqrl_actor_episodes_total",
    "iqrl_actor_chunks_sent_total",
    "iqrl_actor_chunks_acked_total",
    "iqrl_actor_reconnects_total",
    "iqrl_actor_weights_version",
];

fn names(p: &Prometheus, job: &str) -> BTreeSet<String> {
    let r = p.query(&format!("{{job=\"{job}\",__name__=~\"iqrl_.+\"}}"));
    r.iter().map(|(m, _)| m["__name__"].as_str().unwrap().to_string()).collect()
}

#[test]
fn prometheus_scrapes_the_learner_and_an_actor() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = d.join("run");
    let (learner_m, actor_m, nothing) = (
        format!("127.0.0.1:{}", free_port()),
        format!("127.0.0.1:{}", free_port()),
        format!("127.0.0.1:{}", free_port()),
    );
    let extra = vec!["--metrics-listen".to_string(), learner_m.clone()];
    let (mut learner, addr) =
        learner(d, "learner", "127.0.0.1:0", &[fresh_args(&run, 1_000_000, &[]), extra].concat());
    let url = format!("http://{addr}");
    let actor_args: Vec<String> =
        ["actor", "--learner", &url, "--chunk-steps", "25", "--metrics-listen", &actor_m]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let mut actor = spawn(d, "actor", &actor_args);
    let prom = Prometheus::start(
        d,
        &[("iqrl-learner", &learner_m), ("iqrl-actor", &actor_m), ("nothing", &nothing)],
    );
    let l = |m: &str| format!("{m}{{job=\"iqrl-learner\"}}");

    // Counters move: env steps stored, then (after the random episode) updates, rising.
    prom.wait(&l("iqrl_env_steps_total"), "env steps", |v| v > 0.0);
    let u1 = prom.wait(&l("iqrl_updates_total"), "updates", |v| v > 0.0);
    prom.wait(&l("iqrl_updates_total"), "more updates", |v| v > u1);
    prom.wait("iqrl_actor_chunks_acked_total", "the actor's acks", |v| v > 0.0);
    prom.wait("iqrl_actor_weights_version", "the actor's weights", |v| v >= 1.0);

    // Every series is there, with the type its # TYPE line gave.
    let have = names(&prom, "iqrl-learner");
    for n in LEARNER_SERIES {
        assert!(have.contains(*n), "no {n} from the learner; it has {have:?}");
    }
    let have = names(&prom, "iqrl-actor");
    for n in ACTOR_SERIES {
        assert!(have.contains(*n), "no {n} from the actor; it has {have:?}");
    }
    assert_eq!(prom.kind("iqrl_updates_total"), "counter");
    assert_eq!(prom.kind("iqrl_replay_size"), "gauge");
    assert_eq!(prom.kind("iqrl_ingest_ack_latency_seconds"), "histogram");

    // Consistent with status.json (written later than the last scrape) and each other.
    let steps = prom.value(&l("iqrl_env_steps_total")).unwrap();
    let s = status(&run);
    assert!(steps > 0.0 && steps <= st(&s, "env_steps") as f64, "{steps} vs {s}");
    let agent = prom.value(&l("iqrl_agent_steps_total")).unwrap();
    assert_eq!(steps, 2.0 * agent, "action repeat 2");
    let size = prom.value(&l("iqrl_replay_size")).unwrap();
    let cap = prom.value(&l("iqrl_replay_capacity")).unwrap();
    assert!(size > 0.0 && size <= cap && size <= agent, "replay {size}/{cap}, {agent} stored");
    assert_eq!(prom.value("iqrl_actors_registered{role=\"train\"}"), Some(1.0));
    assert_eq!(prom.value("iqrl_actors_connected{stream=\"ingest\"}"), Some(1.0));
    let acked = prom.value(&l("iqrl_ingest_chunks_acked_total")).unwrap();
    let inf = prom.value("iqrl_ingest_ack_latency_seconds_bucket{le=\"+Inf\"}").unwrap();
    assert!(acked > 0.0 && inf == acked, "{acked} acks, {inf} in the +Inf bucket");
    let median = prom.value("histogram_quantile(0.5, iqrl_ingest_ack_latency_seconds_bucket)");
    assert!(median.is_some_and(|m| m.is_finite() && m >= 0.0), "{median:?}");
    assert!(prom.value(&l("iqrl_weights_version")).unwrap() >= 1.0);
    prom.wait(&l("iqrl_checkpoint_duration_seconds_count"), "a checkpoint", |v| v >= 1.0);
    let info = prom.query("iqrl_actor_info");
    assert_eq!(info.len(), 1, "{info:?}");
    assert_eq!(
        (info[0].0["role"].as_str(), info[0].0["actor_id"].as_str()),
        (Some("train"), Some("1"))
    );
    assert!(prom.value("iqrl_actor_env_steps_total").unwrap() > 0.0);

    // The negative control: nothing serving there, nothing stored.
    assert_eq!(prom.value("up{job=\"nothing\"}"), Some(0.0));
    assert!(names(&prom, "nothing").is_empty());
    assert_eq!(prom.value("up{job=\"iqrl-learner\"}"), Some(1.0));

    // A chunk without its actor's secret is refused and counted by cause and field.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let opts = ClientOptions {
        url: url.clone(),
        token: None,
        tls_ca: None,
        tls_domain: None,
        give_up_after: Duration::from_secs(10),
        window: 1,
        chaos_reconnect_every: None,
        interrupt: Default::default(),
    };
    rt.block_on(async {
        use tokio_stream::StreamExt;
        let mut c = connect(&opts).await.unwrap();
        let bad = TransitionChunk {
            actor_id: 999,
            segments: vec![EnvSegment::default()],
            ..Default::default()
        };
        let stream = tokio_stream::once(bad).chain(tokio_stream::pending());
        let mut acks = c.ingest(stream).await.unwrap().into_inner();
        let e = acks.message().await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    });
    let refused =
        "iqrl_ingest_chunks_refused_total{cause=\"permission_denied\",field=\"actor_secret\"}";
    prom.wait(refused, "the refusal", |v| v == 1.0);

    // The endpoint refuses what it does not serve, and goes on serving.
    assert_eq!(http(&learner_m, b"POST /metrics HTTP/1.1\r\nContent-Length: 0\r\n\r\n").0, 405);
    assert_eq!(get(&learner_m, "/").0, 404);
    let mut big = b"GET /metrics HTTP/1.1\r\nX-Pad: ".to_vec();
    big.extend(std::iter::repeat_n(b'a', 64 * 1024));
    big.extend_from_slice(b"\r\n\r\n");
    let (code, _) = http(&learner_m, &big);
    assert!(code == 431 || code == 0, "an oversized request got {code}");
    promtool_accepts(&learner_m);
    promtool_accepts(&actor_m);
    // Clients that hold every connection of the endpoint open take nothing from the
    // gRPC service, and once they are cut off (read timeout) it serves again.
    let held: Vec<TcpStream> = (0..16).map(|_| TcpStream::connect(&learner_m).unwrap()).collect();
    let hello = iqrl_actor::client::hello(&opts).expect("gRPC is served while /metrics is held");
    assert_eq!(hello.task, TASK);
    let s0 = st(&status(&run), "agent_steps");
    wait_status(&run, &learner, Duration::from_secs(120), "ingest while /metrics is held", |s| {
        st(s, "agent_steps") > s0
    });
    let (code, _) = get(&learner_m, "/metrics");
    assert_eq!(code, 200, "served again once the held connections timed out");
    drop(held);
    // Scrapes that failed while the endpoint was held marked the series stale: wait for
    // a fresh one, then for the count to move on.
    let u = prom.wait(&l("iqrl_updates_total"), "scrapes resuming", |_| true);
    prom.wait(&l("iqrl_updates_total"), "scrapes going on", |v| v > u);

    // Actor and learner stop cleanly with their endpoints.
    actor.signal(libc::SIGTERM);
    assert!(actor.wait(Duration::from_secs(60)).success(), "{}", actor.log_tail());
    learner.signal(libc::SIGTERM);
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());
}
