//! `iqrl local` whose only train actor dies mid-run (SIGKILL from outside): instead of
//! waiting for ever on a learner that gets no data, it stops the learner (which writes
//! its final checkpoint) and exits with an error that names the actor and its logs;
//! `iqrl local --resume` then finishes the run with new actors.

mod distributed_support;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use distributed_support::*;

/// Pids of the live children of `parent` whose command line contains `word`.
fn children(parent: u32, word: &str) -> Vec<i32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // `pid (comm) state ppid ...`: the fields after the last ')'.
        let after = stat.rsplit(')').next().unwrap_or_default();
        let ppid = after.split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok());
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if ppid == Some(parent) && String::from_utf8_lossy(&cmd).contains(word) {
            found.push(pid);
        }
    }
    found
}

#[test]
fn local_stops_when_every_train_actor_has_died() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut c = Command::new(IQRL);
    c.args(["local", "--actors", "1", "--no-eval", "--env-steps", "200000"]);
    c.arg("--run-dir").arg(&run).args(["--progress-every", "5"]);
    for s in TINY {
        c.args(["--set", s]);
    }
    let out = dir.path().join("local.out");
    c.stdout(std::fs::File::create(&out).unwrap()).stderr(Stdio::null());
    let mut local = c.spawn().unwrap();
    let end = Instant::now() + Duration::from_secs(180);
    loop {
        let s = status(&run);
        if stored_of(&s, 1) > 0 {
            break;
        }
        assert!(local.try_wait().unwrap().is_none(), "{}", std::fs::read_to_string(&out).unwrap());
        assert!(Instant::now() < end, "the actor never streamed");
        std::thread::sleep(Duration::from_millis(250));
    }
    let actors = children(local.id(), "actor");
    assert_eq!(actors.len(), 1, "one train actor child: {actors:?}");
    // SAFETY: kill(2) on a process this test found as a child of its own child.
    unsafe { libc::kill(actors[0], libc::SIGKILL) };
    let end = Instant::now() + Duration::from_secs(60);
    let status_code = loop {
        if let Some(st) = local.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < end, "iqrl local kept waiting on a learner without actors");
        std::thread::sleep(Duration::from_millis(250));
    };
    let printed = std::fs::read_to_string(&out).unwrap();
    assert!(!status_code.success(), "{printed}");
    assert!(printed.contains("every train actor exited before the run was done"), "{printed}");
    assert!(printed.contains("actor-0: signal: 9"), "{printed}");
    // The learner stopped cleanly, with its final checkpoint.
    assert!(run.join("checkpoints/latest").exists());
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap();
    assert!(log.contains("learner stopped"), "{log}");
    assert!(printed.contains(&format!("iqrl local --resume {}", run.display())), "{printed}");

    // A resumed learner refuses settings that would make it another run, naming the key.
    let refused = Command::new(IQRL)
        .args(["learner", "--listen", "127.0.0.1:0", "--resume"])
        .arg(&run)
        .args(["--set", "td3.lr=0.1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("`td3.lr` cannot change on --resume"),
        "{err}"
    );

    // `iqrl local --resume` goes on from the checkpoint with a new actor to a larger budget.
    let before = status(&run);
    let (steps_before, updates_before) = (st(&before, "env_steps"), st(&before, "updates"));
    let actor_log_before = std::fs::metadata(run.join("logs/actor-0.log")).unwrap().len();
    let budget = steps_before + 1_000;
    let resumed = Command::new(IQRL)
        .args(["local", "--no-eval", "--progress-every", "5", "--resume"])
        .arg(&run)
        .args(["--env-steps", &budget.to_string()])
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&resumed.stdout);
    assert!(resumed.status.success(), "{printed}\n{}", String::from_utf8_lossy(&resumed.stderr));
    assert!(printed.contains("done:"), "{printed}");
    let after = status(&run);
    assert_eq!(after["done"], true, "{after}");
    assert!(st(&after, "env_steps") >= budget, "{after}");
    assert!(st(&after, "updates") > updates_before, "{after}");
    // The first actor's log is kept; the new actor's lines follow it.
    assert!(std::fs::metadata(run.join("logs/actor-0.log")).unwrap().len() > actor_log_before);
    // A complete run is not resumed without a larger budget.
    let again = Command::new(IQRL).args(["local", "--resume"]).arg(&run).output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("is complete"), "{err}");
}
