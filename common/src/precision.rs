//! Mixed precision (`system.precision`): the linear layers' products and their backward
//! in bfloat16, everything else in float32.
//!
//! What runs in bf16 is exactly the matrix products of the linear layers
//! ([`linear`], [`baddbmm`]): their inputs, weights and biases are cast to bf16 for the
//! product and the result is cast back, so the backward of the product runs in bf16 too
//! and the gradients reach the float32 master weights through the casts. (A hidden
//! layer's product is not cast back on CPU: [`linear_native`] hands the bf16 result to
//! [`crate::fused::norm_mish`], which reads it and writes its bf16 output in float32
//! arithmetic, the same values without the casts.) The master
//! weights, the optimisers' moments, LayerNorm (its statistics are computed in float32),
//! FSQ's rounding, the losses, the TD targets and the Polyak/EMA steps
//! stay float32: FSQ rounds to a grid of at most 8 levels per channel, and the small
//! Polyak steps (tau = 0.005) would vanish below bf16's 8-bit mantissa.
//!
//! The compute kind is a per-thread setting like PyTorch's autocast: [`scope`] sets it
//! for a closure (the agent wraps its update, the actors their inference), and the
//! layers read it. Code outside a scope computes in float32.
//!
//! [`resolve`] turns the configured [`Precision`] into a [`Compute`] for a device: `auto`
//! picks bf16 only where the hardware has fast bf16 matrix units, which a short probe of
//! one matrix product in each kind decides (CPU: only with `amx_bf16` or `avx512_bf16`
//! in `/proc/cpuinfo`; without them libtorch emulates bf16 products, tens of times
//! slower than float32).

use std::cell::Cell;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// `system.precision`: what the linear layers compute in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// Everything in float32.
    #[default]
    Fp32,
    /// Linear layers (forward and backward) in bfloat16, the rest in float32.
    Bf16,
    /// bf16 where the device has fast bf16 products (probed at start-up), else fp32.
    Auto,
}

/// What the linear layers of the current thread compute in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compute {
    /// float32 products.
    Fp32,
    /// bfloat16 products, float32 results.
    Bf16,
}

impl Compute {
    /// `"fp32"` or `"bf16"`, as the config spells it.
    pub fn name(self) -> &'static str {
        match self {
            Compute::Fp32 => "fp32",
            Compute::Bf16 => "bf16",
        }
    }
}

thread_local! {
    static COMPUTE: Cell<Compute> = const { Cell::new(Compute::Fp32) };
}

/// Runs `f` with the linear layers of this thread computing in `c`; the previous setting
/// is restored afterwards (also when `f` panics).
pub fn scope<T>(c: Compute, f: impl FnOnce() -> T) -> T {
    set_within(&COMPUTE, c, f)
}

/// Runs `f` with the thread-local `key` set to `v`, restoring the previous value
/// afterwards (also when `f` panics): the mechanism of [`scope`] and of
/// [`crate::fused::scope`].
pub(crate) fn set_within<V: Copy + 'static, T>(
    key: &'static std::thread::LocalKey<Cell<V>>,
    v: V,
    f: impl FnOnce() -> T,
) -> T {
    struct Restore<V: Copy + 'static>(&'static std::thread::LocalKey<Cell<V>>, V);
    impl<V: Copy + 'static> Drop for Restore<V> {
        fn drop(&mut self) {
            self.0.with(|k| k.set(self.1));
        }
    }
    let _restore = Restore(key, key.with(|k| k.replace(v)));
    f()
}

/// The current thread's compute kind.
pub fn current() -> Compute {
    COMPUTE.with(|k| k.get())
}

/// `x W^T + b` in the current compute kind, float32 out. `[.., in] -> [.., out]`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
    linear_native(x, weight, bias).to_kind(Kind::Float)
}

/// [`linear`] with the result left in the compute kind (bf16 under bf16), for a
/// consumer that reads bf16 itself: [`crate::fused::norm_mish`], which saves the two
/// casts per layer and direction that a float32 result costs.
pub fn linear_native(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
    match current() {
        Compute::Fp32 => x.linear(weight, bias),
        Compute::Bf16 => {
            let b = bias.map(|b| b.to_kind(Kind::BFloat16));
            x.to_kind(Kind::BFloat16).linear(&weight.to_kind(Kind::BFloat16), b.as_ref())
        }
    }
}

/// `bias + x @ weight` batched over the leading dimension, in the current compute kind,
/// float32 out. `[E, 1, out], [E, B, in], [E, in, out] -> [E, B, out]`.
pub fn baddbmm(bias: &Tensor, x: &Tensor, weight: &Tensor) -> Tensor {
    baddbmm_native(bias, x, weight).to_kind(Kind::Float)
}

/// [`baddbmm`] with the result left in the compute kind (see [`linear_native`]).
pub fn baddbmm_native(bias: &Tensor, x: &Tensor, weight: &Tensor) -> Tensor {
    match current() {
        Compute::Fp32 => bias.baddbmm(x, weight, 1.0, 1.0),
        Compute::Bf16 => {
            let bf = |t: &Tensor| t.to_kind(Kind::BFloat16);
            bf(bias).baddbmm(&bf(x), &bf(weight), 1.0, 1.0)
        }
    }
}

/// The compute kind `p` means on `device`, and why (for the log).
pub fn resolve(p: Precision, device: Device) -> (Compute, String) {
    match p {
        Precision::Fp32 => (Compute::Fp32, "system.precision = fp32".into()),
        Precision::Bf16 => (Compute::Bf16, "system.precision = bf16".into()),
        Precision::Auto => {
            if device == Device::Cpu {
                let flags = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
                if !cpu_has_bf16_units(&flags) {
                    return (
                        Compute::Fp32,
                        "auto: the CPU has neither amx_bf16 nor avx512_bf16 (bf16 products \
                         would be emulated)"
                            .into(),
                    );
                }
            }
            let (fp32, bf16) = probe(device);
            let c = if bf16 * 1.5 <= fp32 { Compute::Bf16 } else { Compute::Fp32 };
            let why = format!(
                "auto: a probe product took {:.2} ms in fp32 and {:.2} ms in bf16 on {device:?} \
                 (bf16 needs to be 1.5x faster)",
                fp32 * 1e3,
                bf16 * 1e3
            );
            (c, why)
        }
    }
}

/// Whether a `/proc/cpuinfo` text names a CPU flag of native bf16 matrix arithmetic.
pub fn cpu_has_bf16_units(cpuinfo: &str) -> bool {
    cpuinfo
        .lines()
        .filter(|l| l.starts_with("flags"))
        .any(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
}

/// Seconds of one square matrix product in float32 and in bf16 (best of 3 after one
/// warm-up each): 512 on the CPU, 4096 on a GPU.
fn probe(device: Device) -> (f64, f64) {
    let n = if device == Device::Cpu { 512 } else { 4096 };
    let time = |kind: Kind| {
        let a = Tensor::randn([n, n], (kind, device));
        let b = Tensor::randn([n, n], (kind, device));
        let mut best = f64::INFINITY;
        for i in 0..4 {
            let t = Instant::now();
            // Reading one element waits for the device.
            let _ = f64::try_from(a.matmul(&b).sum(Kind::Float));
            if i > 0 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        best
    };
    (time(Kind::Float), time(Kind::BFloat16))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scope_sets_and_restores_even_on_panic() {
        assert_eq!(current(), Compute::Fp32);
        scope(Compute::Bf16, || {
            assert_eq!(current(), Compute::Bf16);
            scope(Compute::Fp32, || assert_eq!(current(), Compute::Fp32));
            assert_eq!(current(), Compute::Bf16);
        });
        assert_eq!(current(), Compute::Fp32);
        let r = std::panic::catch_unwind(|| scope(Compute::Bf16, || panic!("inside")));
        assert!(r.is_err());
        assert_eq!(current(), Compute::Fp32);
        // Per thread: another thread starts at fp32 whatever this one has.
        scope(Compute::Bf16, || {
            let other = std::thread::spawn(current).join().unwrap();
            assert_eq!(other, Compute::Fp32);
        });
    }

    #[test]
    fn cpu_flags_are_read_from_the_flags_lines_only() {
        assert!(cpu_has_bf16_units(
            "processor : 0\nflags : fpu sse avx512f avx512_bf16 amx_tile\n"
        ));
        assert!(cpu_has_bf16_units("flags\t\t: fpu amx_bf16\n"));
        assert!(!cpu_has_bf16_units("flags : fpu sse avx2 avx512f\n"));
        // A flag named elsewhere (a bug list, a model name) does not count.
        assert!(!cpu_has_bf16_units("bugs : avx512_bf16\nflags : fpu avx2\n"));
        assert!(!cpu_has_bf16_units(""));
    }

    #[test]
    fn auto_on_this_cpu_follows_its_flags() {
        let flags = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let (c, why) = resolve(Precision::Auto, Device::Cpu);
        if !cpu_has_bf16_units(&flags) {
            assert_eq!(c, Compute::Fp32, "{why}");
            assert!(why.contains("amx_bf16"), "{why}");
        } else {
            assert!(why.contains("probe"), "{why}");
        }
        assert_eq!(resolve(Precision::Bf16, Device::Cpu).0, Compute::Bf16);
        assert_eq!(resolve(Precision::Fp32, Device::Cpu).0, Compute::Fp32);
    }

    #[test]
    fn bf16_products_are_close_and_give_float32_gradients() {
        tch::manual_seed(0);
        let opts = (Kind::Float, Device::Cpu);
        let x = Tensor::randn([64, 48], opts).set_requires_grad(true);
        let w = (Tensor::randn([32, 48], opts) * 0.1).set_requires_grad(true);
        let b = Tensor::randn([32], opts).set_requires_grad(true);
        let exact = linear(&x, &w, Some(&b));
        let (gx, gw) = {
            exact.square().sum(Kind::Float).backward();
            (x.grad().copy(), w.grad().copy())
        };
        let _ = x.grad().zero_();
        let _ = w.grad().zero_();
        let half = scope(Compute::Bf16, || linear(&x, &w, Some(&b)));
        assert_eq!(half.kind(), Kind::Float);
        half.square().sum(Kind::Float).backward();
        assert_eq!(w.grad().kind(), Kind::Float);
        let rel = |a: &Tensor, e: &Tensor| {
            f64::try_from((a - e).norm()).unwrap() / f64::try_from(e.norm()).unwrap()
        };
        // bf16 keeps 8 bits of mantissa: about 3 significant digits.
        assert!(rel(&half, &exact) < 1e-2, "{}", rel(&half, &exact));
        assert!(rel(&w.grad(), &gw) < 2e-2, "{}", rel(&w.grad(), &gw));
        assert!(rel(&x.grad(), &gx) < 2e-2, "{}", rel(&x.grad(), &gx));
        // And it really is rounded: not bit-equal to the float32 product.
        assert!(rel(&half, &exact) > 0.0);

        let e = Tensor::randn([2, 1, 8], opts);
        let xb = Tensor::randn([2, 16, 12], opts);
        let wb = Tensor::randn([2, 12, 8], opts);
        let full = baddbmm(&e, &xb, &wb);
        let low = scope(Compute::Bf16, || baddbmm(&e, &xb, &wb));
        assert_eq!(low.kind(), Kind::Float);
        assert!(rel(&low, &full) < 1e-2 && rel(&low, &full) > 0.0, "{}", rel(&low, &full));
    }
}
