// LayerNorm -> per-group affine -> Mish as one CPU kernel, forward and backward.
//
// The composed ATen ops take one pass over memory and one OpenMP region each (layer_norm,
// mul, add, mish forward; mish_backward, mul, add, two reductions, layer_norm_backward
// backward), and Mish costs three transcendental functions (exp, log1p, tanh). Here each
// direction is one pass over the rows, and Mish and its derivative come from one exp:
//   mish(y) = y * tanh(softplus(y)) = y * n / (n + 2),  n = e^y (e^y + 2),
//   mish'(y) = t + y * sigmoid(y) * (1 - t^2),          t = n / (n + 2).
// h and the output are float32, or both bf16 (`system.precision = "bf16"`: the linear
// layer's bf16 product is read as it is and the output is written in bf16 for the next
// product, which removes the two casts per layer and direction the composed path has;
// the statistics, the affine, Mish and all arithmetic are float32 either way, and the
// values are the same as casting around the float32 kernel). The Rust side
// (common/src/fused.rs) calls `iqrl_norm_mish` for CPU tensors of those kinds and keeps
// the composed ops as the reference and for every other case.
//
// Shapes: h [..., C] with R rows; w and b hold G affine rows of C (G = 1: one affine for
// all rows, [C]; G > 1: h's leading dimension is G and each of its slices has its own
// affine, [G, 1, C], as the critic ensemble and the seed-batched networks have).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <mutex>
#include <vector>

#include "vec_math.h"

namespace {

using namespace iqrl;

// e^y clamped at y = 20, where tanh(softplus(y)) is 1 to float precision: n stays finite.
inline float exp_mish(float y) { return exp_f32(y < 20.0f ? y : 20.0f); }

// tanh(softplus(y)) from e = exp_mish(y).
inline float tanh_softplus(float e) {
  const float n = e * (e + 2.0f);
  return n / (n + 2.0f);
}

struct Shape {
  int64_t rows;           // R
  int64_t cols;           // C
  int64_t rows_per_group; // R / G
};

// One OpenMP region over rows; chunks of whole rows, at least ~32k elements each (ATen's
// grain size for elementwise kernels).
int64_t grain(const Shape& s) { return std::max<int64_t>(1, 32768 / s.cols); }

// The rows of h: statistics, then out = mish(xhat * w + b). mean/rstd [R].
// always_inline: each clone below must get its own copy compiled for its target.
template <typename T>
__attribute__((always_inline)) inline void forward_rows(const T* h, const float* w, const float* b, T* out, float* mean,
                         float* rstd, Shape s, int64_t begin, int64_t end, float eps) {
  const int64_t C = s.cols;
  for (int64_t r = begin; r < end; ++r) {
    const T* x = h + r * C;
    const int64_t g = r / s.rows_per_group;
    const float* wg = w + g * C;
    const float* bg = b + g * C;
    float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
    for (int64_t j = 0; j < C; ++j) sum += load(x, j);
    const float mu = sum / static_cast<float>(C);
    float sq = 0.0f;
#pragma omp simd reduction(+ : sq)
    for (int64_t j = 0; j < C; ++j) sq += (load(x, j) - mu) * (load(x, j) - mu);
    const float rs = 1.0f / std::sqrt(sq / static_cast<float>(C) + eps);
    mean[r] = mu;
    rstd[r] = rs;
    T* o = out + r * C;
#pragma omp simd
    for (int64_t j = 0; j < C; ++j) {
      const float y = (load(x, j) - mu) * rs * wg[j] + bg[j];
      store(o, j, y * tanh_softplus(exp_mish(y)));
    }
  }
}

IQRL_CLONES void forward_f32(const float* h, const float* w, const float* b, float* out,
                             float* mean, float* rstd, Shape s, int64_t begin, int64_t end,
                             float eps) {
  forward_rows(h, w, b, out, mean, rstd, s, begin, end, eps);
}
IQRL_CLONES void forward_bf16(const bf16_bits* h, const float* w, const float* b,
                              bf16_bits* out, float* mean, float* rstd, Shape s,
                              int64_t begin, int64_t end, float eps) {
  forward_rows(h, w, b, out, mean, rstd, s, begin, end, eps);
}

// Gradients of the rows [begin, end): dh, and this chunk's sums of dw and db for the
// groups g0.. it touches (dw_acc/db_acc hold (g1 - g0 + 1) * C each; scratch 3 * C).
template <typename T>
__attribute__((always_inline)) inline void backward_rows(const T* h, const float* w, const float* b, const float* mean,
                          const float* rstd, const T* grad, T* dh, float* dw_acc,
                          float* db_acc, float* scratch, Shape s, int64_t begin, int64_t end,
                          int64_t g0) {
  const int64_t C = s.cols;
  float* xhat = scratch;          // [C]
  float* dy = scratch + C;        // [C]
  float* dxhat = scratch + 2 * C; // [C]
  for (int64_t r = begin; r < end; ++r) {
    const T* x = h + r * C;
    const T* gr = grad + r * C;
    const int64_t g = r / s.rows_per_group;
    const float* wg = w + g * C;
    const float* bg = b + g * C;
    float* dwg = dw_acc + (g - g0) * C;
    float* dbg = db_acc + (g - g0) * C;
    const float mu = mean[r];
    const float rs = rstd[r];
#pragma omp simd
    for (int64_t j = 0; j < C; ++j) {
      const float xh = (load(x, j) - mu) * rs;
      const float y = xh * wg[j] + bg[j];
      const float e = exp_mish(y);
      const float t = tanh_softplus(e);
      const float sig = e / (1.0f + e);
      xhat[j] = xh;
      dy[j] = load(gr, j) * (t + y * sig * (1.0f - t * t));
    }
    float sum_d = 0.0f;
    float sum_dx = 0.0f;
#pragma omp simd reduction(+ : sum_d, sum_dx)
    for (int64_t j = 0; j < C; ++j) {
      dwg[j] += dy[j] * xhat[j];
      dbg[j] += dy[j];
      const float dx = dy[j] * wg[j];
      dxhat[j] = dx;
      sum_d += dx;
      sum_dx += dx * xhat[j];
    }
    const float a = sum_d / static_cast<float>(C);
    const float c = sum_dx / static_cast<float>(C);
    T* o = dh + r * C;
#pragma omp simd
    for (int64_t j = 0; j < C; ++j) store(o, j, rs * (dxhat[j] - a - xhat[j] * c));
  }
}

IQRL_CLONES void backward_f32(const float* h, const float* w, const float* b,
                              const float* mean, const float* rstd, const float* grad,
                              float* dh, float* dw_acc, float* db_acc, float* scratch, Shape s,
                              int64_t begin, int64_t end, int64_t g0) {
  backward_rows(h, w, b, mean, rstd, grad, dh, dw_acc, db_acc, scratch, s, begin, end, g0);
}
IQRL_CLONES void backward_bf16(const bf16_bits* h, const float* w, const float* b,
                               const float* mean, const float* rstd, const bf16_bits* grad,
                               bf16_bits* dh, float* dw_acc, float* db_acc, float* scratch,
                               Shape s, int64_t begin, int64_t end, int64_t g0) {
  backward_rows(h, w, b, mean, rstd, grad, dh, dw_acc, db_acc, scratch, s, begin, end, g0);
}

Shape shape_of(const at::Tensor& h, const at::Tensor& w) {
  TORCH_CHECK(h.dim() >= 1 && h.size(-1) > 0, "norm_mish: h needs a non-empty last dim");
  const int64_t C = h.size(-1);
  const int64_t R = h.numel() / C;
  TORCH_CHECK(w.numel() % C == 0 && w.numel() > 0, "norm_mish: affine of ", w.numel(),
              " entries for rows of ", C);
  const int64_t G = w.numel() / C;
  TORCH_CHECK(G == 1 || (h.dim() >= 2 && h.size(0) == G), "norm_mish: ", G,
              " affine rows need h's leading dimension to be ", G, ", it is ", h.size(0));
  return Shape{R, C, R / G};
}

struct NormMish : public torch::autograd::Function<NormMish> {
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& h_in,
                            const at::Tensor& w_in, const at::Tensor& b_in, double eps) {
    const at::Tensor h = h_in.contiguous();
    const at::Tensor w = w_in.contiguous();
    const at::Tensor b = b_in.contiguous();
    const bool bf16 = h.scalar_type() == at::kBFloat16;
    TORCH_CHECK((h.scalar_type() == at::kFloat || bf16) && w.scalar_type() == at::kFloat &&
                    b.scalar_type() == at::kFloat && h.is_cpu() && w.is_cpu() && b.is_cpu(),
                "norm_mish: CPU tensors, h float32 or bf16, the affine float32");
    TORCH_CHECK(w.numel() == b.numel(), "norm_mish: weight and bias differ in size");
    const Shape s = shape_of(h, w);
    at::Tensor out = at::empty_like(h);
    at::Tensor mean = at::empty({s.rows}, w.options());
    at::Tensor rstd = at::empty({s.rows}, w.options());
    const float* wp = w.const_data_ptr<float>();
    const float* bp = b.const_data_ptr<float>();
    float* mp = mean.data_ptr<float>();
    float* rp = rstd.data_ptr<float>();
    const float e = static_cast<float>(eps);
    if (bf16) {
      const auto* hp = reinterpret_cast<const bf16_bits*>(h.const_data_ptr<at::BFloat16>());
      auto* op = reinterpret_cast<bf16_bits*>(out.data_ptr<at::BFloat16>());
      at::parallel_for(0, s.rows, grain(s), [&](int64_t begin, int64_t end) {
        forward_bf16(hp, wp, bp, op, mp, rp, s, begin, end, e);
      });
    } else {
      const float* hp = h.const_data_ptr<float>();
      float* op = out.data_ptr<float>();
      at::parallel_for(0, s.rows, grain(s), [&](int64_t begin, int64_t end) {
        forward_f32(hp, wp, bp, op, mp, rp, s, begin, end, e);
      });
    }
    ctx->save_for_backward({h, w, b, mean, rstd});
    return out;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor& h = saved[0];
    const at::Tensor& w = saved[1];
    const at::Tensor& b = saved[2];
    const at::Tensor& mean = saved[3];
    const at::Tensor& rstd = saved[4];
    if (!grads[0].defined()) return {at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    const bool bf16 = h.scalar_type() == at::kBFloat16;
    const at::Tensor grad = grads[0].to(h.scalar_type()).contiguous();
    const Shape s = shape_of(h, w);
    const int64_t C = s.cols;
    at::Tensor dh = at::empty_like(h);
    at::Tensor dw = at::zeros_like(w);
    at::Tensor db = at::zeros_like(b);
    const float* wp = w.const_data_ptr<float>();
    const float* bp = b.const_data_ptr<float>();
    const float* mp = mean.const_data_ptr<float>();
    const float* rp = rstd.const_data_ptr<float>();
    float* dwp = dw.data_ptr<float>();
    float* dbp = db.data_ptr<float>();
    std::mutex merge;
    at::parallel_for(0, s.rows, grain(s), [&](int64_t begin, int64_t end) {
      const int64_t g0 = begin / s.rows_per_group;
      const int64_t g1 = (end - 1) / s.rows_per_group;
      const int64_t n = (g1 - g0 + 1) * C;
      std::vector<float> acc(2 * n + 3 * C, 0.0f);
      float* scratch = acc.data() + 2 * n;
      if (bf16) {
        const auto* hp = reinterpret_cast<const bf16_bits*>(h.const_data_ptr<at::BFloat16>());
        const auto* gp = reinterpret_cast<const bf16_bits*>(grad.const_data_ptr<at::BFloat16>());
        auto* dhp = reinterpret_cast<bf16_bits*>(dh.data_ptr<at::BFloat16>());
        backward_bf16(hp, wp, bp, mp, rp, gp, dhp, acc.data(), acc.data() + n, scratch, s,
                      begin, end, g0);
      } else {
        backward_f32(h.const_data_ptr<float>(), wp, bp, mp, rp, grad.const_data_ptr<float>(),
                     dh.data_ptr<float>(), acc.data(), acc.data() + n, scratch, s, begin, end,
                     g0);
      }
      std::lock_guard<std::mutex> lock(merge);
      for (int64_t i = 0; i < n; ++i) {
        dwp[g0 * C + i] += acc[i];
        dbp[g0 * C + i] += acc[n + i];
      }
    });
    return {dh, dw, db, at::Tensor()};
  }
};

}  // namespace

// C entry point for Rust: a new tensor (owned by the caller, as tch's `Tensor::from_ptr`
// expects), or null with the reason written to `err`.
extern "C" at::Tensor* iqrl_norm_mish(const at::Tensor* h, const at::Tensor* w,
                                      const at::Tensor* b, double eps, char* err,
                                      size_t err_len) {
  try {
    return new at::Tensor(NormMish::apply(*h, *w, *b, eps));
  } catch (const std::exception& e) {
    std::snprintf(err, err_len, "%s", e.what());
    return nullptr;
  }
}
