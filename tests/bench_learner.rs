//! `iqrl bench learner` as a user runs it, with both precisions of ours and both peers
//! (the plain PyTorch update of `bench/torch_update.py` in float32 and under
//! `torch.autocast` in bf16) timed in the same rounds, at tiny sizes so that bf16 stays
//! cheap on a CPU without bf16 units.

mod run_support;

use std::path::Path;
use std::process::Command;

use run_support::{run_ok, set_all, TINY_AGENT};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn bench() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.current_dir(repo());
    cmd.args(["bench", "learner", "--task", "cartpole-balance", "--only-task"]);
    cmd.args(["--updates", "3", "--warmup", "2"]);
    set_all(&mut cmd, TINY_AGENT, &["system.torch_threads=1"]);
    cmd
}

/// The value after `name=` in `line`.
fn field(line: &str, name: &str) -> f64 {
    let v = line.split(&format!("{name}=")).nth(1).unwrap_or_else(|| panic!("{name} in {line}"));
    v.split([' ', ';', ')']).next().unwrap().parse().unwrap_or_else(|_| panic!("{name} in {line}"))
}

#[test]
fn fp32_and_bf16_are_timed_beside_both_peers() {
    let python = repo().join(".venv/bin/python");
    let out = run_ok(bench().args(["--rounds", "2", "--precision", "fp32,bf16"]).args([
        "--peer".as_ref(),
        python.as_os_str(),
        "--peer-autocast".as_ref(),
    ]));
    let rounds: Vec<&str> = out.lines().filter(|l| l.starts_with("round ")).collect();
    assert_eq!(rounds.len(), 2, "{out}");
    for r in &rounds {
        for who in ["iqrl[fp32]", "iqrl[bf16]", "torch", "torch[bf16-autocast]"] {
            assert!(field(r, &format!(" {who} updates_per_s")) > 0.0, "{who} in {r}");
        }
    }
    let results: Vec<&str> = out.lines().filter(|l| l.starts_with("result ")).collect();
    assert_eq!(results.len(), 2, "{out}");
    // The first keeps the format scripts read; each names the precision it ran in.
    assert!(results[0].starts_with("result cartpole-balance: updates_per_s="), "{out}");
    assert!(results[0].contains("precision=fp32"), "{out}");
    assert!(results[1].starts_with("result cartpole-balance iqrl[bf16]:"), "{out}");
    assert!(results[1].contains("precision=bf16"), "{out}");
    for r in &results {
        // One ratio per peer, each the quotient of the figures on the same line.
        let mine = field(r, ": updates_per_s");
        let peers: Vec<&str> = r.split("; ").filter(|p| p.starts_with("torch")).collect();
        assert_eq!(peers.len(), 2, "{r}");
        assert!(peers[0].starts_with("torch updates_per_s="), "{r}");
        assert!(peers[1].starts_with("torch[bf16-autocast] updates_per_s="), "{r}");
        for p in peers {
            let theirs = field(p, "updates_per_s");
            let ratio = field(p, "ratio_best");
            assert!((ratio - mine / theirs).abs() < 0.01 * ratio.max(1.0) + 1e-3, "{r}");
        }
    }
}

/// Without `--precision` the config's `system.precision` is timed, so a `--set` (and the
/// single-seed processes `iqrl bench seeds` starts with the user's `--set`s) times what a
/// run with that config computes in; the default stays fp32.
#[test]
fn without_precision_flag_the_configs_precision_is_timed() {
    for (set, name) in [(None, "fp32"), (Some("system.precision=bf16"), "bf16")] {
        let mut cmd = bench();
        cmd.args(["--rounds", "1"]);
        if let Some(kv) = set {
            cmd.args(["--set", kv]);
        }
        let out = run_ok(&mut cmd);
        let results: Vec<&str> = out.lines().filter(|l| l.starts_with("result ")).collect();
        assert_eq!(results.len(), 1, "{out}");
        assert!(results[0].contains(&format!("precision={name}")), "{set:?}: {out}");
    }
}

#[test]
fn a_precision_that_does_not_exist_is_refused_by_name() {
    let out = bench().args(["--precision", "fp32,fp16"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("fp16") && err.contains("expected fp32, bf16 or auto"), "{err}");

    // The same setting in a run's config names the key and the values it takes.
    let out = Command::new(env!("CARGO_BIN_EXE_iqrl"))
        .args(["config", "--task", "cartpole-balance", "--set", "system.precision=half"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("system.precision") || err.contains("precision"), "{err}");
    assert!(err.contains("bf16"), "{err}");
}
