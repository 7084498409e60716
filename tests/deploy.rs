//! Deployment tests: run the harness scripts of `deploy/test/` so that `cargo test`
//! (and so scripts/test and CI) covers `deploy/`:
//! a real single-machine Slurm cluster running the heterogeneous batch script with the
//! real `iqrl learner` and `iqrl actor`, an `iqrl sweep` job array, a cancel-and-resume and a requeue of such a
//! run, the restart logic shared with Kubernetes against a real learner, the Kubernetes
//! manifests against the Kubernetes schemas, and static checks of the shell scripts and
//! Dockerfiles. Each script prints what it did; a failure shows its output.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

/// The Slurm tests each start a cluster and a learner with actors: one at a time, as the
/// test machine has two cores.
static SLURM: Mutex<()> = Mutex::new(());

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh work directory under the target's test scratch space (kept after the test,
/// for reading the cluster's and the run's logs).
fn workdir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("deploy-{name}"));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).expect("remove the previous work directory");
    }
    dir
}

/// Runs `deploy/test/<script> args...` and fails the test with its output unless it
/// exits 0.
fn run_script(script: &str, args: &[&str]) {
    let path = repo().join("deploy/test").join(script);
    let out = Command::new(&path)
        .args(args)
        .current_dir(repo())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", path.display()));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    eprintln!("{stderr}");
    assert!(
        out.status.success(),
        "{script} {args:?} failed ({}):\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
        out.status
    );
}

#[test]
fn k8s_manifests_validate_against_kubernetes_1_33_schemas() {
    run_script("k8s-validate", &[]);
}

#[test]
fn deploy_shell_scripts_and_dockerfiles_pass_static_checks() {
    run_script("lint", &[]);
}

#[test]
fn k8s_readiness_probe_gets_serving_without_the_token() {
    let work = workdir("k8s-probe");
    run_script("k8s-probe", &[env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}

#[test]
fn learner_start_resumes_or_starts_over_by_what_the_run_dir_holds() {
    let work = workdir("learner-restart");
    run_script("learner-restart", &[env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}

#[test]
fn slurm_hetjob_runs_learner_and_actors_to_eval_results() {
    let _one = SLURM.lock().unwrap_or_else(|e| e.into_inner());
    let work = workdir("slurm-run");
    run_script("slurm-e2e", &["run", env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}

#[test]
fn slurm_sweep_array_runs_every_run_to_its_budget() {
    let _one = SLURM.lock().unwrap_or_else(|e| e.into_inner());
    let work = workdir("slurm-sweep");
    run_script("slurm-e2e", &["sweep", env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}

#[test]
fn slurm_cancelled_run_resumes_from_its_checkpoint() {
    let _one = SLURM.lock().unwrap_or_else(|e| e.into_inner());
    let work = workdir("slurm-preempt");
    run_script("slurm-e2e", &["preempt", env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}

#[test]
fn slurm_hetjob_of_two_seeds_serves_each_seed_its_actors() {
    let _one = SLURM.lock().unwrap_or_else(|e| e.into_inner());
    let work = workdir("slurm-seeds");
    run_script("slurm-e2e", &["seeds", env!("CARGO_BIN_EXE_iqrl"), work.to_str().unwrap()]);
}
