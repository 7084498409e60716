//! `iqrl eval`, `iqrl export` and `iqrl plot` on one tiny real `iqrl train` run, and
//! the run's TensorBoard file read back by tensorboard itself.
//!
//! The exported policy is checked against an independent implementation: a dozen lines
//! of PyTorch (the README's reference code) run on the exported safetensors file must
//! give the actions that the Rust agent restored from the checkpoint gives.

mod observe_support;

use std::path::Path;
use std::process::{Command, Output};

use iqrl_common::rundir::RunDir;
use iqrl_common::TaskSpec;
use iqrl_learner::agent::Agent;
use observe_support::{copy_dir, read_tensorboard, run_python, tiny_run};
use tch::{Device, Kind, Tensor};

fn iqrl(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_iqrl")).args(args).output().unwrap()
}

fn os<S: AsRef<std::ffi::OsStr> + ?Sized>(s: &S) -> &std::ffi::OsStr {
    s.as_ref()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The README's reference PyTorch code, then a check: actions for the observations in
/// argv[2] (JSON) printed as JSON together with the file's metadata.
const TORCH_POLICY: &str = r#"
import json, sys, torch, torch.nn.functional as F
from safetensors import safe_open

def load_policy(path):
    with safe_open(path, "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()

def mlp(w, prefix, x):
    i = 0
    while f"{prefix}.{i}.linear.weight" in w:  # hidden layers: Linear -> LayerNorm -> Mish
        x = F.linear(x, w[f"{prefix}.{i}.linear.weight"], w[f"{prefix}.{i}.linear.bias"])
        x = F.layer_norm(x, x.shape[-1:], w[f"{prefix}.{i}.norm.weight"], w[f"{prefix}.{i}.norm.bias"], 1e-5)
        x, i = F.mish(x), i + 1
    return F.linear(x, w[f"{prefix}.{i}.weight"], w[f"{prefix}.{i}.bias"])

def fsq(x, levels, eps=1e-3):  # constants in float64, applied in float32
    L = torch.tensor(levels, dtype=torch.float64)
    half_l = (L - 1) * (1 + eps) / 2
    offset = (L % 2 == 0).double() * 0.5
    shift = torch.atanh(offset / half_l)
    v = x.reshape(*x.shape[:-1], -1, len(levels))
    q = torch.round(torch.tanh(v + shift.float()) * half_l.float() - offset.float())
    return (q / torch.floor(L / 2).float()).reshape(x.shape)

def act(w, meta, obs):
    z = obs
    if meta["encoder_enabled"] == "true":
        z = mlp(w, "encoder", obs)
        if meta["quantize"] == "true":
            z = fsq(z, json.loads(meta["fsq_levels"]))
    low, high = (torch.tensor(json.loads(meta[k])) for k in ("action_low", "action_high"))
    return torch.tanh(mlp(w, "actor", z)) * (high - low) / 2 + (high + low) / 2

w, meta = load_policy(sys.argv[1])
obs = torch.tensor(json.load(open(sys.argv[2])), dtype=torch.float32)
with torch.no_grad():
    a = act(w, meta, obs)
print(json.dumps({"actions": a.tolist(), "meta": meta}))
"#;

#[test]
fn real_run_writes_tensorboard_tags_at_its_eval_steps() {
    let run = RunDir::open(tiny_run()).unwrap();
    let v = read_tensorboard(&run.tb_dir());
    assert_eq!(v["file_version"], "brain.Event:2");
    let scalars = v["scalars"].as_object().unwrap();
    for tag in ["eval/return", "eval/return_std", "repr/rank_pct_1e-2", "system/replay_size"] {
        assert!(scalars.contains_key(tag), "no tag {tag}; tags: {:?}", scalars.keys());
    }
    assert!(scalars.keys().any(|t| t.starts_with("train/")), "{:?}", scalars.keys());
    // eval/return has one point per eval.csv row, at its env_step, with its value.
    let eval = std::fs::read_to_string(run.eval_csv()).unwrap();
    let rows: Vec<(u64, f64)> = eval
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[2].parse().unwrap())
        })
        .collect();
    let tb: Vec<(u64, f64)> = scalars["eval/return"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap()))
        .collect();
    assert_eq!(tb.len(), rows.len());
    for ((s1, r1), (s2, r2)) in tb.iter().zip(&rows) {
        assert_eq!(s1, s2);
        assert!((r1 - r2).abs() <= 1e-4 * r2.abs().max(1.0), "{r1} vs {r2} (f32 in TB)");
    }
}

#[test]
fn exported_policy_in_pytorch_gives_the_rust_actions() {
    let run_dir = tiny_run();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("policy.safetensors");
    let o = iqrl(&[os("export"), run_dir.as_os_str(), os("--out"), out.as_os_str()]);
    assert!(o.status.success(), "iqrl export failed: {}", stderr(&o));

    // The Rust policy: the agent restored from the checkpoint by the learner's code.
    let run = RunDir::open(run_dir).unwrap();
    let cfg = run.read_config().unwrap();
    let spec = TaskSpec::of(&cfg.train.task, cfg.train.action_repeat).unwrap();
    let mut agent = Agent::new(&cfg, &spec, Device::Cpu).unwrap();
    let ckpt = iqrl_learner::checkpoint::latest(&run.checkpoints_dir()).unwrap().unwrap();
    iqrl_learner::checkpoint::load(&ckpt, &mut agent).unwrap();
    tch::manual_seed(3);
    let obs = Tensor::randn([64, spec.obs_dim as i64], (Kind::Float, Device::Cpu)) * 2.0;
    let want: Vec<f32> = Vec::try_from(agent.act_tensor(&obs, 0.0).flatten(0, -1)).unwrap();
    let obs_rows: Vec<Vec<f32>> = Vec::<Vec<f32>>::try_from(&obs).unwrap();
    let obs_file = tmp.path().join("obs.json");
    std::fs::write(&obs_file, serde_json::to_string(&obs_rows).unwrap()).unwrap();

    let got: serde_json::Value =
        serde_json::from_str(&run_python(TORCH_POLICY, &[out.as_os_str(), obs_file.as_os_str()]))
            .unwrap();
    let got_actions: Vec<f32> = got["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32))
        .collect();
    assert_eq!(got_actions.len(), want.len());
    let max_diff = got_actions.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(max_diff <= 1e-5, "PyTorch and Rust actions differ by {max_diff}");
    // Not all actions at the bounds, so the comparison says something.
    assert!(want.iter().any(|a| a.abs() < 0.99), "{want:?}");

    let meta = &got["meta"];
    assert_eq!(meta["format"], "iqrl-policy/1");
    assert_eq!(meta["task"], "cartpole-swingup");
    assert_eq!(meta["obs_dim"], spec.obs_dim.to_string());
    assert_eq!(meta["action_dim"], spec.action_dim.to_string());
    assert_eq!(meta["fsq_levels"], serde_json::to_string(&cfg.encoder.fsq_levels).unwrap());
}

#[test]
fn eval_prints_mean_and_std_and_saves_videos() {
    let run_dir = tiny_run();
    let tmp = tempfile::tempdir().unwrap();
    let mp4 = tmp.path().join("ep.mp4");
    let o = iqrl(&[
        os("eval"),
        run_dir.as_os_str(),
        os("--episodes"),
        os("2"),
        os("--video"),
        mp4.as_os_str(),
        os("--video-size"),
        os("64x48"),
    ]);
    assert!(o.status.success(), "iqrl eval failed: {}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    let line = text.lines().find(|l| l.contains(": return ")).expect("a return line");
    let nums: Vec<f64> = line.split_whitespace().filter_map(|w| w.parse::<f64>().ok()).collect();
    let (mean, std) = (nums[0], nums[1]);
    assert!(mean.is_finite() && mean >= 0.0 && std >= 0.0, "{line}");
    assert!(line.contains("over 2 episodes"), "{line}");

    // ffprobe (from Debian's ffmpeg) reads the video back: size and one frame per
    // agent step plus the first.
    let cfg = RunDir::open(run_dir).unwrap().read_config().unwrap();
    let probe = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args(["-show_entries", "stream=width,height,nb_read_frames", "-of", "json"])
        .arg(&mp4)
        .output()
        .expect("ffprobe (scripts/setup installs ffmpeg)");
    assert!(probe.status.success(), "{}", stderr(&probe));
    let p: serde_json::Value = serde_json::from_slice(&probe.stdout).unwrap();
    let s = &p["streams"][0];
    assert_eq!((s["width"].as_u64(), s["height"].as_u64()), (Some(64), Some(48)));
    let frames: u64 = s["nb_read_frames"].as_str().unwrap().parse().unwrap();
    let agent_steps = 1000u64.div_ceil(u64::from(cfg.train.action_repeat));
    assert_eq!(frames, agent_steps + 1);

    let gif = tmp.path().join("ep.gif");
    let o = iqrl(&[
        os("eval"),
        run_dir.as_os_str(),
        os("--episodes"),
        os("1"),
        os("--video"),
        gif.as_os_str(),
        os("--video-size"),
        os("32x32"),
    ]);
    assert!(o.status.success(), "iqrl eval failed: {}", stderr(&o));
    let g = std::fs::read(&gif).unwrap();
    assert_eq!(&g[..6], b"GIF89a");
    assert_eq!((u16::from_le_bytes([g[6], g[7]]), u16::from_le_bytes([g[8], g[9]])), (32, 32));
}

#[test]
fn plot_of_a_real_run_writes_the_asked_size() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fig.png");
    let o = iqrl(&[
        os("plot"),
        tiny_run().as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--width"),
        os("640"),
        os("--height"),
        os("300"),
    ]);
    assert!(o.status.success(), "iqrl plot failed: {}", stderr(&o));
    let b = std::fs::read(&out).unwrap();
    assert_eq!(&b[12..16], b"IHDR");
    let be = |o: usize| u32::from_be_bytes(b[o..o + 4].try_into().unwrap());
    assert_eq!((be(16), be(20)), (640, 300));
}

/// Runs eval and export on `dir` and returns both error messages.
fn errors_of(dir: &Path, extra: &[&str]) -> [String; 2] {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("p.safetensors");
    let mut eval = vec![os("eval"), dir.as_os_str(), os("--episodes"), os("1")];
    let mut export = vec![os("export"), dir.as_os_str(), os("--out"), out.as_os_str()];
    for e in extra {
        eval.push(os(e));
        export.push(os(e));
    }
    [eval, export].map(|args| {
        let o = iqrl(&args);
        assert!(!o.status.success(), "iqrl {:?} should have failed", args[0]);
        stderr(&o)
    })
}

#[test]
fn missing_corrupt_or_foreign_checkpoints_give_clear_errors() {
    let src = tiny_run();
    let tmp = tempfile::tempdir().unwrap();

    // No checkpoint at all.
    let none = tmp.path().join("none");
    copy_dir(src, &none);
    std::fs::remove_dir_all(none.join("checkpoints")).unwrap();
    std::fs::create_dir(none.join("checkpoints")).unwrap();
    for e in errors_of(&none, &[]) {
        assert!(e.contains("has no checkpoint yet"), "{e}");
    }
    // A checkpoint number that does not exist: the error lists those that do.
    for e in errors_of(src, &["--checkpoint", "777"]) {
        assert!(e.contains("has no checkpoint 777") && e.contains("available:"), "{e}");
    }
    // Corrupt: the networks file truncated.
    let bad = tmp.path().join("bad");
    copy_dir(src, &bad);
    let run = RunDir::open(&bad).unwrap();
    let ckpt = iqrl_learner::checkpoint::latest(&run.checkpoints_dir()).unwrap().unwrap();
    let nets = ckpt.join("networks.safetensors");
    let bytes = std::fs::read(&nets).unwrap();
    std::fs::write(&nets, &bytes[..bytes.len() / 2]).unwrap();
    for e in errors_of(&bad, &[]) {
        assert!(e.contains("is corrupt"), "{e}");
    }
    // A run of another task than the one asked for.
    for e in errors_of(src, &["--task", "walker-walk"]) {
        assert!(e.contains("is a run of task cartpole-swingup, not walker-walk"), "{e}");
    }
    // A run directory whose config names another task than its checkpoint's networks.
    let foreign = tmp.path().join("foreign");
    copy_dir(src, &foreign);
    let cfg_path = foreign.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).unwrap();
    std::fs::write(&cfg_path, text.replace("\"cartpole-swingup\"", "\"walker-walk\"")).unwrap();
    for e in errors_of(&foreign, &[]) {
        assert!(e.contains("not of this run's task walker-walk"), "{e}");
    }
    // Not a run directory.
    for e in errors_of(tmp.path(), &[]) {
        assert!(e.contains("no config.toml"), "{e}");
    }
}
