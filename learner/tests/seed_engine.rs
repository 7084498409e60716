//! The learner service's seed group: the loops of two seeds, each on its own thread as
//! in `iqrl learner --seeds`, update through one [`SeedEngine`] in lockstep. Each seed's
//! first update is its single-seed first update (the representation loss, which does
//! not depend on the smoothing noise, to float tolerance); its agent takes the batch's
//! state when weights are published or checkpointed; and a seed that has finished no
//! longer holds the other back.

mod support;

use std::sync::mpsc;
use std::time::Duration;

use iqrl_common::config::Config;
use iqrl_common::rundir::RunDir;
use iqrl_learner::service::backend::{AgentBackend, SeedBackend, SeedEngine};
use iqrl_learner::service::learner_loop::Backend;
use support::{dims, lock, replay, small_cfg};

fn with_seed(seed: u64) -> Config {
    let mut c = small_cfg();
    c.train.seed = seed;
    c.system.device = "cpu".into();
    c
}

/// A backend of `seed` with the synthetic replay, its run under `dir`.
fn backend(dir: &std::path::Path, seed: u64) -> AgentBackend {
    let cfg = with_seed(seed);
    let run = RunDir::create(&cfg, Some(&dir.join(format!("s{seed}")))).unwrap();
    let (mut b, state) = AgentBackend::open(&cfg, &dims(), &run, false).unwrap();
    assert!(state.is_none());
    *b.replay() = replay(&cfg);
    b
}

fn value(stats: &[(String, f64)], name: &str) -> f64 {
    stats.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no {name}")).1
}

#[test]
fn two_seeds_update_in_lockstep_and_each_starts_as_it_would_alone() {
    let _guard = lock();
    let dir = tempfile::tempdir().unwrap();
    // Alone: each seed's first representation loss, and its initial acting weights.
    let mut alone: Vec<f64> = Vec::new();
    for seed in [1, 2] {
        let mut b = backend(&dir.path().join("alone"), seed);
        alone.push(value(&b.update(true).unwrap().unwrap(), "rep_loss"));
    }
    assert!((alone[0] - alone[1]).abs() > 1e-6, "two seeds start alike: {alone:?}");

    let mut members = vec![backend(dir.path(), 1), backend(dir.path(), 2)];
    let initial: Vec<Vec<u8>> = members.iter_mut().map(|b| b.acting_weights().unwrap()).collect();
    let engine = SeedEngine::new(&mut SeedBackend::agents(&mut members)).unwrap();
    let (tx, rx) = mpsc::channel();
    let mut threads = Vec::new();
    for (k, inner) in members.into_iter().enumerate() {
        let (engine, tx) = (engine.clone(), tx.clone());
        threads.push(std::thread::spawn(move || {
            let mut b = SeedBackend::new(inner, k, engine, Default::default());
            let mut rep = Vec::new();
            // Seed 1 (k = 1) stops after 3 updates; seed 0 goes on to 6 on its own.
            let n = if k == 0 { 6 } else { 3 };
            for _ in 0..n {
                rep.push(value(&b.update(true).unwrap().unwrap(), "rep_loss"));
                if k == 1 && rep.len() == 3 {
                    b.finished().unwrap();
                }
            }
            let weights = b.acting_weights().unwrap();
            b.checkpoint("{}").unwrap();
            tx.send((k, rep, weights)).unwrap();
        }));
    }
    drop(tx);
    let mut got: Vec<(usize, Vec<f64>, Vec<u8>)> = Vec::new();
    for _ in 0..2 {
        got.push(
            rx.recv_timeout(Duration::from_secs(120)).expect("the seeds do not wait for ever"),
        );
    }
    for t in threads {
        t.join().unwrap();
    }
    got.sort_by_key(|g| g.0);
    for (k, rep, weights) in &got {
        let tol = 1e-4 * (1.0 + alone[*k].abs());
        assert!(
            (rep[0] - alone[*k]).abs() < tol,
            "seed {k}: first rep loss {} alone {}",
            rep[0],
            alone[*k]
        );
        assert!(rep.iter().all(|x| x.is_finite()), "seed {k}: {rep:?}");
        assert_ne!(weights, &initial[*k], "seed {k}: the published weights are the initial ones");
    }
    assert_eq!((got[0].1.len(), got[1].1.len()), (6, 3));
    // Each seed's checkpoint holds its own update count.
    for (seed, want) in [(1, 6), (2, 3)] {
        let ckpts = dir.path().join(format!("s{seed}/checkpoints"));
        let latest = iqrl_learner::checkpoint::latest(&ckpts).unwrap().expect("a checkpoint");
        let mut agent =
            iqrl_learner::agent::Agent::new(&with_seed(seed), &dims(), tch::Device::Cpu).unwrap();
        iqrl_learner::checkpoint::load(&latest, &mut agent).unwrap();
        assert_eq!(agent.updates(), want, "seed {seed}");
    }
}
