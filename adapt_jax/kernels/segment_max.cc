// The per-polyline max of the packed subgraph (model/subgraph.py), forward and backward
// (model.cpu_kernels, loaded by adapt_jax/kernels/__init__.py): out[s] = max over the rows i
// of segment s of h[i], -inf for an empty segment, as jax.ops.segment_max; the gradient of
// a row is g[s] / n where it equals the max (n: the rows tied with it), else 0, as JAX's
// scatter-max gradient splits ties. XLA ran these as a scatter, gathers and layout copies.
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

ffi::Error shapes(const ffi::Buffer<ffi::F32>& h, const ffi::Buffer<ffi::S32>& seg, int64_t* G, int64_t* n,
                  int64_t* D) {
  const auto dh = h.dimensions();
  const auto ds = seg.dimensions();
  if (dh.size() != 3 || ds.size() != 2 || dh[0] != ds[0] || dh[1] != ds[1] || dh[2] % 16)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "segment_max takes h (G, n, D), D a multiple of 16, and seg (G, n)");
  *G = dh[0], *n = dh[1], *D = dh[2];
  return ffi::Error::Success();
}

ffi::Error bad_segment() {
  return ffi::Error(ffi::ErrorCode::kInvalidArgument, "segment_max: a segment id outside [0, segments)");
}

}  // namespace

// h (G, n, D), seg (G, n) in [0, segments) -> out (G, segments, D).
static ffi::Error SegMaxForward(ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::S32> seg, int64_t segments,
                                ffi::ResultBuffer<ffi::F32> out) {
  int64_t G, n, D;
  if (auto e = shapes(h, seg, &G, &n, &D); e.failure()) return e;
  const float* hs = h.typed_data();
  const int32_t* ss = seg.typed_data();
  float* os = out->typed_data();
  const __m512 lowest = _mm512_set1_ps(-std::numeric_limits<float>::infinity());
  for (int64_t i = 0; i < G * segments * D; i += 16) _mm512_storeu_ps(os + i, lowest);
  for (int64_t g = 0; g < G; ++g)
    for (int64_t i = 0; i < n; ++i) {
      const int32_t s = ss[g * n + i];
      if (s < 0 || s >= segments) return bad_segment();
      float* o = os + (g * segments + s) * D;
      const float* x = hs + (g * n + i) * D;
      for (int64_t d = 0; d < D; d += 16) {  // a NaN stays, as XLA's max keeps it
        const __m512 a = _mm512_loadu_ps(o + d);
        const __m512 m = _mm512_max_ps(a, _mm512_loadu_ps(x + d));  // x where either is NaN
        _mm512_storeu_ps(o + d, _mm512_mask_mov_ps(m, _mm512_cmp_ps_mask(a, a, _CMP_UNORD_Q), a));
      }
    }
  return ffi::Error::Success();
}

// dh[i] = dout[s] * (h[i] == out[s] ? 1 / ties : 0), s = seg[i].
static ffi::Error SegMaxBackward(ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::S32> seg, ffi::Buffer<ffi::F32> out,
                                 ffi::Buffer<ffi::F32> dout, ffi::ResultBuffer<ffi::F32> dh) {
  int64_t G, n, D;
  if (auto e = shapes(h, seg, &G, &n, &D); e.failure()) return e;
  const int64_t segments = out.dimensions()[1];
  const float* hs = h.typed_data();
  const int32_t* ss = seg.typed_data();
  const float* os = out.typed_data();
  const float* gs = dout.typed_data();
  float* dhs = dh->typed_data();
  std::vector<float> ties(segments * D);
  const __m512 one = _mm512_set1_ps(1.f);
  for (int64_t g = 0; g < G; ++g) {
    std::fill(ties.begin(), ties.end(), 0.f);
    for (int64_t i = 0; i < n; ++i) {
      const int32_t s = ss[g * n + i];
      if (s < 0 || s >= segments) return bad_segment();
      const float* o = os + (g * segments + s) * D;
      const float* x = hs + (g * n + i) * D;
      float* t = ties.data() + s * D;
      for (int64_t d = 0; d < D; d += 16) {
        const __mmask16 eq = _mm512_cmp_ps_mask(_mm512_loadu_ps(x + d), _mm512_loadu_ps(o + d), _CMP_EQ_OQ);
        _mm512_storeu_ps(t + d, _mm512_mask_add_ps(_mm512_loadu_ps(t + d), eq, _mm512_loadu_ps(t + d), one));
      }
    }
    for (int64_t i = 0; i < n; ++i) {
      const int32_t s = ss[g * n + i];
      const float* o = os + (g * segments + s) * D;
      const float* x = hs + (g * n + i) * D;
      const float* t = ties.data() + s * D;
      const float* gr = gs + (g * segments + s) * D;
      float* y = dhs + (g * n + i) * D;
      for (int64_t d = 0; d < D; d += 16) {
        const __mmask16 eq = _mm512_cmp_ps_mask(_mm512_loadu_ps(x + d), _mm512_loadu_ps(o + d), _CMP_EQ_OQ);
        const __m512 coef = _mm512_maskz_div_ps(eq, one, _mm512_loadu_ps(t + d));  // 0 where not the max
        _mm512_storeu_ps(y + d, _mm512_mul_ps(_mm512_loadu_ps(gr + d), coef));
      }
    }
  }
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptSegMaxForward, SegMaxForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("segments")
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptSegMaxBackward, SegMaxBackward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
