//! Safe wrappers over `csrc/torch_ext.cpp`: libtorch operations that tch does not wrap.
//!
//! - [`fused_adamw`]: one multi-tensor Adam(W) step (`at::_fused_adamw_`), CPU and CUDA;
//! - [`clip_grad_norm`], [`foreach_lerp`]: multi-tensor gradient clipping and Polyak steps;
//! - [`grads_to_none`]: drops gradients, as `zero_grad(set_to_none=True)` does;
//! - [`rng_state`], [`set_rng_state`]: libtorch's generator state, for checkpoints;
//! - [`pin_memory`]: page-locked host copies for asynchronous host-to-GPU copies;
//! - [`CudaGraph`], [`use_side_stream`], [`cuda_synchronize`], [`cuda_peak_memory`]: CUDA
//!   graphs and memory statistics, present when libtorch has CUDA (`cfg(iqrl_cuda)`, set
//!   by `build.rs`); elsewhere they return an error that says so.
//!
//! Tensors are passed as tch's `C_tensor` pointers, which are `at::Tensor*`.

use std::ffi::{c_char, c_int, CStr};

use tch::{Device, TchError, Tensor};

type Raw = *mut torch_sys::C_tensor;

extern "C" {
    fn iqrl_ext_free_error(e: *mut c_char);
    fn iqrl_ext_has_cuda() -> c_int;
    fn iqrl_fused_adamw(
        params: *const Raw,
        exp_avgs: *const Raw,
        exp_avg_sqs: *const Raw,
        steps: *const Raw,
        n: c_int,
        lr: f64,
        beta1: f64,
        beta2: f64,
        weight_decay: f64,
        eps: f64,
    ) -> *mut c_char;
    fn iqrl_clip_grad_norm(
        params: *const Raw,
        n: c_int,
        max_norm: f64,
        out: *mut Raw,
    ) -> *mut c_char;
    fn iqrl_rng_state(device: c_int, out: *mut Raw) -> *mut c_char;
    fn iqrl_set_rng_state(device: c_int, state: Raw) -> *mut c_char;
    fn iqrl_grads_to_none(params: *const Raw, n: c_int) -> *mut c_char;
    fn iqrl_pin_memory(t: Raw, out: *mut Raw) -> *mut c_char;
    fn iqrl_foreach_lerp(targets: *const Raw, online: *const Raw, n: c_int, w: f64) -> *mut c_char;
}

/// Turns a returned error string into a `TchError` (and frees it).
fn check(e: *mut c_char) -> Result<(), TchError> {
    if e.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null return is a NUL-terminated string from malloc, ours to free.
    let msg = unsafe { CStr::from_ptr(e) }.to_string_lossy().into_owned();
    unsafe { iqrl_ext_free_error(e) };
    Err(TchError::Torch(msg))
}

fn raw(ts: &[Tensor]) -> Vec<Raw> {
    ts.iter().map(|t| t.as_ptr() as Raw).collect()
}

/// Whether the extension was built with CUDA (graphs and memory statistics).
pub fn has_cuda() -> bool {
    // SAFETY: no arguments, no state.
    unsafe { iqrl_ext_has_cuda() != 0 }
}

/// Adam(W) hyper-parameters of [`fused_adamw`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamHyper {
    /// Learning rate.
    pub lr: f64,
    /// `(beta1, beta2)`.
    pub betas: (f64, f64),
    /// Decoupled weight decay (AdamW); 0 is Adam.
    pub weight_decay: f64,
    /// Added to the denominator.
    pub eps: f64,
}

/// One Adam(W) step over the parameters that have a gradient: `steps[i] += 1`, then
/// PyTorch's fused AdamW. All slices have the same length; `steps` are float scalars on
/// the parameters' device.
pub fn fused_adamw(
    params: &[Tensor],
    exp_avgs: &[Tensor],
    exp_avg_sqs: &[Tensor],
    steps: &[Tensor],
    h: &AdamHyper,
) -> Result<(), TchError> {
    let n = params.len();
    assert!(exp_avgs.len() == n && exp_avg_sqs.len() == n && steps.len() == n);
    let (p, m, v, s) = (raw(params), raw(exp_avgs), raw(exp_avg_sqs), raw(steps));
    // SAFETY: the pointers are live tensors of the borrowed slices, n of each.
    check(unsafe {
        iqrl_fused_adamw(
            p.as_ptr(),
            m.as_ptr(),
            v.as_ptr(),
            s.as_ptr(),
            n as c_int,
            h.lr,
            h.betas.0,
            h.betas.1,
            h.weight_decay,
            h.eps,
        )
    })
}

/// Global L2 norm of the gradients of `params` (a 0-dim tensor on their device); when
/// `max_norm > 0` the gradients are then scaled by `min(1, max_norm / (norm + 1e-6))`
/// (PyTorch's `clip_grad_norm_`), all on the device.
pub fn clip_grad_norm(params: &[Tensor], max_norm: f64) -> Result<Tensor, TchError> {
    assert!(!params.is_empty(), "clip_grad_norm needs parameters");
    let p = raw(params);
    let mut out: Raw = std::ptr::null_mut();
    // SAFETY: live tensors; on success `out` is a new `at::Tensor*` that we own.
    check(unsafe { iqrl_clip_grad_norm(p.as_ptr(), p.len() as c_int, max_norm, &mut out) })?;
    Ok(unsafe { Tensor::from_ptr(out) })
}

/// `targets[i] <- targets[i] + weight (online[i] - targets[i])`, one multi-tensor op.
pub fn foreach_lerp(targets: &[Tensor], online: &[Tensor], weight: f64) -> Result<(), TchError> {
    assert_eq!(targets.len(), online.len());
    let (t, o) = (raw(targets), raw(online));
    // SAFETY: live tensors of the borrowed slices.
    check(unsafe { iqrl_foreach_lerp(t.as_ptr(), o.as_ptr(), t.len() as c_int, weight) })
}

fn device_code(device: Device) -> c_int {
    match device {
        Device::Cuda(i) => i as c_int,
        _ => -1,
    }
}

/// The state of libtorch's default random generator for `device` (CPU or a CUDA device),
/// as bytes (what [`set_rng_state`] takes back).
pub fn rng_state(device: Device) -> Result<Vec<u8>, TchError> {
    let mut out: Raw = std::ptr::null_mut();
    // SAFETY: on success `out` is a new `at::Tensor*` (uint8, CPU) that we own.
    check(unsafe { iqrl_rng_state(device_code(device), &mut out) })?;
    let t = unsafe { Tensor::from_ptr(out) };
    Vec::<u8>::try_from(&t)
}

/// Restores a state from [`rng_state`] into `device`'s default generator. A state of
/// the wrong size (another libtorch or device kind) is an error from libtorch.
pub fn set_rng_state(device: Device, state: &[u8]) -> Result<(), TchError> {
    let t = Tensor::from_slice(state);
    // SAFETY: a live tensor; libtorch copies the state.
    check(unsafe { iqrl_set_rng_state(device_code(device), t.as_ptr() as Raw) })
}

/// Drops the gradients of `params` (PyTorch's `zero_grad(set_to_none=True)`).
pub fn grads_to_none(params: &[Tensor]) -> Result<(), TchError> {
    let p = raw(params);
    // SAFETY: live tensors of the borrowed slice.
    check(unsafe { iqrl_grads_to_none(p.as_ptr(), p.len() as c_int) })
}

/// A copy of the CPU tensor `t` in pinned host memory (for asynchronous copies to a GPU).
pub fn pin_memory(t: &Tensor) -> Result<Tensor, TchError> {
    let mut out: Raw = std::ptr::null_mut();
    // SAFETY: a live tensor; on success `out` is a new `at::Tensor*` that we own.
    check(unsafe { iqrl_pin_memory(t.as_ptr() as Raw, &mut out) })?;
    Ok(unsafe { Tensor::from_ptr(out) })
}

pub use cuda::{cuda_peak_memory, cuda_synchronize, use_side_stream, CudaGraph};

#[cfg(iqrl_cuda)]
mod cuda {
    use super::check;
    use std::ffi::{c_char, c_int};
    use tch::TchError;

    #[repr(C)]
    struct RawGraph {
        _private: [u8; 0],
    }

    extern "C" {
        fn iqrl_cuda_use_side_stream(device: c_int) -> *mut c_char;
        fn iqrl_cuda_synchronize(device: c_int) -> *mut c_char;
        fn iqrl_graph_new(out: *mut *mut RawGraph) -> *mut c_char;
        fn iqrl_graph_free(g: *mut RawGraph);
        fn iqrl_graph_capture_begin(g: *mut RawGraph) -> *mut c_char;
        fn iqrl_graph_capture_end(g: *mut RawGraph) -> *mut c_char;
        fn iqrl_graph_replay(g: *mut RawGraph) -> *mut c_char;
        fn iqrl_cuda_peak_memory(device: c_int, alloc: *mut i64, reserved: *mut i64)
            -> *mut c_char;
    }

    /// Makes a pool stream of `device` the calling thread's current CUDA stream, after
    /// waiting for the work queued so far. Graph capture needs a non-default stream, and
    /// warm-up must run on the stream that is captured.
    pub fn use_side_stream(device: usize) -> Result<(), TchError> {
        // SAFETY: plain call.
        check(unsafe { iqrl_cuda_use_side_stream(device as c_int) })
    }

    /// Waits for all work on the device.
    pub fn cuda_synchronize(device: usize) -> Result<(), TchError> {
        // SAFETY: plain call.
        check(unsafe { iqrl_cuda_synchronize(device as c_int) })
    }

    /// Peak bytes `(allocated, reserved)` of libtorch's caching allocator on `device`.
    pub fn cuda_peak_memory(device: usize) -> Result<(i64, i64), TchError> {
        let (mut a, mut r) = (0i64, 0i64);
        // SAFETY: out-pointers to locals.
        check(unsafe { iqrl_cuda_peak_memory(device as c_int, &mut a, &mut r) })?;
        Ok((a, r))
    }

    /// One captured CUDA graph (`at::cuda::CUDAGraph`, its own memory pool).
    #[derive(Debug)]
    pub struct CudaGraph {
        raw: *mut RawGraph,
    }

    // SAFETY: the graph is used by one thread at a time (the learner's); CUDA graphs
    // are not tied to the creating thread.
    unsafe impl Send for CudaGraph {}

    impl CudaGraph {
        /// An empty graph.
        pub fn new() -> Result<Self, TchError> {
            let mut raw = std::ptr::null_mut();
            // SAFETY: out-pointer to a local.
            check(unsafe { iqrl_graph_new(&mut raw) })?;
            Ok(Self { raw })
        }

        /// Starts capturing the work this thread queues on its current (side) stream.
        pub fn capture_begin(&mut self) -> Result<(), TchError> {
            // SAFETY: live graph.
            check(unsafe { iqrl_graph_capture_begin(self.raw) })
        }

        /// Ends the capture and instantiates the graph.
        pub fn capture_end(&mut self) -> Result<(), TchError> {
            // SAFETY: live graph.
            check(unsafe { iqrl_graph_capture_end(self.raw) })
        }

        /// Launches the captured work again, on the current stream.
        pub fn replay(&mut self) -> Result<(), TchError> {
            // SAFETY: live graph.
            check(unsafe { iqrl_graph_replay(self.raw) })
        }
    }

    impl Drop for CudaGraph {
        fn drop(&mut self) {
            // SAFETY: made by iqrl_graph_new, freed once.
            unsafe { iqrl_graph_free(self.raw) }
        }
    }
}

#[cfg(not(iqrl_cuda))]
mod cuda {
    use tch::TchError;

    fn missing() -> TchError {
        TchError::Torch(
            "this iqrl was built against a libtorch without CUDA (no libtorch_cuda or no CUDA \
             runtime headers at build time); CUDA graphs and GPU memory statistics need one"
                .into(),
        )
    }

    /// Unavailable without CUDA: returns an error.
    pub fn use_side_stream(_device: usize) -> Result<(), TchError> {
        Err(missing())
    }

    /// Unavailable without CUDA: returns an error.
    pub fn cuda_synchronize(_device: usize) -> Result<(), TchError> {
        Err(missing())
    }

    /// Unavailable without CUDA: returns an error.
    pub fn cuda_peak_memory(_device: usize) -> Result<(i64, i64), TchError> {
        Err(missing())
    }

    /// Unavailable without CUDA: [`CudaGraph::new`] returns an error.
    #[derive(Debug)]
    pub struct CudaGraph;

    impl CudaGraph {
        /// Returns an error: built without CUDA.
        pub fn new() -> Result<Self, TchError> {
            Err(missing())
        }
        /// Never reached.
        pub fn capture_begin(&mut self) -> Result<(), TchError> {
            Err(missing())
        }
        /// Never reached.
        pub fn capture_end(&mut self) -> Result<(), TchError> {
            Err(missing())
        }
        /// Never reached.
        pub fn replay(&mut self) -> Result<(), TchError> {
            Err(missing())
        }
    }
}
