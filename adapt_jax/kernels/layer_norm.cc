// A fused LayerNorm forward and backward over rows of D floats (model.cpu_kernels, loaded by
// adapt_jax/kernels/__init__.py): one pass over the rows each way, the formulas of
// adapt_jax/model/mlp.py (row sums in SIMD lanes, so the rounding differs from XLA's).
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

static ffi::Error LnForward(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> scale, ffi::Buffer<ffi::F32> bias,
                            float eps, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> rstd_out) {
  const auto dims = x.dimensions();
  const int64_t D = dims.back();
  const int64_t R = x.element_count() / D;
  const float* xs = x.typed_data();
  const float* g = scale.typed_data();
  const float* b = bias.typed_data();
  float* ys = y->typed_data();
  float* rs = rstd_out->typed_data();
  for (int64_t r = 0; r < R; ++r) {
    const float* row = xs + r * D;
    float* out = ys + r * D;
    float sum = 0.f;
#pragma omp simd reduction(+ : sum)
    for (int64_t i = 0; i < D; ++i) sum += row[i];
    const float mean = sum / D;
    float sq = 0.f;
#pragma omp simd reduction(+ : sq)
    for (int64_t i = 0; i < D; ++i) { const float c = row[i] - mean; sq += c * c; }
    const float rstd = 1.f / std::sqrt(sq / D + eps);
    rs[r] = rstd;
    for (int64_t i = 0; i < D; ++i) out[i] = (row[i] - mean) * (rstd * g[i]) + b[i];
  }
  return ffi::Error::Success();
}

// dx = rstd * (g - mean(g) - xhat * mean(g * xhat)), g = dy * scale; xhat from x and rstd.
static ffi::Error LnBackward(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> rstd_in, ffi::Buffer<ffi::F32> scale,
                             ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dx,
                             ffi::ResultBuffer<ffi::F32> dscale, ffi::ResultBuffer<ffi::F32> dbias) {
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
  float xhat[1024];
  if (D > 1024) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "D > 1024");
  for (int64_t r = 0; r < R; ++r) {
    const float* row = xs + r * D;
    const float* d = dys + r * D;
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptLnForward, LnForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("eps")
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
