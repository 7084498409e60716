use iqrl_common::config::Config;
use iqrl_learner::agent::{replay_window, Agent, AgentDims};
use iqrl_learner::replay::ReplayBuffer;
use rand::{Rng, SeedableRng};
use std::time::Instant;
use tch::{Device, Kind, Tensor, nn::Module};

#[test]
#[ignore]
fn profile() {
    let cfg = Config::resolve(Some("walker-walk"), None, &[]).unwrap();
    let (obs, act) = (24, 6);
    let dims = AgentDims { obs_dim: obs, action_dim: act, action_low: vec![-1.0; act], action_high: vec![1.0; act] };
    let mut agent = Agent::new(&cfg, &dims, Device::Cpu).unwrap();
    let mut r = ReplayBuffer::new(100_000, obs, act, replay_window(&cfg));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for _ in 0..20 {
        let o: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        r.begin_episode(0, &o).unwrap();
        for t in 0..500 {
            let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
            let o: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
            r.push(0, &a, 0.5, &o, false, t == 499).unwrap();
        }
    }
    let t = Instant::now();
    for _ in 0..20 { let _ = agent.sample(&r).unwrap(); }
    println!("sample {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 20.0);
    let b = agent.sample(&r).unwrap();
    for _ in 0..2 { agent.update_on(&b); }
    let t = Instant::now();
    for _ in 0..5 { let s = agent.update_on(&b); let _ = f64::try_from(&s.critic_loss); }
    println!("update {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    for _ in 0..5 { let (l, _) = agent.representation_loss(&b, false).unwrap(); let _ = f64::try_from(&l); }
    println!("rep fwd {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    for _ in 0..5 { let (l, _) = agent.representation_loss(&b, false).unwrap(); l.backward(); }
    println!("rep fwd+bwd {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let enc = agent.encoder();
    let o = Tensor::randn([1536, 24], (Kind::Float, Device::Cpu));
    let t = Instant::now();
    for _ in 0..5 { let _ = tch::no_grad(|| enc.forward(&o)); }
    println!("encoder 1536 rows {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let m = enc.mlp.as_ref().unwrap();
    let t = Instant::now();
    for _ in 0..5 { let _ = tch::no_grad(|| m.forward(&o)); }
    println!("encoder mlp only {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let zz = Tensor::randn([1536, 1024], (Kind::Float, Device::Cpu));
    let t = Instant::now();
    for _ in 0..5 { let _ = tch::no_grad(|| enc.quantize(&zz)); }
    println!("fsq 1536x1024 {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    for _ in 0..5 { let _ = zz.tanh(); }
    println!("tanh 1536x1024 {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    for _ in 0..5 { let _ = zz.round(); }
    println!("round 1536x1024 {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let x = Tensor::randn([1280, 1030], (Kind::Float, Device::Cpu));
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let l = tch::nn::linear(vs.root(), 1030, 512, Default::default());
    let t = Instant::now();
    for _ in 0..5 { let _ = l.forward(&x); }
    println!("linear 1280x1030x512 {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    for _ in 0..5 { let _ = x.matmul(&Tensor::randn([1030, 512], (Kind::Float, Device::Cpu))); }
    println!("matmul {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let h = Tensor::randn([1280, 512], (Kind::Float, Device::Cpu));
    let t = Instant::now();
    for _ in 0..5 { let _ = h.mish(); }
    println!("mish {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
    let t = Instant::now();
    let none: Option<&Tensor> = None;
    for _ in 0..5 { let _ = h.layer_norm([512], none, none, 1e-5, true); }
    println!("ln {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 5.0);
}
