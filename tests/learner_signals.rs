//! A supervisor may stop the learner the moment it has published its address (Slurm's
//! and Kubernetes' SIGTERM, `deploy/bin/learner-start`): the learner must then still write
//! its final checkpoint and exit 0, not die of the default action (exit 143). Each round
//! watches the address file every millisecond and signals as soon as it appears.

mod distributed_support;

use distributed_support::*;
use std::time::{Duration, Instant};

/// Starts a fresh learner in `dir`, signals it with `sig` the instant its address file
/// is written, and returns its exit status.
fn stop_as_soon_as_listening(dir: &std::path::Path, sig: i32) -> std::process::ExitStatus {
    let addr_file = dir.join("learner.addr");
    let mut args: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        "127.0.0.1:0".into(),
        "--addr-file".into(),
        addr_file.display().to_string(),
    ];
    args.extend(fresh_args(&dir.join("run"), 1000, &[]));
    let mut p = spawn(dir, "learner", &args);
    let end = Instant::now() + Duration::from_secs(120);
    while !std::fs::read_to_string(&addr_file).is_ok_and(|a| !a.trim().is_empty()) {
        assert!(p.running(), "the learner exited before listening:\n{}", p.log_tail());
        assert!(Instant::now() < end, "the learner did not listen in time:\n{}", p.log_tail());
        std::thread::sleep(Duration::from_millis(1));
    }
    p.signal(sig);
    let status = p.wait(Duration::from_secs(60));
    assert!(status.success(), "signal {sig} right after listening: {status}:\n{}", p.log_tail());
    assert!(
        dir.join("run/checkpoints/latest").exists(),
        "no final checkpoint after signal {sig}:\n{}",
        p.log_tail()
    );
    status
}

#[test]
fn a_signal_right_after_the_address_is_published_still_checkpoints_and_exits_0() {
    let root = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("learner-signals");
    let _ = std::fs::remove_dir_all(&root);
    for (round, sig) in [libc::SIGTERM, libc::SIGINT, libc::SIGTERM, libc::SIGTERM, libc::SIGINT]
        .into_iter()
        .enumerate()
    {
        let dir = root.join(format!("round{round}"));
        std::fs::create_dir_all(&dir).unwrap();
        stop_as_soon_as_listening(&dir, sig);
    }
}
