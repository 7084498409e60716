//! Do the fused CPU kernels (`system.fused_kernels`) compute what the composed ATen ops
//! compute, on a trained agent? A diagnostic, not a test:
//!
//! `cargo run --release -p iqrl-learner --example kernel_grads -- RUN_DIR [BATCHES]`
//!
//! 1. The LayerNorm/Mish kernel's bias: the mean signed difference from the composed ops
//!    over a walker-sized batch, forward and every gradient, as a t statistic.
//! 2. On the run's latest checkpoint and a batch from its replay: the encoder's output and
//!    gradients, and FSQ's codes and straight-through gradient, kernel against composed.
//! 3. For each of BATCHES replay batches, two updates (the second with an actor step) from
//!    the checkpoint with the kernels and with the composed ops, and as the control the
//!    composed ops from weights perturbed by 1e-7 relative (float rounding's size): how
//!    far each weight step is from the composed one, relative to the step. A kernel that
//!    computed something else would stand out from the control.
use iqrl_common::config::{Config, FusedKernels};
use iqrl_common::TaskSpec;
use iqrl_learner::agent::Agent;
use iqrl_learner::checkpoint;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::Module;
use tch::{Device, Tensor};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let run = std::path::PathBuf::from(&args[1]);
    let batches: u64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(3);
    let cfg =
        Config::from_toml_str(&std::fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    let dims = TaskSpec::of_config(&cfg).unwrap();
    let ckpt = checkpoint::latest(&run.join("checkpoints")).unwrap().unwrap();
    println!("checkpoint {}", ckpt.display());
    let make = |k: FusedKernels| {
        let mut c = cfg.clone();
        c.system.fused_kernels = k;
        let mut a = Agent::new(&c, &dims, Device::Cpu).unwrap();
        let (_, replay) = checkpoint::load(&ckpt, &mut a).unwrap();
        (a, replay.unwrap())
    };
    // Bias: the mean signed difference of the LayerNorm/Mish kernel from the composed
    // ops, in units of its own spread (|t| >> 1 would be a systematic difference).
    {
        use iqrl_common::fused::{norm_mish, norm_mish_composed};
        tch::manual_seed(11);
        let opts = (tch::Kind::Float, Device::Cpu);
        let h = Tensor::randn([1536, 512], opts) * 3.0 + 0.5;
        let w = Tensor::rand([512], opts) * 2.0;
        let b = Tensor::randn([512], opts);
        let g = Tensor::randn([1536, 512], opts);
        let run = |on: bool| {
            let leaf = |t: &Tensor| t.copy().set_requires_grad(true);
            let (h, w, b) = (leaf(&h), leaf(&w), leaf(&b));
            let y = if on {
                iqrl_common::fused::scope(true, || norm_mish(&h, &w, &b, 1e-5))
            } else {
                norm_mish_composed(&h, &w, &b, 1e-5)
            };
            (&y * &g).sum(tch::Kind::Float).backward();
            [y.detach(), h.grad(), w.grad(), b.grad()]
        };
        let (k, c) = (run(true), run(false));
        for (name, (k, c)) in ["out", "dh", "dw", "db"].iter().zip(k.iter().zip(&c)) {
            let d = (k - c).to_kind(tch::Kind::Double);
            let n = d.numel() as f64;
            let mean = d.mean(tch::Kind::Double).double_value(&[]);
            let sd = d.std(true).double_value(&[]);
            let scale = c.abs().mean(tch::Kind::Float).double_value(&[]);
            let t = if sd > 0.0 { mean / sd * n.sqrt() } else { 0.0 };
            println!(
                "norm_mish {name}: mean diff {mean:.3e}, sd {sd:.3e}, mean |x| {scale:.3e}, t = {t:.1}"
            );
        }
    }
    // Each kernel alone on the checkpoint's encoder and a replay batch's observations.
    {
        let (agent, replay) = make(FusedKernels::Off);
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let t = &cfg.td3;
        let host = replay.sample(t.batch_size, t.n_step, t.gamma, &mut rng).unwrap();
        let batch = host.to_device(Device::Cpu, dims.obs_dim, dims.action_dim);
        let obs = batch.obs.select(1, 0);
        let enc = agent.encoder();
        let mlp = enc.mlp.as_ref().unwrap();
        let x_off = tch::no_grad(|| mlp.forward(&obs));
        let x_on = tch::no_grad(|| iqrl_common::fused::scope(true, || mlp.forward(&obs)));
        let rel = |a: &Tensor, b: &Tensor| {
            ((a - b).abs().max().double_value(&[]), b.abs().max().double_value(&[]))
        };
        println!(
            "encoder MLP output, kernel vs composed: max |diff|, max |x| = {:?}",
            rel(&x_on, &x_off)
        );
        let fsq = enc.fsq.as_ref().unwrap();
        let q_off = fsq.quantize(&x_off);
        let q_on = iqrl_common::fused::scope(true, || fsq.quantize(&x_off));
        let flips = i64::try_from(q_on.ne_tensor(&q_off).sum(tch::Kind::Int64)).unwrap();
        println!(
            "FSQ codes of the same input, kernel vs composed: {flips} of {} differ",
            x_off.numel()
        );
        let q_mlp = fsq.quantize(&x_on);
        let flips = i64::try_from(q_mlp.ne_tensor(&q_off).sum(tch::Kind::Int64)).unwrap();
        println!(
            "FSQ codes (composed) of the kernel-MLP output vs of the composed one: {flips} differ"
        );
        let g = Tensor::randn_like(&x_off);
        let grad = |on: bool| {
            let leaf = x_off.copy().set_requires_grad(true);
            let y = iqrl_common::fused::scope(on, || fsq.quantize(&leaf));
            (&y * &g).sum(tch::Kind::Float).backward();
            leaf.grad()
        };
        println!(
            "FSQ straight-through gradient, kernel vs composed: {:?}",
            rel(&grad(true), &grad(false))
        );
        let grad_mlp = |on: bool| {
            let mut vs_grads = Vec::new();
            let y = iqrl_common::fused::scope(on, || mlp.forward(&obs));
            (&y * &g).sum(tch::Kind::Float).backward();
            for (_, vs) in agent.stores().iter().take(1) {
                let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
                v.sort_by(|a, b| a.0.cmp(&b.0));
                for (n, t) in v {
                    if n.starts_with("encoder") {
                        vs_grads.push((n, t.grad().copy()));
                        let _ = t.grad().zero_();
                    }
                }
            }
            vs_grads
        };
        let (a, c) = (grad_mlp(true), grad_mlp(false));
        for ((n, x), (_, y)) in a.iter().zip(&c) {
            println!("  encoder MLP grad {n}: {:?}", rel(x, y));
        }
    }
    for b in 0..batches {
        let (mut off, replay) = make(FusedKernels::Off);
        let (mut on, _) = make(FusedKernels::On);
        let (mut alt, _) = make(FusedKernels::Off);
        // The control: the composed ops from weights perturbed by 1e-7 relative (float
        // rounding's size): how far two updates carry a difference of that size.
        tch::no_grad(|| {
            for (_, vs) in alt.stores() {
                for (_, mut t) in vs.variables() {
                    let noise = Tensor::randn_like(&t) * 1e-7 + 1.0;
                    t.copy_(&(&t * noise));
                }
            }
        });
        let snap = |a: &Agent| -> Vec<Vec<(String, Tensor)>> {
            a.stores()
                .iter()
                .map(|(_, vs)| vs.variables().into_iter().map(|(n, t)| (n, t.copy())).collect())
                .collect()
        };
        let (before, before_on, before_alt) = (snap(&off), snap(&on), snap(&alt));
        let mut rng = ChaCha8Rng::seed_from_u64(b);
        let t = &cfg.td3;
        let host = replay.sample(t.batch_size, t.n_step, t.gamma, &mut rng).unwrap();
        let batch = host.to_device(Device::Cpu, dims.obs_dim, dims.action_dim);
        // Two updates, so that the second has an actor step (every second update).
        for u in 0..2 {
            tch::manual_seed(1000 + b as i64 * 10 + u);
            let x = off.update_on(&batch).values();
            tch::manual_seed(1000 + b as i64 * 10 + u);
            let y = on.update_on(&batch).values();
            tch::manual_seed(1000 + b as i64 * 10 + u);
            let _ = alt.update_on(&batch);
            for ((n, x), (_, y)) in x.iter().zip(&y) {
                if (x - y).abs() > 1e-4 * (1.0 + x.abs()) {
                    println!("batch {b} update {u}: {n} composed {x} kernels {y}");
                }
            }
        }
        for (label, other, start) in
            [("kernels", &on, &before_on), ("1e-7 perturbed", &alt, &before_alt)]
        {
            let mut worst: Vec<(f64, String)> = Vec::new();
            let mut total = (0.0, 0.0);
            for (i, ((role, a), (_, k))) in off.stores().into_iter().zip(other.stores()).enumerate()
            {
                let k = k.variables();
                let k0: std::collections::HashMap<&String, &Tensor> =
                    start[i].iter().map(|(n, t)| (n, t)).collect();
                for (n, w0) in &before[i] {
                    let a = &a.variables()[n];
                    let step = (a - w0).norm().double_value(&[]);
                    let gap = ((a - w0) - (&k[n] - k0[n])).norm().double_value(&[]);
                    total.0 += gap * gap;
                    total.1 += step * step;
                    if step > 0.0 {
                        worst.push((gap / step, format!("{role}.{n} (step {step:.3e})")));
                    }
                }
            }
            worst.sort_by(|x, y| y.0.partial_cmp(&x.0).unwrap());
            let all = (total.0 / total.1).sqrt();
            println!("batch {b}, {label} against composed: all weights {all:.3e}; largest:");
            for (r, n) in worst.iter().take(4) {
                println!("  {r:.3e}  {n}");
            }
        }
    }
}
