//! LayerNorm -> affine -> Mish, the block every hidden layer ends with, as one CPU kernel.
//!
//! Composed from ATen ops the block is four kernels forward (layer_norm, mul, add, mish)
//! and about seven backward, each a pass over the layer's activations and an OpenMP
//! region, and Mish evaluates exp, log1p and tanh. After the bf16 products those passes
//! are most of an update on CPU (BENCHMARKS.md, "Mixed precision on a CPU with bf16
//! units"). [`norm_mish`] runs the block as one pass each way, with Mish and its
//! derivative from a single exp (`common/csrc/norm_mish.cpp`, compiled by `build.rs` for
//! x86-64-v4, v3 and the baseline, picked at load time). It is used for CPU tensors with
//! `h` in float32 or bf16 and the affine in float32; everything else (CUDA, other kinds)
//! takes [`norm_mish_composed`], which is also the reference the tests compare it with.
//! A bf16 `h` (a linear layer's bf16 product under `system.precision = "bf16"`) gives a
//! bf16 output, ready for the next product: the kernel reads and writes bf16 and computes
//! in float32, which is what the composed path computes between its two casts.
//!
//! Whether the kernels run is `system.fused_kernels` ([`FusedKernels`]), a per-thread
//! setting like [`crate::precision::scope`]: [`scope`] turns them on for a closure (the
//! learner's update), and code outside a scope takes the composed ops. The FSQ kernel
//! ([`crate::fsq::Fsq::quantize`]) follows the same setting. The default, `off`, takes
//! the composed ops in either precision (the path that produced the float32 learning
//! figures, and the one without the mid-run lag of BENCHMARKS.md, "The kernels behind a
//! switch"); `auto` runs them under bf16 only, `on` always.

use std::cell::Cell;
use std::ffi::{c_char, CStr};

use serde::{Deserialize, Serialize};

use tch::{Device, Kind, Tensor};

unsafe extern "C" {
    fn iqrl_norm_mish(
        h: *const torch_sys::C_tensor,
        w: *const torch_sys::C_tensor,
        b: *const torch_sys::C_tensor,
        eps: f64,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut torch_sys::C_tensor;
}

/// `system.fused_kernels`: whether the CPU kernels (this module's LayerNorm/Mish block
/// and FSQ's kernel) replace the composed ATen ops in the learner's update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FusedKernels {
    /// On when the update computes in bf16, off in float32.
    Auto,
    /// Always (on CPU tensors of the kinds they take).
    On,
    /// Never: the composed ATen ops. The default, because walker-walk runs with the
    /// kernels have learned more slowly in the middle of the budget than runs without
    /// them, in either precision, for a cause not yet found (BENCHMARKS.md, "The kernels
    /// behind a switch").
    #[default]
    Off,
}

impl FusedKernels {
    /// Whether the kernels run for an update whose linear layers compute in `c`.
    pub fn resolve(self, c: crate::precision::Compute) -> bool {
        match self {
            FusedKernels::Auto => c == crate::precision::Compute::Bf16,
            FusedKernels::On => true,
            FusedKernels::Off => false,
        }
    }
}

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with the kernels of this thread on or off; the previous setting is restored
/// afterwards (also when `f` panics).
pub fn scope<T>(on: bool, f: impl FnOnce() -> T) -> T {
    crate::precision::set_within(&ENABLED, on, f)
}

/// Runs `f` with this thread's linear layers computing in `c` and the kernels `on` or
/// off: the setting every update and every acting policy runs under.
pub fn compute_scope<T>(c: crate::precision::Compute, on: bool, f: impl FnOnce() -> T) -> T {
    scope(on, || crate::precision::scope(c, f))
}

/// Whether the kernels are on for the current thread.
pub fn enabled() -> bool {
    ENABLED.with(|k| k.get())
}

/// `mish(layer_norm(h) * w + b)` over the last dimension `C`. `h [.., C]`; `w` and `b`
/// either `[C]` (one affine for every row) or `[G, 1, C]` with `h [G, .., C]` (each
/// slice of the leading dimension its own affine: ensemble members, seeds).
/// Differentiable in `h`, `w` and `b`. The output has `h`'s kind on the fused path
/// (float32 or bf16, inside a [`scope`] that turns the kernels on), float32 on the
/// composed one.
pub fn norm_mish(h: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
    if !enabled() {
        return norm_mish_composed(&h.to_kind(Kind::Float), w, b, eps);
    }
    let cpu = [h, w, b].iter().all(|t| t.device() == Device::Cpu);
    let kinds = matches!(h.kind(), Kind::Float | Kind::BFloat16)
        && w.kind() == Kind::Float
        && b.kind() == Kind::Float;
    if !(cpu && kinds) {
        return norm_mish_composed(&h.to_kind(Kind::Float), w, b, eps);
    }
    let mut err = [0 as c_char; 512];
    // SAFETY: the three pointers are live tensors borrowed for the call; the kernel
    // returns a new heap tensor that `from_ptr` takes ownership of, or null with a
    // NUL-terminated message in `err`.
    unsafe {
        let out =
            iqrl_norm_mish(h.as_ptr(), w.as_ptr(), b.as_ptr(), eps, err.as_mut_ptr(), err.len());
        if out.is_null() {
            let why = CStr::from_ptr(err.as_ptr()).to_string_lossy();
            panic!("norm_mish on h {:?}, affine {:?}: {why}", h.size(), w.size());
        }
        Tensor::from_ptr(out)
    }
}

/// The same block from ATen ops: `layer_norm` (with the affine when it is one `[C]` row,
/// as `nn::LayerNorm` computes it; else without, then `* w + b`), then Mish. These are
/// the ops the networks ran before the kernels, so a run with the kernels off computes
/// what those runs computed.
pub fn norm_mish_composed(h: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
    let c = *h.size().last().expect("a layer output has a last dimension");
    if w.dim() == 1 {
        return h.layer_norm([c], Some(w), Some(b), eps, true).mish();
    }
    let none: Option<&Tensor> = None;
    (h.layer_norm([c], none, none, eps, true) * w + b).mish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernel: [`norm_mish`] with the kernels on (the backward is the kernel's too,
    /// chosen when the forward runs).
    fn kernel(h: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
        scope(true, || norm_mish(h, w, b, eps))
    }

    /// Forward and all three gradients of both paths on the same inputs, under the same
    /// non-uniform upstream gradient (so every term of the backward matters).
    fn both(h: &Tensor, w: &Tensor, b: &Tensor) -> [(Tensor, Tensor); 4] {
        let g = Tensor::randn_like(h);
        let run = |f: fn(&Tensor, &Tensor, &Tensor, f64) -> Tensor| {
            let leaf = |t: &Tensor| t.copy().set_requires_grad(true);
            let (h, w, b) = (leaf(h), leaf(w), leaf(b));
            let y = f(&h, &w, &b, 1e-5);
            (&y * &g).sum(Kind::Float).backward();
            (y.detach(), h.grad(), w.grad(), b.grad())
        };
        let (f, c) = (run(kernel), run(norm_mish_composed));
        [(f.0, c.0), (f.1, c.1), (f.2, c.2), (f.3, c.3)]
    }

    fn assert_close(name: &str, a: &Tensor, b: &Tensor, tol: f64) {
        assert_eq!(a.size(), b.size(), "{name}: shapes");
        let err = (a - b).abs().max().double_value(&[]);
        let scale = b.abs().max().double_value(&[]).max(1.0);
        assert!(err <= tol * scale, "{name}: max |fused - composed| = {err:e} (scale {scale})");
    }

    fn check(h: Tensor, w: Tensor, b: Tensor) {
        for ((f, c), name) in both(&h, &w, &b).iter().zip(["out", "dh", "dw", "db"]) {
            assert_close(name, f, c, 1e-4);
        }
    }

    #[test]
    fn one_affine_matches_the_composed_ops_forward_and_backward() {
        tch::manual_seed(1);
        let h = Tensor::randn([300, 512], (Kind::Float, Device::Cpu)) * 3.0 + 0.5;
        let w = Tensor::rand([512], (Kind::Float, Device::Cpu)) * 2.0;
        let b = Tensor::randn([512], (Kind::Float, Device::Cpu));
        check(h, w, b);
    }

    #[test]
    fn per_group_affine_matches_the_composed_ops_forward_and_backward() {
        tch::manual_seed(2);
        // 3 groups of 257 rows (chunks of the parallel loop straddle group borders) and a
        // width that is not a multiple of the vector length.
        let h = Tensor::randn([3, 257, 100], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([3, 1, 100], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([3, 1, 100], (Kind::Float, Device::Cpu)) * 4.0;
        check(h, w, b);
    }

    #[test]
    fn saturated_and_far_negative_inputs_stay_finite_and_match() {
        // Mish's tails: y up to +-60 after the affine (e^y would overflow float).
        tch::manual_seed(3);
        let h = Tensor::randn([64, 32], (Kind::Float, Device::Cpu));
        let w = Tensor::full([32], 30.0, (Kind::Float, Device::Cpu));
        let b = Tensor::linspace(-20.0, 20.0, 32, (Kind::Float, Device::Cpu));
        check(h, w, b);
    }

    #[test]
    fn non_contiguous_input_and_no_grad_mode_work() {
        tch::manual_seed(4);
        let h = Tensor::randn([40, 64], (Kind::Float, Device::Cpu)).tr(); // [64, 40], strided
        let w = Tensor::randn([40], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([40], (Kind::Float, Device::Cpu));
        let f = tch::no_grad(|| kernel(&h, &w, &b, 1e-5));
        assert_close("out", &f, &norm_mish_composed(&h, &w, &b, 1e-5), 1e-5);
    }

    #[test]
    fn a_mismatched_affine_is_refused_with_the_shapes() {
        let h = Tensor::zeros([4, 3, 8], (Kind::Float, Device::Cpu));
        let w = Tensor::ones([2, 1, 8], (Kind::Float, Device::Cpu));
        let r = std::panic::catch_unwind(|| kernel(&h, &w, &w, 1e-5));
        let msg =
            *r.expect_err("2 affine rows for a leading dim of 4").downcast::<String>().unwrap();
        assert!(msg.contains("leading dimension to be 2, it is 4"), "{msg}");
    }

    #[test]
    fn bf16_rows_give_the_composed_float_result_rounded_to_bf16() {
        // Under bf16 the layer's product arrives in bf16; the composed path casts it to
        // float32, normalises and casts the output back for the next product.
        tch::manual_seed(5);
        let h = Tensor::randn([2, 200, 256], (Kind::Float, Device::Cpu)).to_kind(Kind::BFloat16);
        let w = Tensor::randn([2, 1, 256], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([2, 1, 256], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([2, 200, 256], (Kind::Float, Device::Cpu)).to_kind(Kind::BFloat16);
        let run = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor| {
            let leaf = |t: &Tensor| t.copy().set_requires_grad(true);
            let (h, w, b) = (leaf(&h), leaf(&w), leaf(&b));
            let y = f(&h, &w, &b);
            (y.to_kind(Kind::Float) * g.to_kind(Kind::Float)).sum(Kind::Float).backward();
            (y.detach(), h.grad(), w.grad(), b.grad())
        };
        let fused = run(&|h, w, b| kernel(h, w, b, 1e-5));
        let composed = run(&|h, w, b| {
            norm_mish_composed(&h.to_kind(Kind::Float), w, b, 1e-5).to_kind(Kind::BFloat16)
        });
        assert_eq!((fused.0.kind(), fused.1.kind()), (Kind::BFloat16, Kind::BFloat16));
        assert_eq!(fused.2.kind(), Kind::Float, "the affine's gradient stays float32");
        let f32 = |t: &Tensor| t.to_kind(Kind::Float);
        // One bf16 rounding apart at most (8 bits of mantissa: 2^-8 relative).
        assert_close("out", &f32(&fused.0), &f32(&composed.0), 1e-2);
        assert_close("dh", &f32(&fused.1), &f32(&composed.1), 1e-2);
        assert_close("dw", &fused.2, &composed.2, 1e-3);
        assert_close("db", &fused.3, &composed.3, 1e-3);
    }

    #[test]
    fn cases_it_does_not_fuse_take_the_composed_path_in_float32() {
        let h = Tensor::randn([8, 16], (Kind::Half, Device::Cpu));
        let w = Tensor::ones([16], (Kind::Float, Device::Cpu));
        let b = Tensor::zeros([16], (Kind::Float, Device::Cpu));
        let y = kernel(&h, &w, &b, 1e-5);
        assert_eq!(y.kind(), Kind::Float);
        assert_close("out", &y, &norm_mish_composed(&h.to_kind(Kind::Float), &w, &b, 1e-5), 0.0);
    }

    #[test]
    fn the_kernel_runs_only_where_a_scope_turns_it_on() {
        // A bf16 h comes out bf16 from the kernel and float32 from the composed ops.
        let h = Tensor::randn([4, 16], (Kind::Float, Device::Cpu)).to_kind(Kind::BFloat16);
        let w = Tensor::ones([16], (Kind::Float, Device::Cpu));
        let b = Tensor::zeros([16], (Kind::Float, Device::Cpu));
        assert!(!enabled(), "off by default");
        assert_eq!(norm_mish(&h, &w, &b, 1e-5).kind(), Kind::Float);
        assert_eq!(kernel(&h, &w, &b, 1e-5).kind(), Kind::BFloat16);
        assert!(!enabled(), "the scope restores the setting");
        let off = scope(true, || scope(false, || norm_mish(&h, &w, &b, 1e-5)));
        assert_eq!(off.kind(), Kind::Float);
    }

    #[test]
    fn the_composed_ops_with_one_affine_row_are_the_layer_norm_module() {
        // What `nn::LayerNorm` then `.mish()` computed before the kernels: bit for bit.
        tch::manual_seed(6);
        let h = Tensor::randn([50, 64], (Kind::Float, Device::Cpu));
        let w = Tensor::rand([64], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([64], (Kind::Float, Device::Cpu));
        let module = h.layer_norm([64], Some(&w), Some(&b), 1e-5, true).mish();
        assert!(norm_mish(&h, &w, &b, 1e-5).equal(&module));
    }

    #[test]
    fn auto_runs_the_kernels_under_bf16_only() {
        use crate::precision::Compute;
        assert!(FusedKernels::Auto.resolve(Compute::Bf16));
        assert!(!FusedKernels::Auto.resolve(Compute::Fp32));
        assert!(FusedKernels::On.resolve(Compute::Fp32));
        assert!(!FusedKernels::Off.resolve(Compute::Bf16));
    }
}
