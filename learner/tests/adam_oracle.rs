//! Our Adam(W) (PyTorch's fused kernel through `torch_ext`, with our own checkpointable
//! state) against the independent oracle `torch.optim.AdamW` in its plain per-parameter
//! form, run by the venv's Python: same final parameters after 12 steps, with weight
//! decay and without, and with gradient clipping (norms compared too).

use std::path::PathBuf;
use std::process::Command;

use iqrl_learner::agent::Adam;
use tch::{nn, Device, Kind, Tensor};

fn python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(p.exists(), "{} missing: run scripts/setup --test", p.display());
    p
}

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.flatten(0, -1)).unwrap()
}

fn check(weight_decay: f64, clip: f64) {
    let shapes: [&[i64]; 3] = [&[5, 3], &[4], &[2, 2, 3]];
    let (steps, lr) = (12usize, 0.05);
    tch::manual_seed(7);
    let vs = nn::VarStore::new(Device::Cpu);
    // Names sort as the oracle's order: p0, p1, p2.
    let params: Vec<Tensor> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| vs.root().var(&format!("p{i}"), s, nn::Init::Randn { mean: 0.0, stdev: 1.0 }))
        .collect();
    let mut bytes: Vec<f32> = params.iter().flat_map(floats).collect();
    let mut opt = Adam::new(&vs, lr, weight_decay);
    let mut norms = Vec::new();
    for step in 0..steps {
        opt.zero_grad();
        for (p, s) in params.iter().zip(shapes) {
            // Gradients of growing scale, so that clipping bites on some steps.
            let g = Tensor::randn(s, (Kind::Float, Device::Cpu)) * (1.0 + step as f64);
            bytes.extend(floats(&g));
            let mut grad = p.grad();
            if grad.defined() {
                grad.copy_(&g);
            } else {
                (p * &g).sum(Kind::Float).backward();
            }
        }
        let n = if clip > 0.0 { f64::try_from(opt.clip_grad_norm(clip)).unwrap() } else { 0.0 };
        norms.push(n as f32);
        opt.step();
    }

    let dir = tempfile::tempdir().unwrap();
    let (spec, inp, out) =
        (dir.path().join("spec.json"), dir.path().join("in.bin"), dir.path().join("out.bin"));
    let spec_v = serde_json::json!({
        "shapes": shapes, "steps": steps, "lr": lr, "wd": weight_decay, "clip": clip,
    });
    std::fs::write(&spec, spec_v.to_string()).unwrap();
    std::fs::write(&inp, bytes.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/adam_oracle.py");
    let o = Command::new(python()).arg(&script).args([&spec, &inp, &out]).output().unwrap();
    assert!(o.status.success(), "oracle failed: {}", String::from_utf8_lossy(&o.stderr));
    let want: Vec<f32> = std::fs::read(&out)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let mut got: Vec<f32> = params.iter().flat_map(floats).collect();
    got.extend(&norms);
    assert_eq!(got.len(), want.len());
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "wd {weight_decay} clip {clip}: max difference {worst}");
    // The steps moved the parameters for real (a test that cannot fail would not).
    let start: Vec<f32> = bytes[..got.len() - steps].to_vec();
    let moved = start.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(moved > 0.1, "parameters barely moved: {moved}");
}

#[test]
fn adam_matches_torch_optim_adam() {
    check(0.0, 0.0);
}

#[test]
fn adamw_with_clipping_matches_torch() {
    check(0.1, 5.0);
}
