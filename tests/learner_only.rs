//! The learner-only deployment: `iqrl` built without the embedded Python
//! (`--no-default-features`, what `scripts/build-learner-binary` builds and what a GPU
//! node runs) serves a normal actor (the default build, stepping dm_control through
//! Python) that streams transitions and receives weights to the end of the budget; then
//! the same binary exports the run's policy and benchmarks the learner.
//!
//! The binary is not a product of this crate's build, so the test is ignored in a plain
//! `cargo test`; `scripts/test` builds it and runs this test with
//! `IQRL_LEARNER_ONLY_BIN` naming it.

mod distributed_support;

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use distributed_support::*;

fn learner_only_bin() -> PathBuf {
    let bin = std::env::var_os("IQRL_LEARNER_ONLY_BIN").map(PathBuf::from).expect(
        "IQRL_LEARNER_ONLY_BIN must name a learner-only iqrl (scripts/build-learner-binary \
         builds one; scripts/test builds it and sets this)",
    );
    assert!(bin.is_file(), "IQRL_LEARNER_ONLY_BIN={} is not a file", bin.display());
    bin
}

#[test]
#[ignore = "needs the learner-only binary: scripts/test builds it and runs this test"]
fn learner_built_without_python_serves_a_python_actor() {
    let bin = learner_only_bin();
    // No libpython in it, and no subcommand that steps dm_control.
    let ldd = Command::new("ldd").arg(&bin).output().expect("ldd");
    let libs = String::from_utf8_lossy(&ldd.stdout);
    assert!(ldd.status.success() && !libs.contains("libpython"), "{libs}");
    let help = Command::new(&bin).arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    let command = |c: &str| help.lines().any(|l| l.trim_start().starts_with(&format!("{c} ")));
    assert!(command("learner") && command("export") && !command("actor"), "{help}");

    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = d.join("run");
    // Three episodes of 500 agent steps; learning starts after the first.
    let (mut learner, addr) =
        learner_of(&bin, d, "learner", "127.0.0.1:0", &fresh_args(&run, 3000, &[]));
    let actor_args: Vec<String> =
        ["actor", "--learner", &format!("http://{addr}"), "--chunk-steps", "50"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let mut actor = spawn(d, "actor", &actor_args);
    assert!(actor.wait(Duration::from_secs(300)).success(), "{}", actor.log_tail());
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());
    let s = status(&run);
    assert!(st(&s, "env_steps") >= 3000 && st(&s, "updates") == utd_target(&s), "{s}");
    let summary = actor.summary();
    assert_eq!(summary["acked_transitions"].as_u64(), Some(st(&s, "agent_steps")), "{summary}");
    // The actor acted with the learner's weights after learning started.
    assert!(summary["versions_loaded"].as_u64().unwrap() >= 2, "{summary}");
    assert!(summary["last_version"].as_u64().unwrap() > 1, "{summary}");

    // The same binary exports the run's policy and runs the learner benchmark.
    let out = d.join("policy.safetensors");
    let export = Command::new(&bin).arg("export").arg(&run).arg("--out").arg(&out).output();
    let export = export.unwrap();
    assert!(export.status.success(), "{}", String::from_utf8_lossy(&export.stderr));
    assert!(std::fs::metadata(&out).unwrap().len() > 1000);
    let bench = Command::new(&bin)
        .args(["bench", "learner", "--task", "cartpole-balance", "--only-task"])
        .args(["--updates", "2", "--warmup", "1", "--set", "system.torch_threads=1"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&bench.stdout);
    assert!(bench.status.success(), "{text}{}", String::from_utf8_lossy(&bench.stderr));
    assert!(text.contains("result cartpole-balance: updates_per_s="), "{text}");
}
