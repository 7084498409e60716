//! The device copy of the replay (`system.replay_sampling = "device"`): the host sampler
//! is its oracle. At the same window starts the device builds the same batch (windows
//! cut at episode ends, n-step target parts) while streams interleave, episodes end
//! both ways, the ring overwrites and the copy syncs only what changed; its starts are
//! uniform over the slots that can start a window; a buffer read back from a file is
//! copied whole. An agent's update sampled on the device equals its update on the host
//! batch at the same starts, and as CUDA graphs (sampling captured) equals the eager
//! update. On CPU the tensor ops run on the CPU device; the same checks on CUDA (and the
//! CUDA graphs) are ignored tests, run where a GPU is (`--include-ignored`, bench/gpu.sh).

mod support;

use iqrl_common::config::{Config, ReplaySampling};
use iqrl_learner::agent::Agent;
use iqrl_learner::replay::{Batch, DeviceReplay, HostBatch, ReplayBuffer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

const OBS: usize = 3;
const ACT: usize = 2;
const GAMMA: f64 = 0.9;

/// Pushes `steps` transitions over 3 interleaved streams with random episode lengths
/// (2..12), ending by termination or truncation, and now and then abandoning an open
/// episode (a new `begin_episode` on the same stream).
struct Feeder {
    rng: ChaCha8Rng,
    open: [Option<usize>; 3],
    next_value: f32,
}

impl Feeder {
    fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed), open: [None; 3], next_value: 0.0 }
    }

    fn obs(&mut self) -> Vec<f32> {
        self.next_value += 1.0;
        (0..OBS).map(|i| self.next_value + i as f32 / 10.0).collect()
    }

    fn feed(&mut self, r: &mut ReplayBuffer, steps: usize) {
        for _ in 0..steps {
            let s = self.rng.random_range(0..3usize);
            if self.open[s].is_none() || self.rng.random_bool(0.01) {
                let o = self.obs();
                r.begin_episode(s as u64, &o).unwrap();
                self.open[s] = Some(self.rng.random_range(2..12));
            }
            let left = self.open[s].as_mut().unwrap();
            *left -= 1;
            let ends = *left == 0;
            let terminated = ends && self.rng.random_bool(0.5);
            let a: Vec<f32> = (0..ACT).map(|_| self.rng.random_range(-1.0..1.0)).collect();
            let reward = self.rng.random_range(0.0..1.0);
            let o = self.obs();
            r.push(s as u64, &a, reward, &o, terminated, ends && !terminated).unwrap();
            if ends {
                self.open[s] = None;
            }
        }
    }
}

/// Window starts from the device as host slot numbers.
fn slots_of(starts: &Tensor) -> Vec<usize> {
    to_vec::<i64>(starts).into_iter().map(|s| s as usize).collect()
}

fn to_vec<T: tch::kind::Element>(t: &Tensor) -> Vec<T> {
    let t = t.to_device(Device::Cpu).contiguous().view([-1]);
    let mut v = vec![T::ZERO; t.numel()];
    t.copy_data(&mut v, t.numel());
    v
}

/// Every field of the device batch equals the host batch (n-step parts to 1e-5: the
/// host sums in f64).
fn assert_same(host: &HostBatch, dev: &Batch, at: &str) {
    let exact = [
        ("obs", &host.obs, &dev.obs),
        ("action", &host.action, &dev.action),
        ("reward", &host.reward, &dev.reward),
        ("valid", &host.valid, &dev.valid),
    ];
    for (name, h, d) in exact {
        assert_eq!(h, &to_vec::<f32>(d), "{at}: {name} differs");
    }
    assert_eq!(host.bootstrap_index, to_vec::<i64>(&dev.bootstrap_index), "{at}: bootstrap index");
    for (name, h, d) in [
        ("nstep_return", &host.nstep_return, &dev.nstep_return),
        ("bootstrap_discount", &host.bootstrap_discount, &dev.bootstrap_discount),
    ] {
        for (i, (x, y)) in h.iter().zip(to_vec::<f32>(d)).enumerate() {
            assert!((x - y).abs() <= 1e-5, "{at}: {name}[{i}] host {x} vs device {y}");
        }
    }
}

#[test]
fn device_batches_equal_host_batches_at_the_same_starts_on_cpu() {
    batches_equal_host_batches(Device::Cpu);
}

#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn device_batches_equal_host_batches_at_the_same_starts_on_cuda() {
    batches_equal_host_batches(support::cuda_device());
}

fn batches_equal_host_batches(device: Device) {
    let _guard = support::lock();
    tch::manual_seed(3);
    // Window 4 with 3-step targets: ends inside and after the n-step part. The ring
    // of 300 slots wraps many times over 3000 transitions.
    let mut r = ReplayBuffer::new(300, OBS, ACT, 4);
    let mut feeder = Feeder::new(9);
    feeder.feed(&mut r, 40);
    let mut d = DeviceReplay::new(&r, GAMMA, device);
    for round in 0..60 {
        d.sync(&mut r).unwrap();
        assert_eq!(d.sampleable(), r.sampleable(), "round {round}");
        let starts = d.draw_starts(64);
        let at = slots_of(&starts);
        // The host refuses a start that cannot begin a window.
        let host = r.sample_at(&at, 3, GAMMA).unwrap();
        assert_same(&host, &d.sample_at(&starts, 3), &format!("{device:?} round {round}"));
        // Between syncs: from one transition (UTD 1) to more than the ring holds.
        feeder.feed(&mut r, [1, 7, 50, 400][round % 4]);
    }
    assert!(d.sample(8, 3).is_ok());
}

#[test]
fn device_starts_are_uniform_over_the_ready_slots() {
    let _guard = support::lock();
    let mut r = ReplayBuffer::new(1000, OBS, ACT, 4);
    Feeder::new(4).feed(&mut r, 120);
    let ready: Vec<usize> = (0..r.capacity()).filter(|&s| r.is_ready(s)).collect();
    assert!(ready.len() > 40, "{} ready slots", ready.len());
    let mut d = DeviceReplay::new(&r, GAMMA, Device::Cpu);
    d.sync(&mut r).unwrap();
    tch::manual_seed(5);
    let draws = 400 * ready.len();
    let mut count = vec![0usize; r.capacity()];
    for _ in 0..draws / 1000 {
        for s in to_vec::<i64>(&d.draw_starts(1000)) {
            count[s as usize] += 1;
        }
    }
    let drawn: usize = count.iter().sum();
    assert!(ready.iter().map(|&s| count[s]).sum::<usize>() == drawn, "a start was not ready");
    // Pearson's chi-square over the ready slots, k - 1 degrees of freedom: its mean is
    // k - 1 and its sd sqrt(2 (k - 1)); a bias of a few percent per slot fails by far.
    let expected = drawn as f64 / ready.len() as f64;
    let chi2: f64 = ready.iter().map(|&s| (count[s] as f64 - expected).powi(2) / expected).sum();
    let k = ready.len() as f64 - 1.0;
    assert!(chi2 < k + 6.0 * (2.0 * k).sqrt(), "chi-square {chi2:.1} with {k} degrees of freedom");
}

#[test]
fn a_buffer_read_back_from_a_file_is_copied_whole() {
    let _guard = support::lock();
    let mut r = ReplayBuffer::new(500, OBS, ACT, 4);
    let mut feeder = Feeder::new(2);
    feeder.feed(&mut r, 300);
    let mut d = DeviceReplay::new(&r, GAMMA, Device::Cpu);
    d.sync(&mut r).unwrap();
    // As a resumed learner does: the checkpoint's replay replaces the live one.
    let mut bytes = Vec::new();
    r.write_to(&mut bytes).unwrap();
    feeder.feed(&mut r, 200);
    let mut restored = ReplayBuffer::read_from(&mut bytes.as_slice()).unwrap();
    Feeder::new(8).feed(&mut restored, 30);
    assert!(d.fits(&restored, GAMMA));
    d.sync(&mut restored).unwrap();
    tch::manual_seed(1);
    assert_exact(&restored, &d, "restored");
    // A buffer of another shape is refused by name, not sampled wrong.
    let mut other = ReplayBuffer::new(400, OBS, ACT, 4);
    Feeder::new(1).feed(&mut other, 20);
    let e = d.sync(&mut other).unwrap_err().to_string();
    assert!(e.contains("capacity 500") && e.contains("400"), "{e}");
}

/// One synthetic transition per stream 0 and 1 of [`support::replay`]'s episodes (what
/// actors stream in between two updates at UTD 1), the same for the same `seed`.
fn ingest(r: &mut ReplayBuffer, seed: u64) {
    let d = support::dims();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let s = 10 + seed % 2;
    r.begin_episode(s, &v(d.obs_dim)).unwrap();
    r.push(s, &v(d.action_dim), 0.5, &v(d.obs_dim), seed.is_multiple_of(3), seed % 3 == 1).unwrap();
}

fn assert_close(a: &[(&str, f64)], b: &[(&str, f64)], tol: f64, what: &str) {
    for ((name, x), (_, y)) in a.iter().zip(b) {
        if x.is_nan() && y.is_nan() {
            continue;
        }
        let tol = tol * (1.0 + x.abs().max(y.abs()));
        assert!((x - y).abs() <= tol, "{what}: {name} {x} vs {y}");
    }
}

fn device_cfg(device: Device) -> Config {
    let mut cfg = support::small_cfg();
    cfg.td3.n_step = 3;
    cfg.system.replay_sampling = ReplaySampling::Device;
    cfg.system.device = if device == Device::Cpu { "cpu".into() } else { "cuda".into() };
    cfg
}

#[test]
fn device_sampled_update_equals_the_update_on_the_host_batch_at_the_same_starts_on_cpu() {
    sampled_update_equals_host_batch_update(Device::Cpu);
}

#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn device_sampled_update_equals_the_update_on_the_host_batch_at_the_same_starts_on_cuda() {
    sampled_update_equals_host_batch_update(support::cuda_device());
}

fn sampled_update_equals_host_batch_update(device: Device) {
    let _guard = support::lock();
    let cfg = device_cfg(device);
    let mut host_cfg = cfg.clone();
    host_cfg.system.replay_sampling = ReplaySampling::Host;
    let mut sampled = Agent::new(&cfg, &support::dims(), device).unwrap();
    let mut oracle = Agent::new(&host_cfg, &support::dims(), device).unwrap();
    assert!(sampled.samples_on_device() && !oracle.samples_on_device());
    let mut r = support::replay(&cfg);
    let mut r_oracle = r.clone();
    let mut starts_of = DeviceReplay::new(&r_oracle, cfg.td3.gamma, device);
    for step in 0..4u64 {
        ingest(&mut r, step);
        ingest(&mut r_oracle, step);
        tch::manual_seed(70 + step as i64);
        let a = sampled.update(&mut r).unwrap().values();
        // The same draw from the same generator state, then the host's batch there.
        tch::manual_seed(70 + step as i64);
        starts_of.sync(&mut r_oracle).unwrap();
        let starts = starts_of.draw_starts(cfg.td3.batch_size);
        let at = slots_of(&starts);
        let host = r_oracle.sample_at(&at, cfg.td3.n_step, cfg.td3.gamma).unwrap();
        let b = oracle.update_on(&host.to_device(device, 7, 3)).values();
        assert_close(&a, &b, 1e-5, &format!("{device:?} update {step}"));
    }
}

/// On a GPU: updates replayed from CUDA graphs that sample inside the graph equal eager
/// device-sampled updates from the same generator state (the graph's draws take the
/// generator's offsets in the same order as eager ones).
#[test]
#[ignore = "needs a CUDA device; bench/gpu.sh runs it (--include-ignored)"]
fn graphed_device_sampling_equals_eager_on_cuda() {
    let device = support::cuda_device();
    let _guard = support::lock();
    let mut cfg = device_cfg(device);
    cfg.system.cuda_graphs = true;
    cfg.system.replay_sampling = ReplaySampling::Auto;
    let mut eager_cfg = cfg.clone();
    eager_cfg.system.cuda_graphs = false;
    eager_cfg.system.replay_sampling = ReplaySampling::Device;
    let mut graphed = Agent::new(&cfg, &support::dims(), device).unwrap();
    let mut eager = Agent::new(&eager_cfg, &support::dims(), device).unwrap();
    assert!(graphed.uses_cuda_graphs() && graphed.samples_on_device());
    let (mut r, mut r_eager) = (support::replay(&cfg), support::replay(&cfg));
    for step in 0..10u64 {
        ingest(&mut r, step);
        ingest(&mut r_eager, step);
        let state = iqrl_learner::torch_ext::rng_state(device).unwrap();
        let a = graphed.update(&mut r).unwrap().values();
        iqrl_learner::torch_ext::set_rng_state(device, &state).unwrap();
        let b = eager.update(&mut r_eager).unwrap().values();
        assert_close(&a, &b, 1e-4, &format!("update {step} (graphed vs eager)"));
    }
    assert_eq!(graphed.updates(), 10);
}

/// Samples of `d` at fresh starts equal the host's windows there.
fn assert_exact(r: &ReplayBuffer, d: &DeviceReplay, at: &str) {
    let starts = d.draw_starts(128);
    let slots = slots_of(&starts);
    assert_same(&r.sample_at(&slots, 2, GAMMA).unwrap(), &d.sample_at(&starts, 2), at);
}

#[test]
fn two_copies_of_one_buffer_both_stay_exact() {
    let _guard = support::lock();
    let mut r = ReplayBuffer::new(400, OBS, ACT, 4);
    let mut feeder = Feeder::new(6);
    feeder.feed(&mut r, 100);
    let (mut a, mut b) =
        (DeviceReplay::new(&r, GAMMA, Device::Cpu), DeviceReplay::new(&r, GAMMA, Device::Cpu));
    tch::manual_seed(2);
    for round in 0..6 {
        // Each copy syncs after changes the other one took from the log.
        feeder.feed(&mut r, 5);
        a.sync(&mut r).unwrap();
        assert_exact(&r, &a, &format!("copy a, round {round}"));
        feeder.feed(&mut r, 5);
        b.sync(&mut r).unwrap();
        assert_exact(&r, &b, &format!("copy b, round {round}"));
    }
}
