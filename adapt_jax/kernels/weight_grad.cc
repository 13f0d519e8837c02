// The weight gradient of a dense layer, dw = xᵀ g over rows (model.cpu_kernels, loaded by
// adapt_jax/kernels/__init__.py): x (N, I), g (N, O) -> dw (I, O). XLA-CPU runs this
// transposed product at about half the rate of the forward one; here blocks of 6 rows of dw
// by 64 columns stay in AVX-512 registers over chunks of 128 rows of x and g.
#include <algorithm>
#include <cstdint>
#include <cstring>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kChunk = 128;  // rows of x and g per pass (their chunk stays in L1/L2)

// dw[i0 + r, o0 + 16 v ...] += sum_n x[n, i0 + r] g[n, o0 + 16 v ...] for r < R, v < NV over
// rows n0 .. n1; `last` masks the columns of the last vector.
template <int R, int NV>
inline void block(const float* __restrict x, const float* __restrict g, int64_t I, int64_t O, int64_t n0,
                  int64_t n1, int64_t i0, int64_t o0, __mmask16 last, float* __restrict dw) {
  __m512 acc[R][NV];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int64_t n = n0; n < n1; ++n) {
    __m512 gv[NV];
    for (int v = 0; v < NV; ++v) {
      const __mmask16 m = v == NV - 1 ? last : 0xFFFF;
      gv[v] = _mm512_maskz_loadu_ps(m, g + n * O + o0 + 16 * v);
    }
    const float* xr = x + n * I + i0;
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(xr[r]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, gv[v], acc[r][v]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < NV; ++v) {
      const __mmask16 m = v == NV - 1 ? last : 0xFFFF;
      float* at = dw + (i0 + r) * O + o0 + 16 * v;
      _mm512_mask_storeu_ps(at, m, _mm512_add_ps(_mm512_maskz_loadu_ps(m, at), acc[r][v]));
    }
}

// R (4 or 6) rows of dw by 64 columns with named accumulators: GCC kept a stack copy of
// the array version's accumulators and stored it on every row.
#define ADAPT_ACC(r) __m512 a##r##0 = _mm512_setzero_ps(), a##r##1 = a##r##0, a##r##2 = a##r##0, a##r##3 = a##r##0;
#define ADAPT_FMA(r)                           \
  if (r < R) {                                 \
    const __m512 b = _mm512_set1_ps(xr[r]);    \
    a##r##0 = _mm512_fmadd_ps(b, g0, a##r##0); \
    a##r##1 = _mm512_fmadd_ps(b, g1, a##r##1); \
    a##r##2 = _mm512_fmadd_ps(b, g2, a##r##2); \
    a##r##3 = _mm512_fmadd_ps(b, g3, a##r##3); \
  }
#define ADAPT_OUT(r)                                                             \
  if (r < R) {                                                                   \
    float* at = dw + (i0 + r) * O + o0;                                          \
    _mm512_storeu_ps(at, _mm512_add_ps(_mm512_loadu_ps(at), a##r##0));           \
    _mm512_storeu_ps(at + 16, _mm512_add_ps(_mm512_loadu_ps(at + 16), a##r##1)); \
    _mm512_storeu_ps(at + 32, _mm512_add_ps(_mm512_loadu_ps(at + 32), a##r##2)); \
    _mm512_storeu_ps(at + 48, _mm512_add_ps(_mm512_loadu_ps(at + 48), a##r##3)); \
  }
template <int R>
inline void block64(const float* __restrict x, const float* __restrict g, int64_t I, int64_t O, int64_t n0,
                    int64_t n1, int64_t i0, int64_t o0, float* __restrict dw) {
  ADAPT_ACC(0) ADAPT_ACC(1) ADAPT_ACC(2) ADAPT_ACC(3) ADAPT_ACC(4) ADAPT_ACC(5)
  for (int64_t n = n0; n < n1; ++n) {
    const float* gr = g + n * O + o0;
    const __m512 g0 = _mm512_loadu_ps(gr), g1 = _mm512_loadu_ps(gr + 16), g2 = _mm512_loadu_ps(gr + 32),
                 g3 = _mm512_loadu_ps(gr + 48);
    const float* xr = x + n * I + i0;
    ADAPT_FMA(0) ADAPT_FMA(1) ADAPT_FMA(2) ADAPT_FMA(3) ADAPT_FMA(4) ADAPT_FMA(5)
  }
  ADAPT_OUT(0) ADAPT_OUT(1) ADAPT_OUT(2) ADAPT_OUT(3) ADAPT_OUT(4) ADAPT_OUT(5)
}
#undef ADAPT_ACC
#undef ADAPT_FMA
#undef ADAPT_OUT

template <int NV>
inline void columns(const float* x, const float* g, int64_t I, int64_t O, int64_t n0, int64_t n1, int64_t o0,
                    __mmask16 last, float* dw) {
  int64_t i = 0;
  if (NV == 4 && last == 0xFFFF) {
    for (; i + 6 <= I; i += 6) block64<6>(x, g, I, O, n0, n1, i, o0, dw);
    for (; i + 4 <= I; i += 4) block64<4>(x, g, I, O, n0, n1, i, o0, dw);
  }
  for (; i + 4 <= I; i += 4) block<4, NV>(x, g, I, O, n0, n1, i, o0, last, dw);
  for (; i < I; ++i) block<1, NV>(x, g, I, O, n0, n1, i, o0, last, dw);
}

}  // namespace

static ffi::Error WeightGrad(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g, ffi::ResultBuffer<ffi::F32> dw) {
  const auto dx = x.dimensions();
  const auto dg = g.dimensions();
  if (dx.size() != 2 || dg.size() != 2 || dx[0] != dg[0])
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "weight_grad takes x (N, I) and g (N, O)");
  const int64_t N = dx[0], I = dx[1], O = dg[1];
  const float *xs = x.typed_data(), *gs = g.typed_data();
  float* out = dw->typed_data();
  std::fill(out, out + I * O, 0.f);
  const int64_t full = O / 64 * 64;
  const int64_t rest = O - full;  // 0 .. 63 columns: 1 .. 4 vectors, the last masked
  const int64_t rest_vectors = (rest + 15) / 16;
  const __mmask16 last = rest % 16 ? static_cast<__mmask16>((1u << (rest % 16)) - 1) : 0xFFFF;
  for (int64_t n0 = 0; n0 < N; n0 += kChunk) {
    const int64_t n1 = std::min(N, n0 + kChunk);
    for (int64_t o0 = 0; o0 < full; o0 += 64) columns<4>(xs, gs, I, O, n0, n1, o0, 0xFFFF, out);
    switch (rest_vectors) {
      case 4: columns<4>(xs, gs, I, O, n0, n1, full, last, out); break;
      case 3: columns<3>(xs, gs, I, O, n0, n1, full, last, out); break;
      case 2: columns<2>(xs, gs, I, O, n0, n1, full, last, out); break;
      case 1: columns<1>(xs, gs, I, O, n0, n1, full, last, out); break;
      default: break;
    }
  }
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptWeightGrad, WeightGrad,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
