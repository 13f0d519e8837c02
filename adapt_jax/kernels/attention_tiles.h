// AVX-512 pieces of the attention kernels, shared by attention.cc (the training core) and
// block.cc (the fused inference block): an inline exp, score tiles, softmax rows and
// probability-weighted sums of value rows, for heads of 16 features.
#pragma once

#include <cstddef>
#include <cstdint>
#include <new>
#include <vector>

#include <immintrin.h>

namespace adapt {

// std::vector storage on 64-byte (cache-line) boundaries, so that 16-float rows are never
// split across two lines (malloc's 16-byte alignment split every one of them).
template <typename T>
struct LineAligned {
  using value_type = T;
  LineAligned() = default;
  template <typename U>
  LineAligned(const LineAligned<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64))); }
  void deallocate(T* p, size_t) { ::operator delete(p, std::align_val_t(64)); }
  template <typename U>
  bool operator==(const LineAligned<U>&) const { return true; }
  template <typename U>
  bool operator!=(const LineAligned<U>&) const { return false; }
};
template <typename T>
using aligned_vector = std::vector<T, LineAligned<T>>;

// exp(x) for x <= 0, exactly 0 below kFloor (exp(-10000), every masked score, is 0 in
// float32 anyway), inline so that the loops around it keep their registers: x = n·ln2 + r,
// |r| <= ln2/2, Cephes' polynomial for e^r, times 2^n. Within 1 ulp of the correctly rounded
// exp on every 7th float of [-87, 0] (checked against double-precision exp).
constexpr float kFloor = -87.f;
inline __m512 exp_neg(__m512 x) {
  const __mmask16 live = _mm512_cmp_ps_mask(x, _mm512_set1_ps(kFloor), _CMP_GE_OQ);
  x = _mm512_max_ps(x, _mm512_set1_ps(kFloor));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 y = _mm512_set1_ps(1.9875691500e-4f);
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.3981999507e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(8.3334519073e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.1665795894e-2f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.6666665459e-1f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(5.0000001201e-1f));
  y = _mm512_fmadd_ps(y, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.f)));
  return _mm512_maskz_scalef_ps(live, y, n);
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

// Softmax probabilities of R score rows in place, after adding their mask rows (bias, the
// model's (1 - mask) * -10000 on the scene's keys, -3e38 on the padding to Kp). The row max
// and sum go to m[r], l[r] (given = true: use those instead, in one pass).
template <int R>
inline void softmax_rows(float* __restrict s, const float* __restrict bias, int64_t Kp, float* m, float* l,
                         bool given) {
  for (int r = 0; r < R; ++r) {
    float* x = s + r * Kp;
    const float* b = bias + r * Kp;
    __m512 vmax = _mm512_set1_ps(-3.0e38f);
    for (int64_t j = 0; j < Kp; j += 16) {
      const __m512 xj = _mm512_add_ps(_mm512_loadu_ps(x + j), _mm512_loadu_ps(b + j));
      _mm512_storeu_ps(x + j, xj);
      vmax = _mm512_max_ps(vmax, xj);
    }
    if (given) {
      const __m512 mx = _mm512_set1_ps(m[r]), inv = _mm512_set1_ps(1.f / l[r]);
      for (int64_t j = 0; j < Kp; j += 16)
        _mm512_storeu_ps(x + j, _mm512_mul_ps(exp_neg(_mm512_sub_ps(_mm512_loadu_ps(x + j), mx)), inv));
      continue;
    }
    m[r] = _mm512_reduce_max_ps(vmax);
    const __m512 mx = _mm512_set1_ps(m[r]);
    __m512 vsum = _mm512_setzero_ps();
    for (int64_t j = 0; j < Kp; j += 16) {
      const __m512 e = exp_neg(_mm512_sub_ps(_mm512_loadu_ps(x + j), mx));
      _mm512_storeu_ps(x + j, e);
      vsum = _mm512_add_ps(vsum, e);
    }
    l[r] = _mm512_reduce_add_ps(vsum);
    const __m512 inv = _mm512_set1_ps(1.f / l[r]);
    for (int64_t j = 0; j < Kp; j += 16) _mm512_storeu_ps(x + j, _mm512_mul_ps(_mm512_loadu_ps(x + j), inv));
  }
}

}  // namespace adapt
