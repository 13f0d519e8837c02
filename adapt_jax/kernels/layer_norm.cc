// A fused LayerNorm forward and backward over rows of D floats (model.cpu_kernels, loaded by
// adapt_jax/kernels/__init__.py): one pass over the rows each way, the formulas of
// adapt_jax/model/mlp.py (row sums in SIMD lanes, so the rounding differs from XLA's), with
// or without the ReLU that follows it in the MLP.
#include <algorithm>
#include <cmath>
#include <cstdint>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"
#include "dense.h"

namespace ffi = xla::ffi;

// relu: max(LN(x), 0), the MLP's LayerNorm and ReLU in one pass.
static ffi::Error LnForward(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> scale, ffi::Buffer<ffi::F32> bias,
                            float eps, bool relu, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> rstd_out) {
  const auto dims = x.dimensions();
  const int64_t D = dims.back();
  const int64_t R = x.element_count() / D;
  const float* xs = x.typed_data();
  const float* g = scale.typed_data();
  const float* b = bias.typed_data();
  float* ys = y->typed_data();
  float* rs = rstd_out->typed_data();
  adapt::layer_norm_all(xs, ys, rs, D, R, D, g, b, eps, relu);  // 4 rows at a time
  return ffi::Error::Success();
}

// ln_backward's rows r0 .. r0 + R - 1 at once when D is a multiple of 16 (their reductions
// interleaved), adding to ds and db in row order as the loop below does.
template <int R>
static void ln_backward_rows(const float* xs, const float* rs, const float* sc, const float* relu_out,
                             const float* dys, int64_t D, int64_t r0, float* dxs, float* ds, float* db) {
  __m512 acc[R], mean[R], rstd[R], mg[R], mgx[R];
  const __m512 zero = _mm512_setzero_ps();
  auto dy = [&](int r, int64_t j) {  // the ReLU's gradient applied
    const __m512 d = _mm512_loadu_ps(dys + (r0 + r) * D + j);
    if (!relu_out) return d;
    return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(_mm512_loadu_ps(relu_out + (r0 + r) * D + j), zero, _CMP_GT_OQ), d);
  };
  for (int r = 0; r < R; ++r) acc[r] = zero;
  for (int64_t j = 0; j < D; j += 16)
    for (int r = 0; r < R; ++r) acc[r] = _mm512_add_ps(acc[r], _mm512_loadu_ps(xs + (r0 + r) * D + j));
  for (int r = 0; r < R; ++r) {
    mean[r] = _mm512_set1_ps(_mm512_reduce_add_ps(acc[r]) / D);
    rstd[r] = _mm512_set1_ps(rs[r0 + r]);
    mg[r] = mgx[r] = zero;
  }
  for (int64_t j = 0; j < D; j += 16) {
    const __m512 scj = _mm512_loadu_ps(sc + j);
    __m512 dsj = _mm512_loadu_ps(ds + j), dbj = _mm512_loadu_ps(db + j);
    for (int r = 0; r < R; ++r) {
      const __m512 xhat = _mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(xs + (r0 + r) * D + j), mean[r]), rstd[r]);
      const __m512 d = dy(r, j), gi = _mm512_mul_ps(d, scj);
      mg[r] = _mm512_add_ps(mg[r], gi);
      mgx[r] = _mm512_add_ps(mgx[r], _mm512_mul_ps(gi, xhat));
      dsj = _mm512_add_ps(dsj, _mm512_mul_ps(d, xhat));
      dbj = _mm512_add_ps(dbj, d);
    }
    _mm512_storeu_ps(ds + j, dsj);
    _mm512_storeu_ps(db + j, dbj);
  }
  for (int r = 0; r < R; ++r) {
    mg[r] = _mm512_set1_ps(_mm512_reduce_add_ps(mg[r]) / D);
    mgx[r] = _mm512_set1_ps(_mm512_reduce_add_ps(mgx[r]) / D);
  }
  for (int64_t j = 0; j < D; j += 16) {
    const __m512 scj = _mm512_loadu_ps(sc + j);
    for (int r = 0; r < R; ++r) {
      const __m512 xhat = _mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(xs + (r0 + r) * D + j), mean[r]), rstd[r]);
      const __m512 g = _mm512_sub_ps(_mm512_sub_ps(_mm512_mul_ps(dy(r, j), scj), mg[r]), _mm512_mul_ps(xhat, mgx[r]));
      _mm512_storeu_ps(dxs + (r0 + r) * D + j, _mm512_mul_ps(rstd[r], g));
    }
  }
}

// dx = rstd * (g - mean(g) - xhat * mean(g * xhat)), g = dy * scale; xhat from x and rstd.
// With the forward's ReLU output y: dy where y > 0, else 0 (jax.nn.relu's gradient).
static ffi::Error ln_backward(const ffi::Buffer<ffi::F32>& x, const ffi::Buffer<ffi::F32>& rstd_in,
                              const ffi::Buffer<ffi::F32>& scale, const float* relu_out, const ffi::Buffer<ffi::F32>& dy,
                              ffi::ResultBuffer<ffi::F32>& dx, ffi::ResultBuffer<ffi::F32>& dscale,
                              ffi::ResultBuffer<ffi::F32>& dbias) {
  const auto dims = x.dimensions();
  const int64_t D = dims.back();
  const int64_t R = x.element_count() / D;
  const float* xs = x.typed_data();
  const float* rs = rstd_in.typed_data();
  const float* sc = scale.typed_data();
  const float* dys = dy.typed_data();
  float* dxs = dx->typed_data();
  float* ds = dscale->typed_data();
  float* db = dbias->typed_data();
  for (int64_t i = 0; i < D; ++i) { ds[i] = 0.f; db[i] = 0.f; }
  float xhat[1024], masked[1024];
  if (D > 1024) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "D > 1024");
  int64_t r = 0;
  if (D % 16 == 0)
    for (; r + 4 <= R; r += 4) ln_backward_rows<4>(xs, rs, sc, relu_out, dys, D, r, dxs, ds, db);
  for (; r < R; ++r) {
    const float* row = xs + r * D;
    const float* d = dys + r * D;
    if (relu_out) {
      const float* y = relu_out + r * D;
      for (int64_t i = 0; i < D; ++i) masked[i] = y[i] > 0.f ? d[i] : 0.f;
      d = masked;
    }
    float sum = 0.f;
#pragma omp simd reduction(+ : sum)
    for (int64_t i = 0; i < D; ++i) sum += row[i];
    const float mean = sum / D;
    const float rstd = rs[r];
    float mg = 0.f, mgx = 0.f;
#pragma omp simd reduction(+ : mg, mgx)
    for (int64_t i = 0; i < D; ++i) {
      xhat[i] = (row[i] - mean) * rstd;
      const float gi = d[i] * sc[i];
      mg += gi;
      mgx += gi * xhat[i];
      ds[i] += d[i] * xhat[i];
      db[i] += d[i];
    }
    mg /= D;
    mgx /= D;
    float* o = dxs + r * D;
    for (int64_t i = 0; i < D; ++i) o[i] = rstd * (d[i] * sc[i] - mg - xhat[i] * mgx);
  }
  return ffi::Error::Success();
}

static ffi::Error LnBackward(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> rstd_in, ffi::Buffer<ffi::F32> scale,
                             ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dx,
                             ffi::ResultBuffer<ffi::F32> dscale, ffi::ResultBuffer<ffi::F32> dbias) {
  return ln_backward(x, rstd_in, scale, nullptr, dy, dx, dscale, dbias);
}

static ffi::Error LnReluBackward(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> rstd_in, ffi::Buffer<ffi::F32> scale,
                                 ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dx,
                                 ffi::ResultBuffer<ffi::F32> dscale, ffi::ResultBuffer<ffi::F32> dbias) {
  return ln_backward(x, rstd_in, scale, y.typed_data(), dy, dx, dscale, dbias);
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptLnForward, LnForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("eps")
                                  .Attr<bool>("relu")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptLnBackward, LnBackward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptLnReluBackward, LnReluBackward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
