//! Replay windows on hand-built episodes, values worked out by hand: n-step returns,
//! truncation (bootstrap) versus termination (no bootstrap), the mask after an episode's
//! end, interleaved streams, and each observation stored once.

use iqrl_learner::replay::{n_step_target, HostBatch, ReplayBuffer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Observation of step t of stream s: `[100 s + t]` (so a window shows where it is).
fn o(s: u64, t: usize) -> Vec<f32> {
    vec![(100 * s as usize + t) as f32]
}

/// Episode of 4 transitions with rewards 1, 2, 3, 4 on `stream`; ends as given.
fn episode(r: &mut ReplayBuffer, stream: u64, terminated: bool) {
    r.begin_episode(stream, &o(stream, 0)).unwrap();
    for t in 0..4 {
        let last = t == 3;
        r.push(
            stream,
            &[t as f32 / 10.0],
            (t + 1) as f32,
            &o(stream, t + 1),
            last && terminated,
            last && !terminated,
        )
        .unwrap();
    }
}

/// Window b of a batch as (first obs, obs, valid, return, discount, bootstrap index).
fn window(h: &HostBatch, b: usize) -> (f32, Vec<f32>, Vec<f32>, f32, f32, i64) {
    let l = h.window;
    (
        h.obs[b * (l + 1)],
        h.obs[b * (l + 1)..(b + 1) * (l + 1)].to_vec(),
        h.valid[b * l..(b + 1) * l].to_vec(),
        h.nstep_return[b],
        h.bootstrap_discount[b],
        h.bootstrap_index[b],
    )
}

#[test]
fn n_step_target_by_hand() {
    // gamma 0.5, n 3, rewards 1 2 3: 1 + 0.5*2 + 0.25*3 = 2.75, bootstrap 0.125 at o_3.
    assert_eq!(n_step_target(&[1.0, 2.0, 3.0], &[None, None, None], 3, 0.5), (2.75, 0.125, 3));
    // Truncated after the second: 1 + 0.5*2 = 2, bootstrap kept, gamma^2 = 0.25 at o_2.
    assert_eq!(n_step_target(&[1.0, 2.0, 9.0], &[None, Some(false), None], 3, 0.5), (2.0, 0.25, 2));
    // Terminated after the second: same return, no bootstrap.
    assert_eq!(n_step_target(&[1.0, 2.0, 9.0], &[None, Some(true), None], 3, 0.5), (2.0, 0.0, 2));
    // n = 1 ignores what follows.
    assert_eq!(n_step_target(&[1.0, 2.0, 9.0], &[None, None, None], 1, 0.5), (1.0, 0.5, 1));
}

fn check_windows(terminated: bool) {
    // Window L = 3 (e.g. H = 3, n = 3), gamma 0.5; two streams interleaved step by step.
    let mut r = ReplayBuffer::new(1000, 1, 1, 3);
    r.begin_episode(1, &o(1, 0)).unwrap();
    r.begin_episode(2, &o(2, 0)).unwrap();
    for t in 0..4 {
        for s in [1u64, 2] {
            let last = t == 3;
            r.push(
                s,
                &[0.0],
                (t + 1) as f32,
                &o(s, t + 1),
                last && terminated,
                last && !terminated,
            )
            .unwrap();
        }
    }
    // 2 episodes x (4 transitions + 5 observations): each observation stored once.
    assert_eq!(r.len(), 8);
    assert_eq!(r.sampleable(), 8);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let h = r.sample(400, 3, 0.5, &mut rng).unwrap();
    let mut seen = std::collections::HashSet::new();
    let d_end = |d: f32| if terminated { 0.0 } else { d };
    for b in 0..400 {
        let (first, obs, valid, ret, disc, idx) = window(&h, b);
        let s = (first as usize) / 100;
        let t = first as usize % 100;
        let base = (100 * s) as f32;
        seen.insert(first as i64);
        // Hand-worked values per start t (rewards t+1, ...; ends after reward 4).
        let want = match t {
            0 => (vec![0., 1., 2., 3.], vec![1., 1., 1.], 2.75, 0.125, 3),
            1 => (vec![1., 2., 3., 4.], vec![1., 1., 1.], 2.0 + 1.5 + 1.0, d_end(0.125), 3),
            2 => (vec![2., 3., 4., 4.], vec![1., 1., 0.], 3.0 + 2.0, d_end(0.25), 2),
            3 => (vec![3., 4., 4., 4.], vec![1., 0., 0.], 4.0, d_end(0.5), 1),
            _ => panic!("window starts at the final observation {first}"),
        };
        let want_obs: Vec<f32> = want.0.iter().map(|v| base + v).collect();
        assert_eq!(obs, want_obs, "start {first}: a window stays inside its own episode and repeats the final observation");
        assert_eq!(valid, want.1, "start {first}: mask after the end");
        assert!((ret - want.2).abs() < 1e-6, "start {first}: return {ret} vs {}", want.2);
        assert_eq!(disc, want.3, "start {first}: bootstrap discount (terminated = {terminated})");
        assert_eq!(idx, want.4, "start {first}: bootstrap index");
    }
    assert_eq!(seen.len(), 8, "all 8 starts are drawn: {seen:?}");
}

#[test]
fn truncated_episode_bootstraps_through_the_time_limit() {
    check_windows(false);
}

#[test]
fn terminated_episode_does_not_bootstrap() {
    check_windows(true);
}

#[test]
fn open_episode_tail_is_not_sampled_until_complete() {
    let mut r = ReplayBuffer::new(100, 1, 1, 3);
    r.begin_episode(0, &o(0, 0)).unwrap();
    for t in 0..4 {
        r.push(0, &[0.0], 1.0, &o(0, t + 1), false, false).unwrap();
    }
    // 4 transitions of an open episode: only starts 0 and 1 have 3 transitions after.
    assert_eq!(r.sampleable(), 2);
    let h = r.sample(50, 3, 0.9, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    assert!((0..50).all(|b| h.obs[b * 4] <= 1.0));
    assert!(h.valid.iter().all(|&v| v == 1.0));
}

#[test]
fn ring_overwrites_oldest_and_memory_stays_at_capacity() {
    let mut r = ReplayBuffer::new(12, 1, 1, 2);
    for ep in 0..10u64 {
        episode(&mut r, ep, false);
    }
    // 12 slots: the last two episodes (5 slots each) and part of the one before.
    let h = r.sample(300, 1, 0.9, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    for b in 0..300 {
        let first = h.obs[b * 3] as usize;
        assert!(first / 100 >= 7, "window from an overwritten episode: {first}");
        // The window's next observation is the same episode's next step.
        assert_eq!(h.obs[b * 3 + 1] as usize, first + 1);
    }
    assert!(r.bytes() <= 12 * (4 + 4 + 4 + 1 + 4 + 8), "{} bytes", r.bytes());
}

#[test]
fn bad_sizes_and_unknown_streams_are_refused() {
    let mut r = ReplayBuffer::new(10, 2, 1, 1);
    assert!(r.begin_episode(0, &[1.0]).unwrap_err().to_string().contains("observation"));
    let e = r.push(5, &[0.0], 0.0, &[0.0, 0.0], false, false).unwrap_err().to_string();
    assert!(e.contains("begin_episode"), "{e}");
    assert!(r.sample(1, 1, 0.9, &mut ChaCha8Rng::seed_from_u64(0)).is_err());
}

#[test]
fn write_and_read_back_is_identical() {
    let mut r = ReplayBuffer::new(50, 1, 1, 3);
    episode(&mut r, 0, false);
    r.begin_episode(1, &o(1, 0)).unwrap();
    r.push(1, &[0.5], 2.0, &o(1, 1), false, false).unwrap();
    let mut bytes = Vec::new();
    r.write_to(&mut bytes).unwrap();
    let back = ReplayBuffer::read_from(&mut std::io::Cursor::new(bytes)).unwrap();
    let a = r.sample(64, 3, 0.9, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
    let b = back.sample(64, 3, 0.9, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
    assert_eq!(a, b);
}
