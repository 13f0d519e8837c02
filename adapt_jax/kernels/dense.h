// Row-wise pieces of the C++ kernels: dense products of a few rows in AVX-512 register
// tiles (the fused inference kernels), the LayerNorm of one row (all of them), and
// `Team`, which shares a call's chunks of work with the process's helper threads.
#pragma once

#include <sched.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include <immintrin.h>

namespace adapt {

// Products run over the rows of w in blocks of kRows (the sum over i stays in order: a
// block's partial sums are kept in y and go on from there), so that the rows of w a block
// of 64 columns reads (16 KB at a 512-byte stride for a 128-wide w) stay in L1. A C++
// harness: 16-row products cycling over 40 weight matrices 1.3-1.4x faster; the one-scene
// forward 1.01-1.02x.
constexpr int64_t kRows = 64;

// y[r, c0 : c0 + 16 NV] (+)= x[r, i0:i1] @ w[i0:i1, c0 : c0 + 16 NV] for r < R (first: =); w
// (I, O) row-major, the sum over i in order, one FMA per term.
template <int R, int NV>
inline void mm_tile(const float* __restrict x, int64_t ldx, int64_t i0, int64_t i1, bool first,
                    const float* __restrict w, int64_t O, int64_t c0, float* __restrict y, int64_t ldy) {
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = first ? _mm512_setzero_ps() : _mm512_loadu_ps(y + r * ldy + c0 + 16 * v);
  for (int64_t i = i0; i < i1; ++i) {
    __m512 wv[NV];
    for (int v = 0; v < NV; ++v) wv[v] = _mm512_loadu_ps(w + i * O + c0 + 16 * v);
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(x[r * ldx + i]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, wv[v], acc[r][v]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) _mm512_storeu_ps(y + r * ldy + c0 + 16 * v, acc[r][v]);
}

template <int NV>
inline void mm_cols(const float* x, int64_t ldx, int64_t T, int64_t I, const float* w, int64_t O, int64_t c0,
                    float* y, int64_t ldy) {
  for (int64_t i0 = 0; i0 < I; i0 += kRows) {
    const int64_t i1 = std::min(I, i0 + kRows);
    const bool first = i0 == 0;
    int64_t r = 0;
    for (; r + 6 <= T; r += 6) mm_tile<6, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy);
    switch (T - r) {
      case 5: mm_tile<5, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy); break;
      case 4: mm_tile<4, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy); break;
      case 3: mm_tile<3, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy); break;
      case 2: mm_tile<2, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy); break;
      case 1: mm_tile<1, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, y + r * ldy, ldy); break;
      default: break;
    }
  }
}

// y (T, O) = x (T, I) @ w (I, O), O a multiple of 16: per block of 64 columns, the rows in
// tiles of 6.
inline void matmul(const float* x, int64_t ldx, int64_t T, int64_t I, const float* w, int64_t O, float* y,
                   int64_t ldy) {
  int64_t c = 0;
  for (; c + 64 <= O; c += 64) mm_cols<4>(x, ldx, T, I, w, O, c, y, ldy);
  switch ((O - c) / 16) {
    case 3: mm_cols<3>(x, ldx, T, I, w, O, c, y, ldy); break;
    case 2: mm_cols<2>(x, ldx, T, I, w, O, c, y, ldy); break;
    case 1: mm_cols<1>(x, ldx, T, I, w, O, c, y, ldy); break;
    default: break;
  }
}

// mm_tile whose last vector holds only the columns in `last` (O not a multiple of 16).
template <int R, int NV>
inline void mm_tile_tail(const float* __restrict x, int64_t ldx, int64_t i0, int64_t i1, bool first,
                         const float* __restrict w, int64_t O, int64_t c0, __mmask16 last, float* __restrict y,
                         int64_t ldy) {
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v)
      acc[r][v] = first ? _mm512_setzero_ps()
                        : _mm512_maskz_loadu_ps(v == NV - 1 ? last : static_cast<__mmask16>(0xFFFF),
                                                y + r * ldy + c0 + 16 * v);
  for (int64_t i = i0; i < i1; ++i) {
    __m512 wv[NV];
    for (int v = 0; v < NV; ++v)
      wv[v] = _mm512_maskz_loadu_ps(v == NV - 1 ? last : static_cast<__mmask16>(0xFFFF), w + i * O + c0 + 16 * v);
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(x[r * ldx + i]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, wv[v], acc[r][v]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v)
      _mm512_mask_storeu_ps(y + r * ldy + c0 + 16 * v, v == NV - 1 ? last : static_cast<__mmask16>(0xFFFF), acc[r][v]);
}

template <int NV>
inline void mm_cols_tail(const float* x, int64_t ldx, int64_t T, int64_t I, const float* w, int64_t O, int64_t c0,
                         __mmask16 last, float* y, int64_t ldy) {
  for (int64_t i0 = 0; i0 < I; i0 += kRows) {
    const int64_t i1 = std::min(I, i0 + kRows);
    const bool first = i0 == 0;
    int64_t r = 0;
    for (; r + 6 <= T; r += 6)
      mm_tile_tail<6, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy);
    switch (T - r) {
      case 5: mm_tile_tail<5, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy); break;
      case 4: mm_tile_tail<4, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy); break;
      case 3: mm_tile_tail<3, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy); break;
      case 2: mm_tile_tail<2, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy); break;
      case 1: mm_tile_tail<1, NV>(x + r * ldx, ldx, i0, i1, first, w, O, c0, last, y + r * ldy, ldy); break;
      default: break;
    }
  }
}

// `matmul` for any O: the last block of columns masked.
inline void matmul_any(const float* x, int64_t ldx, int64_t T, int64_t I, const float* w, int64_t O, float* y,
                       int64_t ldy) {
  const int64_t full = O / 64 * 64;
  for (int64_t c = 0; c < full; c += 64) mm_cols<4>(x, ldx, T, I, w, O, c, y, ldy);
  const int64_t rest = O - full;
  if (rest == 0) return;
  const int nv = static_cast<int>((rest + 15) / 16);
  const __mmask16 last = static_cast<__mmask16>((1u << (rest - 16 * (nv - 1))) - 1u);
  switch (nv) {
    case 4: mm_cols_tail<4>(x, ldx, T, I, w, O, full, last, y, ldy); break;
    case 3: mm_cols_tail<3>(x, ldx, T, I, w, O, full, last, y, ldy); break;
    case 2: mm_cols_tail<2>(x, ldx, T, I, w, O, full, last, y, ldy); break;
    default: mm_cols_tail<1>(x, ldx, T, I, w, O, full, last, y, ldy); break;
  }
}

// LayerNorm of R rows of ld floats at once, the formulas of adapt_jax/model/mlp.py (the
// training kernels of layer_norm.cc and the fused ones): y = (x - mean) * (rstd * g) + b,
// rstd = 1 / sqrt(E[(x - mean)^2] + eps), then max(y, 0) when relu (NaN stays NaN, as in
// XLA); y may be x. The rows' reductions are interleaved so that each row's chains of adds
// overlap the others'; a last block of fewer than 16 columns is masked. rstd_out (R,): the
// rows' rstd, when given.
template <int R>
inline void layer_norm_rows(const float* x, float* y, int64_t ld, int64_t D, const float* g, const float* b,
                            float eps, bool relu, float* rstd_out = nullptr) {
  const int64_t full = D / 16 * 16;
  const __mmask16 tail = static_cast<__mmask16>((1u << (D - full)) - 1u);
  __m512 acc[R], mv[R];
  float rstd[R];
  for (int r = 0; r < R; ++r) acc[r] = _mm512_setzero_ps();
  for (int64_t j = 0; j < full; j += 16)
    for (int r = 0; r < R; ++r) acc[r] = _mm512_add_ps(acc[r], _mm512_loadu_ps(x + r * ld + j));
  if (tail)
    for (int r = 0; r < R; ++r) acc[r] = _mm512_add_ps(acc[r], _mm512_maskz_loadu_ps(tail, x + r * ld + full));
  for (int r = 0; r < R; ++r) mv[r] = _mm512_set1_ps(_mm512_reduce_add_ps(acc[r]) / D), acc[r] = _mm512_setzero_ps();
  for (int64_t j = 0; j < full; j += 16)
    for (int r = 0; r < R; ++r) {
      const __m512 c = _mm512_sub_ps(_mm512_loadu_ps(x + r * ld + j), mv[r]);
      acc[r] = _mm512_fmadd_ps(c, c, acc[r]);
    }
  if (tail)
    for (int r = 0; r < R; ++r) {
      const __m512 c = _mm512_maskz_sub_ps(tail, _mm512_maskz_loadu_ps(tail, x + r * ld + full), mv[r]);
      acc[r] = _mm512_fmadd_ps(c, c, acc[r]);
    }
  for (int r = 0; r < R; ++r) rstd[r] = 1.f / std::sqrt(_mm512_reduce_add_ps(acc[r]) / D + eps);
  if (rstd_out)
    for (int r = 0; r < R; ++r) rstd_out[r] = rstd[r];
  const __m512 zero = _mm512_setzero_ps();
  for (int64_t j = 0; j < D; j += 16) {
    const __mmask16 m = j < full ? static_cast<__mmask16>(0xFFFF) : tail;
    const __m512 gj = _mm512_maskz_loadu_ps(m, g + j), bj = _mm512_maskz_loadu_ps(m, b + j);
    for (int r = 0; r < R; ++r) {
      __m512 o = _mm512_fmadd_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, x + r * ld + j), mv[r]),
                                 _mm512_mul_ps(_mm512_set1_ps(rstd[r]), gj), bj);
      if (relu) o = _mm512_max_ps(zero, o);  // NaN (the second operand) stays NaN
      _mm512_mask_storeu_ps(y + r * ld + j, m, o);
    }
  }
}

// layer_norm_rows over T rows in groups of 4, x to y; rstd (T,) when given.
inline void layer_norm_all(const float* x, float* y, float* rstd, int64_t ld, int64_t T, int64_t D, const float* g,
                           const float* b, float eps, bool relu) {
  int64_t t = 0;
  for (; t + 4 <= T; t += 4)
    layer_norm_rows<4>(x + t * ld, y + t * ld, ld, D, g, b, eps, relu, rstd ? rstd + t : nullptr);
  float* rt = rstd ? rstd + t : nullptr;
  switch (T - t) {
    case 3: layer_norm_rows<3>(x + t * ld, y + t * ld, ld, D, g, b, eps, relu, rt); break;
    case 2: layer_norm_rows<2>(x + t * ld, y + t * ld, ld, D, g, b, eps, relu, rt); break;
    case 1: layer_norm_rows<1>(x + t * ld, y + t * ld, ld, D, g, b, eps, relu, rt); break;
    default: break;
  }
}

// In place.
inline void layer_norm_all(float* x, int64_t ld, int64_t T, int64_t D, const float* g, const float* b, float eps,
                           bool relu) {
  layer_norm_all(x, x, nullptr, ld, T, D, g, b, eps, relu);
}

// Per-thread scratch kept between calls: slot `slot`'s buffer of at least n elements, its
// contents undefined (no allocation, and no zeroing, once it is large enough). Buffers
// alive at once take distinct slots.
constexpr int kScratchSlots = 16;

template <typename T = float>
inline T* scratch(int slot, size_t n) {
  static thread_local std::vector<T> buffers[kScratchSlots];
  std::vector<T>& b = buffers[slot];
  if (b.size() < n) b.resize(n);
  return b.data();
}

// Phases of chunks: every chunk of phase p may start once all of phase p - 1 are done. The
// calling thread and the helper threads claim chunks from shared counters, so a call never
// waits for a helper that has not started: one that comes late finds nothing left. The
// state is shared with the helpers (they may look at it after the call has returned).
class Team {
 public:
  static constexpr int kMaxPhases = 16;

  Team(int phases, const int64_t* totals, std::function<void(int, int64_t)> work)
      : phases_(phases), work_(std::move(work)) {
    for (int p = 0; p < phases_; ++p) total_[p] = totals[p], next_[p] = 0, done_[p] = 0;
  }

  // Runs every chunk on the caller and, when threads > 1, the process's helper threads;
  // returns when all are done.
  static void run(int64_t threads, int phases, const int64_t* totals, std::function<void(int, int64_t)> work);

  void claim() {
    for (int p = 0; p < phases_; ++p) {
      for (;;) {
        const int64_t c = next_[p].fetch_add(1, std::memory_order_relaxed);
        if (c >= total_[p]) break;
        if (p > 0)
          while (done_[p - 1].load(std::memory_order_acquire) < total_[p - 1]) _mm_pause();
        work_(p, c);
        done_[p].fetch_add(1, std::memory_order_release);
      }
    }
  }

  void wait() const {
    for (int p = 0; p < phases_; ++p)
      while (done_[p].load(std::memory_order_acquire) < total_[p]) _mm_pause();
  }

 private:
  int phases_;
  std::function<void(int, int64_t)> work_;
  int64_t total_[kMaxPhases];
  std::atomic<int64_t> next_[kMaxPhases], done_[kMaxPhases];
};

// The process's helper threads, one per CPU of its affinity mask beyond the first (or
// $ADAPT_KERNEL_THREADS - 1: the threads a call may use, its own included), started
// on first use and never stopped (XLA's intra-op pool, reached through the FFI, ran the
// tasks given to it inline or after the call). Each spins for kSpin after its last team,
// then sleeps until the next.
class Helpers {
 public:
  static Helpers& get() {
    static Helpers* helpers = new Helpers();  // never destroyed: its threads outlive main
    return *helpers;
  }

  void offer(const std::shared_ptr<Team>& team) {
    if (threads_ == 0) return;
    {
      std::lock_guard<std::mutex> lock(mu_);
      team_ = team;
      ++epoch_;
    }
    if (sleeping_.load(std::memory_order_acquire) > 0) cv_.notify_all();
  }

 private:
  // Longer than the host work between two predictions (a one-scene collate takes 150-220
  // us), so that a helper is awake for the next call's first kernel.
  static constexpr auto kSpin = std::chrono::microseconds(1000);

  Helpers() {
    cpu_set_t set;
    int cpus = sched_getaffinity(0, sizeof(set), &set) == 0 ? CPU_COUNT(&set) : 1;
    if (const char* env = std::getenv("ADAPT_KERNEL_THREADS")) cpus = std::max(1, std::atoi(env));
    threads_ = std::max(0, cpus - 1);
    for (int i = 0; i < threads_; ++i) std::thread([this] { loop(); }).detach();
  }

  void loop() {
    uint64_t seen = 0;
    for (;;) {
      std::shared_ptr<Team> team;
      const auto idle = std::chrono::steady_clock::now();
      while (epoch_.load(std::memory_order_acquire) == seen) {
        if (std::chrono::steady_clock::now() - idle < kSpin) {
          _mm_pause();
          continue;
        }
        std::unique_lock<std::mutex> lock(mu_);
        sleeping_.fetch_add(1, std::memory_order_acq_rel);
        cv_.wait(lock, [&] { return epoch_.load(std::memory_order_acquire) != seen; });
        sleeping_.fetch_sub(1, std::memory_order_acq_rel);
      }
      {
        std::lock_guard<std::mutex> lock(mu_);
        seen = epoch_.load(std::memory_order_acquire);
        team = team_;
      }
      if (team) team->claim();
    }
  }

  int threads_ = 0;
  std::mutex mu_;
  std::condition_variable cv_;
  std::shared_ptr<Team> team_;
  std::atomic<uint64_t> epoch_{0};
  std::atomic<int> sleeping_{0};
};

inline void Team::run(int64_t threads, int phases, const int64_t* totals, std::function<void(int, int64_t)> work) {
  auto team = std::make_shared<Team>(phases, totals, std::move(work));
  if (threads > 1) Helpers::get().offer(team);
  team->claim();
  team->wait();
}

}  // namespace adapt
