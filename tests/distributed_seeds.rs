//! `iqrl learner --seeds`: one learner process serves two seeds, each on its own port
//! with its own run directory, replay and actor (real processes on loopback, real
//! dm_control); each seed's updates keep its own rate limiter's count, its checkpoints
//! and evaluations land in its own directory, `--resume GROUP_DIR` continues both, and
//! `iqrl local --seeds` runs the same with actors and evaluators of its own. Settings
//! the batch cannot train, and a seed given twice, are refused by name before anything
//! is written.

mod distributed_support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use distributed_support::*;

/// `SEED ADDR` lines of a group learner's address file.
fn seed_addrs(file_text: &str) -> Vec<(u64, String)> {
    file_text
        .lines()
        .map(|l| {
            let (s, a) = l.split_once(' ').unwrap_or_else(|| panic!("not `SEED ADDR`: {l}"));
            (s.parse().unwrap(), a.to_string())
        })
        .collect()
}

/// One train actor per seed against `addrs`, run to their end, then the learner's end.
fn serve_one_actor_each(dir: &Path, round: &str, learner: &mut Proc, addrs: &[(u64, String)]) {
    let mut actors: Vec<Proc> = addrs
        .iter()
        .map(|(seed, addr)| {
            let url = format!("http://{addr}");
            let args: Vec<String> =
                ["actor", "--learner", &url, "--chunk-steps", "50"].map(String::from).to_vec();
            spawn(dir, &format!("{round}-actor-s{seed}"), &args)
        })
        .collect();
    for a in &mut actors {
        let st = a.wait(Duration::from_secs(400));
        assert!(st.success(), "{} failed:\n{}", a.name, a.log_tail());
    }
    let st = learner.wait(Duration::from_secs(120));
    assert!(st.success(), "the learner failed:\n{}", learner.log_tail());
}

#[test]
fn one_learner_trains_two_seeds_each_in_its_own_run_and_resumes_them() {
    let dir = tempfile::tempdir().unwrap();
    let group = dir.path().join("group");
    let mut args = vec!["--seeds".to_string(), "1,2".into()];
    args.extend(fresh_args(&group, 2_000, &[]));
    let (mut first, addrs) = learner(dir.path(), "learner", "127.0.0.1:0", &args);
    let addrs = seed_addrs(&addrs);
    assert_eq!(addrs.iter().map(|a| a.0).collect::<Vec<_>>(), [1, 2]);
    assert_ne!(addrs[0].1, addrs[1].1, "the seeds share a port");
    serve_one_actor_each(dir.path(), "first", &mut first, &addrs);

    let mut first_updates = Vec::new();
    for seed in [1, 2] {
        let run = group.join(format!("s{seed}"));
        let s = status(&run);
        assert!(s["done"].as_bool().unwrap(), "seed {seed}: {s}");
        assert_eq!(st(&s, "env_steps"), 2_000, "seed {seed}: {s}");
        // Its own rate limiter: the updates its own stored steps call for.
        assert_eq!(st(&s, "updates"), utd_target(&s), "seed {seed}: {s}");
        let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(cfg.contains(&format!("seed = {seed}\n")), "seed {seed}: {cfg}");
        assert!(iqrl_checkpoints(&run) > 0, "seed {seed}: no checkpoint");
        first_updates.push(st(&s, "updates"));
    }
    let out = first.stdout();
    assert!(out.contains("seed 1: stopped at env_step 2000"), "{out}");
    assert!(out.contains("seed 2: stopped at env_step 2000"), "{out}");

    // Resume the group with a larger budget: both seeds go on from their checkpoints.
    let resume = vec![
        "--resume".to_string(),
        group.display().to_string(),
        "--env-steps".into(),
        "3000".into(),
    ];
    let (mut resumed, addrs) = learner(dir.path(), "resumed", "127.0.0.1:0", &resume);
    serve_one_actor_each(dir.path(), "second", &mut resumed, &seed_addrs(&addrs));
    for (k, seed) in [1, 2].into_iter().enumerate() {
        let s = status(&group.join(format!("s{seed}")));
        assert_eq!(st(&s, "env_steps"), 3_000, "seed {seed}: {s}");
        assert!(st(&s, "updates") > first_updates[k], "seed {seed}: {s}");
        assert_eq!(st(&s, "updates"), utd_target(&s), "seed {seed}: {s}");
    }
}

/// Checkpoints in `run/checkpoints`.
fn iqrl_checkpoints(run: &Path) -> usize {
    std::fs::read_dir(run.join("checkpoints"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.file_name().to_string_lossy().starts_with("ckpt-"))
                .count()
        })
        .unwrap_or(0)
}

#[test]
fn local_runs_every_seed_with_its_actor_and_evaluator() {
    let dir = tempfile::tempdir().unwrap();
    let group = dir.path().join("group");
    let mut args: Vec<String> =
        ["local", "--task", TASK, "--seeds", "3,4", "--env-steps", "2000", "--progress-every", "5"]
            .map(String::from)
            .to_vec();
    args.extend(["--run-dir".to_string(), group.display().to_string()]);
    args.extend(set_flags(TINY));
    let mut local = spawn(dir.path(), "local", &args);
    let st = local.wait(Duration::from_secs(500));
    assert!(st.success(), "iqrl local failed:\n{}\n{}", local.stdout(), local.log_tail());
    for seed in [3, 4] {
        let run = group.join(format!("s{seed}"));
        let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
        let last = eval.lines().last().unwrap();
        assert!(
            last.starts_with("2000,"),
            "seed {seed}: no evaluation of the final weights:\n{eval}"
        );
        let header = eval.lines().next().unwrap();
        assert!(header.contains("rank_pct_1e-2"), "seed {seed}: {header}");
        assert!(group.join(format!("logs/actor-s{seed}-0.log")).exists());
        assert!(group.join(format!("logs/eval-s{seed}.log")).exists());
    }
    assert!(local.stdout().contains("seed 4: "), "{}", local.stdout());
}

/// Two free consecutive ports: seed k's metrics port is the flag's port + k.
fn free_port_pair() -> u16 {
    loop {
        let a = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let p = a.local_addr().unwrap().port();
        if p < u16::MAX && std::net::TcpListener::bind(("127.0.0.1", p + 1)).is_ok() {
            return p;
        }
    }
}

/// The body of `GET /metrics` at `addr`.
fn scrape(addr: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    assert!(out.starts_with("HTTP/1.1 200"), "{addr}: {out}");
    out
}

#[test]
fn each_seed_serves_its_own_metrics_on_the_flag_port_plus_k() {
    let dir = tempfile::tempdir().unwrap();
    let group = dir.path().join("group");
    let port = free_port_pair();
    let mut args = vec!["--seeds".to_string(), "1,2".into()];
    args.extend(["--metrics-listen".to_string(), format!("127.0.0.1:{port}")]);
    args.extend(fresh_args(&group, 2_000, &[]));
    let (learner, addrs) = learner(dir.path(), "learner", "127.0.0.1:0", &args);
    let addrs = seed_addrs(&addrs);
    // An actor of seed 1 only: seed 1's endpoint counts it, seed 2's does not.
    let url = format!("http://{}", addrs[0].1);
    let actor = spawn(dir.path(), "actor", &["actor", "--learner", &url].map(String::from));
    let metrics = |k: u16| scrape(&format!("127.0.0.1:{}", port + k));
    let end = std::time::Instant::now() + Duration::from_secs(120);
    while !metrics(0).contains("iqrl_actors_registered{role=\"train\"} 1") {
        let late = std::time::Instant::now() > end;
        assert!(!late, "seed 1 never counted its actor: {}\n{}", metrics(0), actor.log_tail());
        std::thread::sleep(Duration::from_millis(200));
    }
    let second = metrics(1);
    assert!(second.contains("iqrl_env_step_budget 2000"), "seed 2: {second}");
    assert!(second.contains("iqrl_actors_registered{role=\"train\"} 0"), "seed 2: {second}");
    let mut learner = learner;
    learner.signal(libc::SIGTERM);
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());
}

#[test]
fn what_a_group_cannot_train_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let refused = |extra: &[&str], says: &str| {
        let group = dir.path().join("refused");
        let mut cmd = Command::new(IQRL);
        cmd.args(["learner", "--task", TASK, "--listen", "127.0.0.1:0", "--run-dir"])
            .arg(&group)
            .args(extra);
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{extra:?} was accepted");
        assert!(err.contains(says), "{extra:?}: {err}");
        assert!(!group.exists(), "{extra:?} left {} behind", group.display());
    };
    refused(&["--seeds", "1,1"], "--seeds lists seed 1 twice");
    refused(&["--seeds", "1,2", "--set", "system.cuda_graphs=true"], "system.cuda_graphs = true");
    refused(&["--seeds", "1,2", "--seed", "3"], "--seed");
}
