//! Hostile and buggy clients against the real service ([`iqrl_learner::service::run`]
//! on loopback, a fake learning backend with a real replay buffer), driven through the
//! generated gRPC client of `proto/` alone. One case per kind of attack: acting for
//! another actor's id, ids never handed out, oversized and malformed requests,
//! evaluation reports from non-evaluators, chunks that could be stored half, idle
//! streams at shutdown, registrations beyond `max_actors`, and a flood of refused
//! oversized requests (the process's memory stays flat). Each asserts the named status, that nothing refused changed a
//! stored count, and (where it applies) that an honest actor is served meanwhile.

mod service_support;

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use iqrl_common::proto::{EnvSegment, EvalReport, RegisterRequest, Role, WeightsRequest};
use iqrl_learner::service::identity::MAX_ACTOR_ID;
use iqrl_learner::service::Limits as RequestLimits;
use service_support::*;
use tonic::transport::Channel;
use tonic::{Code, Status};

type Client = iqrl_common::proto::learner_client::LearnerClient<Channel>;

/// The refusal of `c` sent alone on a new ingest stream.
async fn refused(c: &mut Client, chunk: iqrl_common::proto::TransitionChunk) -> Status {
    let mut s = Stream::open(c).await;
    s.send(chunk).await;
    s.next().await.expect_err("the chunk is refused")
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// `e` has code `code` and its message contains each of `parts` and no secret.
fn assert_refusal(e: &Status, code: Code, parts: &[&str], secrets: &[&[u8]]) {
    assert_eq!(e.code(), code, "{e:?}");
    for p in parts {
        assert!(e.message().contains(p), "wants `{p}`: {}", e.message());
    }
    for s in secrets {
        assert!(!e.message().contains(&hex(s)), "echoes a secret: {}", e.message());
    }
    assert!(e.message().len() < 300, "a long refusal: {}", e.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_actor_that_registered_an_id_may_use_it() {
    let learner = Learner::start(Limits::default(), None).await;
    let mut c = learner.client().await;
    let honest = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    assert_eq!(honest.secret.len(), 16, "128 bits");
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&honest, 0, 3, true, false)).await, 0);
    // An intruder with the bearer token registers itself, then tries the honest id.
    let intruder = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    assert_ne!(intruder.secret, honest.secret);
    let secrets: [&[u8]; 2] = [&honest.secret, &intruder.secret];
    let id = honest.id.to_string();
    let no_secret = Who { id: honest.id, secret: Vec::new() };
    let wrong_secret = Who { id: honest.id, secret: intruder.secret.clone() };
    for (forged, why) in [(&no_secret, "missing"), (&wrong_secret, "not the secret")] {
        // Its chunks: the honest ones would then be acknowledged as duplicates.
        let e = refused(&mut c, chunk(forged, 1, 3, false, false)).await;
        assert_refusal(&e, Code::PermissionDenied, &["actor_secret", why, &id], &secrets);
        // Re-registering the id, moving its next_seq or turning it into an evaluator.
        for req in [forged.again(Role::Train, 1000), forged.again(Role::Eval, 0)] {
            let e = c.register(req).await.unwrap_err();
            assert_refusal(&e, Code::PermissionDenied, &["actor_secret", why], &secrets);
        }
        // Its weights stream.
        let req = WeightsRequest { actor_id: honest.id, actor_secret: forged.secret.clone() };
        let e = c.weights(req).await.unwrap_err();
        assert_refusal(&e, Code::PermissionDenied, &["actor_secret", why], &secrets);
    }
    // Its own secret does not make the honest actor an evaluator either.
    let e = c.register(honest.again(Role::Eval, 0)).await.unwrap_err();
    assert_refusal(&e, Code::PermissionDenied, &["eval role"], &secrets);
    // Ids never handed out, the largest ones included, whatever secret comes with them.
    for bad in [honest.id + 10, MAX_ACTOR_ID, u64::MAX] {
        let forged = Who { id: bad, secret: intruder.secret.clone() };
        let e = c.register(forged.again(Role::Train, 0)).await.unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{bad}: {e:?}");
        let e = refused(&mut c, chunk(&forged, 0, 1, true, false)).await;
        assert_eq!(e.code(), Code::PermissionDenied, "{bad}: {e:?}");
    }
    let e = c.weights(WeightsRequest { actor_id: 0, actor_secret: Vec::new() }).await;
    assert_refusal(&e.unwrap_err(), Code::PermissionDenied, &["actor_id: 0"], &secrets);
    // Meanwhile the honest actor is served on its open stream, and after a reconnect
    // its secret is the same and nothing moved its next_seq.
    assert_eq!(s.acked(chunk(&honest, 1, 2, false, false)).await, 1);
    let again = register(&mut c, honest.again(Role::Train, 2)).await;
    assert_eq!(
        (again.actor_id, again.next_seq, &again.actor_secret),
        (honest.id, 2, &honest.secret)
    );
    assert_eq!(s.acked(chunk(&honest, 2, 2, false, false)).await, 2);
    s.close().await;
    let st = learner.finish().await;
    assert_eq!((st.agent_steps, st.duplicate_chunks, st.dropped_transitions), (7, 0, 0), "{st:?}");
    assert_eq!((st.actors[&honest.id].next_seq, st.actors[&honest.id].stored), (3, 7));
    assert!(!st.actors[&honest.id].eval);
    assert_eq!(st.actors.len(), 2, "no record for a forged id: {st:?}");
    assert_eq!(st.next_actor_id, 3, "a forged id reserved nothing");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn secrets_survive_a_resume_even_from_before_the_registration() {
    let learner = Learner::start(Limits::default(), None).await;
    let mut c = learner.client().await;
    let early = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let late = Who::of(&register(&mut c, request(Role::Eval, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&early, 0, 3, true, false)).await, 0);
    s.close().await;
    let mut st = learner.finish().await;
    // The checkpoint predates the evaluator's registration.
    st.actors.remove(&late.id);
    st.next_actor_id = late.id;
    let learner = Learner::start(Limits::default(), Some(st)).await;
    let mut c = learner.client().await;
    let r = register(&mut c, early.again(Role::Train, 1)).await;
    assert_eq!((r.next_seq, &r.actor_secret), (1, &early.secret));
    let r = register(&mut c, late.again(Role::Eval, 0)).await;
    assert_eq!((r.actor_id, &r.actor_secret), (late.id, &late.secret));
    let wrong = Who { id: early.id, secret: late.secret.clone() };
    let e = c.register(wrong.again(Role::Train, 1)).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    // The evaluator's id is not handed out again.
    let fresh = register(&mut c, request(Role::Train, 0, 0)).await;
    assert!(fresh.actor_id > late.id, "{}", fresh.actor_id);
    let st = learner.finish().await;
    assert_eq!(st.agent_steps, 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_and_malformed_requests_are_refused_before_any_work() {
    let limits = RequestLimits {
        envs_per_actor: 4,
        chunk_steps: 10,
        chunk_segments: 3,
        abs_value: 1000.0,
        eval_returns: 5,
        message_bytes: 2048,
        string_bytes: 64,
        ..RequestLimits::default()
    };
    let learner = Learner::start_with(Limits::default(), None, |s| s.limits = limits).await;
    let mut c = learner.client().await;
    let honest = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&honest, 0, 3, true, false)).await, 0);
    let secrets: [&[u8]; 1] = [&honest.secret];

    // Registration: envs (a million would be answered with a million seeds), strings.
    for envs in [5, 1_000_000] {
        let e = c.register(RegisterRequest { num_envs: envs, ..request(Role::Train, 0, 0) });
        let e = e.await.unwrap_err();
        assert_refusal(&e, Code::ResourceExhausted, &["num_envs", "max_envs_per_actor"], &[]);
    }
    let long = RegisterRequest { task: "x".repeat(100), ..request(Role::Train, 0, 0) };
    let e = c.register(long).await.unwrap_err();
    assert_refusal(&e, Code::ResourceExhausted, &["task: 100 bytes", "max_string_bytes"], &[]);
    // Bytes: a multi-megabyte task string is not even decoded (tonic's refusal of a
    // message over the limit is OUT_OF_RANGE).
    let huge = RegisterRequest { task: "x".repeat(4 << 20), ..request(Role::Train, 0, 0) };
    let e = c.register(huge).await.unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    assert!(e.message().contains("2048"), "names the limit: {}", e.message());

    // Chunks: steps, segments, bytes, empty segments, magnitudes.
    let e = refused(&mut c, chunk(&honest, 1, 11, false, false)).await;
    assert_refusal(
        &e,
        Code::ResourceExhausted,
        &["segments: 11 steps", "max_chunk_steps"],
        &secrets,
    );
    let mut many = chunk(&honest, 1, 1, false, false);
    many.segments = vec![many.segments[0].clone(); 4];
    let e = refused(&mut c, many).await;
    assert_refusal(&e, Code::ResourceExhausted, &["segments: 4", "max_chunk_segments"], &secrets);
    // 80 steps of 5 observations are about 2.4 KB.
    let e = refused(&mut c, chunk(&honest, 1, 80, false, false)).await;
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    assert!(e.message().contains("2048"), "names the limit: {}", e.message());
    let mut empty = chunk(&honest, 1, 1, false, false);
    empty.segments.insert(0, EnvSegment { reset_obs: vec![0.0; obs_dim()], ..Default::default() });
    let e = refused(&mut c, empty).await;
    assert_refusal(&e, Code::InvalidArgument, &["segments[0].rewards: empty"], &secrets);
    let mut big = chunk(&honest, 1, 2, false, false);
    big.segments[0].rewards[1] = 1e4;
    let e = refused(&mut c, big).await;
    assert_refusal(
        &e,
        Code::InvalidArgument,
        &["segments[0].rewards[1]", "max_abs_value"],
        &secrets,
    );
    let mut big = chunk(&honest, 1, 2, false, false);
    big.segments[0].next_obs[3] = -1e30;
    let e = refused(&mut c, big).await;
    assert_refusal(
        &e,
        Code::InvalidArgument,
        &["segments[0].next_obs[3]", "max_abs_value"],
        &secrets,
    );
    let e = refused(&mut c, chunk(&honest, u64::MAX, 1, false, false)).await;
    assert_refusal(&e, Code::InvalidArgument, &["seq"], &secrets);

    // The honest stream was served throughout; nothing refused was stored.
    assert_eq!(s.acked(chunk(&honest, 1, 2, false, false)).await, 1);
    s.close().await;
    let st = learner.finish().await;
    assert_eq!((st.agent_steps, st.actors[&honest.id].next_seq), (5, 2), "{st:?}");
    assert_eq!(st.actors.len(), 1, "no refused registration left a record: {st:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn evaluation_reports_come_only_from_evaluators_with_bounded_finite_returns() {
    let limits = RequestLimits { eval_returns: 5, ..RequestLimits::default() };
    let learner = Learner::start_with(Limits::default(), None, |s| s.limits = limits).await;
    let mut c = learner.client().await;
    let train = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let eval = Who::of(&register(&mut c, request(Role::Eval, 0, 0)).await);
    let report = |who: &Who, returns: Vec<f64>| EvalReport {
        actor_id: who.id,
        actor_secret: who.secret.clone(),
        weights_version: 1,
        returns,
        ..Default::default()
    };
    c.report_eval(report(&eval, vec![10.0, 12.0])).await.unwrap();
    assert_eq!(learner.probe.eval_rows.load(Ordering::SeqCst), 1);
    let secrets: [&[u8]; 2] = [&train.secret, &eval.secret];
    let cases = [
        (report(&train, vec![1e9]), Code::PermissionDenied, "in the eval role"),
        (
            report(&Who { secret: Vec::new(), ..eval.clone() }, vec![1.0]),
            Code::PermissionDenied,
            "missing",
        ),
        (
            report(&Who { id: eval.id + 1, ..eval.clone() }, vec![1.0]),
            Code::PermissionDenied,
            "not the secret",
        ),
        (report(&eval, vec![1.0; 6]), Code::ResourceExhausted, "max_eval_returns"),
        (report(&eval, vec![1.0, f64::INFINITY]), Code::InvalidArgument, "returns[1]"),
        (report(&eval, Vec::new()), Code::InvalidArgument, "returns: empty"),
    ];
    for (r, code, part) in cases {
        let e = c.report_eval(r).await.unwrap_err();
        assert_refusal(&e, code, &[part], &secrets);
    }
    assert_eq!(learner.probe.eval_rows.load(Ordering::SeqCst), 1, "no refused report was written");
    learner.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_is_stored_whole_or_not_at_all() {
    // A replay of 64 slots, so that another actor's steps overwrite an idle stream.
    let learner = Learner::start(Limits { replay_capacity: 64, ..Limits::default() }, None).await;
    let mut c = learner.client().await;
    let two_envs = RegisterRequest { num_envs: 2, ..request(Role::Train, 0, 0) };
    let a = Who::of(&register(&mut c, two_envs).await);
    let b = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let env = |env_index: u32, reset: bool, steps: usize| {
        let mut s = chunk(&a, 0, steps, reset, false).segments.remove(0);
        s.env_index = env_index;
        s
    };
    let (mut sa, mut sb) = (Stream::open(&mut c).await, Stream::open(&mut c).await);
    let mut first = chunk(&a, 0, 1, true, false);
    first.segments = vec![env(0, true, 1), env(1, true, 1)];
    assert_eq!(sa.acked(first).await, 0);
    // A chunk with a bad second segment: its good first segment is not stored either.
    let mut half_bad = chunk(&a, 1, 1, false, false);
    half_bad.segments = vec![env(0, false, 2), env(1, false, 2)];
    half_bad.segments[1].rewards[0] = f32::NAN;
    let e = refused(&mut c, half_bad).await;
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    // More slots than the replay holds: refused before storing.
    let e = refused(&mut c, chunk(&b, 0, 64, true, false)).await;
    assert_refusal(&e, Code::ResourceExhausted, &["replay holds (64"], &[]);
    // B's 75 steps overwrite the latest observations of A's two open episodes.
    for seq in 0..3 {
        assert_eq!(sb.acked(chunk(&b, seq, 25, seq == 0, false)).await, seq);
    }
    // A starts a new episode on env 1 and continues the lost one on env 0: the chunk
    // is taken whole (acknowledged once); env 0's steps are dropped as steps of an
    // episode without continuity, before anything of the chunk is stored.
    let mut next = chunk(&a, 1, 1, false, false);
    next.segments = vec![env(1, true, 2), env(0, false, 2)];
    assert_eq!(sa.acked(next).await, 1);
    sa.close().await;
    sb.close().await;
    let st = learner.finish().await;
    assert_eq!((st.actors[&a.id].stored, st.actors[&b.id].stored), (4, 75), "{st:?}");
    assert_eq!((st.agent_steps, st.dropped_transitions), (79, 2), "{st:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stopping_ends_idle_streams_within_seconds() {
    // A grace period longer than the test allows: the streams themselves must end.
    let learner = Learner::start_with(Limits::default(), None, |s| {
        s.shutdown_grace = Duration::from_secs(120)
    })
    .await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut idle = Stream::open(&mut c).await;
    let req = WeightsRequest { actor_id: me.id, actor_secret: me.secret.clone() };
    let mut weights = c.weights(req).await.unwrap().into_inner();
    assert!(weights.message().await.unwrap().is_some(), "the current weights come first");
    let t0 = Instant::now();
    learner.finish().await;
    assert!(t0.elapsed() < Duration::from_secs(5), "stopped after {:?}", t0.elapsed());
    assert!(!matches!(idle.next().await, Ok(Some(_))), "the idle stream ended");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_registers_at_most_max_actors() {
    let learner =
        Learner::start_with(Limits::default(), None, |s| s.learner_loop.max_actors = 3).await;
    let mut c = learner.client().await;
    let first = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    register(&mut c, request(Role::Train, 0, 0)).await;
    register(&mut c, request(Role::Eval, 0, 0)).await;
    let e = c.register(request(Role::Train, 0, 0)).await.unwrap_err();
    assert_refusal(&e, Code::ResourceExhausted, &["actor_id", "distributed.max_actors"], &[]);
    // A known actor comes back (a reconnect) and is served.
    assert_eq!(register(&mut c, first.again(Role::Train, 0)).await.actor_id, first.id);
    let st = learner.finish().await;
    assert_eq!((st.actors.len(), st.next_actor_id), (3, 4), "{st:?}");
}

/// This process's resident memory in MiB.
fn rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_refused_requests_leaves_memory_flat_and_the_honest_actor_served() {
    let limits = RequestLimits { message_bytes: 64 << 10, ..RequestLimits::default() };
    let learner = Learner::start_with(Limits::default(), None, |s| s.limits = limits).await;
    let mut c = learner.client().await;
    let honest = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&honest, 0, 3, true, false)).await, 0);
    // Chunks of 1 MiB against a 64 KiB limit, each on a stream of its own, and
    // registrations with a 100 KiB task name.
    let mut flooder = learner.client().await;
    let big = |seq| {
        let mut ch = chunk(&honest, seq, 1, false, false);
        ch.segments[0].next_obs = vec![0.5; (1 << 20) / 4];
        ch
    };
    let mut before = 0.0;
    for round in 0..250u64 {
        if round == 50 {
            before = rss_mib(); // after allocator and connection warm-up
        }
        let e = refused(&mut flooder, big(1)).await;
        assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
        let long = RegisterRequest { task: "x".repeat(100 << 10), ..request(Role::Train, 0, 0) };
        assert!(flooder.register(long).await.is_err());
        if round % 50 == 0 {
            // The honest actor is served meanwhile.
            assert_eq!(
                s.acked(chunk(&honest, 1 + round / 50, 2, false, false)).await,
                1 + round / 50
            );
        }
    }
    let grown = rss_mib() - before;
    // 200 refused MiB-size messages went through: none of them is kept.
    assert!(grown < 64.0, "memory grew by {grown:.0} MiB over 200 refused 1 MiB chunks");
    s.close().await;
    let st = learner.finish().await;
    assert_eq!(
        (st.agent_steps, st.actors.len()),
        (3 + 5 * 2, 1),
        "refusals stored nothing: {st:?}"
    );
}
