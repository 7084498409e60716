//! Bad clients are refused with the right status, naming the field, while a good actor
//! keeps being served; over TLS with a bearer token. Then SIGTERM stops the learner
//! cleanly with a final checkpoint.

mod distributed_support;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use distributed_support::*;
use iqrl_actor::client::{connect, ClientOptions};
use iqrl_common::proto::{EnvSegment, RegisterRequest, Role, TransitionChunk, PROTOCOL_VERSION};
use tonic::Code;

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().expect("openssl");
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// A CA and a server certificate for localhost / 127.0.0.1 signed by it.
fn certificates(dir: &Path) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-days",
            "2",
            "-subj",
            "/CN=iqrl test CA",
        ],
    );
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
            "-subj",
            "/CN=localhost",
        ],
    );
    std::fs::write(
        dir.join("ext.cnf"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            "server.pem",
            "-days",
            "2",
            "-extfile",
            "ext.cnf",
        ],
    );
}

/// The task's observation size.
fn obs_dim() -> usize {
    iqrl_common::TaskSpec::of(TASK, 2).unwrap().obs_dim
}

fn chunk(actor_id: u64, seq: u64, reward: f32, action: f32) -> TransitionChunk {
    TransitionChunk {
        actor_id,
        seq,
        weights_version: 0,
        // Set to the secret registration answered.
        actor_secret: Vec::new(),
        segments: vec![EnvSegment {
            env_index: 0,
            reset_obs: vec![0.0; obs_dim()],
            actions: vec![action],
            rewards: vec![reward],
            next_obs: vec![0.0; obs_dim()],
            terminated: vec![false],
            truncated: vec![false],
        }],
    }
}

#[test]
fn bad_clients_are_refused_while_a_good_actor_is_served() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    certificates(d);
    std::fs::write(d.join("token"), "correct-horse-battery\n").unwrap();
    std::fs::write(d.join("wrong-token"), "incorrect-horse\n").unwrap();
    let run = d.join("run");
    let p = |f: &str| d.join(f).display().to_string();
    let tls = vec![
        "--tls-cert".to_string(),
        p("server.pem"),
        "--tls-key".into(),
        p("server.key"),
        "--token-file".into(),
        p("token"),
    ];
    let (mut learner, addr) =
        learner(d, "learner", "127.0.0.1:0", &[fresh_args(&run, 10_000_000, &[]), tls].concat());
    let url = format!("https://{addr}");
    let actor_args = |token: &str, extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = vec![
            "actor".into(),
            "--learner".into(),
            url.clone(),
            "--tls-ca".into(),
            p("ca.pem"),
            "--tls-domain".into(),
            "localhost".into(),
            "--token-file".into(),
            p(token),
            "--chunk-steps".into(),
            "25".into(),
            "--give-up-after".into(),
            "20".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let good = spawn(d, "good", &actor_args("token", &[]));
    let s = wait_status(&run, &learner, Duration::from_secs(120), "the good actor's data", |s| {
        stored_of(s, 1) > 0
    });
    let before = stored_of(&s, 1);

    // Processes with a wrong token or protocol version exit with the learner's refusal.
    let mut wrong_token = spawn(d, "wrong-token", &actor_args("wrong-token", &[]));
    assert!(!wrong_token.wait(Duration::from_secs(60)).success());
    assert!(wrong_token.stderr().contains("Unauthenticated"), "{}", wrong_token.stderr());
    let mut wrong_proto =
        spawn(d, "wrong-proto", &actor_args("token", &["--protocol-version", "9"]));
    assert!(!wrong_proto.wait(Duration::from_secs(60)).success());
    let e = wrong_proto.stderr();
    assert!(e.contains("FailedPrecondition") && e.contains("protocol_version"), "{e}");
    let mut wrong_task = spawn(d, "wrong-task", &actor_args("token", &["--task", "walker-walk"]));
    assert!(!wrong_task.wait(Duration::from_secs(60)).success());
    let e = wrong_task.stderr();
    assert!(e.contains("FailedPrecondition") && e.contains("task"), "{e}");

    // A raw client: no token, wrong dims, NaN, out-of-bound action.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let opts = |token: Option<&str>| ClientOptions {
        url: url.clone(),
        token: token.map(str::to_string),
        tls_ca: Some(std::fs::read(d.join("ca.pem")).unwrap()),
        tls_domain: Some("localhost".into()),
        give_up_after: Duration::from_secs(5),
        window: 1,
        chaos_reconnect_every: None,
        interrupt: Default::default(),
    };
    let good_req = RegisterRequest {
        protocol_version: PROTOCOL_VERSION,
        task: TASK.into(),
        obs_dim: obs_dim() as u32,
        action_dim: 1,
        action_repeat: 2,
        role: Role::Train as i32,
        num_envs: 1,
        ..Default::default()
    };
    let (raw_id, idle) = rt.block_on(async {
        let mut c = connect(&opts(None)).await.unwrap();
        let e = c.register(good_req.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

        let mut c = connect(&opts(Some("correct-horse-battery"))).await.unwrap();
        let e = c.register(RegisterRequest { obs_dim: 24, ..good_req.clone() }).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with("obs_dim"), "{}", e.message());
        let e =
            c.register(RegisterRequest { action_dim: 6, ..good_req.clone() }).await.unwrap_err();
        assert!(e.message().starts_with("action_dim"), "{}", e.message());

        let reply = c.register(good_req.clone()).await.unwrap().into_inner();
        let (id, secret) = (reply.actor_id, reply.actor_secret);
        for (mut bad, field) in [
            (chunk(id, 0, f32::NAN, 0.0), "segments[0].rewards[0]"),
            (chunk(id, 0, 1.0, 2.0), "segments[0].actions[0]"),
            (chunk(id, 0, f32::INFINITY, 0.0), "segments[0].rewards[0]"),
        ] {
            bad.actor_secret = secret.clone();
            let stream = tokio_stream_once(bad);
            let mut acks = c.ingest(stream).await.unwrap().into_inner();
            let e = acks.message().await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
            assert!(e.message().starts_with(field), "{field}: {}", e.message());
        }
        // A wrong-length observation.
        let mut bad = chunk(id, 0, 1.0, 0.0);
        bad.actor_secret = secret.clone();
        bad.segments[0].next_obs.push(0.0);
        let mut acks = c.ingest(tokio_stream_once(bad)).await.unwrap().into_inner();
        let e = acks.message().await.unwrap_err();
        assert!(e.message().starts_with("segments[0].next_obs"), "{}", e.message());

        // The standard health service answers without the token (Kubernetes' probe
        // sends none) and says no more than SERVING.
        let channel = tonic::transport::Endpoint::from_shared(url.clone())
            .unwrap()
            .tls_config(
                tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(
                        std::fs::read(d.join("ca.pem")).unwrap(),
                    ))
                    .domain_name("localhost"),
            )
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = h
            .check(tonic::Request::new(tonic_health::pb::HealthCheckRequest {
                service: "iqrl.v1.Learner".into(),
            }))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
        // An ingest stream that a client opens and then leaves idle, open until the end.
        let idle = c.ingest(tokio_stream::pending::<TransitionChunk>()).await.unwrap().into_inner();
        (id, idle)
    });

    // Nothing of the refused data was stored; the good actor keeps being served.
    let end = Instant::now() + Duration::from_secs(120);
    let s = loop {
        let s = status(&run);
        if stored_of(&s, 1) > before + 200 {
            break s;
        }
        assert!(Instant::now() < end, "the good actor stalled: {s}\n{}", learner.log_tail());
        std::thread::sleep(Duration::from_millis(250));
    };
    assert_eq!(stored_of(&s, raw_id), 0, "{s}");
    // The key actor secrets derive from stays in the checkpoints, out of status.json.
    assert!(s["state"].get("actor_key").is_none(), "{s}");
    let stored: u64 = s["state"]["actors"]
        .as_object()
        .unwrap()
        .values()
        .map(|a| a["stored"].as_u64().unwrap())
        .sum();
    assert_eq!(stored, st(&s, "agent_steps"), "{s}");

    // SIGTERM: final checkpoint, streams closed (the idle one too), clean exit.
    learner.signal(libc::SIGTERM);
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());
    drop(idle);
    assert!(learner.stderr().contains("SIGTERM"), "{}", learner.log_tail());
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    assert!(run.join("checkpoints").join(latest.trim()).join("state.json").is_file());
    drop(good);
}

/// A request stream of one chunk that then stays open (so the reply is the refusal,
/// not an end of stream).
fn tokio_stream_once(
    c: TransitionChunk,
) -> impl tokio_stream::Stream<Item = TransitionChunk> + Send + 'static {
    use tokio_stream::StreamExt;
    tokio_stream::once(c).chain(tokio_stream::pending())
}
