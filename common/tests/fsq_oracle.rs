//! FSQ against the independent oracle `vector_quantize_pytorch.FSQ` (pinned in
//! requirements-test.txt, run from `.venv/bin/python`): same codes and indices on random
//! inputs for levels [8, 8], [8, 6, 5] and [5, 3]; and straight-through gradients.

use std::path::PathBuf;
use std::process::Command;

use iqrl_common::fsq::Fsq;
use iqrl_common::fused;
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let p = root.join(".venv/bin/python");
    assert!(p.exists(), "{} missing: run scripts/setup --test", p.display());
    p
}

fn read_f32(p: &std::path::Path) -> Vec<f32> {
    std::fs::read(p)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn read_i64(p: &std::path::Path) -> Vec<i64> {
    std::fs::read(p)
        .unwrap()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn check_levels(levels: &[i64], seed: i64) {
    let (n, d) = (64i64, 32i64);
    let c = levels.len() as i64;
    tch::manual_seed(seed);
    // Wide inputs (std 3) reach every level, including the saturated ends.
    let x = Tensor::randn([n, d * c], (Kind::Float, Device::Cpu)) * 3.0;
    let xs: Vec<f32> = Vec::try_from(x.flatten(0, -1)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let inp = dir.path().join("x.bin");
    std::fs::write(&inp, xs.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let (oc, oi) = (dir.path().join("codes.bin"), dir.path().join("idx.bin"));
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fsq_oracle.py");
    let lv: Vec<String> = levels.iter().map(|l| l.to_string()).collect();
    let out = Command::new(python())
        .arg(&script)
        .args([&inp, &oc, &oi])
        .args([n.to_string(), d.to_string(), lv.join(",")])
        .output()
        .unwrap();
    assert!(out.status.success(), "oracle failed: {}", String::from_utf8_lossy(&out.stderr));
    let want_codes = read_f32(&oc);
    let want_idx = read_i64(&oi);

    let f = Fsq::new(levels, Device::Cpu);
    // Both paths: the composed ops and the CPU kernel (`system.fused_kernels`).
    for kernel in [false, true] {
        let q = fused::scope(kernel, || f.quantize(&x));
        let codes: Vec<f32> = Vec::try_from(q.flatten(0, -1)).unwrap();
        let idx: Vec<i64> = Vec::try_from(f.indices(&q).flatten(0, -1)).unwrap();
        assert_eq!(codes.len(), want_codes.len());
        assert_eq!(codes, want_codes, "codes differ, levels {levels:?}, kernel {kernel}");
        assert_eq!(idx, want_idx, "indices differ, levels {levels:?}, kernel {kernel}");
    }
    // Every level of every channel is used (the inputs cover the range), so the test
    // compares the whole grid, not only its middle.
    let levels_used = f.level_indices(&f.quantize(&x));
    for (i, &l) in levels.iter().enumerate() {
        let ch = levels_used.select(-1, i as i64);
        assert_eq!(i64::try_from(ch.max()).unwrap(), l - 1);
        assert_eq!(i64::try_from(ch.min()).unwrap(), 0);
    }
}

#[test]
fn fsq_matches_vector_quantize_pytorch_8_8() {
    check_levels(&[8, 8], 1);
}

#[test]
fn fsq_matches_vector_quantize_pytorch_8_6_5() {
    check_levels(&[8, 6, 5], 2);
}

#[test]
fn fsq_matches_vector_quantize_pytorch_5_3() {
    check_levels(&[5, 3], 3);
}

#[test]
fn fsq_gradient_passes_straight_through_the_rounding() {
    // d code / d v = d bound / d v / floor(L/2) = (1 - tanh^2(v + shift)) half_l / floor(L/2)
    let levels = [8i64, 5];
    let f = Fsq::new(&levels, Device::Cpu);
    let x = (Tensor::randn([16, 6], (Kind::Float, Device::Cpu)) * 2.0).set_requires_grad(true);
    let w = Tensor::randn([16, 6], (Kind::Float, Device::Cpu));
    (f.quantize(&x) * &w).sum(Kind::Float).backward();
    let g = x.grad();
    let eps = 1e-3f64;
    let mut want = Vec::new();
    let xs: Vec<f32> = Vec::try_from(x.detach().flatten(0, -1)).unwrap();
    let ws: Vec<f32> = Vec::try_from(w.flatten(0, -1)).unwrap();
    for (i, (&xv, &wv)) in xs.iter().zip(&ws).enumerate() {
        let l = levels[i % 2];
        let half_l = (l - 1) as f64 * (1.0 + eps) / 2.0;
        let offset = if l % 2 == 0 { 0.5 } else { 0.0 };
        let shift = (offset / half_l).atanh();
        let t = (xv as f64 + shift).tanh();
        want.push(wv as f64 * (1.0 - t * t) * half_l / (l / 2) as f64);
    }
    let got: Vec<f32> = Vec::try_from(g.flatten(0, -1)).unwrap();
    for (a, b) in got.iter().zip(&want) {
        assert!((*a as f64 - b).abs() < 1e-5, "gradient {a} vs straight-through {b}");
    }
    // And it is not the zero gradient of a plain round.
    assert!(got.iter().any(|v| v.abs() > 1e-3));
}
