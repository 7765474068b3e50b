// Parallel loops for mope's kernels on a small pool of their own threads, not at::parallel_for.
//
// Why: torch's OpenMP workers busy-wait after every parallel region (libgomp's default spin
// policy); on shared cores (another job keeping both busy) a spinning worker steals the time
// slices of the thread doing real work, and the region's end waits for a descheduled thread;
// measured 2-10x slower with 2 threads than with 1. Here idle workers sleep on a condition
// variable, all work is handed out dynamically, and the caller waits only for blocks that a
// worker has actually claimed, never for a worker to wake up (if none does, the caller does every
// block itself). Results must not depend on which thread ran what: callers write disjoint slots.
#pragma once

#include <ATen/Parallel.h>

#if defined(__SSE2__)
#include <pmmintrin.h>
#include <xmmintrin.h>
#endif
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <system_error>
#include <thread>

// Hidden visibility: each extension module keeps its own copy (its own pool), as when this code
// lived in the kernel's anonymous namespace, instead of the loader merging the statics of
// get() across modules.
namespace mope __attribute__((visibility("hidden"))) {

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

// One parallel loop: blocks of `grain` items of [0, n) claimed through an atomic counter.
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

// fn(b, e, worker) over [0, n) in blocks of `grain` items, handed out dynamically (uneven work:
// a preempted thread must not hold a fixed share).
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

}  // namespace mope
