//! A supervisor may stop the learner the moment it has published its address (Slurm's
//! and Kubernetes' SIGTERM, `deploy/bin/learner-start`): the learner must then still write
//! its final checkpoint and exit 0, not die of the default action (exit 143). Each round
//! signals as soon as [`learner`] sees the address file (it polls every millisecond).

mod distributed_support;

use distributed_support::*;
use std::time::Duration;

/// Starts a fresh learner in `dir`, signals it with `sig` the instant its address file
/// is written, and asserts a clean exit with a final checkpoint.
fn stop_as_soon_as_listening(dir: &std::path::Path, sig: i32) {
    let (mut p, _addr) =
        learner(dir, "learner", "127.0.0.1:0", &fresh_args(&dir.join("run"), 1000, &[]));
    p.signal(sig);
    let status = p.wait(Duration::from_secs(60));
    assert!(status.success(), "signal {sig} right after listening: {status}:\n{}", p.log_tail());
    assert!(
        dir.join("run/checkpoints/latest").exists(),
        "no final checkpoint after signal {sig}:\n{}",
        p.log_tail()
    );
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
