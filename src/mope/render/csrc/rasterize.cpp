// mope CPU Gaussian rasteriser: EWA projection, depth sort, tile binning, front-to-back
// compositing and the analytic backward pass, with gsplat 1.5.3's constants so that the cpu and
// cuda backends produce the same images.
//
// Layout and parallelism (why it is fast on a few cores):
//   * projection / culling / binning / sorting are native (through torch ops they cost ~1/3 of the
//     time);
//   * compositing is "Gaussian outer, pixel inner" per 16x16 tile: the tile's per-pixel state
//     (transmittance, colour, ...) stays in L1, each Gaussian is read once per tile, and the pixel
//     loop covers only the Gaussian's extent box (where alpha >= 1/255 can hold; pixels outside
//     are skipped by the 1/255 rule anyway), 8 pixels of a row at a time in SIMD lanes
//     (mope/simd.h), branch-free except for cheap whole-chunk skips;
//   * tiles are handed to threads dynamically (mope/thread_pool.h); the backward pass writes each
//     (tile, Gaussian) pair's gradient into that pair's own slot and reduces the slots per
//     Gaussian afterwards, so there are no data races and results are deterministic.
//
// Stages. forward: project_gaussian (per Gaussian) -> bin_by_tile (depth sort, tile lists) ->
// composite_tile (per tile). backward: tile_pair_gradients (per tile, back to front) ->
// reduce_pairs -> projection_backward (per Gaussian, the chain rule through project_one in
// double) -> pose_gradient. Each keeps the floating-point operation order of the single
// functions it was split from (no output changed by a bit), so keep it when editing.
#include <torch/extension.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <vector>

#include "mope/mat3.h"
#include "mope/simd.h"
#include "mope/thread_pool.h"

namespace {

using namespace mope;
using namespace mope::simd;

// MOPE_RASTER_PROFILE=1 prints per-phase wall times (for benchmarking the kernel itself).
struct PhaseTimer {
  bool on = std::getenv("MOPE_RASTER_PROFILE") != nullptr;
  std::chrono::steady_clock::time_point t = std::chrono::steady_clock::now();
  std::clock_t c = std::clock();  // process CPU time: robust when other jobs share the cores
  void lap(const char* what) {
    if (!on) return;
    auto now = std::chrono::steady_clock::now();
    const std::clock_t cn = std::clock();
    std::fprintf(stderr, "[mope raster] %-22s wall %8.3f ms  cpu %8.3f ms\n", what,
                 std::chrono::duration<double, std::milli>(now - t).count(),
                 1e3 * double(cn - c) / CLOCKS_PER_SEC);
    t = now;
    c = cn;
  }
};

constexpr int TILE = 16;
constexpr int TPIX = TILE * TILE;
constexpr float ALPHA_MIN = 1.f / 255.f;  // contributions below are skipped (gsplat)
constexpr float ALPHA_MAX = 0.999f;       // alpha clamp (gsplat)
constexpr float T_MIN = 1e-4f;            // stop when transmittance would fall to this (gsplat)
constexpr int GD = 16;  // floats per projected Gaussian: mx my ca cb cc op r g b z hx hy lvl, padded to 64 B
constexpr int PREFETCH = 8;  // Gaussians fetched ahead in the tile loops
constexpr int NG = 10;  // per-pair gradient slots: mx my ca cb cc op r g b z
constexpr int CHUNKS = TPIX / LANES;  // 32 chunks of 8 pixels per tile (a tile row is 2 chunks)

struct Camera {
  float R[9], t[3];
  float fx, fy, cx, cy;
  float lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;
  int W, H, tiles_x, tiles_y;
  float near_plane, far_plane;
};

Camera make_camera(const at::Tensor& viewmat, const at::Tensor& K, int W, int H, double near_plane,
                   double far_plane) {
  Camera c;
  auto v = viewmat.accessor<float, 2>();
  auto k = K.accessor<float, 2>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[i * 3 + j] = v[i][j];
    c.t[i] = v[i][3];
  }
  c.fx = k[0][0]; c.fy = k[1][1]; c.cx = k[0][2]; c.cy = k[1][2];
  // gsplat's fov clamp of x/z, y/z to 1.3x the tan-fov limits (persp_proj)
  const float tan_fov_x = 0.5f * W / c.fx, tan_fov_y = 0.5f * H / c.fy;
  c.lim_x_pos = (W - c.cx) / c.fx + 0.3f * tan_fov_x;
  c.lim_x_neg = c.cx / c.fx + 0.3f * tan_fov_x;
  c.lim_y_pos = (H - c.cy) / c.fy + 0.3f * tan_fov_y;
  c.lim_y_neg = c.cy / c.fy + 0.3f * tan_fov_y;
  c.W = W; c.H = H;
  c.tiles_x = (W + TILE - 1) / TILE;
  c.tiles_y = (H + TILE - 1) / TILE;
  c.near_plane = static_cast<float>(near_plane);
  c.far_plane = static_cast<float>(far_plane);
  return c;
}

// The Gaussians' parameters (N rows each), as the caller passed them.
struct Gaussians {
  int64_t N;
  const float *means, *quats, *log_scales, *opacity_logits;
};

Gaussians gaussians_of(const at::Tensor& means, const at::Tensor& quats,
                       const at::Tensor& log_scales, const at::Tensor& opacity_logits) {
  return {means.size(0), means.data_ptr<float>(), quats.data_ptr<float>(),
          log_scales.data_ptr<float>(), opacity_logits.data_ptr<float>()};
}

// Pixel bounds of a tile: X0, Y0 its first pixel, X1, Y1 its last one inside the image.
struct TileRect {
  int X0, Y0, X1, Y1;
};

inline TileRect tile_rect(const Camera& cam, int64_t tile) {
  const int tx = static_cast<int>(tile % cam.tiles_x), ty = static_cast<int>(tile / cam.tiles_x);
  const int X0 = tx * TILE, Y0 = ty * TILE;
  return {X0, Y0, std::min(X0 + TILE, cam.W) - 1, std::min(Y0 + TILE, cam.H) - 1};
}

// The part of a projected Gaussian's pixel box (its extents hx, hy around the mean) inside a
// tile, in tile pixel coordinates (columns c0..c1, rows r0..r1); empty when c0 > c1 or r0 > r1.
struct Box {
  int c0, c1, r0, r1;
  bool empty() const { return c0 > c1 || r0 > r1; }
};

inline Box box_in_tile(const TileRect& t, float mx, float my, float hx, float hy) {
  return {std::max(t.X0, static_cast<int>(std::floor(mx - hx))) - t.X0,
          std::min(t.X1, static_cast<int>(std::ceil(mx + hx))) - t.X0,
          std::max(t.Y0, static_cast<int>(std::floor(my - hy))) - t.Y0,
          std::min(t.Y1, static_cast<int>(std::ceil(my + hy))) - t.Y0};
}

// pixel-centre offsets of the 8 lanes of a chunk
inline v8f lane_centres() { return v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f}; }

// ---------------------------------------------------------------------------------------------
// Projection of one Gaussian (EWA). Returns false if culled.
// T = float in the forward pass (gsplat's arithmetic); T = double when the backward pass
// recomputes it: the chain rule through a near-singular 2D covariance (thin, elongated splats)
// loses too much in float32.
template <typename T>
struct Proj {
  T pc[3];
  T Rq[9], qn[4], s[3], M[9], cov[9], covc[9], J[6];
  T cov2d[3];  // a b c of cov2d incl. eps2d
  T tx, ty;
};

// gsplat 1.5.3 (ProjectionEWA3DGSFused.cu): cull outside [near, far], det <= 0, opacity < 1/255;
// opacity-aware per-axis extents r = ceil(sqrt(2 ln(255 op)) * sqrt(cov2d_xx)) (at most 3.33
// sigma; exactly the box where alpha >= 1/255 can hold); cull if off-screen.
// kGeometryOnly (the backward pass, for Gaussians the forward kept): fill P up to cov2d, no
// culling tests (a borderline one could flip in double) and no extents.
template <typename T, bool kGeometryOnly = false>
inline bool project_one(const Camera& c, const float* mean, const float* quat, const float* ls,
                        float op, float eps2d, Proj<T>& P, float* gd, int& rx, int& ry) {
  T R[9];
  for (int i = 0; i < 9; ++i) R[i] = c.R[i];
  mat3_affine(R, mean, c.t, P.pc);  // camera frame
  const T x = P.pc[0], y = P.pc[1], z = P.pc[2];
  rx = ry = 0;
  if (!kGeometryOnly && !(z >= c.near_plane && z <= c.far_plane)) return false;
  // covariance cov = M M^T, M = Rq diag(s), in the camera frame covc = R cov R^T
  quat_to_rotmat(quat, P.Rq, P.qn);
  for (int j = 0; j < 3; ++j) P.s[j] = std::exp(ls[j]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.M[i * 3 + j] = P.Rq[i * 3 + j] * P.s[j];
  mat_mul_bt<3, 3, 3>(P.M, P.M, P.cov);
  T RS[9];  // R * cov
  mat_mul<3, 3, 3>(R, P.cov, RS);
  mat_mul_bt<3, 3, 3>(RS, R, P.covc);
  // perspective Jacobian at the fov-clamped point, cov2d = J covc J^T + eps2d I
  const T rz = T(1) / z, rz2 = rz * rz;
  P.tx = z * std::min<T>(c.lim_x_pos, std::max<T>(-c.lim_x_neg, x * rz));
  P.ty = z * std::min<T>(c.lim_y_pos, std::max<T>(-c.lim_y_neg, y * rz));
  T* J = P.J;  // 2x3 row-major
  J[0] = c.fx * rz; J[1] = 0; J[2] = -c.fx * P.tx * rz2;
  J[3] = 0; J[4] = c.fy * rz; J[5] = -c.fy * P.ty * rz2;
  T JS[6];  // J * covc
  mat_mul<2, 3, 3>(J, P.covc, JS);
  T S[4];  // JS J^T
  mat_mul_bt<2, 3, 2>(JS, J, S);
  const T a = S[0] + eps2d, b = S[1], cc = S[3] + eps2d;
  P.cov2d[0] = a; P.cov2d[1] = b; P.cov2d[2] = cc;
  if (kGeometryOnly) return true;
  // culling and extents
  const T det = a * cc - b * b;
  if (!(det > 0.f)) return false;
  if (!(op >= ALPHA_MIN)) return false;
  const float extend = std::min(3.33f, std::sqrt(2.f * std::log(op / ALPHA_MIN)));
  const float rxf = std::ceil(extend * std::sqrt(float(a))), ryf = std::ceil(extend * std::sqrt(float(cc)));
  if (rxf <= 0.f && ryf <= 0.f) return false;
  const float u = float(c.fx * x * rz + c.cx), v = float(c.fy * y * rz + c.cy);
  if (u + rxf <= 0 || u - rxf >= c.W || v + ryf <= 0 || v - ryf >= c.H) return false;
  // a splat wider than 1e7 px covers the whole image anyway; keep the int conversion defined
  rx = static_cast<int>(std::min(rxf, 1e7f));
  ry = static_cast<int>(std::min(ryf, 1e7f));
  // 2D mean, conic = inverse(cov2d), depth
  const T idet = T(1) / det;
  gd[0] = u; gd[1] = v;
  gd[2] = float(cc * idet); gd[3] = float(-b * idet); gd[4] = float(a * idet);
  gd[9] = float(z);
  return true;
}

// ---------------------------------------------------------------------------------------------
// Forward stage 1: project Gaussian g into its row gd of the projected data (GD floats), its
// radius pr (0 = culled) and its tile rectangle rect (tx0 ty0 tx1 ty1, ends exclusive).
inline void project_gaussian(const Camera& cam, const Gaussians& in, const float* colors,
                             float eps2d, int64_t g, Proj<float>& P, float* gd, int* pr,
                             int* rect) {
  std::memset(gd, 0, GD * sizeof(float));  // culled rows stay defined (never read)
  const float op = 1.f / (1.f + std::exp(-in.opacity_logits[g]));
  int rx, ry;
  if (!project_one(cam, in.means + g * 3, in.quats + g * 4, in.log_scales + g * 3, op, eps2d, P,
                   gd, rx, ry)) {
    *pr = 0;
    return;
  }
  *pr = std::max(rx, ry);
  gd[5] = op;
  gd[6] = colors[g * 3]; gd[7] = colors[g * 3 + 1]; gd[8] = colors[g * 3 + 2];
  // pixel box inside a tile: the extents are where alpha >= 1/255 can hold; +1 px margin
  gd[10] = rx + 1.f;
  gd[11] = ry + 1.f;
  gd[12] = std::log(op / ALPHA_MIN);  // alpha >= 1/255  <=>  sigma <= lvl
  // gsplat's tile rectangle (IntersectTile.cu), ends exclusive
  const float tu = gd[0] / TILE, tv = gd[1] / TILE;
  const float trx = rx / static_cast<float>(TILE), try_ = ry / static_cast<float>(TILE);
  auto clampi = [](float f, int hi) { return static_cast<int>(std::min<float>(std::max<float>(f, 0.f), hi)); };
  rect[0] = clampi(std::floor(tu - trx), cam.tiles_x);
  rect[1] = clampi(std::floor(tv - try_), cam.tiles_y);
  rect[2] = clampi(std::ceil(tu + trx), cam.tiles_x);
  rect[3] = clampi(std::ceil(tv + try_), cam.tiles_y);
}

// Forward stage 2 (part): the visible Gaussians' ids in depth order, by one stable radix sort of
// their z (ties keep id order, as gsplat's stable global sort).
std::vector<int32_t> depth_order(int64_t N, const float* pg, const int* pr) {
  std::vector<uint32_t> key, key2;
  std::vector<int32_t> order, order2;
  for (int64_t g = 0; g < N; ++g) {
    if (pr[g] == 0) continue;
    uint32_t zb;
    std::memcpy(&zb, pg + g * GD + 9, 4);  // z > 0: float bits order like the floats
    key.push_back(zb);
    order.push_back(static_cast<int32_t>(g));
  }
  const size_t nv = key.size();
  key2.resize(nv);
  order2.resize(nv);
  constexpr int RBITS = 11, RBUCKETS = 1 << RBITS;  // 3 passes cover the 32 key bits
  std::vector<uint32_t> hist(RBUCKETS);
  for (int shift = 0; shift < 32; shift += RBITS) {
    std::fill(hist.begin(), hist.end(), 0u);
    for (size_t i = 0; i < nv; ++i) hist[(key[i] >> shift) & (RBUCKETS - 1)]++;
    uint32_t sum = 0;
    for (int b = 0; b < RBUCKETS; ++b) {
      const uint32_t c = hist[b];
      hist[b] = sum;
      sum += c;
    }
    for (size_t i = 0; i < nv; ++i) {  // stable scatter
      const uint32_t d = hist[(key[i] >> shift) & (RBUCKETS - 1)]++;
      key2[d] = key[i];
      order2[d] = order[i];
    }
    key.swap(key2);
    order.swap(order2);
  }
  return order;
}

// The tile lists: offsets (ntiles + 1,) int64 into ids (n_isect,) int32, each tile's Gaussians
// in depth order.
struct Bins {
  at::Tensor offsets, ids;
};

// Forward stage 2: per-tile counts and offsets, then the tile lists filled in depth order, so
// every tile's list comes out sorted (as gsplat's global sort by tile | depth) without a
// comparison sort per tile.
Bins bin_by_tile(const Camera& cam, int64_t N, const float* pg, const int* pr, const int* prect,
                 const at::TensorOptions& iopt) {
  const int ntiles = cam.tiles_x * cam.tiles_y;
  std::vector<int64_t> tile_count(ntiles + 1, 0);
  for (int64_t g = 0; g < N; ++g) {
    if (pr[g] == 0) continue;
    const int* rc = prect + g * 4;
    for (int ty = rc[1]; ty < rc[3]; ++ty)
      for (int tx = rc[0]; tx < rc[2]; ++tx) tile_count[ty * cam.tiles_x + tx]++;
  }
  Bins bins;
  bins.offsets = at::zeros({ntiles + 1}, iopt.dtype(at::kLong));
  int64_t* poff = bins.offsets.data_ptr<int64_t>();
  for (int t = 0; t < ntiles; ++t) poff[t + 1] = poff[t] + tile_count[t];
  const int64_t n_isect = poff[ntiles];
  bins.ids = at::empty({n_isect}, iopt);
  int* pids = bins.ids.data_ptr<int>();
  const std::vector<int32_t> order = depth_order(N, pg, pr);
  std::vector<int64_t> cursor(poff, poff + ntiles);
  for (size_t i = 0; i < order.size(); ++i) {
    const int32_t g = order[i];
    const int* rc = prect + static_cast<int64_t>(g) * 4;
    for (int ty = rc[1]; ty < rc[3]; ++ty)
      for (int tx = rc[0]; tx < rc[2]; ++tx) pids[cursor[ty * cam.tiles_x + tx]++] = g;
  }
  return bins;
}

// Per-pixel outputs of the forward pass (H, W): colour (3 channels), depth numerator sum w z,
// alpha, final transmittance, and the number of Gaussians of the pixel's tile list up to the
// last one composited there (the backward pass's start).
struct ImageOut {
  float *color, *depth_num, *alpha, *T_final;
  int* last;
};

// Front-to-back state of one tile's pixels (p = row * TILE + column; lane masks are -1 / 0).
struct CompositeTile {
  alignas(32) float T[TPIX], C0[TPIX], C1[TPIX], C2[TPIX], D[TPIX];
  alignas(32) int32_t act[TPIX], lst[TPIX];
  int32_t chunk_act[CHUNKS];  // live pixels per 8-pixel chunk: done chunks are skipped
  int n_active = 0;

  void init(const TileRect& t) {
    for (int p = 0; p < TPIX; ++p) {
      const int px = t.X0 + p % TILE, py = t.Y0 + p / TILE;
      T[p] = 1.f; C0[p] = C1[p] = C2[p] = D[p] = 0.f; lst[p] = 0;
      act[p] = (px <= t.X1 && py <= t.Y1) ? -1 : 0;  // pixels outside the image never live
    }
    for (int ch = 0; ch < CHUNKS; ++ch) {
      chunk_act[ch] = -hsumi(vloadi(act + ch * LANES));
      n_active += chunk_act[ch];
    }
  }

  // Composite the k-th Gaussian of the tile's list (projected data gd) into the pixels of its
  // box. A pixel stops (before this Gaussian) where its transmittance would fall to T_MIN.
  void add(const TileRect& t, const float* gd, int64_t k, int64_t& n_evals) {
    const float mx = gd[0], my = gd[1], ca = gd[2], cb = gd[3], cc = gd[4], op = gd[5];
    const float cr = gd[6], cg = gd[7], cbl = gd[8], z = gd[9], hx = gd[10], hy = gd[11];
    const Box box = box_in_tile(t, mx, my, hx, hy);
    if (box.empty()) return;
    const v8f lane = lane_centres();
    const v8i kk = vsplati(static_cast<int32_t>(k + 1));
    // a chunk none of whose lanes reaches sigma <= ln(255 op) cannot reach alpha >= 1/255:
    // skipped before the exp (small margin: the exact per-lane test follows)
    const float lvl = gd[12] * 1.0001f + 1e-6f;
    const float hca = 0.5f * ca;
    for (int r = box.r0; r <= box.r1; ++r) {
      const float dy = my - (t.Y0 + r + 0.5f);
      // sigma = 0.5 (ca dx^2 + cc dy^2) + cb dx dy = dx (0.5 ca dx + cb dy) + 0.5 cc dy^2
      const float bdy = cb * dy, cdy = 0.5f * cc * dy * dy;
      for (int h = box.c0 / LANES; h <= box.c1 / LANES; ++h) {
        const int ch = r * (TILE / LANES) + h;
        if (chunk_act[ch] == 0) continue;
        const int p = ch * LANES;
        ++n_evals;
        const v8f dx = (mx - static_cast<float>(t.X0 + h * LANES)) - lane;
        const v8f sigma = dx * (hca * dx + bdy) + cdy;
        if (movemask(sigma <= lvl) == 0) continue;  // all lanes below alpha 1/255: skip the exp
        v8f a = op * vexp(-sigma);
        a = a < ALPHA_MAX ? a : vsplat(ALPHA_MAX);
        const v8f Tp = vload(T + p);
        const v8f nT = Tp * (1.f - a);
        v8i ok = vloadi(act + p) & (sigma >= 0.f) & (a >= ALPHA_MIN);
        if (movemask(ok) == 0) continue;  // common: the chunk is outside the splat's 1/255 level
        const v8i stop = ok & (nT <= T_MIN);
        const int stopm = movemask(stop);
        if (stopm != 0) {  // rare: some pixels finish here (this Gaussian is not composited)
          ok &= ~stop;
          vstorei(act + p, vloadi(act + p) & ~stop);
          const int nstop = __builtin_popcount(stopm);
          chunk_act[ch] -= nstop;
          n_active -= nstop;
        }
        const v8f w = ok ? a * Tp : vsplat(0.f);
        vstore(C0 + p, fmadd(w, vsplat(cr), vload(C0 + p)));
        vstore(C1 + p, fmadd(w, vsplat(cg), vload(C1 + p)));
        vstore(C2 + p, fmadd(w, vsplat(cbl), vload(C2 + p)));
        vstore(D + p, fmadd(w, vsplat(z), vload(D + p)));
        vstore(T + p, ok ? nT : Tp);
        vstorei(lst + p, ok ? kk : vloadi(lst + p));
      }
    }
  }

  // the tile's pixels inside the image, background behind the remaining transmittance
  void write(const TileRect& t, int W, const float bg[3], const ImageOut& img) const {
    for (int p = 0; p < TPIX; ++p) {
      const int px = t.X0 + p % TILE, py = t.Y0 + p / TILE;
      if (px > t.X1 || py > t.Y1) continue;
      const int64_t o = static_cast<int64_t>(py) * W + px;
      img.color[o * 3 + 0] = C0[p] + T[p] * bg[0];
      img.color[o * 3 + 1] = C1[p] + T[p] * bg[1];
      img.color[o * 3 + 2] = C2[p] + T[p] * bg[2];
      img.depth_num[o] = D[p];
      img.alpha[o] = 1.f - T[p];
      img.T_final[o] = T[p];
      img.last[o] = lst[p];
    }
  }
};

// Forward stage 3: front-to-back compositing of one tile's list (ids[off, off + cnt)) into its
// pixels. Returns the chunk evaluations (profiling).
int64_t composite_tile(const Camera& cam, int64_t tile, const float* pg, const int64_t* poff,
                       const int* pids, const float bg[3], const ImageOut& img) {
  const int64_t off = poff[tile], cnt = poff[tile + 1] - poff[tile];
  const TileRect t = tile_rect(cam, tile);
  CompositeTile s;
  s.init(t);
  int64_t n_evals = 0;
  for (int64_t k = 0; k < cnt && s.n_active > 0; ++k) {
    // the Gaussians of a tile are scattered in memory: fetch a few ahead (the loads were the
    // single hottest instruction without this)
    if (k + PREFETCH < cnt) __builtin_prefetch(pg + static_cast<int64_t>(pids[off + k + PREFETCH]) * GD);
    s.add(t, pg + static_cast<int64_t>(pids[off + k]) * GD, k, n_evals);
  }
  s.write(t, cam.W, bg, img);
  return n_evals;
}

// ---------------------------------------------------------------------------------------------
// Backward stage 1 state: one tile's pixels, visited back to front (p = row * TILE + column).
struct GradientTile {
  // T: transmittance behind the Gaussian being visited (starts at T_final); V0 V1 V2 VD: the
  // incoming gradient of colour and depth numerator; TfVA = T_final (v_alpha - bg . v): the part
  // of dL/da_i that comes from the end of the ray
  alignas(32) float T[TPIX], TfVA[TPIX], V0[TPIX], V1[TPIX], V2[TPIX], VD[TPIX];
  // BV = sum over the Gaussians behind (already visited) of w_j (c_j . v): the incoming
  // gradient v of a pixel is fixed, so one dot-product buffer replaces four channel buffers
  alignas(32) float BV[TPIX];
  alignas(32) int32_t lst[TPIX];
  int32_t chunk_last[CHUNKS];  // chunks whose pixels all stopped before Gaussian k are skipped
  int32_t max_last = 0;

  // pT, plast: the forward's T_final and last; pvc, pvD, pvA: the gradients of colour, depth
  // numerator and alpha (H, W)
  void init(const TileRect& t, int W, const float bg[3], const float* pT, const int* plast,
            const float* pvc, const float* pvD, const float* pvA) {
    for (int p = 0; p < TPIX; ++p) {
      const int px = t.X0 + p % TILE, py = t.Y0 + p / TILE;
      BV[p] = 0.f;
      if (px > t.X1 || py > t.Y1) {
        T[p] = 1.f; TfVA[p] = V0[p] = V1[p] = V2[p] = VD[p] = 0.f; lst[p] = 0;
        continue;
      }
      const int64_t o = static_cast<int64_t>(py) * W + px;
      T[p] = pT[o];
      V0[p] = pvc[o * 3]; V1[p] = pvc[o * 3 + 1]; V2[p] = pvc[o * 3 + 2];
      VD[p] = pvD[o];
      // d alpha_pix / d a_i = T_final / (1 - a_i); the background term enters with the opposite sign
      TfVA[p] = pT[o] * (pvA[o] - (bg[0] * V0[p] + bg[1] * V1[p] + bg[2] * V2[p]));
      lst[p] = plast[o];
    }
    for (int ch = 0; ch < CHUNKS; ++ch) {
      int32_t m = 0;
      for (int l = 0; l < LANES; ++l) m = std::max(m, lst[ch * LANES + l]);
      chunk_last[ch] = m;
      max_last = std::max(max_last, m);
    }
  }

  // Gradients of the k-th Gaussian of the tile's list (projected data gd) w.r.t. its 2D
  // parameters into out[NG] (zero where it was composited into no pixel of the tile), and
  // the pixels' state moved in front of it.
  void add(const TileRect& t, const float* gd, int64_t k, float* out) {
    const float mx = gd[0], my = gd[1], ca = gd[2], cb = gd[3], cc = gd[4], op = gd[5];
    const float cr = gd[6], cg = gd[7], cbl = gd[8], z = gd[9], hx = gd[10], hy = gd[11];
    const Box box = box_in_tile(t, mx, my, hx, hy);
    if (box.empty()) return;
    const v8f lane = lane_centres();
    const v8i kk = vsplati(static_cast<int32_t>(k));
    const v8f zero = vsplat(0.f);
    // dL/dsigma moments: conic, mean and opacity gradients are linear in sum vs, sum vs dx,
    // sum vs dx^2 (dy is fixed per row), so the chunk loop accumulates only those three
    v8f a_r = zero, a_g = zero, a_b = zero, a_z = zero;
    v8f acc_v = zero, acc_vx = zero, acc_vxx = zero, acc_vy = zero, acc_vxy = zero, acc_vyy = zero;
    // a chunk none of whose lanes reaches sigma <= ln(255 op) cannot reach alpha >= 1/255:
    // skipped before the exp (small margin: the exact per-lane test follows)
    const float lvl = gd[12] * 1.0001f + 1e-6f;
    const float hca = 0.5f * ca;
    for (int r = box.r0; r <= box.r1; ++r) {
      const float dy = my - (t.Y0 + r + 0.5f);
      // sigma = 0.5 (ca dx^2 + cc dy^2) + cb dx dy = dx (0.5 ca dx + cb dy) + 0.5 cc dy^2
      const float bdy = cb * dy, cdy = 0.5f * cc * dy * dy;
      v8f rv = zero, rvx = zero;
      for (int h = box.c0 / LANES; h <= box.c1 / LANES; ++h) {
        const int ch = r * (TILE / LANES) + h;
        if (k >= chunk_last[ch]) continue;
        const int p = ch * LANES;
        const v8f dx = (mx - static_cast<float>(t.X0 + h * LANES)) - lane;
        const v8f sigma = dx * (hca * dx + bdy) + cdy;
        if (movemask(sigma <= lvl) == 0) continue;  // all lanes below alpha 1/255
        const v8f vis = vexp(-sigma);
        const v8f a_raw = op * vis;
        const v8f a = a_raw < ALPHA_MAX ? a_raw : vsplat(ALPHA_MAX);
        const v8i ok = (kk < vloadi(lst + p)) & (sigma >= 0.f) & (a >= ALPHA_MIN);
        if (movemask(ok) == 0) continue;  // nothing composited here: no gradient, T unchanged
        const v8f ra = 1.f / (1.f - a);
        const v8f Tc = vload(T + p);
        const v8f Tb = Tc * ra;  // transmittance in front of this Gaussian
        const v8f fac = ok ? a * Tb : zero;
        const v8f v0 = vload(V0 + p), v1 = vload(V1 + p), v2 = vload(V2 + p), vd = vload(VD + p);
        const v8f cv = fmadd(vsplat(cr), v0, fmadd(vsplat(cg), v1, fmadd(vsplat(cbl), v2, z * vd)));
        const v8f bv = vload(BV + p);
        // dL/da_i = T_i (c_i . v) - (sum_{j>i} w_j c_j . v + T_final (v_alpha - bg . v)) / (1 - a_i)
        const v8f vA = fmadd(Tb, cv, ra * (vload(TfVA + p) - bv));
        const v8i live = ok & (a_raw <= ALPHA_MAX);  // a clamped alpha has zero gradient
        const v8f vs = live ? -(a_raw * vA) : zero;   // dL/dsigma
        a_r = fmadd(fac, v0, a_r); a_g = fmadd(fac, v1, a_g);
        a_b = fmadd(fac, v2, a_b); a_z = fmadd(fac, vd, a_z);
        const v8f vsx = vs * dx;
        rv += vs;
        rvx += vsx;
        acc_vxx = fmadd(vsx, dx, acc_vxx);
        vstore(BV + p, fmadd(fac, cv, bv));
        vstore(T + p, ok ? Tb : Tc);
      }
      acc_v += rv; acc_vy = fmadd(vsplat(dy), rv, acc_vy); acc_vyy = fmadd(vsplat(dy * dy), rv, acc_vyy);
      acc_vx += rvx; acc_vxy = fmadd(vsplat(dy), rvx, acc_vxy);
    }
    // sigma = 0.5 ca dx^2 + cb dx dy + 0.5 cc dy^2, dx = mx - px, dy = my - py; a = op e^-sigma
    const float sv = hsum(acc_v), svx = hsum(acc_vx), svy = hsum(acc_vy);
    out[0] = ca * svx + cb * svy;
    out[1] = cb * svx + cc * svy;
    out[2] = 0.5f * hsum(acc_vxx);
    out[3] = hsum(acc_vxy);
    out[4] = 0.5f * hsum(acc_vyy);
    out[5] = -sv / op;  // dL/dop = sum vis vA = -sum vs / op
    out[6] = hsum(a_r); out[7] = hsum(a_g); out[8] = hsum(a_b); out[9] = hsum(a_z);
  }
};

// The forward pass's outputs that the backward pass reads.
struct ForwardState {
  const float* gdata;   // (N, GD) projected Gaussians
  const int* radii;     // (N,) 0 = culled
  const int64_t* offsets;
  const int* ids;       // tile lists
  const int* last;      // (H, W)
  const float* T_final; // (H, W)
};

// Backward stage 1: the gradients of one tile's (tile, Gaussian) pairs w.r.t. the Gaussians' 2D
// parameters, back to front, into their slots ppg[(off + k) * NG] (each pair its own slot).
void tile_pair_gradients(const Camera& cam, int64_t tile, const ForwardState& f, const float bg[3],
                         const float* pvc, const float* pvD, const float* pvA, float* ppg) {
  const int64_t off = f.offsets[tile], cnt = f.offsets[tile + 1] - f.offsets[tile];
  if (cnt == 0) return;
  const TileRect t = tile_rect(cam, tile);
  GradientTile s;
  s.init(t, cam.W, bg, f.T_final, f.last, pvc, pvD, pvA);
  for (int64_t k = cnt - 1; k >= 0; --k) {
    float* out = ppg + (off + k) * NG;
    for (int j = 0; j < NG; ++j) out[j] = 0.f;
    if (k >= s.max_last) continue;
    if (k >= PREFETCH) __builtin_prefetch(f.gdata + static_cast<int64_t>(f.ids[off + k - PREFETCH]) * GD);
    s.add(t, f.gdata + static_cast<int64_t>(f.ids[off + k]) * GD, k, out);
  }
}

// Backward stage 2: pair slots -> per-Gaussian 2D gradients (N, NG), serially in pair order
// (deterministic).
std::vector<float> reduce_pairs(int64_t N, int64_t n_isect, const int* pids, const float* ppg) {
  std::vector<float> g2(static_cast<size_t>(N) * NG, 0.f);
  for (int64_t i = 0; i < n_isect; ++i) {
    float* dst = g2.data() + static_cast<int64_t>(pids[i]) * NG;
    const float* src = ppg + i * NG;
    for (int j = 0; j < NG; ++j) dst[j] += src[j];
  }
  return g2;
}

// ---------------------------------------------------------------------------------------------
// Backward stage 3: the chain rule through project_one for one Gaussian, in double, one step per
// forward step (last to first).

// conic = inverse(cov2d): dL/dcov2d = -Ci G Ci with G the symmetric gradient matrix of the conic
// (G2 = the 2D gradients: ca cb cc at 2 3 4). V: the symmetric 2x2 dL/dcov2d.
inline void conic_backward(const Proj<double>& P, const float* G2, double V[4]) {
  const double det = P.cov2d[0] * P.cov2d[2] - P.cov2d[1] * P.cov2d[1];
  const double ca = P.cov2d[2] / det, cb = -P.cov2d[1] / det, cc = P.cov2d[0] / det;
  const double G00 = G2[2], G01 = 0.5f * G2[3], G11 = G2[4];
  // Ci G
  const double m00 = ca * G00 + cb * G01, m01 = ca * G01 + cb * G11;
  const double m10 = cb * G00 + cc * G01, m11 = cb * G01 + cc * G11;
  // -(Ci G) Ci
  const double V00 = -(m00 * ca + m01 * cb), V01 = -(m00 * cb + m01 * cc);
  const double V11 = -(m10 * cb + m11 * cc);
  V[0] = V00; V[1] = V01; V[2] = V01; V[3] = V11;
}

// cov2d = J covc J^T: v_covc = J^T V J, v_J = 2 V J covc
inline void cov2d_backward(const Proj<double>& P, const double V[4], double v_covc[9],
                           double v_J[6]) {
  const double* J = P.J;
  double VJ[6];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j) VJ[i * 3 + j] = V[i * 2] * J[j] + V[i * 2 + 1] * J[3 + j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) v_covc[i * 3 + j] = J[i] * VJ[j] + J[3 + i] * VJ[3 + j];
  double VJS[6];  // VJ covc
  mat_mul<2, 3, 3>(VJ, P.covc, VJS);
  for (int i = 0; i < 6; ++i) v_J[i] = 2.f * VJS[i];
}

// mean2d and J (through the fov clamp) -> the camera-frame mean pc (G2: mx my at 0 1, z at 9)
inline void mean_backward(const Camera& cam, const Proj<double>& P, const float* G2,
                          const double v_J[6], double v_pc[3]) {
  const double x = P.pc[0], y = P.pc[1], z = P.pc[2];
  const double rz = 1.0 / z, rz2 = rz * rz, rz3 = rz2 * rz;
  v_pc[0] = cam.fx * rz * G2[0];
  v_pc[1] = cam.fy * rz * G2[1];
  v_pc[2] = -(cam.fx * x * G2[0] + cam.fy * y * G2[1]) * rz2 + G2[9];
  const double xr = x * rz, yr = y * rz;
  if (xr <= cam.lim_x_pos && xr >= -cam.lim_x_neg) v_pc[0] += -cam.fx * rz2 * v_J[2];
  else v_pc[2] += -cam.fx * rz3 * v_J[2] * P.tx;
  if (yr <= cam.lim_y_pos && yr >= -cam.lim_y_neg) v_pc[1] += -cam.fy * rz2 * v_J[5];
  else v_pc[2] += -cam.fy * rz3 * v_J[5] * P.ty;
  v_pc[2] += -cam.fx * rz2 * v_J[0] - cam.fy * rz2 * v_J[4] +
             2.f * cam.fx * P.tx * rz3 * v_J[2] + 2.f * cam.fy * P.ty * rz3 * v_J[5];
}

// pc = R p + t: the world mean's gradient vm (3) and the view's vR (9 rotation entries, then 3
// translation), set here
inline void view_backward(const float* R, const double v_pc[3], const float* mean, float* vm,
                          float* vR) {
  mat3_tvec(R, v_pc, vm);
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) vR[i * 3 + j] = v_pc[i] * mean[j];
    vR[9 + i] = v_pc[i];
  }
}

// covc = R cov R^T: v_cov = R^T v_covc R, v_R += 2 v_covc R cov
inline void covc_backward(const float* R, const Proj<double>& P, const double v_covc[9],
                          float* vR, double v_cov[9]) {
  double t1[9];  // v_covc R
  mat_mul<3, 3, 3>(v_covc, R, t1);
  double t1c[9];  // v_covc R cov
  mat_mul<3, 3, 3>(t1, P.cov, t1c);
  for (int i = 0; i < 9; ++i) vR[i] += 2.f * t1c[i];
  mat_mul_at<3, 3, 3>(R, t1, v_cov);
}

// cov = M M^T, M = Rq diag(s): v_M = 2 v_cov M; the log-scales' gradient vs (3, ds/dls = s) and
// Gq = dL/dRq
inline void cov_backward(const Proj<double>& P, const double v_cov[9], float* vs, double Gq[9]) {
  double v_covM[9];
  mat_mul<3, 3, 3>(v_cov, P.M, v_covM);
  double v_M[9];
  for (int i = 0; i < 9; ++i) v_M[i] = 2.f * v_covM[i];
  for (int j = 0; j < 3; ++j) {
    double acc = 0;
    for (int i = 0; i < 3; ++i) {
      Gq[i * 3 + j] = v_M[i * 3 + j] * P.s[j];
      acc += v_M[i * 3 + j] * P.Rq[i * 3 + j];
    }
    vs[j] = acc * P.s[j];
  }
}

// rotation matrix of the normalised quaternion -> quaternion, then through the normalisation
// (q: the quaternion as passed; vq (4) set here)
inline void quat_backward(const Proj<double>& P, const double Gq[9], const float* q, float* vq) {
  const double w = P.qn[0], qx = P.qn[1], qy = P.qn[2], qz = P.qn[3];
  double vqn[4];
  vqn[0] = 2.f * (-qz * Gq[1] + qy * Gq[2] + qz * Gq[3] - qx * Gq[5] - qy * Gq[6] + qx * Gq[7]);
  vqn[1] = 2.f * (qy * Gq[1] + qz * Gq[2] + qy * Gq[3] - 2.f * qx * Gq[4] - w * Gq[5] +
                  qz * Gq[6] + w * Gq[7] - 2.f * qx * Gq[8]);
  vqn[2] = 2.f * (-2.f * qy * Gq[0] + qx * Gq[1] + w * Gq[2] + qx * Gq[3] + qz * Gq[5] -
                  w * Gq[6] + qz * Gq[7] - 2.f * qy * Gq[8]);
  vqn[3] = 2.f * (-2.f * qz * Gq[0] - w * Gq[1] + qx * Gq[2] + w * Gq[3] - 2.f * qz * Gq[4] +
                  qy * Gq[5] + qx * Gq[6] + qy * Gq[7]);
  const double qnorm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
  const double dotq = vqn[0] * w + vqn[1] * qx + vqn[2] * qy + vqn[3] * qz;
  for (int i = 0; i < 4; ++i) vq[i] = (vqn[i] - dotq * P.qn[i]) / qnorm;
}

// The per-Gaussian gradients (N rows each): means, quats, log-scales, opacity logits, colours,
// and the view's per-Gaussian terms (12: rotation then translation), summed by pose_gradient.
struct GaussianGrads {
  float *means, *quats, *log_scales, *logit, *colors, *view;
};

// Backward stage 3: all gradients of Gaussian g from its 2D gradients G2 (NG); zeros if culled.
inline void projection_backward(const Camera& cam, const Gaussians& in, const ForwardState& f,
                                float eps2d, int64_t g, const float* G2, Proj<double>& P,
                                const GaussianGrads& out) {
  float* vm = out.means + g * 3;
  float* vq = out.quats + g * 4;
  float* vs = out.log_scales + g * 3;
  float* vc = out.colors + g * 3;
  float* vR = out.view + g * 12;
  if (f.radii[g] == 0) {
    std::memset(vm, 0, 3 * sizeof(float));
    std::memset(vq, 0, 4 * sizeof(float));
    std::memset(vs, 0, 3 * sizeof(float));
    out.logit[g] = 0.f;
    std::memset(vc, 0, 3 * sizeof(float));
    std::memset(vR, 0, 12 * sizeof(float));
    return;
  }
  float gd_tmp[GD];
  int rx, ry;
  project_one<double, true>(cam, in.means + g * 3, in.quats + g * 4, in.log_scales + g * 3,
                            f.gdata[g * GD + 5], eps2d, P, gd_tmp, rx, ry);
  const double op = f.gdata[g * GD + 5];
  out.logit[g] = G2[5] * op * (1.f - op);
  vc[0] = G2[6]; vc[1] = G2[7]; vc[2] = G2[8];
  double V[4], v_covc[9], v_J[6], v_pc[3], v_cov[9], Gq[9];
  conic_backward(P, G2, V);
  cov2d_backward(P, V, v_covc, v_J);
  mean_backward(cam, P, G2, v_J, v_pc);
  view_backward(cam.R, v_pc, in.means + g * 3, vm, vR);
  covc_backward(cam.R, P, v_covc, vR, v_cov);
  cov_backward(P, v_cov, vs, Gq);
  quat_backward(P, Gq, in.quats + g * 4, vq);
}

// Backward stage 4: the view matrix's gradient (4, 4), the sum of the per-Gaussian terms in a
// fixed order (deterministic for any thread count), accumulated in double.
at::Tensor pose_gradient(int64_t N, const float* vv, const at::TensorOptions& fopt) {
  double acc[12] = {0};
  for (int64_t g = 0; g < N; ++g)
    for (int j = 0; j < 12; ++j) acc[j] += vv[g * 12 + j];
  at::Tensor v_viewmat = at::zeros({4, 4}, fopt);
  float* pvm = v_viewmat.data_ptr<float>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) pvm[i * 4 + j] = static_cast<float>(acc[i * 3 + j]);
    pvm[i * 4 + 3] = static_cast<float>(acc[9 + i]);
  }
  return v_viewmat;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
std::vector<at::Tensor> forward(const at::Tensor& means, const at::Tensor& quats,
                                const at::Tensor& log_scales, const at::Tensor& opacity_logits,
                                const at::Tensor& colors, const at::Tensor& viewmat,
                                const at::Tensor& K, int64_t width, int64_t height,
                                const at::Tensor& background, double near_plane, double far_plane,
                                double eps2d) {
  const Gaussians in = gaussians_of(means, quats, log_scales, opacity_logits);
  const int64_t N = in.N;
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const Camera cam = make_camera(viewmat, K, W, H, near_plane, far_plane);
  const int ntiles = cam.tiles_x * cam.tiles_y;
  auto fopt = means.options();
  auto iopt = fopt.dtype(at::kInt);
  const float* pbg = background.data_ptr<float>();
  const float bg[3] = {pbg[0], pbg[1], pbg[2]};

  // at::empty, never at::zeros/fill here: torch fills large tensors with an OpenMP region, and
  // each such fork/join can cost a scheduler time slice on shared cores. Every entry that is
  // read later is written by the stages below.
  at::Tensor gdata = at::empty({N, GD}, fopt);
  at::Tensor radii = at::empty({N}, iopt);
  at::Tensor rects = at::empty({N, 4}, iopt);  // tile rect tx0 ty0 tx1 ty1 (exclusive ends); visible only
  const float* pcol = colors.data_ptr<float>();
  float* pg = gdata.data_ptr<float>();
  int* pr = radii.data_ptr<int>();
  int* prect = rects.data_ptr<int>();

  PhaseTimer timer;
  // 1. projection + culling + tile rectangles (parallel over Gaussians)
  dynamic_for(N, 2048, work_threads(N, 8192), [&](int64_t b, int64_t e, int) {
    Proj<float> P;
    for (int64_t g = b; g < e; ++g)
      project_gaussian(cam, in, pcol, static_cast<float>(eps2d), g, P, pg + g * GD, pr + g,
                       prect + g * 4);
  });
  timer.lap("fwd projection");

  // 2. binning: depth order, tile lists
  const Bins bins = bin_by_tile(cam, N, pg, pr, prect, iopt);
  const int64_t* poff = bins.offsets.data_ptr<int64_t>();
  const int* pids = bins.ids.data_ptr<int>();
  const int64_t n_isect = bins.ids.size(0);
  timer.lap("fwd binning");

  // 3. per tile: front-to-back compositing
  at::Tensor color = at::empty({H, W, 3}, fopt);
  at::Tensor depth_num = at::empty({H, W}, fopt);
  at::Tensor alpha = at::empty({H, W}, fopt);
  at::Tensor T_final = at::empty({H, W}, fopt);
  at::Tensor last = at::empty({H, W}, iopt);
  const ImageOut img{color.data_ptr<float>(), depth_num.data_ptr<float>(),
                     alpha.data_ptr<float>(), T_final.data_ptr<float>(), last.data_ptr<int>()};
  std::atomic<int64_t> g_evals{0};
  each_dynamic(ntiles, work_threads(n_isect, 4096), [&](int64_t tile) {
    g_evals += composite_tile(cam, tile, pg, poff, pids, bg, img);
  });
  timer.lap("fwd composite");
  if (timer.on) std::fprintf(stderr, "[mope raster] chunk evals %lld\n", (long long)g_evals.load());
  return {color, depth_num, alpha, radii, gdata, bins.offsets, bins.ids, last, T_final};
}

// ---------------------------------------------------------------------------------------------
std::vector<at::Tensor> backward(const at::Tensor& means, const at::Tensor& quats,
                                 const at::Tensor& log_scales, const at::Tensor& opacity_logits,
                                 const at::Tensor& viewmat, const at::Tensor& K, int64_t width,
                                 int64_t height, const at::Tensor& background,
                                 double near_plane, double far_plane, double eps2d,
                                 const at::Tensor& gdata, const at::Tensor& radii,
                                 const at::Tensor& offsets, const at::Tensor& ids,
                                 const at::Tensor& last, const at::Tensor& T_final,
                                 const at::Tensor& v_color, const at::Tensor& v_depth_num,
                                 const at::Tensor& v_alpha) {
  const Gaussians in = gaussians_of(means, quats, log_scales, opacity_logits);
  const int64_t N = in.N;
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const Camera cam = make_camera(viewmat, K, W, H, near_plane, far_plane);
  const int ntiles = cam.tiles_x * cam.tiles_y;
  auto fopt = means.options();
  const ForwardState f{gdata.data_ptr<float>(), radii.data_ptr<int>(),
                       offsets.data_ptr<int64_t>(), ids.data_ptr<int>(), last.data_ptr<int>(),
                       T_final.data_ptr<float>()};
  const float* pvc = v_color.data_ptr<float>();
  const float* pvD = v_depth_num.data_ptr<float>();
  const float* pvA = v_alpha.data_ptr<float>();
  const float* pbg = background.data_ptr<float>();
  const float bg[3] = {pbg[0], pbg[1], pbg[2]};
  const int64_t n_isect = ids.size(0);

  PhaseTimer timer;
  // 1. per tile, back to front: gradients w.r.t. each pair's 2D parameters
  at::Tensor pair_grad = at::empty({n_isect, NG}, fopt);
  float* ppg = pair_grad.data_ptr<float>();
  each_dynamic(ntiles, work_threads(n_isect, 4096), [&](int64_t tile) {
    tile_pair_gradients(cam, tile, f, bg, pvc, pvD, pvA, ppg);
  });
  timer.lap("bwd tiles");

  // 2. reduce pairs -> Gaussians (serial, deterministic)
  const std::vector<float> g2 = reduce_pairs(N, n_isect, f.ids, ppg);
  timer.lap("bwd pair reduce");

  // 3. per-Gaussian chain rule through the projection (parallel, no shared writes)
  // at::empty (see forward); culled Gaussians get their zeros in the loop
  at::Tensor v_means = at::empty({N, 3}, fopt);
  at::Tensor v_quats = at::empty({N, 4}, fopt);
  at::Tensor v_ls = at::empty({N, 3}, fopt);
  at::Tensor v_logit = at::empty({N}, fopt);
  at::Tensor v_colors = at::empty({N, 3}, fopt);
  at::Tensor v_view_per = at::empty({N, 12}, fopt);
  const GaussianGrads out{v_means.data_ptr<float>(), v_quats.data_ptr<float>(),
                          v_ls.data_ptr<float>(), v_logit.data_ptr<float>(),
                          v_colors.data_ptr<float>(), v_view_per.data_ptr<float>()};
  dynamic_for(N, 1024, work_threads(N, 4096), [&](int64_t b, int64_t e, int) {
    Proj<double> P;
    for (int64_t g = b; g < e; ++g)
      projection_backward(cam, in, f, static_cast<float>(eps2d), g, g2.data() + g * NG, P, out);
  });
  timer.lap("bwd projection");

  // 4. pose gradient
  at::Tensor v_viewmat = pose_gradient(N, out.view, fopt);
  return {v_means, v_quats, v_ls, v_logit, v_colors, v_viewmat};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "mope cpu rasteriser forward");
  m.def("backward", &backward, "mope cpu rasteriser backward");
}
