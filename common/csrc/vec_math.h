// Scalar maths the CPU kernels share, written so that GCC vectorises the loops that use
// them (no branches, no libm calls), and the target clones each kernel is compiled for.
#pragma once

#include <cstdint>

namespace iqrl {

// e^x for float, branch-free so that the row loops vectorise: Cody-Waite range reduction
// x = n ln2 + r and Cephes' degree-6 polynomial for e^r (relative error about 1e-7),
// 2^n built in the exponent bits. Inputs are clamped to the normal float range.
// (Ternaries and the 1.5 * 2^23 rounding trick instead of std::min/max and std::floor:
// GCC vectorises these.)
inline float exp_f32(float x) {
  x = x < -87.3f ? -87.3f : x;
  x = x > 88.3f ? 88.3f : x;
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  const float r = x - n * 0.693359375f + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  return p * __builtin_bit_cast(float, bits);
}

// bfloat16 as its 16 bits; conversions as ATen's (round to nearest even, NaN kept).
using bf16_bits = uint16_t;
inline float load(const float* p, int64_t j) { return p[j]; }
inline float load(const bf16_bits* p, int64_t j) {
  return __builtin_bit_cast(float, static_cast<uint32_t>(p[j]) << 16);
}
inline void store(float* p, int64_t j, float v) { p[j] = v; }
inline void store(bf16_bits* p, int64_t j, float v) {
  const uint32_t u = __builtin_bit_cast(uint32_t, v);
  const uint32_t rounded = (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16;
  p[j] = static_cast<bf16_bits>(v != v ? 0x7FC0u : rounded);
}

// tanh for float, branch-free: Cephes' tanhf (an odd degree-9 polynomial below |x| =
// 0.625, 1 - 2 / (e^{2|x|} + 1) above it; about 2 ulp).
inline float tanh_f32(float x) {
  const float a = x < 0.0f ? -x : x;
  const float big = 1.0f - 2.0f / (exp_f32(2.0f * a) + 1.0f);
  const float z = x * x;
  float p = -5.70498872745e-3f;
  p = p * z + 2.06390887954e-2f;
  p = p * z - 5.37397155531e-2f;
  p = p * z + 1.33314422036e-1f;
  p = p * z - 3.33332819422e-1f;
  const float small = p * z * x + x;
  const float signed_big = x < 0.0f ? -big : big;
  return a < 0.625f ? small : signed_big;
}

// Round half to even in the default rounding mode (as torch.round), exact for |x| < 2^22.
inline float round_even_f32(float x) { return (x + 12582912.0f) - 12582912.0f; }

}  // namespace iqrl

// Each kernel entry point is compiled for x86-64-v4 (AVX-512), v3 (AVX2, FMA) and the
// baseline, and the loader picks the one for the CPU (target_clones does not apply to
// templates: one entry point per element type). Elsewhere the compiler's own target.
#if defined(__x86_64__)
#define IQRL_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define IQRL_CLONES
#endif
