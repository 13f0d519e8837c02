// The forward pass of one attention block of adapt_jax/model/attention.py on packed rows
// (model.cpu_kernels, inference), fused into one call whose chunks the process's helper
// threads share (dense.h):
//   q = x Wq + bq, k = kv Wk, v = kv Wv + bv (heads of 16), every query attends to every
//   key of its scene (softmax(q kᵀ / 4), no dropout), a = ctx Wo + bo,
//   x1 = LN1(a + x), out = LN2(relu(LN(x1 W1 + b1)) W2 + b2 + x1).
// Phase 1 projects the keys and values (chunks of key rows), phase 2 runs everything else
// on chunks of query rows, which need no other query row. Rows without keys (unused pack
// rows, scenes without keys) get a zero context, as in the training kernels.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"
#include "attention_tiles.h"
#include "dense.h"

namespace ffi = xla::ffi;

namespace {

using namespace adapt;

constexpr int64_t kKeyChunk = 30, kQueryChunk = 18;  // at most; multiples of the products' 6-row tiles
constexpr int kTile = 4;  // query rows per score tile
constexpr float kEps = 1e-5f;

enum Weight { Wq, Bq, Wk, Wv, Bv, Wo, Bo, N1s, N1b, W1, B1, Nfs, Nfb, W2, B2, N2s, N2b, kWeights };

// Per group: each scene's keys [k0, k1) in the packed rows, and their offset in the
// transposed-key and value scratch (in padded key columns).
struct Ranges {
  std::vector<int64_t> k0, k1, col;
};

// exp(s - max) of R score rows in place, over their first Kc of Kp columns (the rest 0), and
// 1 / the row sums in inv: the normalization is applied to the context instead.
template <int R>
inline void exp_rows(float* __restrict s, int64_t Kc, int64_t Kp, float* inv) {
  const int64_t full = Kc / 16 * 16;
  const __mmask16 tail = static_cast<__mmask16>((1u << (Kc - full)) - 1u);
  __m512 vmax[R], vsum[R], mx[R];
  for (int r = 0; r < R; ++r) vmax[r] = _mm512_set1_ps(-3.0e38f), vsum[r] = _mm512_setzero_ps();
  for (int64_t j = 0; j < full; j += 16)
    for (int r = 0; r < R; ++r) vmax[r] = _mm512_max_ps(vmax[r], _mm512_loadu_ps(s + r * Kp + j));
  if (tail)
    for (int r = 0; r < R; ++r) vmax[r] = _mm512_mask_max_ps(vmax[r], tail, vmax[r], _mm512_loadu_ps(s + r * Kp + full));
  for (int r = 0; r < R; ++r) mx[r] = _mm512_set1_ps(_mm512_reduce_max_ps(vmax[r]));
  for (int64_t j = 0; j < full; j += 16)
    for (int r = 0; r < R; ++r) {
      const __m512 e = exp_neg(_mm512_sub_ps(_mm512_loadu_ps(s + r * Kp + j), mx[r]));
      _mm512_storeu_ps(s + r * Kp + j, e);
      vsum[r] = _mm512_add_ps(vsum[r], e);
    }
  if (full < Kp)
    for (int r = 0; r < R; ++r) {
      const __m512 e = _mm512_maskz_mov_ps(tail, exp_neg(_mm512_sub_ps(_mm512_loadu_ps(s + r * Kp + full), mx[r])));
      _mm512_storeu_ps(s + r * Kp + full, e);
      vsum[r] = _mm512_add_ps(vsum[r], e);
    }
  for (int r = 0; r < R; ++r) inv[r] = 1.f / _mm512_reduce_add_ps(vsum[r]);
}

struct Block {
  int64_t G, nQ, nK, D, H, scenes, width;  // width: padded key columns per group
  const float *x, *kv;
  const int32_t *q_scene, *k_scene;
  const float* w[kWeights];
  float* out;
  std::vector<Ranges> ranges;
  std::unique_ptr<float[]> kT, vr;  // (G, H, 16 * width) per-scene (16, Kp) blocks; (G, H, width, 16)

  static int64_t pad16(int64_t n) { return (n + 15) / 16 * 16; }

  // The scenes' key ranges and the scratch; false when the scene ids do not ascend.
  bool index() {
    ranges.resize(G);
    width = 0;
    for (int64_t g = 0; g < G; ++g) {
      Ranges& R = ranges[g];
      for (auto* v : {&R.k0, &R.k1, &R.col}) v->assign(scenes, 0);
      const int32_t *qs = q_scene + g * nQ, *ks = k_scene + g * nK;
      int64_t k = 0, col = 0;
      for (int64_t s = 0; s < scenes; ++s) {
        R.k0[s] = k, R.col[s] = col;
        while (k < nK && ks[k] == s) ++k;
        R.k1[s] = k;
        col += pad16(k - R.k0[s]);
      }
      for (; k < nK; ++k)
        if (ks[k] >= 0 && ks[k] < scenes) return false;
      for (int64_t q = 1; q < nQ; ++q)
        if (qs[q] < qs[q - 1]) return false;
      width = std::max(width, col);
    }
    // uninitialized but for the key blocks' padding columns (their scores must be finite);
    // no value row past a scene's keys is read
    kT.reset(new float[G * H * 16 * width]);
    vr.reset(new float[G * H * width * 16]);
    for (int64_t g = 0; g < G; ++g)
      for (int64_t s = 0; s < scenes; ++s) {
        const Ranges& R = ranges[g];
        const int64_t Kc = R.k1[s] - R.k0[s], Kp = pad16(Kc);
        for (int64_t h = 0; h < H; ++h)
          for (int d = 0; d < 16; ++d) {
            float* row = kT.get() + (g * H + h) * 16 * width + 16 * R.col[s] + d * Kp;
            std::fill(row + Kc, row + Kp, 0.f);
          }
      }
    return true;
  }

  // Phase 1: keys and values of key rows [j0, j1) of group g into their scene's blocks.
  void keys(int64_t g, int64_t j0, int64_t j1) {
    const int64_t T = j1 - j0;
    std::vector<float> kp(T * D), vp(T * D);
    const float* src = kv + (g * nK + j0) * D;
    matmul(src, D, T, D, w[Wk], D, kp.data(), D);
    matmul(src, D, T, D, w[Wv], D, vp.data(), D);
    const Ranges& R = ranges[g];
    const int32_t* ks = k_scene + g * nK;
    for (int64_t t = 0; t < T;) {  // runs of rows of one scene: consecutive key columns
      const int64_t s = ks[j0 + t];
      int64_t e = t + 1;
      while (e < T && ks[j0 + e] == s) ++e;
      if (s >= 0 && s < scenes) {
        const int64_t Kp = pad16(R.k1[s] - R.k0[s]), c0 = j0 + t - R.k0[s];
        for (int64_t h = 0; h < H; ++h) {
          float* kt = kT.get() + (g * H + h) * 16 * width + 16 * R.col[s] + c0;
          for (int d = 0; d < 16; ++d)
            for (int64_t i = t; i < e; ++i) kt[d * Kp + i - t] = kp[i * D + h * 16 + d];
          const __m512 bias = _mm512_loadu_ps(w[Bv] + h * 16);
          float* vv = vr.get() + ((g * H + h) * width + R.col[s] + c0) * 16;
          for (int64_t i = t; i < e; ++i)
            _mm512_storeu_ps(vv + (i - t) * 16, _mm512_add_ps(_mm512_loadu_ps(vp.data() + i * D + h * 16), bias));
        }
      }
      t = e;
    }
  }

  // Head h of the context of the chunk's rows r .. r + Rn - 1 (all of scene s; qs their
  // scaled queries) into ctx (T, D).
  template <int Rn>
  void attend(int64_t g, int64_t s, int64_t h, int64_t r, const float* qs, float* ctx, std::vector<float>& sc) {
    const Ranges& R = ranges[g];
    const int64_t Kc = R.k1[s] - R.k0[s], Kp = pad16(Kc);
    alignas(64) float qh[Rn * 16];
    for (int i = 0; i < Rn; ++i) std::memcpy(qh + 16 * i, qs + (r + i) * D + h * 16, 64);
    const float* kt = kT.get() + (g * H + h) * 16 * width + 16 * R.col[s];
    const float* vv = vr.get() + ((g * H + h) * width + R.col[s]) * 16;
    dots<Rn>(qh, kt, Kp, sc.data());
    float inv[Rn];
    exp_rows<Rn>(sc.data(), Kc, Kp, inv);
    __m512 o[Rn];
    weighted_rows<Rn>(sc.data(), Kp, vv, Kc, o);
    for (int i = 0; i < Rn; ++i)
      _mm512_storeu_ps(ctx + (r + i) * D + h * 16, _mm512_mul_ps(o[i], _mm512_set1_ps(inv[i])));
  }

  // Phase 2: query rows [i0, i1) of group g, from their projection to the block's output.
  void queries(int64_t g, int64_t i0, int64_t i1) {
    const int64_t T = i1 - i0;
    const float* xs = x + (g * nQ + i0) * D;
    std::vector<float> qs(T * D), ctx(T * D, 0.f), y(T * D), hmid(T * D), sc;
    matmul(xs, D, T, D, w[Wq], D, qs.data(), D);
    for (int64_t t = 0; t < T; ++t)
      for (int64_t i = 0; i < D; ++i) qs[t * D + i] = (qs[t * D + i] + w[Bq][i]) * 0.25f;
    const Ranges& R = ranges[g];
    const int32_t* qsc = q_scene + g * nQ;
    for (int64_t t = 0; t < T;) {  // runs of rows of one scene
      const int64_t s = qsc[i0 + t];
      int64_t e = t + 1;
      while (e < T && qsc[i0 + e] == s) ++e;
      if (s >= 0 && s < scenes && R.k1[s] > R.k0[s]) {
        sc.resize(kTile * pad16(R.k1[s] - R.k0[s]));
        for (int64_t h = 0; h < H; ++h) {  // a head's keys and values stay in L1 across the rows
          int64_t r = t;
          for (; r + kTile <= e; r += kTile) attend<kTile>(g, s, h, r, qs.data(), ctx.data(), sc);
          switch (e - r) {
            case 3: attend<3>(g, s, h, r, qs.data(), ctx.data(), sc); break;
            case 2: attend<2>(g, s, h, r, qs.data(), ctx.data(), sc); break;
            case 1: attend<1>(g, s, h, r, qs.data(), ctx.data(), sc); break;
            default: break;
          }
        }
      }
      t = e;
    }
    matmul(ctx.data(), D, T, D, w[Wo], D, y.data(), D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = y.data() + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] = (row[i] + w[Bo][i]) + xs[t * D + i];
    }
    layer_norm_all(y.data(), D, T, D, w[N1s], w[N1b], kEps, false);
    matmul(y.data(), D, T, D, w[W1], D, hmid.data(), D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = hmid.data() + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] += w[B1][i];
    }
    layer_norm_all(hmid.data(), D, T, D, w[Nfs], w[Nfb], kEps, true);
    float* o = out + (g * nQ + i0) * D;
    matmul(hmid.data(), D, T, D, w[W2], D, o, D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = o + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] = (row[i] + w[B2][i]) + y[t * D + i];
    }
    layer_norm_all(o, D, T, D, w[N2s], w[N2b], kEps, false);
  }
};

// Chunks of about a quarter of a thread's share of the rows (so that a late helper still
// finds work), in multiples of 6 rows, at most kKeyChunk / kQueryChunk.
inline int64_t chunk_rows(int64_t rows, int64_t threads, int64_t most) {
  const int64_t share = (rows + 4 * threads - 1) / (4 * threads);
  return std::min(most, std::max<int64_t>(6, (share + 5) / 6 * 6));
}

void run(Block& b, int64_t threads) {
  const int64_t kr = chunk_rows(b.nK, threads, kKeyChunk), qr = chunk_rows(b.nQ, threads, kQueryChunk);
  const int64_t kchunks = (b.nK + kr - 1) / kr, qchunks = (b.nQ + qr - 1) / qr;
  const int64_t totals[2] = {b.G * kchunks, b.G * qchunks};
  Team::run(threads, 2, totals, [&b, kchunks, qchunks, kr, qr](int phase, int64_t c) {
    if (phase == 0) {
      const int64_t g = c / kchunks, j0 = c % kchunks * kr;
      b.keys(g, j0, std::min(b.nK, j0 + kr));
    } else {
      const int64_t g = c / qchunks, i0 = c % qchunks * qr;
      b.queries(g, i0, std::min(b.nQ, i0 + qr));
    }
  });
}

}  // namespace

static ffi::Error BlockInfer(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> kv,
                             ffi::Buffer<ffi::S32> q_scene, ffi::Buffer<ffi::S32> k_scene, ffi::RemainingArgs weights,
                             int64_t scenes, int64_t threads, ffi::ResultBuffer<ffi::F32> out) {
  const auto dx = x.dimensions(), dk = kv.dimensions();
  if (dx.size() != 3 || dk.size() != 3 || dx[0] != dk[0] || dx[2] != dk[2] || dx[2] % 16)
    return ffi::Error::InvalidArgument("attention block: x (G, nQ, D) and kv (G, nK, D) with D a multiple of 16");
  if (weights.size() != kWeights) return ffi::Error::InvalidArgument("attention block: 17 weight arrays expected");
  Block b;
  b.G = dx[0], b.nQ = dx[1], b.nK = dk[1], b.D = dx[2], b.H = dx[2] / 16, b.scenes = scenes;
  b.x = x.typed_data(), b.kv = kv.typed_data(), b.out = out->typed_data();
  b.q_scene = q_scene.typed_data(), b.k_scene = k_scene.typed_data();
  for (int i = 0; i < kWeights; ++i) {
    auto a = weights.get<ffi::Buffer<ffi::F32>>(i);
    if (a.has_error()) return a.error();
    const bool matrix = i == Wq || i == Wk || i == Wv || i == Wo || i == W1 || i == W2;
    if (a->element_count() != static_cast<size_t>(matrix ? b.D * b.D : b.D))
      return ffi::Error::InvalidArgument("attention block: weights of (D, D) and (D,) expected");
    b.w[i] = a->typed_data();
  }
  if (!b.index()) return ffi::Error::InvalidArgument("attention block: the rows' scene ids must ascend");
  run(b, threads);
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptBlockInfer, BlockInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .RemainingArgs()
                                  .Attr<int64_t>("scenes")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F32>>());
