// mope permanence warp, fused CPU kernel: the core of mope.permanence.warp.warp_log_odds on the
// filter grid in one pass per output pixel (the torch path spends ~85% of the filter's time in the
// per-op overhead of ~20 small full-image ops and two grid_samples).
//
// It reproduces the torch reference expression by expression in the same float32 operation order
// (built with -ffp-contract=off, so the compiler fuses nothing on its own), and so gives the same
// bits as the torch path on this machine (the tests allow a few flipped margins and 1e-5 in L):
//   * moved point G = A [x, y, 1] D + a0 per component as ((A0 x + A2) + A1 y) D + a0 (A, a0 and
//     the filter-grid intrinsics come from Python, where the torch path builds them);
//   * Zs = clamp_min(Z, 1e-6), g = G / Zs; valid = 1 - max|g| > 0, D > 0, Z > 0 (NaN fails);
//   * grid = nan_to_num(g, 0, 0, 0);
//   * L sample: grid_sample(bilinear, padding_mode=border, align_corners=False) as ATen's
//     vectorised CPU kernel computes it: u = clamp(fma(g + 1, W/2, -0.5), 0, W - 1), corner weights
//     s*e, s*w, n*e, n*w, east/south corners past the edge contribute 0, summed by an fma chain;
//   * occlusion: inverse previous depth (holes -> 0), the 2x2 max of the cell around the point
//     taken as the nearest sample (round half to even, border) of the (h-1, w-1) cell image at
//     g * (w/(w-1), h/(h-1)); d_prev = 1 / max (all holes -> inf, never an occluder);
//     not occluded: d_prev - min(Z (1 - rel), Z - abs) + 1e-12 > 0;
//   * L_w = L_sample * valid.
// One deliberate difference: a previous depth of -inf is a hole here (inverse +0); the torch path
// keeps reciprocal(-inf) = -0 through clamp_min(0) and so treats it as an occluder at -inf.
// Single-threaded on purpose: ~0.3 ms at 320x240 (8 pixels per step), where waking a second thread
// on a busy 2-core machine can cost more than it saves.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "mope/simd.h"

namespace {

using namespace mope::simd;

inline bool finite(float v) { return std::fabs(v) <= std::numeric_limits<float>::max(); }

void check(const at::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), "warp kernel: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, "warp kernel: ", name, " must be float32");
  TORCH_CHECK(t.dim() == dim, "warp kernel: ", name, " must be ", dim, "-D, got ", t.dim(), "-D");
  TORCH_CHECK(t.is_contiguous(), "warp kernel: ", name, " must be contiguous");
}

struct Consts {
  int32_t W, H, w;
  float fW, fH, maxW, maxH;       // L_prev sample: (g + 1) * size / 2 - 0.5, clamped to [0, size-1]
  float cW, cH, cmaxW, cmaxH;     // the same for the (h-1, w-1) image of 2x2 cells
  float sgx, sgy, c_rel, c_abs;   // scale_g, 1 - occlusion_rel, occlusion_abs (as float32)
};

// 8 pixels at a time in the vector extensions of mope/simd.h (AVX2 where built with -mavx2, SSE
// pairs or scalar code otherwise): GCC does not auto-vectorise the loop (indexed loads), and doing
// the arithmetic and the three divisions in lanes is ~5x faster than scalar code. Its fmadd (one
// rounding where built for FMA) is what ATen's vectorised grid_sample does: built with FMA
// contraction in its AVX2/AVX512 kernels, which torch runs on CPUs that have FMA, it rounds its
// unnormalisation and its corner sum that way; elsewhere torch runs its non-FMA default kernels,
// and so do we.

// Pixels [c, c + 8) of one row of the filter grid (cx*, Dc, out, vout hold >= 8 entries).
template <bool OCCL>
inline void warp_chunk(const Consts& k, const float* cx0, const float* cx1, const float* cx2,
                       const float r[3], const float ab[3], const float* Dc, const float* Lb,
                       const float* dcell, float* out, uint8_t* vout) {
  const v8f d = vload(Dc);
  const v8f Gx = (vload(cx0) + r[0]) * d + ab[0];
  const v8f Gy = (vload(cx1) + r[1]) * d + ab[1];
  const v8f Z = (vload(cx2) + r[2]) * d + ab[2];
  const v8f Zs = vselect(Z < 1e-6f, vsplat(1e-6f), Z);  // clamp_min(1e-6); NaN stays NaN
  const v8f gx = Gx / Zs, gy = Gy / Zs;
  // 1 - max(|gx|, |gy|) > 0, D > 0, Z > 0 (NaN fails, like torch's NaN-propagating min/max)
  v8i ok = (gx < 1.0f) & (gx > -1.0f) & (gy < 1.0f) & (gy > -1.0f) & (d > 0.0f) & (Z > 0.0f);
  // nan_to_num(0, 0, 0): x - x is 0 exactly for finite x, NaN for NaN and +-inf
  const v8f qx = vselect((gx - gx) == 0.0f, gx, vsplat(0.0f));
  const v8f qy = vselect((gy - gy) == 0.0f, gy, vsplat(0.0f));

  // bilinear sample of L_prev, border padding (east/south corners past the edge count 0)
  const v8f ux = vclamp(fmadd(qx + 1.0f, vsplat(k.fW), vsplat(-0.5f)), 0.0f, k.maxW);
  const v8f uy = vclamp(fmadd(qy + 1.0f, vsplat(k.fH), vsplat(-0.5f)), 0.0f, k.maxH);
  // floor: truncation, as u >= 0
  const v8i ix = __builtin_convertvector(ux, v8i), iy = __builtin_convertvector(uy, v8i);
  const v8f we = ux - __builtin_convertvector(ix, v8f), e = 1.0f - we;
  const v8f n = uy - __builtin_convertvector(iy, v8f), s = 1.0f - n;
  const v8i east = (ix + 1) < k.W, south = (iy + 1) < k.H;
  const v8i i_nw = iy * k.W + ix;
  const v8i i_ne = i_nw + (east & 1), i_sw = i_nw + (south & k.W), i_se = i_ne + (south & k.W);
  const v8f zero = vsplat(0.0f);
  const v8f v_nw = vgather(Lb, i_nw);
  const v8f v_ne = vselect(east, vgather(Lb, i_ne), zero);
  const v8f v_sw = vselect(south, vgather(Lb, i_sw), zero);
  const v8f v_se = vselect(east & south, vgather(Lb, i_se), zero);
  const v8f lw = fmadd(v_se, n * we, fmadd(v_sw, n * e, fmadd(v_ne, s * we, v_nw * (s * e))));

  if constexpr (OCCL) {
    // nearest cell (round half to even, border) of the (h-1, w-1) image of 2x2 cells, which holds
    // d_prev = 1 / (max inverse depth of the cell) (all holes: +inf, never an occluder)
    const v8f px = round_half_even(
        vclamp(fmadd(qx * k.sgx + 1.0f, vsplat(k.cW), vsplat(-0.5f)), 0.0f, k.cmaxW));
    const v8f py = round_half_even(
        vclamp(fmadd(qy * k.sgy + 1.0f, vsplat(k.cH), vsplat(-0.5f)), 0.0f, k.cmaxH));
    const v8i q = __builtin_convertvector(py, v8i) * (k.w - 1) + __builtin_convertvector(px, v8i);
    const v8f d_prev = vgather(dcell, q);
    // not occluded: d_prev - min(Z (1 - rel), Z - abs) + 1e-12 > 0 (Z is finite where ok holds)
    const v8f t1 = Z * k.c_rel, t2 = Z - k.c_abs;
    const v8f thr = vselect(t1 < t2, t1, t2);
    ok &= ((d_prev - thr) + 1e-12f) > 0.0f;
  }
  const v8f res = lw * vselect(ok, vsplat(1.0f), zero);
  std::memcpy(out, &res, sizeof res);
  for (int l = 0; l < LANES; ++l) vout[l] = ok[l] != 0;
}

// One row of the filter grid; the last partial chunk goes through padded copies (padding lanes
// compute in-range indices, as every index is clamped, and are dropped).
template <bool OCCL>
void warp_row(const Consts& k, const float* colterm, int64_t wpad, const float r[3],
              const float ab[3], const float* Drow, const float* Lb, const float* dcell, float* out,
              uint8_t* vout) {
  const float* cx0 = colterm;
  const float* cx1 = colterm + wpad;
  const float* cx2 = colterm + 2 * wpad;
  int32_t c = 0;
  for (; c + LANES <= k.w; c += LANES)
    warp_chunk<OCCL>(k, cx0 + c, cx1 + c, cx2 + c, r, ab, Drow + c, Lb, dcell, out + c, vout + c);
  if (c < k.w) {
    const int32_t m = k.w - c;
    float dbuf[LANES] = {}, obuf[LANES];
    uint8_t vbuf[LANES];
    std::memcpy(dbuf, Drow + c, sizeof(float) * m);
    warp_chunk<OCCL>(k, cx0 + c, cx1 + c, cx2 + c, r, ab, dbuf, Lb, dcell, obuf, vbuf);
    std::memcpy(out + c, obuf, sizeof(float) * m);
    std::memcpy(vout + c, vbuf, m);
  }
}

}  // namespace

// L (B, H, W) previous log-odds; D (B, h, w) current depth on the filter grid; Dp (B, h, w)
// previous depth on the filter grid, or an empty tensor (no occlusion test); Ks (B, 3, 3)
// intrinsics of the filter grid; A (B, 3, 3), a0 (B, 3): the moved point's (z gx, z gy, z) =
// A [x, y, 1] D + a0. Returns (L_w (B, h, w) float32, valid (B, h, w) bool).
std::vector<at::Tensor> warp(const at::Tensor& L, const at::Tensor& D, const at::Tensor& Dp,
                             const at::Tensor& Ks, const at::Tensor& A, const at::Tensor& a0,
                             double occlusion_rel, double occlusion_abs) {
  check(L, "L_prev", 3);
  check(D, "depth_cur", 3);
  check(Ks, "K", 3);
  check(A, "A", 3);
  check(a0, "a0", 2);
  const int64_t B = L.size(0), H = L.size(1), W = L.size(2);
  const int64_t h = D.size(1), w = D.size(2);
  TORCH_CHECK(D.size(0) == B && Ks.size(0) == B && A.size(0) == B && a0.size(0) == B,
              "warp kernel: all inputs need batch ", B);
  TORCH_CHECK(H >= 2 && W >= 2 && h >= 2 && w >= 2, "warp kernel: images must be at least 2x2");
  TORCH_CHECK(Ks.size(1) == 3 && Ks.size(2) == 3 && A.size(1) == 3 && A.size(2) == 3 &&
              a0.size(1) == 3, "warp kernel: K and A must be (B, 3, 3), a0 (B, 3)");
  const bool occl = Dp.numel() > 0;
  if (occl) {
    check(Dp, "depth_prev", 3);
    TORCH_CHECK(Dp.size(0) == B && Dp.size(1) == h && Dp.size(2) == w,
                "warp kernel: depth_prev must be (B, h, w) like depth_cur");
  }

  at::Tensor Lw = at::empty({B, h, w}, L.options());
  at::Tensor valid = at::empty({B, h, w}, L.options().dtype(at::kBool));
  const float* Lp = L.data_ptr<float>();
  const float* Dptr = D.data_ptr<float>();
  const float* Dpp = occl ? Dp.data_ptr<float>() : nullptr;
  const float* Kp = Ks.data_ptr<float>();
  const float* Ap = A.data_ptr<float>();
  const float* a0p = a0.data_ptr<float>();
  float* out = Lw.data_ptr<float>();
  bool* vout = valid.data_ptr<bool>();

  // constants exactly as the torch path forms them (Python doubles rounded to float32)
  Consts k;
  k.W = static_cast<int32_t>(W);
  k.H = static_cast<int32_t>(H);
  k.w = static_cast<int32_t>(w);
  k.fW = static_cast<float>(W) / 2;
  k.fH = static_cast<float>(H) / 2;
  k.maxW = static_cast<float>(W - 1);
  k.maxH = static_cast<float>(H - 1);
  k.cW = static_cast<float>(w - 1) / 2;
  k.cH = static_cast<float>(h - 1) / 2;
  k.cmaxW = static_cast<float>(w - 2);
  k.cmaxH = static_cast<float>(h - 2);
  k.sgx = static_cast<float>(static_cast<double>(w) / static_cast<double>(w - 1));
  k.sgy = static_cast<float>(static_cast<double>(h) / static_cast<double>(h - 1));
  k.c_rel = static_cast<float>(1.0 - occlusion_rel);
  k.c_abs = static_cast<float>(occlusion_abs);
  TORCH_CHECK(H * W < (int64_t(1) << 31) && h * w < (int64_t(1) << 31),
              "warp kernel: images too large for 32-bit indices");

  {
    pybind11::gil_scoped_release no_gil;
    const int64_t wpad = (w + LANES - 1) / LANES * LANES;  // colterm rows padded to whole chunks
    std::vector<float> colterm(3 * wpad, 0.0f), inv(occl ? h * w : 0);
    std::vector<float> dcell(occl ? (h - 1) * (w - 1) : 0);
    for (int64_t b = 0; b < B; ++b) {
      const float* K = Kp + 9 * b;
      const float* Ab = Ap + 9 * b;
      const float* ab = a0p + 3 * b;
      const float* Lb = Lp + b * H * W;
      // per column: A_k0 x + A_k2 with x = (u + 0.5 - cx) / fx (torch: arange(w) + 0.5)
      for (int64_t c = 0; c < w; ++c) {
        const float x = (static_cast<float>(c) + 0.5f - K[2]) / K[0];
        for (int i = 0; i < 3; ++i) colterm[i * wpad + c] = Ab[3 * i + 0] * x + Ab[3 * i + 2];
      }
      if (occl) {
        // inverse previous depth, holes (<= 0, NaN, inf) -> 0 (nan_to_num, clamp_min(0); -0 -> +0)
        const float* Dpb = Dpp + b * h * w;
        for (int64_t i = 0; i < h * w; ++i) {
          const float r = 1.0f / Dpb[i];
          inv[i] = (finite(r) & (r > 0.0f)) ? r : 0.0f;
        }
        // d_prev of the cells: 1 / the 2x2 max (cell (j, i) covers pixels j..j+1, i..i+1)
        for (int64_t j = 0; j + 1 < h; ++j) {
          const float* r0 = inv.data() + j * w;
          const float* r1 = r0 + w;
          float* dc = dcell.data() + j * (w - 1);
          for (int64_t i = 0; i + 1 < w; ++i) {
            const float m = std::max(std::max(r0[i], r0[i + 1]), std::max(r1[i], r1[i + 1]));
            dc[i] = 1.0f / m;
          }
        }
      }
      for (int64_t r = 0; r < h; ++r) {
        const float y = (static_cast<float>(r) + 0.5f - K[5]) / K[4];
        const float rowterm[3] = {Ab[1] * y, Ab[4] * y, Ab[7] * y};
        const int64_t o = (b * h + r) * w;
        auto* vrow = reinterpret_cast<uint8_t*>(vout + o);
        if (occl)
          warp_row<true>(k, colterm.data(), wpad, rowterm, ab, Dptr + o, Lb, dcell.data(), out + o,
                         vrow);
        else
          warp_row<false>(k, colterm.data(), wpad, rowterm, ab, Dptr + o, Lb, nullptr, out + o,
                          vrow);
      }
    }
  }
  return {Lw, valid};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("warp", &warp, "mope permanence warp (fused CPU kernel)");
}
