// The forward pass of adapt_jax/model/subgraph.py's packed polyline subgraph (model.cpu_kernels,
// inference) in one call whose chunks the process's helper threads share (dense.h). Each
// chunk is a run of whole polylines, so it goes through every layer on its own:
//   layer 0: h = relu(LN(x W1[cols] + b1)) W2 + b2,
//   layer l: h = relu(LN((h W1[:H] + b1) + (pooled W1[H:])[polyline])) W2 + b2,
// with pooled = max(max of h over the polyline's vectors, 0) after each layer; the feature
// is [max of h, pooled] (H = D / 2), and 0 for a polyline without vectors. Each layer's
// hidden width M is its W1's; M and H are multiples of 16.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"
#include "dense.h"

namespace ffi = xla::ffi;

namespace {

using namespace adapt;

constexpr int64_t kChunkRows = 48;
constexpr float kEps = 1e-5f;
constexpr int kPerLayer = 7;  // w1 (rows of h, or of x's columns), w1 of pooled (layers > 0), b1, scale, bias, w2, b2

struct Subgraph {
  int64_t G, n, F, D, S, layers;  // x (G, n, F); out (G, S, D)
  std::vector<int64_t> M;          // per layer: the hidden width
  const float* x;
  const int32_t* seg;
  std::vector<const float*> w;  // kPerLayer per layer (layer 0's pooled w1 unused)
  float* out;

  const float* weight(int64_t layer, int i) const { return w[layer * kPerLayer + i]; }

  // Polylines [p0, p1) of group g, whose vectors are rows [r0, r1).
  void chunk(int64_t g, int64_t p0, int64_t p1, int64_t r0, int64_t r1) const {
    const int64_t T = r1 - r0, P = p1 - p0, H = D / 2;
    float* o = out + (g * S + p0) * D;
    std::fill(o, o + P * D, 0.f);
    if (T == 0) return;
    const int32_t* sg = seg + g * n + r0;
    const int64_t Mmax = *std::max_element(M.begin(), M.end());
    std::vector<float> hid(T * Mmax), h(T * H), pooled(P * H), table(P * Mmax), top(P * H);
    for (int64_t l = 0; l < layers; ++l) {
      const int64_t Ml = M[l];
      if (l == 0) {
        matmul(x + (g * n + r0) * F, F, T, F, weight(0, 0), Ml, hid.data(), Ml);
      } else {
        matmul(h.data(), H, T, H, weight(l, 0), Ml, hid.data(), Ml);
        matmul(pooled.data(), H, P, H, weight(l, 1), Ml, table.data(), Ml);
      }
      const float* b1 = weight(l, 2);
      for (int64_t t = 0; t < T; ++t) {
        float* row = hid.data() + t * Ml;
        if (l == 0) {
          for (int64_t i = 0; i < Ml; ++i) row[i] += b1[i];
        } else {
          const float* tr = table.data() + (sg[t] - p0) * Ml;
          for (int64_t i = 0; i < Ml; ++i) row[i] = (row[i] + b1[i]) + tr[i];
        }
        layer_norm_row(row, Ml, weight(l, 3), weight(l, 4), kEps, true);
      }
      matmul(hid.data(), Ml, T, Ml, weight(l, 5), H, h.data(), H);
      const float* b2 = weight(l, 6);
      std::fill(top.begin(), top.end(), -INFINITY);
      for (int64_t t = 0; t < T; ++t) {
        float* row = h.data() + t * H;
        float* m = top.data() + (sg[t] - p0) * H;
        for (int64_t i = 0; i < H; ++i) {
          row[i] += b2[i];
          m[i] = std::max(m[i], row[i]);
        }
      }
      for (int64_t i = 0; i < P * H; ++i) pooled[i] = std::max(top[i], 0.f);
    }
    for (int64_t t = 0; t < T;) {  // each polyline with vectors: [max of h, pooled]
      const int64_t p = sg[t] - p0;
      std::memcpy(o + p * D, top.data() + p * H, H * sizeof(float));
      std::memcpy(o + p * D + H, pooled.data() + p * H, H * sizeof(float));
      while (t < T && sg[t] - p0 == p) ++t;
    }
  }
};

}  // namespace

static ffi::Error SubgraphInfer(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::S32> seg, ffi::RemainingArgs weights,
                                int64_t polylines, int64_t threads, ffi::ResultBuffer<ffi::F32> out) {
  const auto dx = x.dimensions(), dout = out->dimensions();
  if (dx.size() != 3 || dout.size() != 3 || dout[0] != dx[0] || dout[1] != polylines || dout[2] % 32)
    return ffi::Error::InvalidArgument("subgraph: x (G, n, F), out (G, polylines, D) with D a multiple of 32");
  if (weights.size() == 0 || weights.size() % kPerLayer)
    return ffi::Error::InvalidArgument("subgraph: 7 weight arrays per layer expected");
  Subgraph s;
  s.G = dx[0], s.n = dx[1], s.F = dx[2], s.D = dout[2], s.S = polylines, s.layers = weights.size() / kPerLayer;
  s.x = x.typed_data(), s.seg = seg.typed_data(), s.out = out->typed_data();
  for (size_t i = 0; i < weights.size(); ++i) {
    auto a = weights.get<ffi::Buffer<ffi::F32>>(i);
    if (a.has_error()) return a.error();
    s.w.push_back(a->typed_data());
    if (i % kPerLayer == 0) {
      const auto dw = a->dimensions();
      if (dw.size() != 2 || dw[1] % 16) return ffi::Error::InvalidArgument("subgraph: W1 (in, M), M a multiple of 16");
      s.M.push_back(dw[1]);
    }
  }
  // chunks of whole polylines, about kChunkRows vectors each, covering ids [0, S) of each group
  struct Chunk {
    int64_t g, p0, p1, r0, r1;
  };
  std::vector<Chunk> chunks;
  for (int64_t g = 0; g < s.G; ++g) {
    const int32_t* sg = s.seg + g * s.n;
    int64_t r = 0, p0 = 0, r0 = 0;
    while (r < s.n && sg[r] < s.S) {
      const int32_t p = sg[r];
      if (p < p0 || (r > r0 && p < sg[r - 1]))
        return ffi::Error::InvalidArgument("subgraph: polyline ids must ascend");
      while (r < s.n && sg[r] == p) ++r;
      if (r - r0 >= kChunkRows) {
        chunks.push_back({g, p0, p + 1, r0, r});
        p0 = p + 1, r0 = r;
      }
    }
    if (p0 < s.S || r > r0) chunks.push_back({g, p0, s.S, r0, r});
  }
  const int64_t total = static_cast<int64_t>(chunks.size());
  Team::run(threads, 1, &total, [&s, &chunks](int, int64_t c) {
    const Chunk& k = chunks[c];
    s.chunk(k.g, k.p0, k.p1, k.r0, k.r1);
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptSubgraphInfer, SubgraphInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .RemainingArgs()
                                  .Attr<int64_t>("polylines")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F32>>());
