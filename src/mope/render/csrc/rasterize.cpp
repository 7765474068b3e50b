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
//     are skipped by the 1/255 rule anyway), 8 pixels of a row at a time in SIMD lanes (GCC
//     vector extensions), branch-free except for cheap whole-chunk skips;
//   * tiles are handed to threads dynamically (an atomic counter; plain std::threads, see
//     LoopPool); the backward pass writes each (tile, Gaussian) pair's gradient into that
//     pair's own slot and reduces the slots per Gaussian afterwards, so there are no data races
//     and results are deterministic.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#if defined(__SSE2__)
#include <pmmintrin.h>
#include <xmmintrin.h>
#endif
#if defined(__AVX__)
#include <immintrin.h>
#endif
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <condition_variable>
#include <functional>
#include <memory>
#include <mutex>
#include <system_error>
#include <thread>
#include <unistd.h>
#include <vector>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <ctime>

namespace {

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

// 8-lane vectors (GCC/Clang vector extensions: AVX2 registers when built with -mavx2, two SSE
// registers otherwise). One lane = one pixel of a tile row (16 px = 2 chunks).
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
constexpr int LANES = 8;
constexpr int CHUNKS = TPIX / LANES;  // 32 chunks of 8 pixels per tile

inline v8f vsplat(float x) { return v8f{x, x, x, x, x, x, x, x}; }
inline v8i vsplati(int32_t x) { return v8i{x, x, x, x, x, x, x, x}; }
inline v8f vload(const float* p) { v8f v; std::memcpy(&v, p, sizeof(v)); return v; }
inline v8i vloadi(const int32_t* p) { v8i v; std::memcpy(&v, p, sizeof(v)); return v; }
inline void vstore(float* p, v8f v) { std::memcpy(p, &v, sizeof(v)); }
inline void vstorei(int32_t* p, v8i v) { std::memcpy(p, &v, sizeof(v)); }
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
// a * b + c, fused where the CPU has FMA. Used explicitly, never by contraction
// (-ffp-contract=off): in accumulations that feed no skip/stop decision (colour, depth,
// gradients) and in vexp, which both passes share; every expression that decides a skip or stop
// is spelled the same, unfused, in the forward and the backward pass.
inline v8f fmadd(v8f a, v8f b, v8f c) {
#if defined(__FMA__)
  return reinterpret_cast<v8f>(_mm256_fmadd_ps(reinterpret_cast<__m256>(a), reinterpret_cast<__m256>(b),
                                                reinterpret_cast<__m256>(c)));
#else
  return a * b + c;
#endif
}
inline float hsum(v8f v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }
inline int32_t hsumi(v8i v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }

// exp(x), vectorised (std::exp is a libm call; gcc vectorises it only under -ffast-math, which we
// avoid because it breaks NaN handling). Cephes expf polynomial, relative error ~2e-7.
inline v8f vexp(v8f x) {
  const v8f lo = vsplat(-87.f), hi = vsplat(87.f);
  x = x < lo ? lo : x;
  x = x > hi ? hi : x;
  const v8f fx = x * 1.44269504088896341f;
  const v8f n = (fx + 12582912.f) - 12582912.f;  // round to nearest
  // fused (FMA) Horner steps halve the latency of this dependency chain, which bounds the
  // tile loops; forward and backward call this same function, so they still agree exactly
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

template <typename T>
inline void quat_to_rotmat(const float* q, T* R, T* qn) {
  const T n = std::max<T>(std::sqrt(T(q[0]) * q[0] + T(q[1]) * q[1] + T(q[2]) * q[2] + T(q[3]) * q[3]), T(1e-12));
  const T w = q[0] / n, x = q[1] / n, y = q[2] / n, z = q[3] / n;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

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

// Flush denormals to zero inside the kernels (restored on exit): masked-out lanes (far tails,
// exp(-87) * opacity * T) are subnormal and would otherwise run ~100x slower; results are
// unaffected at float32 tolerance.
struct DenormalGuard {
#if defined(__SSE2__)
  unsigned int saved = _mm_getcsr();
  DenormalGuard() { _mm_setcsr(saved | 0x8040); }  // FTZ | DAZ
  ~DenormalGuard() { _mm_setcsr(saved); }
#endif
};

// Parallel loops on a small pool of our own threads instead of at::parallel_for. Torch's
// OpenMP workers busy-wait after every parallel region (libgomp's default spin policy): on
// shared cores (another job keeping both busy) a spinning worker steals the time slices of the
// thread doing real work, and the region's end waits for a descheduled thread; measured 2-10x
// slower with 2 threads than with 1. Here idle workers sleep on a condition variable, all work
// is handed out dynamically, and the caller waits only for blocks that a worker has actually
// claimed, never for a worker to wake up (if none does, the caller does every block itself).
// Results do not depend on which thread ran what.
struct LoopJob {
  std::function<void(int64_t, int64_t, int)> fn;  // called only for claimed blocks < n
  int64_t n = 0, grain = 1;
  std::atomic<int64_t> next{0}, remaining{0};      // items not claimed yet / not finished yet
  std::mutex m;
  std::condition_variable cv;
  bool finished = false;
  void work(int worker) {
    DenormalGuard guard;
    for (int64_t b = next.fetch_add(grain); b < n; b = next.fetch_add(grain)) {
      const int64_t e = std::min(n, b + grain);
      fn(b, e, worker);
      if (remaining.fetch_sub(e - b) == e - b) {
        std::lock_guard<std::mutex> lk(m);
        finished = true;
        cv.notify_all();
      }
    }
  }
};

class LoopPool {
 public:
  // the process's pool (a fresh one after fork(): the parent's threads do not exist there)
  static LoopPool& get() {
    static std::mutex mu;
    static LoopPool* pool = nullptr;
    std::lock_guard<std::mutex> lk(mu);
    if (pool == nullptr || pool->pid_ != getpid()) pool = new LoopPool();  // never freed: workers outlive callers
    return *pool;
  }
  // offer job to up to `helpers` pool threads (started on demand)
  void offer(const std::shared_ptr<LoopJob>& job, int helpers) {
    std::lock_guard<std::mutex> lk(m_);
    while (static_cast<int>(nthreads_) < helpers) {
      const int id = static_cast<int>(nthreads_) + 1;
      try {
        std::thread([this, id] { loop(id); }).detach();
      } catch (const std::system_error&) {  // no more threads: the caller does the work
        break;
      }
      ++nthreads_;
    }
    job_ = job;
    ++gen_;
    cv_.notify_all();
  }

 private:
  LoopPool() : pid_(getpid()) {}
  void loop(int id) {
    uint64_t seen = 0;
    for (;;) {
      std::shared_ptr<LoopJob> job;
      {
        std::unique_lock<std::mutex> lk(m_);
        cv_.wait(lk, [&] { return gen_ != seen; });
        seen = gen_;
        job = job_;
      }
      if (job) job->work(id);
    }
  }
  pid_t pid_;
  std::mutex m_;
  std::condition_variable cv_;
  std::shared_ptr<LoopJob> job_;
  uint64_t gen_ = 0;
  size_t nthreads_ = 0;
};

// Worker threads for a job: torch's intra-op thread count (torch.set_num_threads), but one
// thread for small jobs, where waking threads costs more than it saves.
inline int work_threads(int64_t work, int64_t min_work) {
  return work < min_work ? 1 : std::max(1, at::get_num_threads());
}

// fn(b, e, worker) over [0, n) in blocks of `grain` items, handed out dynamically (tiles have
// very uneven work; a preempted thread must not hold a fixed share).
template <typename F>
void dynamic_for(int64_t n, int64_t grain, int nworkers, const F& fn) {
  if (nworkers <= 1 || n <= grain) {
    DenormalGuard guard;
    if (n > 0) fn(int64_t(0), n, 0);
    return;
  }
  auto job = std::make_shared<LoopJob>();
  job->fn = [&fn](int64_t b, int64_t e, int w) { fn(b, e, w); };
  job->n = n;
  job->grain = grain;
  job->remaining = n;
  LoopPool::get().offer(job, nworkers - 1);
  job->work(0);
  std::unique_lock<std::mutex> lk(job->m);
  job->cv.wait(lk, [&] { return job->finished; });
}

// fn(item) for each item in [0, n), one item at a time (dynamic_for with grain 1)
template <typename F>
void each_dynamic(int64_t n, int nworkers, const F& fn) {
  dynamic_for(n, 1, nworkers, [&](int64_t b, int64_t e, int) {
    for (int64_t i = b; i < e; ++i) fn(i);
  });
}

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
  for (int i = 0; i < 3; ++i)
    P.pc[i] = R[i * 3] * mean[0] + R[i * 3 + 1] * mean[1] + R[i * 3 + 2] * mean[2] + c.t[i];
  const T x = P.pc[0], y = P.pc[1], z = P.pc[2];
  rx = ry = 0;
  if (!kGeometryOnly && !(z >= c.near_plane && z <= c.far_plane)) return false;
  quat_to_rotmat(quat, P.Rq, P.qn);
  for (int j = 0; j < 3; ++j) P.s[j] = std::exp(ls[j]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.M[i * 3 + j] = P.Rq[i * 3 + j] * P.s[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      T acc = 0;
      for (int k = 0; k < 3; ++k) acc += P.M[i * 3 + k] * P.M[j * 3 + k];
      P.cov[i * 3 + j] = acc;
    }
  T RS[9];  // R * cov
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      T acc = 0;
      for (int k = 0; k < 3; ++k) acc += R[i * 3 + k] * P.cov[k * 3 + j];
      RS[i * 3 + j] = acc;
    }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      T acc = 0;
      for (int k = 0; k < 3; ++k) acc += RS[i * 3 + k] * R[j * 3 + k];
      P.covc[i * 3 + j] = acc;
    }
  const T rz = T(1) / z, rz2 = rz * rz;
  P.tx = z * std::min<T>(c.lim_x_pos, std::max<T>(-c.lim_x_neg, x * rz));
  P.ty = z * std::min<T>(c.lim_y_pos, std::max<T>(-c.lim_y_neg, y * rz));
  T* J = P.J;  // 2x3 row-major
  J[0] = c.fx * rz; J[1] = 0; J[2] = -c.fx * P.tx * rz2;
  J[3] = 0; J[4] = c.fy * rz; J[5] = -c.fy * P.ty * rz2;
  T JS[6];  // J * covc
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j) {
      T acc = 0;
      for (int k = 0; k < 3; ++k) acc += J[i * 3 + k] * P.covc[k * 3 + j];
      JS[i * 3 + j] = acc;
    }
  T a = 0, b = 0, cc = 0;
  for (int k = 0; k < 3; ++k) {
    a += JS[k] * J[k];
    b += JS[k] * J[3 + k];
    cc += JS[3 + k] * J[3 + k];
  }
  a += eps2d; cc += eps2d;
  P.cov2d[0] = a; P.cov2d[1] = b; P.cov2d[2] = cc;
  if (kGeometryOnly) return true;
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
  const T idet = T(1) / det;
  gd[0] = u; gd[1] = v;
  gd[2] = float(cc * idet); gd[3] = float(-b * idet); gd[4] = float(a * idet);
  gd[9] = float(z);
  return true;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
std::vector<at::Tensor> forward(const at::Tensor& means, const at::Tensor& quats,
                                const at::Tensor& log_scales, const at::Tensor& opacity_logits,
                                const at::Tensor& colors, const at::Tensor& viewmat,
                                const at::Tensor& K, int64_t width, int64_t height,
                                const at::Tensor& background, double near_plane, double far_plane,
                                double eps2d) {
  const int64_t N = means.size(0);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const Camera cam = make_camera(viewmat, K, W, H, near_plane, far_plane);
  const int ntiles = cam.tiles_x * cam.tiles_y;
  auto fopt = means.options();
  auto iopt = fopt.dtype(at::kInt);

  // at::empty, never at::zeros/fill here: torch fills large tensors with an OpenMP region, and
  // each such fork/join can cost a scheduler time slice on shared cores. Every entry that is
  // read later is written by the loops below.
  at::Tensor gdata = at::empty({N, GD}, fopt);
  at::Tensor radii = at::empty({N}, iopt);
  at::Tensor rects = at::empty({N, 4}, iopt);  // tile rect tx0 ty0 tx1 ty1 (exclusive ends); visible only
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = log_scales.data_ptr<float>();
  const float* po = opacity_logits.data_ptr<float>();
  const float* pcol = colors.data_ptr<float>();
  float* pg = gdata.data_ptr<float>();
  int* pr = radii.data_ptr<int>();
  int* prect = rects.data_ptr<int>();

  PhaseTimer timer;
  std::atomic<int64_t> g_evals{0};
  // 1. projection + culling + tile rectangles (parallel over Gaussians)
  dynamic_for(N, 2048, work_threads(N, 8192), [&](int64_t b, int64_t e, int) {
    Proj<float> P;
    for (int64_t g = b; g < e; ++g) {
      float* gd = pg + g * GD;
      std::memset(gd, 0, GD * sizeof(float));  // culled rows stay defined (never read)
      const float op = 1.f / (1.f + std::exp(-po[g]));
      int rx, ry;
      if (!project_one(cam, pm + g * 3, pq + g * 4, ps + g * 3, op, static_cast<float>(eps2d), P, gd,
                       rx, ry)) {
        pr[g] = 0;
        continue;
      }
      pr[g] = std::max(rx, ry);
      gd[5] = op;
      gd[6] = pcol[g * 3]; gd[7] = pcol[g * 3 + 1]; gd[8] = pcol[g * 3 + 2];
      // pixel box inside a tile: the extents are where alpha >= 1/255 can hold; +1 px margin
      gd[10] = rx + 1.f;
      gd[11] = ry + 1.f;
      gd[12] = std::log(op / ALPHA_MIN);  // alpha >= 1/255  <=>  sigma <= lvl
      // gsplat's tile rectangle (IntersectTile.cu), ends exclusive
      const float tu = gd[0] / TILE, tv = gd[1] / TILE;
      const float trx = rx / static_cast<float>(TILE), try_ = ry / static_cast<float>(TILE);
      auto clampi = [](float f, int hi) { return static_cast<int>(std::min<float>(std::max<float>(f, 0.f), hi)); };
      prect[g * 4 + 0] = clampi(std::floor(tu - trx), cam.tiles_x);
      prect[g * 4 + 1] = clampi(std::floor(tv - try_), cam.tiles_y);
      prect[g * 4 + 2] = clampi(std::ceil(tu + trx), cam.tiles_x);
      prect[g * 4 + 3] = clampi(std::ceil(tv + try_), cam.tiles_y);
    }
  });

  timer.lap("fwd projection");
  // 2. binning: per-tile counts, offsets, fill in Gaussian order
  std::vector<int64_t> tile_count(ntiles + 1, 0);
  for (int64_t g = 0; g < N; ++g) {
    if (pr[g] == 0) continue;
    const int* rc = prect + g * 4;
    for (int ty = rc[1]; ty < rc[3]; ++ty)
      for (int tx = rc[0]; tx < rc[2]; ++tx) tile_count[ty * cam.tiles_x + tx]++;
  }
  at::Tensor offsets = at::zeros({ntiles + 1}, fopt.dtype(at::kLong));
  int64_t* poff = offsets.data_ptr<int64_t>();
  for (int t = 0; t < ntiles; ++t) poff[t + 1] = poff[t] + tile_count[t];
  const int64_t n_isect = poff[ntiles];
  // Depth order: one stable radix sort of the visible Gaussians by depth (ties keep id order),
  // then the tile lists are filled in that order, so every tile's list comes out sorted (as
  // gsplat's global sort by tile | depth) without a comparison sort per tile.
  at::Tensor ids = at::empty({n_isect}, iopt);
  int* pids = ids.data_ptr<int>();
  {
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
    std::vector<int64_t> cursor(poff, poff + ntiles);
    for (size_t i = 0; i < nv; ++i) {
      const int32_t g = order[i];
      const int* rc = prect + static_cast<int64_t>(g) * 4;
      for (int ty = rc[1]; ty < rc[3]; ++ty)
        for (int tx = rc[0]; tx < rc[2]; ++tx) pids[cursor[ty * cam.tiles_x + tx]++] = g;
    }
  }

  timer.lap("fwd binning");
  // 3. outputs
  at::Tensor color = at::empty({H, W, 3}, fopt);
  at::Tensor depth_num = at::empty({H, W}, fopt);
  at::Tensor alpha = at::empty({H, W}, fopt);
  at::Tensor T_final = at::empty({H, W}, fopt);
  at::Tensor last = at::empty({H, W}, iopt);
  at::Tensor isect_count = at::empty({n_isect}, iopt);
  float* pcolor = color.data_ptr<float>();
  float* pD = depth_num.data_ptr<float>();
  float* pA = alpha.data_ptr<float>();
  float* pT = T_final.data_ptr<float>();
  int* plast = last.data_ptr<int>();
  int* pic = isect_count.data_ptr<int>();
  const float* pbg = background.data_ptr<float>();
  const float bg0 = pbg[0], bg1 = pbg[1], bg2 = pbg[2];

  // 4. per tile: front-to-back compositing.
  each_dynamic(ntiles, work_threads(n_isect, 4096), [&](int64_t tile) {
    const int64_t off = poff[tile], cnt = poff[tile + 1] - poff[tile];
    std::memset(pic + off, 0, static_cast<size_t>(cnt) * sizeof(int));
    const int tx = static_cast<int>(tile % cam.tiles_x), ty = static_cast<int>(tile / cam.tiles_x);
    const int X0 = tx * TILE, Y0 = ty * TILE;
    const int X1 = std::min(X0 + TILE, W) - 1, Y1 = std::min(Y0 + TILE, H) - 1;  // inclusive
    alignas(32) float T[TPIX], C0[TPIX], C1[TPIX], C2[TPIX], D[TPIX];
    alignas(32) int32_t act[TPIX], lst[TPIX];
    int32_t chunk_act[CHUNKS];  // live pixels per 8-pixel chunk: done chunks are skipped
    int n_active = 0;
    for (int p = 0; p < TPIX; ++p) {
      const int px = X0 + p % TILE, py = Y0 + p / TILE;
      T[p] = 1.f; C0[p] = C1[p] = C2[p] = D[p] = 0.f; lst[p] = 0;
      act[p] = (px <= X1 && py <= Y1) ? -1 : 0;  // lane masks are -1 / 0
    }
    for (int ch = 0; ch < CHUNKS; ++ch) {
      chunk_act[ch] = -hsumi(vloadi(act + ch * LANES));
      n_active += chunk_act[ch];
    }
    const v8f lane = v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f};
    int64_t n_evals = 0;
    for (int64_t k = 0; k < cnt && n_active > 0; ++k) {
      // the Gaussians of a tile are scattered in memory: fetch a few ahead (the loads were the
      // single hottest instruction without this)
      if (k + PREFETCH < cnt) __builtin_prefetch(pg + static_cast<int64_t>(pids[off + k + PREFETCH]) * GD);
      const float* gd = pg + static_cast<int64_t>(pids[off + k]) * GD;
      const float mx = gd[0], my = gd[1], ca = gd[2], cb = gd[3], cc = gd[4], op = gd[5];
      const float cr = gd[6], cg = gd[7], cbl = gd[8], z = gd[9], hx = gd[10], hy = gd[11];
      const int c0 = std::max(X0, static_cast<int>(std::floor(mx - hx))) - X0;
      const int c1 = std::min(X1, static_cast<int>(std::ceil(mx + hx))) - X0;
      const int r0 = std::max(Y0, static_cast<int>(std::floor(my - hy))) - Y0;
      const int r1 = std::min(Y1, static_cast<int>(std::ceil(my + hy))) - Y0;
      if (c0 > c1 || r0 > r1) continue;
      const v8i kk = vsplati(static_cast<int32_t>(k + 1));
      v8i npix = vsplati(0);
      // a chunk none of whose lanes reaches sigma <= ln(255 op) cannot reach alpha >= 1/255:
      // skipped before the exp (small margin: the exact per-lane test follows)
      const float lvl = gd[12] * 1.0001f + 1e-6f;
      const float hca = 0.5f * ca;
      for (int r = r0; r <= r1; ++r) {
        const float dy = my - (Y0 + r + 0.5f);
        // sigma = 0.5 (ca dx^2 + cc dy^2) + cb dx dy = dx (0.5 ca dx + cb dy) + 0.5 cc dy^2
        const float bdy = cb * dy, cdy = 0.5f * cc * dy * dy;
        for (int h = c0 / LANES; h <= c1 / LANES; ++h) {
          const int ch = r * (TILE / LANES) + h;
          if (chunk_act[ch] == 0) continue;
          const int p = ch * LANES;
          ++n_evals;
          const v8f dx = (mx - static_cast<float>(X0 + h * LANES)) - lane;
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
          npix -= ok;
        }
      }
      pic[off + k] = hsumi(npix);
    }
    g_evals += n_evals;
    for (int p = 0; p < TPIX; ++p) {
      const int px = X0 + p % TILE, py = Y0 + p / TILE;
      if (px > X1 || py > Y1) continue;
      const int64_t o = static_cast<int64_t>(py) * W + px;
      pcolor[o * 3 + 0] = C0[p] + T[p] * bg0;
      pcolor[o * 3 + 1] = C1[p] + T[p] * bg1;
      pcolor[o * 3 + 2] = C2[p] + T[p] * bg2;
      pD[o] = D[p];
      pA[o] = 1.f - T[p];
      pT[o] = T[p];
      plast[o] = lst[p];
    }
  });

  timer.lap("fwd composite");
  if (timer.on) std::fprintf(stderr, "[mope raster] chunk evals %lld\n", (long long)g_evals.load());
  // 6. pixel counts per Gaussian (reduce the per-pair counts)
  at::Tensor pixel_count = at::empty({N}, iopt);
  int* ppc = pixel_count.data_ptr<int>();
  std::memset(ppc, 0, static_cast<size_t>(N) * sizeof(int));
  for (int64_t i = 0; i < n_isect; ++i) ppc[pids[i]] += pic[i];

  timer.lap("fwd pixel counts");
  return {color, depth_num, alpha, radii, pixel_count, gdata, offsets, ids, last, T_final};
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
  const int64_t N = means.size(0);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const Camera cam = make_camera(viewmat, K, W, H, near_plane, far_plane);
  const int ntiles = cam.tiles_x * cam.tiles_y;
  auto fopt = means.options();
  const float* pg = gdata.data_ptr<float>();
  const int64_t* poff = offsets.data_ptr<int64_t>();
  const int* pids = ids.data_ptr<int>();
  const int* plast = last.data_ptr<int>();
  const float* pT = T_final.data_ptr<float>();
  const float* pvc = v_color.data_ptr<float>();
  const float* pvD = v_depth_num.data_ptr<float>();
  const float* pvA = v_alpha.data_ptr<float>();
  const float* pbg = background.data_ptr<float>();
  const float bg0 = pbg[0], bg1 = pbg[1], bg2 = pbg[2];
  const int64_t n_isect = ids.size(0);
  at::Tensor pair_grad = at::empty({n_isect, NG}, fopt);
  float* ppg = pair_grad.data_ptr<float>();

  PhaseTimer timer;
  // 1. per tile, back to front: gradients w.r.t. each pair's 2D parameters
  each_dynamic(ntiles, work_threads(n_isect, 4096), [&](int64_t tile) {
    const int64_t off = poff[tile], cnt = poff[tile + 1] - poff[tile];
    if (cnt == 0) return;
    const int tx = static_cast<int>(tile % cam.tiles_x), ty = static_cast<int>(tile / cam.tiles_x);
    const int X0 = tx * TILE, Y0 = ty * TILE;
    const int X1 = std::min(X0 + TILE, W) - 1, Y1 = std::min(Y0 + TILE, H) - 1;
    // TfVA = T_final (v_alpha - bg . v): the part of dL/da_i that comes from the end of the ray
    alignas(32) float T[TPIX], TfVA[TPIX], V0[TPIX], V1[TPIX], V2[TPIX], VD[TPIX];
    // BV = sum over the Gaussians behind (already visited) of w_j (c_j . v): the incoming
    // gradient v of a pixel is fixed, so one dot-product buffer replaces four channel buffers
    alignas(32) float BV[TPIX];
    alignas(32) int32_t lst[TPIX];
    int32_t chunk_last[CHUNKS];  // chunks whose pixels all stopped before Gaussian k are skipped
    int32_t max_last = 0;
    for (int p = 0; p < TPIX; ++p) {
      const int px = X0 + p % TILE, py = Y0 + p / TILE;
      BV[p] = 0.f;
      if (px > X1 || py > Y1) {
        T[p] = 1.f; TfVA[p] = V0[p] = V1[p] = V2[p] = VD[p] = 0.f; lst[p] = 0;
        continue;
      }
      const int64_t o = static_cast<int64_t>(py) * W + px;
      T[p] = pT[o];
      V0[p] = pvc[o * 3]; V1[p] = pvc[o * 3 + 1]; V2[p] = pvc[o * 3 + 2];
      VD[p] = pvD[o];
      // d alpha_pix / d a_i = T_final / (1 - a_i); the background term enters with the opposite sign
      TfVA[p] = pT[o] * (pvA[o] - (bg0 * V0[p] + bg1 * V1[p] + bg2 * V2[p]));
      lst[p] = plast[o];
    }
    for (int ch = 0; ch < CHUNKS; ++ch) {
      int32_t m = 0;
      for (int l = 0; l < LANES; ++l) m = std::max(m, lst[ch * LANES + l]);
      chunk_last[ch] = m;
      max_last = std::max(max_last, m);
    }
    const v8f lane = v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f};
    for (int64_t k = cnt - 1; k >= 0; --k) {
      float* out = ppg + (off + k) * NG;
      for (int j = 0; j < NG; ++j) out[j] = 0.f;
      if (k >= max_last) continue;
      if (k >= PREFETCH) __builtin_prefetch(pg + static_cast<int64_t>(pids[off + k - PREFETCH]) * GD);
      const float* gd = pg + static_cast<int64_t>(pids[off + k]) * GD;
      const float mx = gd[0], my = gd[1], ca = gd[2], cb = gd[3], cc = gd[4], op = gd[5];
      const float cr = gd[6], cg = gd[7], cbl = gd[8], z = gd[9], hx = gd[10], hy = gd[11];
      const int c0 = std::max(X0, static_cast<int>(std::floor(mx - hx))) - X0;
      const int c1 = std::min(X1, static_cast<int>(std::ceil(mx + hx))) - X0;
      const int r0 = std::max(Y0, static_cast<int>(std::floor(my - hy))) - Y0;
      const int r1 = std::min(Y1, static_cast<int>(std::ceil(my + hy))) - Y0;
      if (c0 > c1 || r0 > r1) continue;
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
      for (int r = r0; r <= r1; ++r) {
        const float dy = my - (Y0 + r + 0.5f);
        // sigma = 0.5 (ca dx^2 + cc dy^2) + cb dx dy = dx (0.5 ca dx + cb dy) + 0.5 cc dy^2
        const float bdy = cb * dy, cdy = 0.5f * cc * dy * dy;
        v8f rv = zero, rvx = zero;
        for (int h = c0 / LANES; h <= c1 / LANES; ++h) {
          const int ch = r * (TILE / LANES) + h;
          if (k >= chunk_last[ch]) continue;
          const int p = ch * LANES;
          const v8f dx = (mx - static_cast<float>(X0 + h * LANES)) - lane;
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
  });

  timer.lap("bwd tiles");
  // 2. reduce pairs -> Gaussians (serial, deterministic)
  std::vector<float> g2(static_cast<size_t>(N) * NG, 0.f);
  for (int64_t i = 0; i < n_isect; ++i) {
    float* dst = g2.data() + static_cast<int64_t>(pids[i]) * NG;
    const float* src = ppg + i * NG;
    for (int j = 0; j < NG; ++j) dst[j] += src[j];
  }

  timer.lap("bwd pair reduce");
  // 3. per-Gaussian chain rule through the projection (parallel, no shared writes)
  // at::empty (see forward); culled Gaussians get their zeros in the loop
  at::Tensor v_means = at::empty({N, 3}, fopt);
  at::Tensor v_quats = at::empty({N, 4}, fopt);
  at::Tensor v_ls = at::empty({N, 3}, fopt);
  at::Tensor v_logit = at::empty({N}, fopt);
  at::Tensor v_colors = at::empty({N, 3}, fopt);
  at::Tensor v_view_per = at::empty({N, 12}, fopt);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = log_scales.data_ptr<float>();
  const float* po = opacity_logits.data_ptr<float>();
  const int* pr = radii.data_ptr<int>();
  float* vm = v_means.data_ptr<float>();
  float* vq = v_quats.data_ptr<float>();
  float* vs = v_ls.data_ptr<float>();
  float* vo = v_logit.data_ptr<float>();
  float* vc = v_colors.data_ptr<float>();
  float* vv = v_view_per.data_ptr<float>();
  const float* R = cam.R;
  dynamic_for(N, 1024, work_threads(N, 4096), [&](int64_t b, int64_t e, int) {
    Proj<double> P;
    float gd_tmp[GD];
    for (int64_t g = b; g < e; ++g) {
      if (pr[g] == 0) {
        std::memset(vm + g * 3, 0, 3 * sizeof(float));
        std::memset(vq + g * 4, 0, 4 * sizeof(float));
        std::memset(vs + g * 3, 0, 3 * sizeof(float));
        vo[g] = 0.f;
        std::memset(vc + g * 3, 0, 3 * sizeof(float));
        std::memset(vv + g * 12, 0, 12 * sizeof(float));
        continue;
      }
      int rx, ry;
      project_one<double, true>(cam, pm + g * 3, pq + g * 4, ps + g * 3, pg[g * GD + 5],
                                static_cast<float>(eps2d), P, gd_tmp, rx, ry);
      const float* G = g2.data() + g * NG;
      const double op = pg[g * GD + 5];
      vo[g] = G[5] * op * (1.f - op);
      vc[g * 3] = G[6]; vc[g * 3 + 1] = G[7]; vc[g * 3 + 2] = G[8];
      const double x = P.pc[0], y = P.pc[1], z = P.pc[2];
      const double rz = 1.0 / z, rz2 = rz * rz, rz3 = rz2 * rz;
      // conic = inverse(cov2d): dL/dcov2d = -Ci G Ci with G the symmetric gradient matrix
      const double det = P.cov2d[0] * P.cov2d[2] - P.cov2d[1] * P.cov2d[1];
      const double ca = P.cov2d[2] / det, cb = -P.cov2d[1] / det, cc = P.cov2d[0] / det;
      const double G00 = G[2], G01 = 0.5f * G[3], G11 = G[4];
      // Ci G
      const double m00 = ca * G00 + cb * G01, m01 = ca * G01 + cb * G11;
      const double m10 = cb * G00 + cc * G01, m11 = cb * G01 + cc * G11;
      // -(Ci G) Ci
      const double V00 = -(m00 * ca + m01 * cb), V01 = -(m00 * cb + m01 * cc);
      const double V11 = -(m10 * cb + m11 * cc);
      const double V[4] = {V00, V01, V01, V11};
      // cov2d = J covc J^T: v_covc = J^T V J, v_J = 2 V J covc
      const double* J = P.J;
      double VJ[6];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) VJ[i * 3 + j] = V[i * 2] * J[j] + V[i * 2 + 1] * J[3 + j];
      double v_covc[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) v_covc[i * 3 + j] = J[i] * VJ[j] + J[3 + i] * VJ[3 + j];
      double v_J[6];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) {
          double acc = 0;
          for (int k = 0; k < 3; ++k) acc += VJ[i * 3 + k] * P.covc[k * 3 + j];
          v_J[i * 3 + j] = 2.f * acc;
        }
      // mean2d and J -> camera-frame mean
      double v_pc[3];
      v_pc[0] = cam.fx * rz * G[0];
      v_pc[1] = cam.fy * rz * G[1];
      v_pc[2] = -(cam.fx * x * G[0] + cam.fy * y * G[1]) * rz2 + G[9];
      const double xr = x * rz, yr = y * rz;
      if (xr <= cam.lim_x_pos && xr >= -cam.lim_x_neg) v_pc[0] += -cam.fx * rz2 * v_J[2];
      else v_pc[2] += -cam.fx * rz3 * v_J[2] * P.tx;
      if (yr <= cam.lim_y_pos && yr >= -cam.lim_y_neg) v_pc[1] += -cam.fy * rz2 * v_J[5];
      else v_pc[2] += -cam.fy * rz3 * v_J[5] * P.ty;
      v_pc[2] += -cam.fx * rz2 * v_J[0] - cam.fy * rz2 * v_J[4] +
                 2.f * cam.fx * P.tx * rz3 * v_J[2] + 2.f * cam.fy * P.ty * rz3 * v_J[5];
      // pc = R p + t
      const float* mean = pm + g * 3;
      float* vR = vv + g * 12;  // 9 rotation entries then 3 translation
      for (int i = 0; i < 3; ++i) {
        vm[g * 3 + i] = R[i] * v_pc[0] + R[3 + i] * v_pc[1] + R[6 + i] * v_pc[2];
        for (int j = 0; j < 3; ++j) vR[i * 3 + j] = v_pc[i] * mean[j];
        vR[9 + i] = v_pc[i];
      }
      // covc = R cov R^T: v_cov = R^T v_covc R, v_R += 2 v_covc R cov
      double t1[9];  // v_covc R
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double acc = 0;
          for (int k = 0; k < 3; ++k) acc += v_covc[i * 3 + k] * R[k * 3 + j];
          t1[i * 3 + j] = acc;
        }
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double acc = 0;
          for (int k = 0; k < 3; ++k) acc += t1[i * 3 + k] * P.cov[k * 3 + j];
          vR[i * 3 + j] += 2.f * acc;
        }
      double v_cov[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double acc = 0;
          for (int k = 0; k < 3; ++k) acc += R[k * 3 + i] * t1[k * 3 + j];
          v_cov[i * 3 + j] = acc;
        }
      // cov = M M^T: v_M = 2 v_cov M; M = Rq diag(s)
      double v_M[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double acc = 0;
          for (int k = 0; k < 3; ++k) acc += v_cov[i * 3 + k] * P.M[k * 3 + j];
          v_M[i * 3 + j] = 2.f * acc;
        }
      double Gq[9];
      for (int j = 0; j < 3; ++j) {
        double acc = 0;
        for (int i = 0; i < 3; ++i) {
          Gq[i * 3 + j] = v_M[i * 3 + j] * P.s[j];
          acc += v_M[i * 3 + j] * P.Rq[i * 3 + j];
        }
        vs[g * 3 + j] = acc * P.s[j];
      }
      // rotation matrix of the normalised quaternion -> quaternion, then through the normalisation
      const double w = P.qn[0], qx = P.qn[1], qy = P.qn[2], qz = P.qn[3];
      double vqn[4];
      vqn[0] = 2.f * (-qz * Gq[1] + qy * Gq[2] + qz * Gq[3] - qx * Gq[5] - qy * Gq[6] + qx * Gq[7]);
      vqn[1] = 2.f * (qy * Gq[1] + qz * Gq[2] + qy * Gq[3] - 2.f * qx * Gq[4] - w * Gq[5] +
                      qz * Gq[6] + w * Gq[7] - 2.f * qx * Gq[8]);
      vqn[2] = 2.f * (-2.f * qy * Gq[0] + qx * Gq[1] + w * Gq[2] + qx * Gq[3] + qz * Gq[5] -
                      w * Gq[6] + qz * Gq[7] - 2.f * qy * Gq[8]);
      vqn[3] = 2.f * (-2.f * qz * Gq[0] - w * Gq[1] + qx * Gq[2] + w * Gq[3] - 2.f * qz * Gq[4] +
                      qy * Gq[5] + qx * Gq[6] + qy * Gq[7]);
      const float* q = pq + g * 4;
      const double qnorm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
      const double dotq = vqn[0] * w + vqn[1] * qx + vqn[2] * qy + vqn[3] * qz;
      for (int i = 0; i < 4; ++i) vq[g * 4 + i] = (vqn[i] - dotq * P.qn[i]) / qnorm;
    }
  });
  (void)po;
  timer.lap("bwd projection");
  // pose gradient: sum of the per-Gaussian terms, serially in a fixed order (deterministic for
  // any thread count), accumulated in double
  double acc[12] = {0};
  for (int64_t g = 0; g < N; ++g)
    for (int j = 0; j < 12; ++j) acc[j] += vv[g * 12 + j];
  at::Tensor v_viewmat = at::zeros({4, 4}, fopt);
  float* pvm = v_viewmat.data_ptr<float>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) pvm[i * 4 + j] = static_cast<float>(acc[i * 3 + j]);
    pvm[i * 4 + 3] = static_cast<float>(acc[9 + i]);
  }
  return {v_means, v_quats, v_ls, v_logit, v_colors, v_viewmat};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "mope cpu rasteriser forward");
  m.def("backward", &backward, "mope cpu rasteriser backward");
}
