// The forward pass of adapt_jax/model/subgraph.py's polyline subgraph (model.cpu_kernels,
// inference) on the padded vectors and their mask, in one call whose chunks the process's
// helper threads share (dense.h). Each chunk is a run of whole polylines whose real vectors
// it gathers itself, so it goes through every layer on its own:
//   layer 0: h = relu(LN(x[cols] W1[rows] + b1)) W2 + b2 (x's columns [lo, hi) meet W1's rows
//            [row0, row0 + hi - lo): the same ones for 128-wide vectors, the layout's for narrow),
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
// per layer: W1 whole (layer 0 reads its rows [row0, row0 + hi - lo), later ones [0, H) for h
// and [H, 2H) for pooled), b1, LN scale and bias, W2, b2
constexpr int kPerLayer = 6;

struct Subgraph {
  int64_t G, S, V, F, lo, hi, row0, D, layers;  // vectors (G, S * V, F), mask (G, S * V); out (G, S, D)
  std::vector<int64_t> M;                  // per layer: the hidden width
  const float* x;
  const bool* mask;
  std::vector<const float*> w;  // kPerLayer per layer
  float* out;

  const float* weight(int64_t layer, int i) const { return w[layer * kPerLayer + i]; }

  // Polylines [p0, p1) of group g, whose real vectors number T: gathered (their columns
  // [lo, hi)) into rows in order, with their polyline's index in the chunk.
  void chunk(int64_t g, int64_t p0, int64_t p1, int64_t T) const {
    const int64_t P = p1 - p0, H = D / 2, Fc = hi - lo;
    float* o = out + (g * S + p0) * D;
    std::fill(o, o + P * D, 0.f);
    if (T == 0) return;
    float* xs = scratch(0, T * Fc);
    int32_t* seg = scratch<int32_t>(1, T);
    int64_t t = 0;
    for (int64_t p = p0; p < p1; ++p)
      for (int64_t v = 0; v < V; ++v)
        if (mask[(g * S + p) * V + v]) {
          std::memcpy(xs + t * Fc, x + ((g * S + p) * V + v) * F + lo, Fc * sizeof(float));
          seg[t++] = static_cast<int32_t>(p - p0);
        }
    const int32_t* sg = seg;
    const int64_t Mmax = *std::max_element(M.begin(), M.end());
    float *hid = scratch(2, T * Mmax), *h = scratch(3, T * H), *pooled = scratch(4, P * H),
          *table = scratch(5, P * Mmax), *top = scratch(6, P * H);
    for (int64_t l = 0; l < layers; ++l) {
      const int64_t Ml = M[l];
      if (l == 0) {
        matmul(xs, Fc, T, Fc, weight(0, 0) + row0 * Ml, Ml, hid, Ml);
      } else {
        matmul(h, H, T, H, weight(l, 0), Ml, hid, Ml);
        matmul(pooled, H, P, H, weight(l, 0) + H * Ml, Ml, table, Ml);
      }
      const float* b1 = weight(l, 1);
      for (int64_t t = 0; t < T; ++t) {
        float* row = hid + t * Ml;
        if (l == 0) {
          for (int64_t i = 0; i < Ml; ++i) row[i] += b1[i];
        } else {
          const float* tr = table + sg[t] * Ml;
          for (int64_t i = 0; i < Ml; ++i) row[i] = (row[i] + b1[i]) + tr[i];
        }
      }
      layer_norm_all(hid, Ml, T, Ml, weight(l, 2), weight(l, 3), kEps, true);
      matmul(hid, Ml, T, Ml, weight(l, 4), H, h, H);
      const float* b2 = weight(l, 5);
      std::fill(top, top + P * H, -INFINITY);
      for (int64_t t = 0; t < T; ++t) {
        float* row = h + t * H;
        float* m = top + sg[t] * H;
        for (int64_t i = 0; i < H; ++i) {
          row[i] += b2[i];
          m[i] = std::max(m[i], row[i]);
        }
      }
      for (int64_t i = 0; i < P * H; ++i) pooled[i] = std::max(top[i], 0.f);
    }
    for (int64_t t = 0; t < T;) {  // each polyline with vectors: [max of h, pooled]
      const int64_t p = sg[t];
      std::memcpy(o + p * D, top + p * H, H * sizeof(float));
      std::memcpy(o + p * D + H, pooled + p * H, H * sizeof(float));
      while (t < T && sg[t] == p) ++t;
    }
  }
};

}  // namespace

static ffi::Error SubgraphInfer(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::PRED> mask, ffi::RemainingArgs weights,
                                int64_t vectors, int64_t lo, int64_t hi, int64_t row0, int64_t threads,
                                ffi::ResultBuffer<ffi::F32> out) {
  const auto dx = x.dimensions(), dm = mask.dimensions(), dout = out->dimensions();
  if (dx.size() != 3 || dm.size() != 2 || dout.size() != 3 || dm[0] != dx[0] || dm[1] != dx[1] || dout[0] != dx[0] ||
      vectors <= 0 || dx[1] != dout[1] * vectors || dout[2] % 32 || lo < 0 || hi > dx[2] || lo >= hi)
    return ffi::Error::InvalidArgument(
        "subgraph: x (G, S * V, F), mask (G, S * V), out (G, S, D) with D a multiple of 32, 0 <= lo < hi <= F");
  if (weights.size() == 0 || weights.size() % kPerLayer)
    return ffi::Error::InvalidArgument("subgraph: 6 weight arrays per layer expected");
  Subgraph s;
  s.G = dx[0], s.S = dout[1], s.V = vectors, s.F = dx[2], s.lo = lo, s.hi = hi, s.row0 = row0, s.D = dout[2];
  s.layers = weights.size() / kPerLayer;
  s.x = x.typed_data(), s.mask = mask.typed_data(), s.out = out->typed_data();
  for (size_t i = 0; i < weights.size(); ++i) {
    auto a = weights.get<ffi::Buffer<ffi::F32>>(i);
    if (a.has_error()) return a.error();
    s.w.push_back(a->typed_data());
    const size_t j = i % kPerLayer, count = a->element_count();
    if (j == 0) {  // W1: layer 0 reads F rows, later ones 2H = D
      const auto dw = a->dimensions();
      if (dw.size() != 2 || dw[1] % 16 || (i == 0 ? row0 < 0 || dw[0] < row0 + hi - lo : dw[0] != s.D))
        return ffi::Error::InvalidArgument("subgraph: W1 (rows for columns [row0, row0 + hi - lo) or D, M), M a multiple of 16");
      s.M.push_back(dw[1]);
    } else {
      const int64_t M = s.M.back(), H = s.D / 2;
      const int64_t want = j <= 3 ? M : j == 4 ? M * H : H;  // b1, scale, bias (M); W2 (M, H); b2 (H)
      if (count != static_cast<size_t>(want))
        return ffi::Error::InvalidArgument("subgraph: a layer's weights do not fit its W1 and D");
    }
  }
  // chunks of whole polylines with about kChunkRows real vectors each, covering [0, S) per group
  struct Chunk {
    int64_t g, p0, p1, rows;
  };
  std::vector<Chunk> chunks;
  for (int64_t g = 0; g < s.G; ++g) {
    int64_t p0 = 0, rows = 0;
    for (int64_t p = 0; p < s.S; ++p) {
      const bool* m = s.mask + (g * s.S + p) * s.V;
      for (int64_t v = 0; v < s.V; ++v) rows += m[v];
      if (rows >= kChunkRows || p == s.S - 1) {
        chunks.push_back({g, p0, p + 1, rows});
        p0 = p + 1, rows = 0;
      }
    }
  }
  const int64_t total = static_cast<int64_t>(chunks.size());
  Team::run(threads, 1, &total, [&s, &chunks](int, int64_t c) {
    const Chunk& k = chunks[c];
    s.chunk(k.g, k.p0, k.p1, k.rows);
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptSubgraphInfer, SubgraphInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .RemainingArgs()
                                  .Attr<int64_t>("vectors")
                                  .Attr<int64_t>("lo")
                                  .Attr<int64_t>("hi")
                                  .Attr<int64_t>("row0")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F32>>());
