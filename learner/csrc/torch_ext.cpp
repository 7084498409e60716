// libtorch operations that tch does not wrap, for the learner's update (learner/src/torch_ext.rs):
//
// - multi-tensor ops: fused Adam(W) (`at::_fused_adamw_`, one kernel over all parameters
//   instead of ~8 per parameter) and the `_foreach_` norm / scale / lerp used for gradient
//   clipping and Polyak averaging;
// - CUDA graphs (`at::cuda::CUDAGraph`) captured on a side stream, and the caching
//   allocator's peak-memory statistics (compiled only when libtorch has CUDA: IQRL_CUDA).
//
// Every function returns nullptr on success, or an error message allocated with malloc
// that the caller frees with `iqrl_ext_free_error`. Tensors cross as `at::Tensor*`, which
// is what tch's `C_tensor` pointer is.

#include <ATen/ATen.h>
#include <ATen/CPUGeneratorImpl.h>
#include <c10/core/GradMode.h>

#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#ifdef IQRL_CUDA
#include <ATen/cuda/CUDAGraph.h>
#include <c10/cuda/CUDACachingAllocator.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAStream.h>
#endif

using at::Tensor;

namespace {

char* error_of(const char* what) {
  char* out = static_cast<char*>(std::malloc(std::strlen(what) + 1));
  if (out != nullptr) std::strcpy(out, what);
  return out;
}

std::vector<Tensor> list(Tensor** ts, int n) {
  std::vector<Tensor> out;
  out.reserve(n);
  for (int i = 0; i < n; ++i) out.push_back(*ts[i]);
  return out;
}

}  // namespace

// Runs the body, turning any C++ exception into a returned message.
#define IQRL_GUARD(...)                       \
  try {                                       \
    __VA_ARGS__;                              \
    return nullptr;                           \
  } catch (const std::exception& e) {         \
    return error_of(e.what());                \
  } catch (...) {                             \
    return error_of("unknown C++ exception"); \
  }

extern "C" {

void iqrl_ext_free_error(char* e) { std::free(e); }

// 1 when this library was built with CUDA support (graphs, memory statistics).
int iqrl_ext_has_cuda() {
#ifdef IQRL_CUDA
  return 1;
#else
  return 0;
#endif
}

// One Adam(W) step over the `n` parameters whose gradient is defined: increments their
// step tensors (float scalars on the parameters' device), then `_fused_adamw_`
// (decoupled decay `weight_decay`; 0 is plain Adam).
char* iqrl_fused_adamw(Tensor** params, Tensor** exp_avgs, Tensor** exp_avg_sqs,
                       Tensor** steps, int n, double lr, double beta1, double beta2,
                       double weight_decay, double eps) {
  IQRL_GUARD({
    c10::NoGradGuard no_grad;
    std::vector<Tensor> p, g, m, v, s;
    for (int i = 0; i < n; ++i) {
      const Tensor& grad = params[i]->grad();
      if (!grad.defined()) continue;
      p.push_back(*params[i]);
      g.push_back(grad);
      m.push_back(*exp_avgs[i]);
      v.push_back(*exp_avg_sqs[i]);
      s.push_back(*steps[i]);
    }
    if (p.empty()) return nullptr;
    at::_foreach_add_(s, 1.0);
    at::_fused_adamw_(p, g, m, v, /*max_exp_avg_sqs=*/{}, s, lr, beta1, beta2, weight_decay,
                      eps, /*amsgrad=*/false, /*maximize=*/false);
  })
}

// Global L2 norm of the defined gradients of `params` into `*out` (a new 0-dim tensor),
// then, when `max_norm > 0`, scales them by min(1, max_norm / (norm + 1e-6)) on the
// device (PyTorch's `clip_grad_norm_`). No host synchronisation.
char* iqrl_clip_grad_norm(Tensor** params, int n, double max_norm, Tensor** out) {
  IQRL_GUARD({
    c10::NoGradGuard no_grad;
    std::vector<Tensor> g;
    for (int i = 0; i < n; ++i) {
      const Tensor& grad = params[i]->grad();
      if (grad.defined()) g.push_back(grad);
    }
    if (g.empty()) {
      *out = new Tensor(at::zeros({}, params[0]->options()));
      return nullptr;
    }
    auto norms = at::_foreach_norm(g, 2.0);
    Tensor total = at::stack(norms, 0).norm();
    if (max_norm > 0.0) {
      Tensor coef = (max_norm / (total + 1e-6)).clamp_max(1.0);
      at::_foreach_mul_(g, coef);
    }
    *out = new Tensor(total);
  })
}

// Drops the gradients of `params` (PyTorch's `zero_grad(set_to_none=True)`): the next
// backward then stores its gradient tensors instead of adding them into zeroed ones.
char* iqrl_grads_to_none(Tensor** params, int n) {
  IQRL_GUARD({
    for (int i = 0; i < n; ++i) params[i]->mutable_grad().reset();
  })
}

// `target[i] <- target[i] + weight * (online[i] - target[i])` for all i, one multi-tensor op.
char* iqrl_foreach_lerp(Tensor** targets, Tensor** online, int n, double weight) {
  IQRL_GUARD({
    c10::NoGradGuard no_grad;
    at::_foreach_lerp_(list(targets, n), list(online, n), weight);
  })
}

// The default random generator of `device` (-1: CPU, else that CUDA device).
static at::Generator default_generator(int device) {
  if (device < 0) return at::detail::getDefaultCPUGenerator();
  return at::globalContext().defaultGenerator(at::Device(at::kCUDA, device));
}

// `*out` = the state of `device`'s default generator (a CPU uint8 tensor), so that a
// checkpoint can continue the same random stream.
char* iqrl_rng_state(int device, Tensor** out) {
  IQRL_GUARD({
    auto gen = default_generator(device);
    std::lock_guard<std::mutex> lock(gen.mutex());
    *out = new Tensor(gen.get_state());
  })
}

// Sets `device`'s default generator to a state from `iqrl_rng_state`.
char* iqrl_set_rng_state(int device, Tensor* state) {
  IQRL_GUARD({
    auto gen = default_generator(device);
    std::lock_guard<std::mutex> lock(gen.mutex());
    gen.set_state(*state);
  })
}

// `*out` = a copy of `t` in pinned (page-locked) host memory from libtorch's caching host
// allocator, so that a copy to the GPU with non_blocking can be asynchronous. (tch's
// `pin_memory` always passes the deprecated device argument.)
char* iqrl_pin_memory(Tensor* t, Tensor** out) { IQRL_GUARD({ *out = new Tensor(t->pin_memory()); }) }

#ifdef IQRL_CUDA
struct IqrlGraph {
  at::cuda::CUDAGraph graph;
};

// Makes a non-default stream of `device` this thread's current stream (CUDA graphs
// cannot be captured on the default stream), after waiting for all work queued so far.
char* iqrl_cuda_use_side_stream(int device) {
  IQRL_GUARD({
    c10::cuda::device_synchronize();
    c10::cuda::setCurrentCUDAStream(c10::cuda::getStreamFromPool(false, device));
  })
}

char* iqrl_cuda_synchronize(int device) {
  IQRL_GUARD({
    (void)device;
    c10::cuda::device_synchronize();
  })
}

char* iqrl_graph_new(IqrlGraph** out) { IQRL_GUARD({ *out = new IqrlGraph(); }) }

void iqrl_graph_free(IqrlGraph* g) { delete g; }

char* iqrl_graph_capture_begin(IqrlGraph* g) { IQRL_GUARD({ g->graph.capture_begin(); }) }

char* iqrl_graph_capture_end(IqrlGraph* g) { IQRL_GUARD({ g->graph.capture_end(); }) }

char* iqrl_graph_replay(IqrlGraph* g) { IQRL_GUARD({ g->graph.replay(); }) }

// Peak bytes allocated and reserved by the caching allocator on `device` since start
// (or the last reset).
char* iqrl_cuda_peak_memory(int device, int64_t* allocated, int64_t* reserved) {
  IQRL_GUARD({
    auto stats = c10::cuda::CUDACachingAllocator::getDeviceStats(device);
    using c10::CachingAllocator::StatType;
    *allocated = stats.allocated_bytes[static_cast<size_t>(StatType::AGGREGATE)].peak;
    *reserved = stats.reserved_bytes[static_cast<size_t>(StatType::AGGREGATE)].peak;
  })
}
#endif

}  // extern "C"
