//! The learner loop in process: [`iqrl_learner::service::run`] on a loopback port with a
//! fake learning backend (a real replay buffer; updates that the test allows one by one,
//! counted instead of computed), driven by the generated gRPC client. Each test takes
//! well under a second: duplicate and out-of-order chunks, lost continuity after a
//! resume, role refusals, the end of the budget, and the rate limiter holding an
//! actor's acks and releasing them.

mod service_support;

use iqrl_common::proto::{RegisterRequest, Role, WeightsRequest};
use iqrl_learner::service::identity::ActorKeys;
use iqrl_learner::service::state::{ActorRecord, ServiceState};
use service_support::*;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resent_chunk_is_acknowledged_not_stored_and_a_gap_is_refused() {
    let learner = Learner::start(Limits::default(), None).await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let id = me.id;
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 0, 3, true, false)).await, 0);
    // A resend after a reconnect: answered with the same ack, dropped.
    assert_eq!(s.acked(chunk(&me, 0, 3, true, false)).await, 0);
    assert_eq!(s.acked(chunk(&me, 1, 2, false, false)).await, 1);
    // Chunk 2 never came: chunk 3 is refused, naming the expected number.
    s.send(chunk(&me, 3, 2, false, false)).await;
    let e = s.next().await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().starts_with("seq: expected 2"), "{}", e.message());
    let st = learner.finish().await;
    assert_eq!((st.agent_steps, st.env_steps, st.duplicate_chunks), (5, 10, 1), "{st:?}");
    assert_eq!(st.actors[&id].next_seq, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_lost_continuity_steps_are_dropped_until_the_next_reset() {
    // A learner restarted from a checkpoint holding all of actor 1's chunks before 5.
    let mut resumed = ServiceState { next_actor_id: 2, ..ServiceState::new_run() };
    resumed.actors.insert(1, ActorRecord { num_envs: 1, next_seq: 5, ..Default::default() });
    // The secret the learner answered before its restart.
    let me =
        Who { id: 1, secret: ActorKeys::from_hex(&resumed.actor_key).unwrap().secret(1, false) };
    let learner = Learner::start(Limits::default(), Some(resumed)).await;
    let mut c = learner.client().await;
    let reply = register(&mut c, me.again(Role::Train, 5)).await;
    assert_eq!((reply.actor_id, reply.next_seq), (1, 5));
    assert_eq!(reply.actor_secret, me.secret, "the resumed learner answers the same secret");
    let mut s = Stream::open(&mut c).await;
    // The rest of the episode that was open before the restart: acknowledged, dropped.
    assert_eq!(s.acked(chunk(&me, 5, 3, false, false)).await, 5);
    // A new episode is stored again.
    assert_eq!(s.acked(chunk(&me, 6, 2, true, false)).await, 6);
    // The actor comes back stating chunks 7 and 8 acknowledged, which this learner never
    // stored (as after a resume from an older checkpoint): its open episode loses
    // continuity too, until its next reset.
    assert_eq!(register(&mut c, me.again(Role::Train, 9)).await.next_seq, 9);
    assert_eq!(s.acked(chunk(&me, 9, 4, false, true)).await, 9);
    assert_eq!(s.acked(chunk(&me, 10, 2, true, false)).await, 10);
    s.close().await;
    let st = learner.finish().await;
    assert_eq!((st.dropped_transitions, st.agent_steps), (7, 4), "{st:?}");
    assert_eq!(st.episodes, 0, "an episode without its start is not counted");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_and_registrations_are_enforced() {
    let learner = Learner::start(Limits::default(), None).await;
    let mut c = learner.client().await;
    // An evaluator sends no transitions: its secret is not one of the train role.
    let eval_who = Who::of(&register(&mut c, request(Role::Eval, 0, 0)).await);
    let eval = eval_who.id;
    let mut s = Stream::open(&mut c).await;
    s.send(chunk(&eval_who, 0, 2, true, false)).await;
    let e = s.next().await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("train role"), "{}", e.message());
    // An id this learner never handed out.
    let mut s = Stream::open(&mut c).await;
    s.send(chunk(&Who { id: 99, ..eval_who.clone() }, 0, 2, true, false)).await;
    let e = s.next().await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(
        e.message().starts_with("actor_secret: not the secret of actor_id 99"),
        "{}",
        e.message()
    );
    // A train actor that comes back with another number of envs.
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let id = me.id;
    let e = c.register(RegisterRequest { num_envs: 3, ..me.again(Role::Train, 0) }).await;
    let e = e.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("num_envs"), "{}", e.message());
    // An env index beyond what it registered.
    let mut s = Stream::open(&mut c).await;
    let mut bad = chunk(&me, 0, 2, true, false);
    bad.segments[0].env_index = 1;
    s.send(bad).await;
    let e = s.next().await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("segments[0].env_index"), "{}", e.message());
    let st = learner.finish().await;
    assert_eq!(st.agent_steps, 0, "nothing of the refused chunks was stored: {st:?}");
    assert!(st.actors[&eval].eval && !st.actors[&id].eval);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_budget_ends_storing_publishes_final_weights_and_ends_the_run() {
    // One random episode of 10 agent steps, then its 10 updates (the sync trainer's
    // first round); the budget is those 20 env steps. Weights every 5 updates.
    let limits = Limits {
        budget: 20,
        random_episodes: 1,
        first_round: 10,
        allowed: u64::MAX,
        publish_every: 5,
        ..Default::default()
    };
    let learner = Learner::start(limits, None).await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let req = WeightsRequest { actor_id: me.id, actor_secret: me.secret.clone() };
    let mut weights = c.weights(req).await.unwrap().into_inner();
    let mut s = Stream::open(&mut c).await;
    s.send(chunk(&me, 0, 10, true, true)).await;
    let ack = s.next().await.unwrap().unwrap();
    let counters = ack.counters.unwrap();
    assert!(counters.done && counters.learning_started, "{counters:?}");
    // Past the budget a chunk is neither stored nor acknowledged: the stream closes.
    s.send(chunk(&me, 1, 5, true, false)).await;
    assert!(s.next().await.unwrap().is_none());
    // The last weights are final, made after the owed updates.
    let mut last = None;
    while let Ok(Some(u)) = weights.message().await {
        last = Some(u);
    }
    let last = last.expect("weights were published");
    assert!(last.is_final && last.counters.unwrap().updates == 10, "{last:?}");
    // The run ends by itself: no shutdown is sent before it has.
    let served = tokio::time::timeout(Duration::from_secs(10), learner.served).await;
    let st = served.expect("the run ends at the budget").unwrap().unwrap();
    assert_eq!((st.env_steps, st.agent_steps, st.updates, st.episodes), (20, 10, 10, 1));
    // The initial weights, then after updates 5 and 10; the 10th is final, and the end of
    // the budget publishes no second final version.
    assert_eq!((st.weights_version, last.version), (3, 3), "{st:?}");
    assert_eq!(learner.probe.updates.load(Ordering::SeqCst), 10);
    assert!(learner.probe.checkpoints.load(Ordering::SeqCst) >= 1);
    let saved: ServiceState =
        serde_json::from_str(&learner.probe.last_checkpoint.lock().unwrap()).unwrap();
    assert_eq!(saved, st, "the final checkpoint holds the final counters");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rate_limiter_holds_acks_until_updates_catch_up() {
    // UTD 1 from the first step; actors may lead by 2 agent steps; no update allowed yet.
    let learner = Learner::start(Limits { tolerance: 2, ..Default::default() }, None).await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    // Learning starts at the first chunk's steps; the second is 3 steps the learner owes.
    assert_eq!(s.acked(chunk(&me, 0, 3, true, false)).await, 0);
    assert_eq!(s.acked(chunk(&me, 1, 3, false, false)).await, 1);
    // 3 owed > 2 tolerated: the third chunk waits, unacknowledged.
    s.send(chunk(&me, 2, 3, false, false)).await;
    let held = tokio::time::timeout(Duration::from_millis(600), s.acks.message()).await;
    assert!(held.is_err(), "acknowledged while 3 updates were owed: {held:?}");
    // One update: 2 owed, within the tolerance; the chunk is stored and acknowledged.
    learner.allow_updates(1);
    let ack = s.next().await.unwrap().unwrap();
    assert_eq!(ack.acked_seq, 2);
    assert_eq!(ack.counters.unwrap().updates, 1);
    s.close().await;
    let st = learner.finish().await;
    assert_eq!((st.agent_steps, st.updates), (9, 1), "{st:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chunks_are_stored_while_the_replay_cannot_serve_a_batch() {
    // Windows of 10 transitions: a stream of 9 steps cannot be sampled, so no update can
    // pay off what 9 steps owe. Holding acks then would wait for ever.
    let limits =
        Limits { tolerance: 2, allowed: u64::MAX, replay_window: 10, ..Default::default() };
    let learner = Learner::start(limits, None).await;
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    let mut s = Stream::open(&mut c).await;
    for seq in 0..3 {
        assert_eq!(s.acked(chunk(&me, seq, 3, seq == 0, false)).await, seq);
    }
    // 12 steps: now sampleable, and the owed updates are paid (one per step after the
    // first chunk, where learning started).
    assert_eq!(s.acked(chunk(&me, 3, 3, false, false)).await, 3);
    s.close().await;
    let st = learner.finish().await;
    assert_eq!((st.agent_steps, st.updates), (12, 9), "{st:?}");
}

/// A learner whose ingest journal lives in `dir`, otherwise as [`Learner::start`].
async fn journalled(
    limits: Limits,
    resumed: Option<ServiceState>,
    dir: &std::path::Path,
) -> Learner {
    let dir = dir.to_path_buf();
    Learner::start_with(limits, resumed, move |s| s.learner_loop.journal_dir = Some(dir)).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_chunks_survive_a_crash_through_the_journal() {
    let (live, copy) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let limits = || Limits { allowed: u64::MAX, ..Default::default() };
    let learner = journalled(limits(), None, live.path()).await;
    // A new run checkpoints before it serves: a crash at any moment can be resumed.
    let mut c = learner.client().await;
    let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
    assert_eq!(learner.probe.checkpoints.load(Ordering::SeqCst), 1);
    let first = learner.probe.last_checkpoint.lock().unwrap().clone();
    let first: ServiceState = serde_json::from_str(&first).unwrap();
    assert_eq!((first.journal_epoch, first.agent_steps), (1, 0), "{first:?}");
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 0, 4, true, false)).await, 0);
    assert_eq!(s.acked(chunk(&me, 1, 3, false, true)).await, 1);
    assert_eq!(s.acked(chunk(&me, 2, 2, true, false)).await, 2);
    // The learner "crashes" now: what is on disk is what a SIGKILL would leave.
    for e in std::fs::read_dir(live.path()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, copy.path().join(p.file_name().unwrap())).unwrap();
    }
    s.close().await;
    let before = learner.finish().await;
    // Resumed from the only checkpoint, the journal replayed on top: every acked chunk
    // is held once, the open episode goes on, a resend is recognised.
    let learner = journalled(limits(), Some(first), copy.path()).await;
    let mut c = learner.client().await;
    let reply = register(&mut c, me.again(Role::Train, 2)).await;
    assert_eq!(reply.next_seq, 3, "chunk 2 is stored: the actor need not resend it");
    let mut s = Stream::open(&mut c).await;
    assert_eq!(s.acked(chunk(&me, 2, 2, true, false)).await, 2, "a resend, dropped");
    assert_eq!(s.acked(chunk(&me, 3, 1, false, false)).await, 3, "the open episode goes on");
    s.close().await;
    let after = learner.finish().await;
    assert_eq!((before.agent_steps, before.episodes), (9, 1), "{before:?}");
    assert_eq!((after.agent_steps, after.episodes, after.dropped_transitions), (10, 1, 0));
    assert_eq!(after.actors[&me.id].stored, 10, "{after:?}");
    assert_eq!(after.duplicate_chunks, 1, "{after:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_is_due_by_time_as_well_as_by_episodes() {
    // Episodes do not trigger checkpoints here (`checkpoint_every_episodes = 0`); time
    // does, once `checkpoint_every_minutes` has passed since the last one (here 6 ms).
    let mut written = Vec::new();
    for minutes in [0.0, 0.0001] {
        let limits = Limits { allowed: u64::MAX, ..Default::default() };
        let learner = Learner::start_with(limits, None, |s| {
            s.learner_loop.checkpoint_every_minutes = minutes;
        })
        .await;
        let mut c = learner.client().await;
        let me = Who::of(&register(&mut c, request(Role::Train, 0, 0)).await);
        let mut s = Stream::open(&mut c).await;
        for seq in 0..2 {
            tokio::time::sleep(Duration::from_millis(20)).await;
            // Mid-episode, then the episode's end.
            assert_eq!(s.acked(chunk(&me, 2 * seq, 3, true, false)).await, 2 * seq);
            assert_eq!(s.acked(chunk(&me, 2 * seq + 1, 2, false, true)).await, 2 * seq + 1);
        }
        written.push(learner.probe.checkpoints.load(Ordering::SeqCst));
        s.close().await;
        learner.finish().await;
    }
    // Off: none (a learner without a run directory writes no first checkpoint).
    assert_eq!(written[0], 0, "{written:?}");
    assert!(written[1] >= 2, "one at least per 20 ms wait: {written:?}");
}
