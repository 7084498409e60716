// FSQ's bound, rounding and straight-through gradient as one CPU kernel.
//
// Composed from ATen ops, FSQ on x [..., d * c] is seven kernels forward (add the shift,
// tanh, mul, sub, round, sub, add, div) and three backward, and each broadcasts a
// per-channel constant of c entries (c = 2 for levels [8, 8]) over the grouped view
// [..., d, c]: TensorIterator's inner loop is then c elements long and does not
// vectorise. Measured on the update's latents ([1536, 512], 2 threads) that took
// 4.1-5.2 ms forward and backward, against 2.6-3.0 ms for the same ops on rows of
// constants. Here the constants are laid out once along a row of d * c entries and each
// row is one vectorised pass:
//   v = x + shift,  t = tanh(v),  b = t * half_l - offset,  code = round(b) / floor(L/2),
// and, when a gradient is wanted, the straight-through factor of the same pass,
//   d code / d x = (1 - t^2) * half_l / floor(L/2),
// is saved so that the backward is one multiplication. The per-channel constants come
// from common/src/fsq.rs; x is float32 on CPU (the Rust side keeps the composed ops for
// every other case and as the reference).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cstdio>
#include <vector>

#include "vec_math.h"

namespace {

using namespace iqrl;

// The per-channel constants repeated along one row of `cols` entries.
struct RowConstants {
  std::vector<float> shift, half_l, offset, half_width;

  RowConstants(const at::Tensor& shift_c, const at::Tensor& half_l_c, const at::Tensor& offset_c,
               const at::Tensor& half_width_c, int64_t cols) {
    const int64_t c = shift_c.numel();
    const auto row = [&](const at::Tensor& t) {
      const at::Tensor v = t.to(at::kFloat).contiguous();
      const float* p = v.const_data_ptr<float>();
      std::vector<float> out(cols);
      for (int64_t j = 0; j < cols; ++j) out[j] = p[j % c];
      return out;
    };
    shift = row(shift_c);
    half_l = row(half_l_c);
    offset = row(offset_c);
    half_width = row(half_width_c);
  }
};

// Rows [begin, end) of x [R, C]: the codes, and the straight-through factor when `factor`
// is not null. The operations and their order are those of the composed path, so the
// codes are the same up to tanh's last bits.
IQRL_CLONES void fsq_rows(const float* x, float* code, float* factor, const float* shift,
                          const float* half_l, const float* offset, const float* half_width,
                          int64_t cols, int64_t begin, int64_t end) {
  for (int64_t r = begin; r < end; ++r) {
    const float* xr = x + r * cols;
    float* cr = code + r * cols;
    if (factor == nullptr) {
#pragma omp simd
      for (int64_t j = 0; j < cols; ++j) {
        const float t = tanh_f32(xr[j] + shift[j]);
        cr[j] = round_even_f32(t * half_l[j] - offset[j]) / half_width[j];
      }
    } else {
      float* fr = factor + r * cols;
#pragma omp simd
      for (int64_t j = 0; j < cols; ++j) {
        const float t = tanh_f32(xr[j] + shift[j]);
        cr[j] = round_even_f32(t * half_l[j] - offset[j]) / half_width[j];
        fr[j] = (1.0f - t * t) * half_l[j] / half_width[j];
      }
    }
  }
}

// Codes of x (float32 CPU, last dimension a multiple of c), and the factor if wanted.
std::pair<at::Tensor, at::Tensor> fsq_forward(const at::Tensor& x_in, const at::Tensor& shift,
                                               const at::Tensor& half_l,
                                               const at::Tensor& offset,
                                               const at::Tensor& half_width, bool want_factor) {
  TORCH_CHECK(x_in.scalar_type() == at::kFloat && x_in.is_cpu(),
              "fsq: x must be a float32 CPU tensor");
  TORCH_CHECK(x_in.dim() >= 1 && x_in.size(-1) > 0, "fsq: x needs a non-empty last dimension");
  const int64_t c = shift.numel();
  const int64_t cols = x_in.size(-1);
  TORCH_CHECK(c > 0 && half_l.numel() == c && offset.numel() == c && half_width.numel() == c,
              "fsq: the four per-channel constants must have the same number of entries");
  TORCH_CHECK(cols % c == 0, "fsq: x's last dimension ", cols, " is not a multiple of the ", c,
              " channels");
  const at::Tensor x = x_in.contiguous();
  const int64_t rows = x.numel() / cols;
  const RowConstants k(shift, half_l, offset, half_width, cols);
  at::Tensor code = at::empty_like(x);
  at::Tensor factor = want_factor ? at::empty_like(x) : at::Tensor();
  const float* xp = x.const_data_ptr<float>();
  float* cp = code.data_ptr<float>();
  float* fp = want_factor ? factor.data_ptr<float>() : nullptr;
  const int64_t grain = std::max<int64_t>(1, 32768 / cols);
  at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
    fsq_rows(xp, cp, fp, k.shift.data(), k.half_l.data(), k.offset.data(),
             k.half_width.data(), cols, begin, end);
  });
  return {code, factor};
}

struct FsqFunction : public torch::autograd::Function<FsqFunction> {
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& x,
                            const at::Tensor& shift, const at::Tensor& half_l,
                            const at::Tensor& offset, const at::Tensor& half_width) {
    auto [code, factor] = fsq_forward(x, shift, half_l, offset, half_width, true);
    ctx->save_for_backward({factor});
    return code;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const at::Tensor factor = ctx->get_saved_variables()[0];
    at::Tensor dx = grads[0].defined() ? grads[0] * factor : at::Tensor();
    return {dx, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

}  // namespace

// C entry point for Rust: the codes as a new tensor (owned by the caller, as tch's
// `Tensor::from_ptr` expects), differentiable in x when autograd records and x requires a
// gradient; or null with the reason written to `err`.
extern "C" at::Tensor* iqrl_fsq(const at::Tensor* x, const at::Tensor* shift,
                                const at::Tensor* half_l, const at::Tensor* offset,
                                const at::Tensor* half_width, char* err, size_t err_len) {
  try {
    if (at::GradMode::is_enabled() && x->requires_grad()) {
      return new at::Tensor(FsqFunction::apply(*x, *shift, *half_l, *offset, *half_width));
    }
    return new at::Tensor(fsq_forward(*x, *shift, *half_l, *offset, *half_width, false).first);
  } catch (const std::exception& e) {
    std::snprintf(err, err_len, "%s", e.what());
    return nullptr;
  }
}
