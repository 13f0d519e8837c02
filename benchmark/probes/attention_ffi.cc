// The attention core of adapt_jax/model/attention.py (scores, additive key mask, softmax,
// hashed dropout of model/dropout.py, probabilities times values) as one forward and one
// backward kernel, for the probe in probes.py ("attn-kernel"). Per (row, head) the scores
// of one query are computed over all keys at once and never stored: the backward pass
// recomputes them from the saved row max and sum. Probe code: not part of the package.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr float kMask = -10000.f;
// exp(x) for x <= 0, exactly 0 below kFloor: libmvec's vector expf takes a scalar path for
// arguments out of range, as every masked score is (exp(-10000) is 0 in float32 anyway).
constexpr float kFloor = -87.f;
inline float exp_neg(float x) { return x < kFloor ? 0.f : std::exp(std::max(x, kFloor)); }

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

// Scores of query row i (scaled query qs) against every key, mask added: s[0..K).
inline void scores(const float* __restrict qs, const float* __restrict kT, const bool* __restrict mrow, int64_t K,
                   int64_t dh, float* __restrict s) {
  for (int64_t j = 0; j < K; ++j) s[j] = 0.f;
  for (int64_t d = 0; d < dh; ++d) {
    const float a = qs[d];
    const float* kr = kT + d * K;
#pragma omp simd
    for (int64_t j = 0; j < K; ++j) s[j] += a * kr[j];
  }
  const uint8_t* __restrict m8 = reinterpret_cast<const uint8_t*>(mrow);
#pragma omp simd
  for (int64_t j = 0; j < K; ++j) s[j] += (1.f - static_cast<float>(m8[j])) * kMask;  // the model's form
}

// keep[j] = 1 / (1 - rate) or 0 from the hash of the probability's flat index.
inline void keep_scale(uint64_t base, int64_t K, uint32_t s0, uint32_t s1, uint32_t thr, float scale,
                       float* __restrict keep) {
#pragma omp simd
  for (int64_t j = 0; j < K; ++j) {
    const uint32_t idx = static_cast<uint32_t>(base + j);
    const uint32_t bits = fmix32(fmix32(idx * 0x9E3779B9u + s0) ^ s1);
    keep[j] = bits >= thr ? scale : 0.f;
  }
}

// out[0..16) = sum_j w[j] * rows[j * stride + 0..16), four partial sums in registers.
inline void weighted_rows16(const float* __restrict w, const float* __restrict rows, int64_t stride, int64_t K,
                            float* __restrict out) {
  float a[4][16] = {};
  int64_t j = 0;
  for (; j + 4 <= K; j += 4)
    for (int u = 0; u < 4; ++u) {
      const float* r = rows + (j + u) * stride;
#pragma omp simd
      for (int d = 0; d < 16; ++d) a[u][d] += w[j + u] * r[d];
    }
  for (; j < K; ++j) {
    const float* r = rows + j * stride;
#pragma omp simd
    for (int d = 0; d < 16; ++d) a[0][d] += w[j] * r[d];
  }
#pragma omp simd
  for (int d = 0; d < 16; ++d) out[d] = (a[0][d] + a[1][d]) + (a[2][d] + a[3][d]);
}

}  // namespace

static ffi::Error AttnForward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                              ffi::Buffer<ffi::PRED> mask, ffi::Buffer<ffi::U32> seeds, float rate, bool train,
                              ffi::ResultBuffer<ffi::F32> ctx, ffi::ResultBuffer<ffi::F32> row_max,
                              ffi::ResultBuffer<ffi::F32> row_sum) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  const int64_t N = D.N, Q = D.Q, K = D.K, H = D.H, dh = D.dh;
  const float qscale = 1.f / std::sqrt(static_cast<float>(dh));
  const float inv_keep = 1.f / (1.f - rate);
  const uint32_t thr = static_cast<uint32_t>(std::min(std::llround(rate * 4294967296.0), 4294967295LL));
  const uint32_t s0 = seeds.typed_data()[0], s1 = seeds.typed_data()[1];
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  const bool* mp = mask.typed_data();
  float *out = ctx->typed_data(), *mx = row_max->typed_data(), *sm = row_sum->typed_data();
  std::vector<float> kT(dh * K), s(K), keep(K), qs(dh);
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t h = 0; h < H; ++h) {
      for (int64_t j = 0; j < K; ++j)
        for (int64_t d = 0; d < dh; ++d) kT[d * K + j] = kp[((n * K + j) * H + h) * dh + d];
      for (int64_t i = 0; i < Q; ++i) {
        const float* qi = qp + ((n * Q + i) * H + h) * dh;
        for (int64_t d = 0; d < dh; ++d) qs[d] = qi[d] * qscale;
        scores(qs.data(), kT.data(), mp + (n * Q + i) * K, K, dh, s.data());
        float m = -3.0e38f;
        for (int64_t j = 0; j < K; ++j) m = std::max(m, s[j]);
        float l = 0.f;
#pragma omp simd reduction(+ : l)
        for (int64_t j = 0; j < K; ++j) {
          s[j] = exp_neg(s[j] - m);
          l += s[j];
        }
#pragma omp simd
        for (int64_t j = 0; j < K; ++j) s[j] = s[j] / l;
        const int64_t row = (n * H + h) * Q + i;
        mx[row] = m;
        sm[row] = l;
        if (train && rate > 0.f) {
          keep_scale(static_cast<uint64_t>(row) * K, K, s0, s1, thr, inv_keep, keep.data());
#pragma omp simd
          for (int64_t j = 0; j < K; ++j) s[j] *= keep[j];
        }
        weighted_rows16(s.data(), vp + (n * K * H + h) * dh, H * dh, K, out + ((n * Q + i) * H + h) * dh);
      }
    }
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
  const int64_t N = D.N, Q = D.Q, K = D.K, H = D.H, dh = D.dh;
  const float qscale = 1.f / std::sqrt(static_cast<float>(dh));
  const float inv_keep = 1.f / (1.f - rate);
  const bool drop = train && rate > 0.f;
  const uint32_t thr = static_cast<uint32_t>(std::min(std::llround(rate * 4294967296.0), 4294967295LL));
  const uint32_t s0 = seeds.typed_data()[0], s1 = seeds.typed_data()[1];
  const float *qp = q.typed_data(), *kp = k.typed_data(), *vp = v.typed_data();
  const float *mx = row_max.typed_data(), *sm = row_sum.typed_data(), *gp = dctx.typed_data();
  const bool* mp = mask.typed_data();
  float *dqp = dq->typed_data(), *dkp = dk->typed_data(), *dvp = dv->typed_data();
  std::vector<float> kT(dh * K), vT(dh * K), kr(K * dh), p(K), keep(K), dp(K), qs(dh);
  std::vector<float> dkh(K * dh), dvh(K * dh);
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t h = 0; h < H; ++h) {
      for (int64_t j = 0; j < K; ++j)
        for (int64_t d = 0; d < dh; ++d) {
          const int64_t at = ((n * K + j) * H + h) * dh + d;
          kT[d * K + j] = kp[at];
          vT[d * K + j] = vp[at];
          kr[j * dh + d] = kp[at];
        }
      std::fill(dkh.begin(), dkh.end(), 0.f);
      std::fill(dvh.begin(), dvh.end(), 0.f);
      for (int64_t i = 0; i < Q; ++i) {
        const float* qi = qp + ((n * Q + i) * H + h) * dh;
        const float* gi = gp + ((n * Q + i) * H + h) * dh;
        const int64_t row = (n * H + h) * Q + i;
        for (int64_t d = 0; d < dh; ++d) qs[d] = qi[d] * qscale;
        scores(qs.data(), kT.data(), mp + (n * Q + i) * K, K, dh, p.data());
        const float m = mx[row], l = sm[row];
#pragma omp simd
        for (int64_t j = 0; j < K; ++j) p[j] = exp_neg(p[j] - m) / l;
        if (drop) keep_scale(static_cast<uint64_t>(row) * K, K, s0, s1, thr, inv_keep, keep.data());
        // dv_j += p_j keep_j g_i; dp_j = keep_j (g_i . v_j)
        for (int64_t j = 0; j < K; ++j) {
          const float pj = drop ? p[j] * keep[j] : p[j];
          float* __restrict o = dvh.data() + j * dh;
#pragma omp simd
          for (int d = 0; d < 16; ++d) o[d] += pj * gi[d];
        }
        for (int64_t j = 0; j < K; ++j) dp[j] = 0.f;
        for (int64_t d = 0; d < dh; ++d) {
          const float a = gi[d];
          const float* vr = vT.data() + d * K;
#pragma omp simd
          for (int64_t j = 0; j < K; ++j) dp[j] += a * vr[j];
        }
        if (drop) {
#pragma omp simd
          for (int64_t j = 0; j < K; ++j) dp[j] *= keep[j];
        }
        float dsum = 0.f;
#pragma omp simd reduction(+ : dsum)
        for (int64_t j = 0; j < K; ++j) dsum += p[j] * dp[j];
#pragma omp simd
        for (int64_t j = 0; j < K; ++j) dp[j] = p[j] * (dp[j] - dsum) * qscale;  // d(score)/scale
        weighted_rows16(dp.data(), kr.data(), dh, K, dqp + ((n * Q + i) * H + h) * dh);
        for (int64_t j = 0; j < K; ++j) {
          const float ds = dp[j];
          float* __restrict o = dkh.data() + j * dh;
#pragma omp simd
          for (int d = 0; d < 16; ++d) o[d] += ds * qi[d];
        }
      }
      for (int64_t j = 0; j < K; ++j)
        for (int64_t d = 0; d < dh; ++d) {
          const int64_t at = ((n * K + j) * H + h) * dh + d;
          dkp[at] = dkh[j * dh + d];
          dvp[at] = dvh[j * dh + d];
        }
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
