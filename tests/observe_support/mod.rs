//! Helpers of the `observe_*` tests: the project's Python, the TensorBoard reader, a
//! tiny real training run.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// `.venv/bin/python` (scripts/setup --test installs tensorboard, torch, safetensors).
pub fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

/// Runs `python -c script args...`; panics with its stderr on failure; returns stdout.
pub fn run_python(script: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("run .venv/bin/python");
    assert!(out.status.success(), "python failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Reads every record of the one event file in a directory strictly (TFRecord CRCs
/// checked by tensorboard's reader, each record parsed as an `Event`), then loads the
/// directory with `EventAccumulator`. Prints JSON: `file_version`, `records`, and
/// `scalars: {tag: [[step, value or null for NaN], ...]}`.
pub const TB_READER: &str = r#"
import json, sys, glob
from tensorboard.compat.tensorflow_stub import pywrap_tensorflow as pw
from tensorboard.compat.proto import event_pb2
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
d = sys.argv[1]
files = glob.glob(d + "/events.out.tfevents.*")
assert len(files) == 1, files
reader = pw.PyRecordReader_New(files[0].encode(), 0, b"", None)
events = []
while True:
    try:
        reader.GetNext()
    except Exception as e:
        if type(e).__name__ == "OutOfRangeError":
            break
        raise
    events.append(event_pb2.Event.FromString(reader.record()))
ea = EventAccumulator(d, size_guidance={"scalars": 0})
ea.Reload()
# NaN (e.g. a loss before the first update) as null: JSON has no NaN.
out = {t: [[s.step, s.value if s.value == s.value else None] for s in ea.Scalars(t)]
       for t in ea.Tags()["scalars"]}
print(json.dumps({"file_version": events[0].file_version, "records": len(events), "scalars": out}))
"#;

/// Reads a run's `tb/` with [`TB_READER`].
pub fn read_tensorboard(tb_dir: &Path) -> serde_json::Value {
    serde_json::from_str(&run_python(TB_READER, &[tb_dir.as_os_str()])).unwrap()
}

/// One tiny real `iqrl train` run (cartpole-swingup, 2000 env steps, small networks),
/// made once per test binary and shared by its tests (which only read it).
pub fn tiny_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("observe-tiny-run");
        let _ = std::fs::remove_dir_all(&dir);
        let sets = [
            "train.random_episodes=1",
            "train.eval_every_episodes=1",
            "train.eval_episodes=2",
            "train.utd=0.2",
            "train.checkpoint_every_episodes=1",
            "td3.mlp_dims=[32,32]",
            "td3.batch_size=32",
            "encoder.mlp_dims=[32]",
            "encoder.latent_dim=16",
            "encoder.dynamics_mlp_dims=[32]",
            "system.log_every_updates=20",
            "system.device=cpu",
        ];
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_iqrl"));
        cmd.args(["train", "--task", "cartpole-swingup", "--env-steps", "2000", "--run-dir"])
            .arg(&dir);
        for s in sets {
            cmd.args(["--set", s]);
        }
        let out = cmd.output().expect("run iqrl train");
        assert!(
            out.status.success(),
            "iqrl train failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

/// Copies a run directory (for tests that damage it).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
