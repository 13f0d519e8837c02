// The attention core of adapt_jax/model/attention.py (scores, additive key mask, softmax,
// hashed dropout of model/dropout.py, probabilities times values) as one forward and one
// backward kernel (model.cpu_kernels, loaded by adapt_jax/kernels/__init__.py). Per head,
// tiles of 4 query rows go through AVX-512 register blocks; the (Q, K) probabilities are
// never stored: the backward pass recomputes them from the saved row max and sum. Head
// width 16.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kMask = -10000.f;
// exp(x) for x <= 0, exactly 0 below kFloor: libmvec's vector expf takes a scalar path for
// arguments out of range, as every masked score is (exp(-10000) is 0 in float32 anyway).
constexpr float kFloor = -87.f;
inline float exp_neg(float x) {  // a select would let the compiler drop the clamp
  return std::exp(std::max(x, kFloor)) * static_cast<float>(x >= kFloor);
}

inline uint32_t fmix32(uint32_t h) {
  h ^= h >> 16;
  h *= 0x85EBCA6Bu;
  h ^= h >> 13;
  h *= 0xC2B2AE35u;
  return h ^ (h >> 16);
}

struct Dims {
  int64_t N, Q, K, H, dh;
};

Dims dims_of(const ffi::Buffer<ffi::F32>& q, const ffi::Buffer<ffi::F32>& k) {
  auto dq = q.dimensions();
  auto dk = k.dimensions();
  return Dims{dq[0], dq[1], dk[1], dq[2], dq[3]};
}

ffi::Error check(const Dims& D) {
  if (D.dh != 16) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "head width must be 16");
  return ffi::Error::Success();
}

// R rows of scores at once: s[r * Kp + j] = qs[r] . kT[., j] over 16-wide blocks of keys,
// the products kept in registers across the 16 head dimensions. qs (R, 16), kT (16, Kp).
template <int R, int NV>
inline void dot_block(const float* __restrict qs, const float* __restrict kT, int64_t Kp, int64_t jb,
                      float* __restrict s) {
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int d = 0; d < 16; ++d) {
    __m512 kv[NV];
    for (int v = 0; v < NV; ++v) kv[v] = _mm512_loadu_ps(kT + d * Kp + jb + 16 * v);
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(qs[r * 16 + d]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, kv[v], acc[r][v]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) _mm512_storeu_ps(s + r * Kp + jb + 16 * v, acc[r][v]);
}

template <int R>
inline void dots(const float* __restrict qs, const float* __restrict kT, int64_t Kp, float* __restrict s) {
  int64_t jb = 0;
  for (; jb + 64 <= Kp; jb += 64) dot_block<R, 4>(qs, kT, Kp, jb, s);
  switch ((Kp - jb) / 16) {
    case 3: dot_block<R, 3>(qs, kT, Kp, jb, s); break;
    case 2: dot_block<R, 2>(qs, kT, Kp, jb, s); break;
    case 1: dot_block<R, 1>(qs, kT, Kp, jb, s); break;
    default: break;
  }
}

// out[r] = sum_{j < K} w[r * Kp + j] * rows[j] for R rows; rows (K, 16) contiguous.
template <int R>
inline void weighted_rows(const float* __restrict w, int64_t Kp, const float* __restrict rows, int64_t K,
                          __m512* out) {
  __m512 a0[R], a1[R];
  for (int r = 0; r < R; ++r) a0[r] = a1[r] = _mm512_setzero_ps();
  int64_t j = 0;
  for (; j + 2 <= K; j += 2) {
    const __m512 x0 = _mm512_loadu_ps(rows + 16 * j), x1 = _mm512_loadu_ps(rows + 16 * (j + 1));
    for (int r = 0; r < R; ++r) {
      a0[r] = _mm512_fmadd_ps(_mm512_set1_ps(w[r * Kp + j]), x0, a0[r]);
      a1[r] = _mm512_fmadd_ps(_mm512_set1_ps(w[r * Kp + j + 1]), x1, a1[r]);
    }
  }
  if (j < K) {
    const __m512 x0 = _mm512_loadu_ps(rows + 16 * j);
    for (int r = 0; r < R; ++r) a0[r] = _mm512_fmadd_ps(_mm512_set1_ps(w[r * Kp + j]), x0, a0[r]);
  }
  for (int r = 0; r < R; ++r) out[r] = _mm512_add_ps(a0[r], a1[r]);
}

// acc[j] += sum_r w[r * Kp + j] * x[r] for j < K; acc (K, 16).
template <int R>
inline void add_outer(const float* __restrict w, int64_t Kp, const __m512* x, int64_t K, float* __restrict acc) {
  for (int64_t j = 0; j < K; ++j) {
    __m512 a = _mm512_loadu_ps(acc + 16 * j);
    for (int r = 0; r < R; ++r) a = _mm512_fmadd_ps(_mm512_set1_ps(w[r * Kp + j]), x[r], a);
    _mm512_storeu_ps(acc + 16 * j, a);
  }
}

// Softmax probabilities of R score rows in place (keys j >= K are padding: probability 0);
// the row max and sum go to m[r], l[r] (given = true: use those instead).
template <int R>
inline void softmax_rows(float* __restrict s, const bool* __restrict mrows, int64_t K, int64_t Kp, float* m,
                         float* l, bool given) {
  for (int r = 0; r < R; ++r) {
    float* x = s + r * Kp;
    const uint8_t* __restrict m8 = reinterpret_cast<const uint8_t*>(mrows + r * K);
#pragma omp simd
    for (int64_t j = 0; j < K; ++j) x[j] += (1.f - static_cast<float>(m8[j])) * kMask;  // the model's form
    for (int64_t j = K; j < Kp; ++j) x[j] = -3.0e38f;
    if (!given) {
      float mx = -3.0e38f;
#pragma omp simd reduction(max : mx)
      for (int64_t j = 0; j < Kp; ++j) mx = std::max(mx, x[j]);
      m[r] = mx;
    }
    const float mx = m[r];
    float sum = 0.f;
#pragma omp simd reduction(+ : sum)
    for (int64_t j = 0; j < Kp; ++j) {
      x[j] = exp_neg(x[j] - mx);
      sum += x[j];
    }
    if (!given) l[r] = sum;
    const float ls = l[r];
#pragma omp simd
    for (int64_t j = 0; j < Kp; ++j) x[j] = x[j] / ls;
  }
}

// keep[r * Kp + j] = 1 / (1 - rate) or 0 from the hash of the probability's flat index.
template <int R>
inline void keep_rows(uint64_t first_row, int64_t K, int64_t Kp, uint32_t s0, uint32_t s1, uint32_t thr, float scale,
                      float* __restrict keep) {
  for (int r = 0; r < R; ++r) {
    const uint64_t base = (first_row + r) * static_cast<uint64_t>(K);
    float* k = keep + r * Kp;
#pragma omp simd
    for (int64_t j = 0; j < K; ++j) {
      const uint32_t bits = fmix32(fmix32(static_cast<uint32_t>(base + j) * 0x9E3779B9u + s0) ^ s1);
      k[j] = bits >= thr ? scale : 0.f;
    }
    for (int64_t j = K; j < Kp; ++j) k[j] = 0.f;
  }
}

struct Common {
  int64_t N, Q, K, Kp, H;
  float qscale, inv_keep;
  uint32_t thr, s0, s1;
  bool drop;
};

Common common(const Dims& D, const ffi::Buffer<ffi::U32>& seeds, float rate, bool train) {
  Common c;
  c.N = D.N, c.Q = D.Q, c.K = D.K, c.Kp = (D.K + 15) / 16 * 16, c.H = D.H;
  c.qscale = 1.f / std::sqrt(16.f);
  c.inv_keep = 1.f / (1.f - rate);
  c.thr = static_cast<uint32_t>(std::min(std::llround(rate * 4294967296.0), 4294967295LL));
  c.s0 = seeds.typed_data()[0], c.s1 = seeds.typed_data()[1];
  c.drop = train && rate > 0.f;
  return c;
}

// (n, h)'s keys transposed and zero-padded: dst (16, Kp) from src (N, K, H, 16).
void transpose_keys(const float* src, const Common& c, int64_t n, int64_t h, float* dst) {
  std::fill(dst, dst + 16 * c.Kp, 0.f);
  for (int64_t j = 0; j < c.K; ++j)
    for (int d = 0; d < 16; ++d) dst[d * c.Kp + j] = src[((n * c.K + j) * c.H + h) * 16 + d];
}

void gather_rows(const float* src, const Common& c, int64_t n, int64_t h, float* dst) {  // (K, 16)
  for (int64_t j = 0; j < c.K; ++j) std::memcpy(dst + 16 * j, src + ((n * c.K + j) * c.H + h) * 16, 64);
}

template <int R>
void forward_rows(const Common& c, int64_t n, int64_t h, int64_t i, const float* qp, const bool* mp,
                  const float* kT, const float* vc, float* s, float* keep, float* out, float* mx, float* sm) {
  alignas(64) float qs[R * 16];
  for (int r = 0; r < R; ++r)
    for (int d = 0; d < 16; ++d) qs[r * 16 + d] = qp[((n * c.Q + i + r) * c.H + h) * 16 + d] * c.qscale;
  dots<R>(qs, kT, c.Kp, s);
  const int64_t row = (n * c.H + h) * c.Q + i;
  softmax_rows<R>(s, mp + (n * c.Q + i) * c.K, c.K, c.Kp, mx + row, sm + row, false);
  if (c.drop) {
    keep_rows<R>(row, c.K, c.Kp, c.s0, c.s1, c.thr, c.inv_keep, keep);
#pragma omp simd
    for (int64_t j = 0; j < R * c.Kp; ++j) s[j] *= keep[j];
  }
  __m512 o[R];
  weighted_rows<R>(s, c.Kp, vc, c.K, o);
  for (int r = 0; r < R; ++r) _mm512_storeu_ps(out + ((n * c.Q + i + r) * c.H + h) * 16, o[r]);
}

template <int R>
void backward_rows(const Common& c, int64_t n, int64_t h, int64_t i, const float* qp, const float* gp,
                   const bool* mp, const float* mx, const float* sm, const float* kT, const float* vT,
                   const float* kc, float* p, float* keep, float* dp, float* dkh, float* dvh, float* dq) {
  alignas(64) float qs[R * 16], gs[R * 16];
  __m512 qv[R], gv[R];
  for (int r = 0; r < R; ++r) {
    const int64_t at = ((n * c.Q + i + r) * c.H + h) * 16;
    for (int d = 0; d < 16; ++d) qs[r * 16 + d] = qp[at + d] * c.qscale;
    std::memcpy(gs + r * 16, gp + at, 64);
    qv[r] = _mm512_loadu_ps(qp + at);
    gv[r] = _mm512_loadu_ps(gp + at);
  }
  const int64_t row = (n * c.H + h) * c.Q + i;
  dots<R>(qs, kT, c.Kp, p);
  softmax_rows<R>(p, mp + (n * c.Q + i) * c.K, c.K, c.Kp, const_cast<float*>(mx + row),
                  const_cast<float*>(sm + row), true);
  if (c.drop) keep_rows<R>(row, c.K, c.Kp, c.s0, c.s1, c.thr, c.inv_keep, keep);
  if (c.drop) {  // dv_j += (p keep)_rj g_r, with dp as scratch for p keep
#pragma omp simd
    for (int64_t j = 0; j < R * c.Kp; ++j) dp[j] = p[j] * keep[j];
    add_outer<R>(dp, c.Kp, gv, c.K, dvh);
  } else {
    add_outer<R>(p, c.Kp, gv, c.K, dvh);
  }
  dots<R>(gs, vT, c.Kp, dp);  // g_r . v_j
  if (c.drop) {
#pragma omp simd
    for (int64_t j = 0; j < R * c.Kp; ++j) dp[j] *= keep[j];
  }
  for (int r = 0; r < R; ++r) {
    float* pr = p + r * c.Kp;
    float* dr = dp + r * c.Kp;
    float dsum = 0.f;
#pragma omp simd reduction(+ : dsum)
    for (int64_t j = 0; j < c.Kp; ++j) dsum += pr[j] * dr[j];
#pragma omp simd
    for (int64_t j = 0; j < c.Kp; ++j) dr[j] = pr[j] * (dr[j] - dsum) * c.qscale;
  }
  __m512 o[R];
  weighted_rows<R>(dp, c.Kp, kc, c.K, o);
  for (int r = 0; r < R; ++r) _mm512_storeu_ps(dq + ((n * c.Q + i + r) * c.H + h) * 16, o[r]);
  add_outer<R>(dp, c.Kp, qv, c.K, dkh);
}

}  // namespace

constexpr int kRows = 4;  // query rows per tile

static ffi::Error AttnForward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                              ffi::Buffer<ffi::PRED> mask, ffi::Buffer<ffi::U32> seeds, float rate, bool train,
                              ffi::ResultBuffer<ffi::F32> ctx, ffi::ResultBuffer<ffi::F32> row_max,
                              ffi::ResultBuffer<ffi::F32> row_sum) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  const Common c = common(D, seeds, rate, train);
  std::vector<float> kT(16 * c.Kp), vc(16 * c.K), s(kRows * c.Kp), keep(kRows * c.Kp);
  for (int64_t n = 0; n < c.N; ++n)
    for (int64_t h = 0; h < c.H; ++h) {
      transpose_keys(k.typed_data(), c, n, h, kT.data());
      gather_rows(v.typed_data(), c, n, h, vc.data());
      int64_t i = 0;
      for (; i + kRows <= c.Q; i += kRows)
        forward_rows<kRows>(c, n, h, i, q.typed_data(), mask.typed_data(), kT.data(), vc.data(), s.data(),
                            keep.data(), ctx->typed_data(), row_max->typed_data(), row_sum->typed_data());
      for (; i < c.Q; ++i)
        forward_rows<1>(c, n, h, i, q.typed_data(), mask.typed_data(), kT.data(), vc.data(), s.data(), keep.data(),
                        ctx->typed_data(), row_max->typed_data(), row_sum->typed_data());
    }
  return ffi::Error::Success();
}

static ffi::Error AttnBackward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                               ffi::Buffer<ffi::PRED> mask, ffi::Buffer<ffi::U32> seeds, ffi::Buffer<ffi::F32> row_max,
                               ffi::Buffer<ffi::F32> row_sum, ffi::Buffer<ffi::F32> dctx, float rate, bool train,
                               ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
                               ffi::ResultBuffer<ffi::F32> dv) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  const Common c = common(D, seeds, rate, train);
  std::vector<float> kT(16 * c.Kp), vT(16 * c.Kp), kc(16 * c.K), p(kRows * c.Kp), keep(kRows * c.Kp),
      dp(kRows * c.Kp), dkh(16 * c.K), dvh(16 * c.K);
  float *dkp = dk->typed_data(), *dvp = dv->typed_data();
  for (int64_t n = 0; n < c.N; ++n)
    for (int64_t h = 0; h < c.H; ++h) {
      transpose_keys(k.typed_data(), c, n, h, kT.data());
      transpose_keys(v.typed_data(), c, n, h, vT.data());
      gather_rows(k.typed_data(), c, n, h, kc.data());
      std::fill(dkh.begin(), dkh.end(), 0.f);
      std::fill(dvh.begin(), dvh.end(), 0.f);
      int64_t i = 0;
      for (; i + kRows <= c.Q; i += kRows)
        backward_rows<kRows>(c, n, h, i, q.typed_data(), dctx.typed_data(), mask.typed_data(), row_max.typed_data(),
                             row_sum.typed_data(), kT.data(), vT.data(), kc.data(), p.data(), keep.data(), dp.data(),
                             dkh.data(), dvh.data(), dq->typed_data());
      for (; i < c.Q; ++i)
        backward_rows<1>(c, n, h, i, q.typed_data(), dctx.typed_data(), mask.typed_data(), row_max.typed_data(),
                         row_sum.typed_data(), kT.data(), vT.data(), kc.data(), p.data(), keep.data(), dp.data(),
                         dkh.data(), dvh.data(), dq->typed_data());
      for (int64_t j = 0; j < c.K; ++j) {
        std::memcpy(dkp + ((n * c.K + j) * c.H + h) * 16, dkh.data() + 16 * j, 64);
        std::memcpy(dvp + ((n * c.K + j) * c.H + h) * 16, dvh.data() + 16 * j, 64);
      }
    }
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptAttnForward, AttnForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Attr<float>("rate")
                                  .Attr<bool>("train")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptAttnBackward, AttnBackward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("rate")
                                  .Attr<bool>("train")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
