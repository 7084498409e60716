//! A sweep on a cluster: every element of a Slurm job array, or every pod of a
//! Kubernetes indexed Job, runs `iqrl sweep --dir D --run-index I` ([`run_one`]), which
//! brings run I forward exactly as the local runner would (skip, resume or start). So a
//! requeued or restarted element resumes its run, and re-submitting the sweep runs
//! only what is left. The sweep directory must be on storage every node sees.

use std::path::Path;
use std::process::Command;

use anyhow::{bail, Context};

use super::local::command;
use super::plan::{Planned, Spec};

/// Brings one run forward in this process's place: its `iqrl train` replaces this
/// process (exec), so the scheduler's SIGTERM (Slurm's time-limit warning, a pod's
/// termination) reaches the trainer, which checkpoints at the next episode end and stops,
/// and the trainer's exit status is this command's.
pub fn run_one(spec: &Spec, root: &Path, run: &Planned) -> anyhow::Result<()> {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().context("cannot find the iqrl binary")?;
    let Some(mut cmd) = command(&exe, spec, root, run, None)? else {
        println!("sweep: {} is complete", run.name);
        return Ok(());
    };
    let err = cmd.exec();
    bail!("cannot start {} for {}: {err}", exe.display(), run.name)
}

/// The job script of a sweep's Slurm array: one run per element, requeued (and so
/// resumed) when Slurm warns of the time limit or preempts it.
fn sbatch_script(root: &Path, exe: &Path) -> String {
    format!(
        r#"#!/bin/bash
# One run of the sweep in {root} per array element (written by `iqrl sweep --backend slurm`).
#SBATCH --job-name=iqrl-sweep
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
#SBATCH --output={root}/slurm/%A_%a.out
set -uo pipefail
export NO_COLOR=1
"{exe}" sweep --dir "{root}" --run-index "$SLURM_ARRAY_TASK_ID" &
pid=$!
# Near the time limit: stop the run (it checkpoints at its next episode end), and requeue
# once it has stopped (a requeue at once would kill it before that checkpoint); the
# requeued element resumes from the checkpoint.
requeue=0
trap 'requeue=1; kill -TERM "$pid"' USR1
wait "$pid"; rc=$?
# A trap interrupts the first wait; wait again for the run's own status.
while kill -0 "$pid" 2>/dev/null; do wait "$pid"; rc=$?; done
if [[ $requeue == 1 ]]; then
  scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}"
fi
exit "$rc"
"#,
        root = root.display(),
        exe = exe.display()
    )
}

/// Writes `D/slurm/array.sbatch` and submits the elements `indices`, at most
/// `parallel` at once; prints the job id.
pub fn submit_slurm(
    root: &Path,
    indices: &[usize],
    parallel: usize,
    flags: &str,
) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("cannot find the iqrl binary")?;
    let dir = root.join("slurm");
    std::fs::create_dir_all(&dir)?;
    let script = dir.join("array.sbatch");
    std::fs::write(&script, sbatch_script(root, &exe))
        .with_context(|| format!("cannot write {}", script.display()))?;
    let list: Vec<String> = indices.iter().map(usize::to_string).collect();
    let array = format!("--array={}%{parallel}", list.join(","));
    let out = Command::new("sbatch")
        .arg("--parsable")
        .arg(&array)
        .args(flags.split_whitespace())
        .arg(&script)
        .output()
        .context("cannot run sbatch: is this a Slurm login node (sbatch on PATH)?")?;
    if !out.status.success() {
        bail!(
            "sbatch {array} {flags} {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let id = String::from_utf8_lossy(&out.stdout).trim().to_string();
    println!("SWEEP_JOB {id}");
    println!(
        "submitted {} runs as Slurm array job {id} ({array}); progress: squeue -j {id}, \
         `iqrl sweep --dir {} --dry-run`",
        indices.len(),
        root.display()
    );
    Ok(())
}

/// Writes `D/k8s/job.yaml`: an indexed Job of `n` completions, `parallel` pods at
/// once, each mounting the sweep directory from the PersistentVolumeClaim
/// `iqrl-sweeps` (ReadWriteMany) at the same path as here.
pub fn write_k8s(root: &Path, n: usize, parallel: usize, image: &str) -> anyhow::Result<()> {
    let name: String = root
        .file_name()
        .map(|s| s.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect::<String>()
        .trim_matches('-')
        .chars()
        .take(40)
        .collect();
    let name = if name.is_empty() { "sweep".to_string() } else { name };
    let yaml = format!(
        r#"# Written by `iqrl sweep --backend k8s`: one pod per run of the sweep in {root}.
# Apply with: kubectl apply -f {root}/k8s/job.yaml
# Needs a ReadWriteMany PersistentVolumeClaim `iqrl-sweeps` that holds this sweep
# directory as its folder `{name}`; it is mounted at {root}, the path it was made at.
apiVersion: batch/v1
kind: Job
metadata:
  name: iqrl-sweep-{name}
  namespace: iqrl
spec:
  completionMode: Indexed
  completions: {n}
  parallelism: {parallel}
  backoffLimitPerIndex: 3
  maxFailedIndexes: {n}
  template:
    metadata:
      labels:
        app.kubernetes.io/name: iqrl-sweep
    spec:
      restartPolicy: Never
      containers:
        - name: run
          image: {image}
          command: ["sh", "-c", 'exec iqrl sweep --dir "{root}" --run-index "$JOB_COMPLETION_INDEX"']
          env:
            - name: NO_COLOR
              value: "1"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: sweeps
              mountPath: {root}
              subPath: {name}
      volumes:
        - name: sweeps
          persistentVolumeClaim:
            claimName: iqrl-sweeps
"#,
        root = root.display()
    );
    let dir = root.join("k8s");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("job.yaml");
    std::fs::write(&path, yaml).with_context(|| format!("cannot write {}", path.display()))?;
    println!("wrote {}: kubectl apply -f {}", path.display(), path.display());
    Ok(())
}
