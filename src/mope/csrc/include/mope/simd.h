// 8-lane float / int32 vectors in GCC/Clang vector extensions, shared by mope's kernels: AVX2
// registers when built with -mavx2, SSE pairs or scalar code otherwise. One lane is one pixel.
// Lane arithmetic is IEEE float32; comparisons give lane masks (-1 / 0) and are false for NaN.
// Built with -ffp-contract=off: the compiler fuses nothing, fmadd below is the only fused op.
#pragma once

#if defined(__AVX__)
#include <immintrin.h>
#endif
#include <cstdint>
#include <cstring>

namespace mope __attribute__((visibility("hidden"))) {
namespace simd {

typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
constexpr int LANES = 8;

inline v8f vsplat(float x) { return v8f{x, x, x, x, x, x, x, x}; }
inline v8i vsplati(int32_t x) { return v8i{x, x, x, x, x, x, x, x}; }
// unaligned loads and stores (memcpy compiles to one vector move)
inline v8f vload(const float* p) { v8f v; std::memcpy(&v, p, sizeof(v)); return v; }
inline v8i vloadi(const int32_t* p) { v8i v; std::memcpy(&v, p, sizeof(v)); return v; }
inline void vstore(float* p, v8f v) { std::memcpy(p, &v, sizeof(v)); }
inline void vstorei(int32_t* p, v8i v) { std::memcpy(p, &v, sizeof(v)); }

// lane-wise m ? a : b
inline v8f vselect(v8i m, v8f a, v8f b) { return m ? a : b; }
// clamp_max(hi, clamp_min(lo, x)) for finite x (NaN stays NaN)
inline v8f vclamp(v8f x, float lo, float hi) {
  x = vselect(x < lo, vsplat(lo), x);
  return vselect(x > hi, vsplat(hi), x);
}

// base[idx[l]] per lane
inline v8f vgather(const float* base, v8i idx) {
#if defined(__AVX2__)
  return (v8f)_mm256_i32gather_ps(base, (__m256i)idx, 4);
#else
  v8f v;
  for (int l = 0; l < LANES; ++l) v[l] = base[idx[l]];
  return v;
#endif
}

// bit l set iff lane l of the mask (-1 / 0 lanes) is set
inline int movemask(v8i m) {
#if defined(__AVX__)
  return _mm256_movemask_ps(reinterpret_cast<const __m256&>(m));
#else
  int r = 0;
  for (int l = 0; l < LANES; ++l) r |= (m[l] != 0) << l;
  return r;
#endif
}

// a * b + c rounded once where built for FMA (-mfma implies AVX), else two roundings. Used only
// where a kernel says so: never by contraction, so every other expression rounds the same in
// vectorised and scalar code.
inline v8f fmadd(v8f a, v8f b, v8f c) {
#if defined(__FMA__) && defined(__AVX__)
  return reinterpret_cast<v8f>(_mm256_fmadd_ps(reinterpret_cast<__m256>(a),
                                                reinterpret_cast<__m256>(b),
                                                reinterpret_cast<__m256>(c)));
#else
  return a * b + c;
#endif
}

// horizontal sums, pairwise in a fixed order (the same bits whatever the build)
inline float hsum(v8f v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }
inline int32_t hsumi(v8i v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }

// round half to even (nearbyint in the default rounding mode) for 0 <= x < 2^22: adding 1.5 * 2^23
// leaves no fraction bits, and the even constant keeps the tie parity (no -ffast-math here).
inline v8f round_half_even(v8f x) { return (x + 12582912.0f) - 12582912.0f; }

// exp(x), vectorised (std::exp is a libm call; gcc vectorises it only under -ffast-math, which
// breaks NaN handling). Cephes expf polynomial, relative error ~2e-7.
inline v8f vexp(v8f x) {
  const v8f lo = vsplat(-87.f), hi = vsplat(87.f);
  x = x < lo ? lo : x;
  x = x > hi ? hi : x;
  const v8f fx = x * 1.44269504088896341f;
  const v8f n = (fx + 12582912.f) - 12582912.f;  // round to nearest
  // fused (FMA) Horner steps halve the latency of this dependency chain, which bounds the
  // rasteriser's tile loops; its forward and backward call this same function, so they agree
  const v8f r = fmadd(n, vsplat(2.12194440e-4f), x - n * 0.693359375f);
  v8f p = vsplat(1.9875691500e-4f);
  p = fmadd(p, r, vsplat(1.3981999507e-3f));
  p = fmadd(p, r, vsplat(8.3334519073e-3f));
  p = fmadd(p, r, vsplat(4.1665795894e-2f));
  p = fmadd(p, r, vsplat(1.6666665459e-1f));
  p = fmadd(p, r, vsplat(5.0000001201e-1f));
  const v8f y = fmadd(p, r * r, r + 1.f);
  const v8i e = (__builtin_convertvector(n, v8i) + 127) << 23;
  return y * reinterpret_cast<const v8f&>(e);
}

}  // namespace simd
}  // namespace mope
