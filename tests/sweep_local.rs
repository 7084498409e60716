//! `iqrl sweep` on this machine, through the real binary: 2 tasks x 2 settings x 2
//! seeds of tiny real dm_control runs, 2 at a time. Then the same command again
//! (nothing reruns), a larger budget with the sweep killed part way (its runs resume
//! from their checkpoints, no row twice), another stopped by Ctrl-C (its runs stop at an
//! episode end after a checkpoint), `iqrl report` and `iqrl plot` of the sweep
//! directory, and the refusals (a changed spec, a bad key before anything starts).

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod run_support;
use run_support::*;

const SETS: &[&str] = &[
    "train.random_episodes=1",
    "train.eval_every_episodes=1",
    "train.eval_episodes=1",
    "train.checkpoint_every_episodes=1",
    "explore.decay_episodes=2",
    "system.log_every_updates=25",
    "system.device=cpu",
];

fn sweep(dir: &Path, env_steps: u64) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["sweep", "--dir"]).arg(dir);
    cmd.args(["--task", "cartpole-balance,cartpole-swingup", "--seeds", "1,2"]);
    cmd.args(["--grid", "td3.n_step=1,3", "--parallel", "2", "--progress-every", "5"]);
    cmd.args(["--env-steps", &env_steps.to_string()]);
    set_all(&mut cmd, TINY_AGENT, SETS);
    cmd
}

fn output(mut cmd: Command) -> (bool, String) {
    let out = cmd.output().expect("iqrl runs");
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

/// Every run directory of the sweep.
fn run_dirs(root: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for task in std::fs::read_dir(root.join("runs")).unwrap() {
        for variant in std::fs::read_dir(task.unwrap().path()).unwrap() {
            for seed in std::fs::read_dir(variant.unwrap().path()).unwrap() {
                out.push(seed.unwrap().path());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_sweep_runs_every_run_skips_finished_ones_resumes_killed_ones_and_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("sweep");

    let (ok, text) = output(sweep(&root, 2000));
    assert!(ok, "the sweep failed:\n{text}");
    assert!(text.contains("8/8 runs complete"), "{text}");
    let runs = run_dirs(&root);
    assert_eq!(runs.len(), 8, "{runs:?}");
    for r in &runs {
        assert_eq!(row_steps(&r.join("eval.csv")).last(), Some(&2000), "{}", r.display());
        let cfg = std::fs::read_to_string(r.join("config.toml")).unwrap();
        let n_step = r.parent().unwrap().file_name().unwrap().to_str().unwrap();
        assert!(cfg.contains(&format!("n_step = {}", &n_step["td3.n_step=".len()..])), "{cfg}");
    }
    let before: Vec<Vec<u8>> =
        runs.iter().map(|r| std::fs::read(r.join("eval.csv")).unwrap()).collect();

    // The same command again: everything is complete, nothing runs.
    let (ok, text) = output(sweep(&root, 2000));
    assert!(ok && text.contains("8 complete, 0 to run"), "{text}");
    let after: Vec<Vec<u8>> =
        runs.iter().map(|r| std::fs::read(r.join("eval.csv")).unwrap()).collect();
    assert_eq!(before, after, "a complete sweep was run again");

    // A larger budget, killed (sweep and runs: one process group) once a run has gone
    // past the old budget.
    let mut child = sweep(&root, 3000)
        .process_group(0)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(900);
    loop {
        let moved = runs.iter().any(|r| row_steps(&r.join("eval.csv")).last() > Some(&2000));
        if moved {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "the sweep ended before it was killed");
        assert!(Instant::now() < deadline, "no run moved past 2000 env steps in 15 minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    unsafe { libc::killpg(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    let unfinished =
        runs.iter().filter(|r| row_steps(&r.join("eval.csv")).last() < Some(&3000)).count();
    assert!(unfinished > 0, "every run finished before the kill");

    let (ok, text) = output(sweep(&root, 3000));
    assert!(ok, "the continued sweep failed:\n{text}");
    assert!(text.contains("resumes from its latest checkpoint"), "{text}");
    for r in &runs {
        let steps = row_steps(&r.join("eval.csv"));
        assert_eq!(steps.last(), Some(&3000), "{}: {steps:?}", r.display());
        // `iqrl train` writes two rows at the end of a run (before and after the last
        // episode's updates, the same env_step, other `updates`); a resume that wrote a
        // row again would repeat a whole row, or step back.
        assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{}: steps back: {steps:?}", r.display());
        assert!(steps.windows(3).all(|w| w[0] < w[2]), "{}: a step thrice: {steps:?}", r.display());
        let text = std::fs::read_to_string(r.join("eval.csv")).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        let n = lines.len();
        lines.sort_unstable();
        lines.dedup();
        assert_eq!(lines.len(), n, "{}: a row twice:\n{text}", r.display());
    }

    // Ctrl-C (SIGINT to the sweep alone, as a terminal sends it: the runs have process
    // groups of their own) once a run has gone past 3000: no run starts, the running
    // ones stop at an episode end after a checkpoint (no row past it), the sweep exits
    // cleanly, and running it again completes every run.
    let mut child =
        sweep(&root, 4000).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(900);
    while !runs.iter().any(|r| row_steps(&r.join("eval.csv")).last() > Some(&3000)) {
        assert!(child.try_wait().unwrap().is_none(), "the sweep ended before the signal");
        assert!(Instant::now() < deadline, "no run moved past 3000 env steps in 15 minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("sweep: stopped,"), "{:?}\n{text}", out.status);
    let mut short = 0;
    for r in &runs {
        let steps = row_steps(&r.join("eval.csv"));
        let ckpt = latest_checkpoint_step(&r.join("checkpoints")).unwrap();
        assert!(steps.iter().all(|&s| s <= ckpt), "{}: rows past {ckpt}: {steps:?}", r.display());
        short += usize::from(ckpt < 4000);
    }
    assert!(short > 0, "every run finished before the signal:\n{text}");
    let (ok, text) = output(sweep(&root, 4000));
    assert!(ok, "the continued sweep:\n{text}");
    for r in &runs {
        assert_eq!(row_steps(&r.join("eval.csv")).last(), Some(&4000), "{}", r.display());
    }

    // The table and the figure of the sweep directory.
    let mut report = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    report.arg("report").arg(&root).args(["--at", "2000,3000"]);
    let (ok, table) = output(report);
    assert!(ok, "{table}");
    for task in ["cartpole-balance", "cartpole-swingup"] {
        for n in [1, 3] {
            let row = table
                .lines()
                .find(|l| l.starts_with(&format!("| {task} | td3.n_step={n} | 2 |")))
                .unwrap_or_else(|| panic!("no row of {task} n_step={n}:\n{table}"));
            assert_eq!(row.matches("(2)").count(), 2, "{row}");
        }
    }
    let fig = tmp.path().join("sweep.png");
    let mut plot = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    plot.arg("plot").arg(&root).arg("--out").arg(&fig);
    let (ok, text) = output(plot);
    assert!(ok && std::fs::metadata(&fig).unwrap().len() > 1000, "{text}");

    // Refusals: another spec in the same directory; a bad key before anything starts.
    let mut other = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    other.args(["sweep", "--dir"]).arg(&root);
    other.args(["--task", "cartpole-balance", "--seeds", "1", "--env-steps", "3000"]);
    let (ok, text) = output(other);
    assert!(!ok && text.contains("holds a different sweep"), "{text}");
    let fresh = tmp.path().join("bad");
    let mut bad = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    bad.args(["sweep", "--dir"]).arg(&fresh);
    bad.args(["--task", "cartpole-balance", "--seeds", "1", "--env-steps", "1000"]);
    bad.args(["--grid", "td3.n_stepz=1,3"]);
    let (ok, text) = output(bad);
    assert!(!ok && text.contains("n_stepz"), "{text}");
    assert!(!fresh.join("runs").exists() && !fresh.join("sweep.toml").exists());
}

/// `--backend k8s` writes an indexed Job of one pod per run that the Kubernetes schemas
/// accept (PyPI `kubernetes-validate`, strict, the version deploy/test/k8s_check.py
/// checks the base against), and whose pods run `iqrl sweep --run-index` on the sweep
/// directory; a copy with a field of the wrong type is rejected (the oracle can fail).
#[test]
fn k8s_backend_writes_an_indexed_job_the_kubernetes_schemas_accept() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("Grid Sweep");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
    cmd.args(["sweep", "--backend", "k8s", "--parallel", "3", "--dir"]).arg(&root);
    cmd.args(["--task", "cartpole-balance,cartpole-swingup", "--seeds", "1,2,3"]);
    cmd.args(["--grid", "td3.n_step=1,3", "--env-steps", "2000"]);
    let (ok, text) = output(cmd);
    assert!(ok, "{text}");
    let job = root.join("k8s/job.yaml");
    let check = r#"
import sys, yaml, kubernetes_validate
doc = yaml.safe_load(open(sys.argv[1]))
kubernetes_validate.validate(doc, "1.33.0", strict=True)
spec = doc["spec"]
c = spec["template"]["spec"]["containers"][0]
print(doc["kind"], spec["completionMode"], spec["completions"], spec["parallelism"])
print(c["command"][-1])
print(c["volumeMounts"][0]["mountPath"], c["volumeMounts"][0]["subPath"])
"#;
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let run = |file: &Path| Command::new(&python).args(["-c", check]).arg(file).output().unwrap();
    let out = run(&job);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<&str> = stdout.lines().collect();
    // 2 tasks x 3 seeds x 2 settings.
    assert_eq!(lines[0], "Job Indexed 12 3", "{stdout}");
    assert!(lines[1].contains(&format!("iqrl sweep --dir \"{}\"", root.display())), "{stdout}");
    assert!(lines[1].contains("--run-index \"$JOB_COMPLETION_INDEX\""), "{stdout}");
    assert_eq!(lines[2], format!("{} grid-sweep", root.display()), "{stdout}");
    let broken = tmp.path().join("broken.yaml");
    let yaml = std::fs::read_to_string(&job).unwrap();
    std::fs::write(&broken, yaml.replace("parallelism: 3", "parallelism: three")).unwrap();
    let out = run(&broken);
    assert!(!out.status.success(), "a Job with `parallelism: three` passed the schemas");
    assert!(String::from_utf8_lossy(&out.stderr).contains("ValidationError"));
}
