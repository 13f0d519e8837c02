// The interaction module's forward pass (adapt_jax/model/interaction.py, iterative order,
// inference) in one call whose chunks the process's helper threads share (dense.h). Each
// attention block, on packed rows:
//   q = x Wq + bq, k = kv Wk, v = kv Wv + bv (heads of 16), every query attends to every
//   key of its scene (softmax(q kᵀ / 4), no dropout), a = ctx Wo + bo,
//   x1 = LN1(a + x), out = LN2(relu(LN(x1 W1 + b1)) W2 + b2 + x1).
// Its keys and values are projected by chunks of key rows; everything else runs on chunks
// of query rows, which need no other query row. Rows without keys (unused pack rows, scenes
// without keys) get a zero context, as in the training kernels.
//
// The schedule (LA, LL, AL, AA, `depth` times): each block's keys are the rows the block
// before it wrote, so each query chunk also projects the next block's keys and values from
// the rows it has just written, and a block waits only for the one before it (one phase per
// block, and one for the first keys).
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

constexpr int64_t kChunkRows = 128;  // rows per chunk, at most (Chunks)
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

inline int64_t pad16(int64_t n) { return (n + 15) / 16 * 16; }

// r[i] = row i of a 16 x 16 block -> r[j] = its column j.
inline void transpose16(__m512* r) {
  __m512 t[16];
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    r[i] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
    r[i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
    r[i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
    r[i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
  }
  for (int i = 0; i < 4; ++i) {
    t[i] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0x88);
    t[i + 4] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0xdd);
    t[i + 8] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0x88);
    t[i + 12] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0xdd);
  }
  for (int i = 0; i < 4; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
    r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
    r[i + 4] = _mm512_shuffle_f32x4(t[i + 4], t[i + 12], 0x88);
    r[i + 12] = _mm512_shuffle_f32x4(t[i + 4], t[i + 12], 0xdd);
  }
}

// Scores of NK keys (kr: their rows of 16 features) against 16 queries at once (qT[d]: the
// queries' feature d in the lanes) into st (NK, 16), the queries' running max in m; each
// score sums over d in the order dots() does.
template <int NK>
inline void score_keys(const __m512* qT, const float* __restrict kr, float* __restrict st, __m512& m) {
  __m512 acc[NK];
  for (int j = 0; j < NK; ++j) acc[j] = _mm512_setzero_ps();
  for (int d = 0; d < 16; ++d)
    for (int j = 0; j < NK; ++j) acc[j] = _mm512_fmadd_ps(_mm512_set1_ps(kr[j * 16 + d]), qT[d], acc[j]);
  for (int j = 0; j < NK; ++j) {
    _mm512_storeu_ps(st + 16 * j, acc[j]);
    m = _mm512_max_ps(m, acc[j]);
  }
}

// One head's context of 16 query rows (q: the first one's 16 features of the head, rows ld
// apart) attending to Kc keys and values (kr, vr: rows of 16), into out (rows ld apart),
// with the queries in the vector lanes: no reduction across lanes, and every product of the
// softmax pass and the weighted sum a full vector. st: (Kc, 16) scratch.
inline void attend16(const float* q, int64_t ld, const float* __restrict kr, const float* __restrict vr, int64_t Kc,
                     float* __restrict st, float* out) {
  __m512 qT[16];
  for (int i = 0; i < 16; ++i) qT[i] = _mm512_loadu_ps(q + i * ld);
  transpose16(qT);
  __m512 m = _mm512_set1_ps(-3.0e38f);
  int64_t k = 0;
  for (; k + 8 <= Kc; k += 8) score_keys<8>(qT, kr + 16 * k, st + 16 * k, m);
  switch (Kc - k) {
    case 7: score_keys<7>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 6: score_keys<6>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 5: score_keys<5>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 4: score_keys<4>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 3: score_keys<3>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 2: score_keys<2>(qT, kr + 16 * k, st + 16 * k, m); break;
    case 1: score_keys<1>(qT, kr + 16 * k, st + 16 * k, m); break;
    default: break;
  }
  __m512 l0 = _mm512_setzero_ps(), l1 = _mm512_setzero_ps();
  for (k = 0; k + 2 <= Kc; k += 2) {
    const __m512 e0 = exp_neg(_mm512_sub_ps(_mm512_loadu_ps(st + 16 * k), m));
    const __m512 e1 = exp_neg(_mm512_sub_ps(_mm512_loadu_ps(st + 16 * k + 16), m));
    _mm512_storeu_ps(st + 16 * k, e0);
    _mm512_storeu_ps(st + 16 * k + 16, e1);
    l0 = _mm512_add_ps(l0, e0), l1 = _mm512_add_ps(l1, e1);
  }
  if (k < Kc) {
    const __m512 e0 = exp_neg(_mm512_sub_ps(_mm512_loadu_ps(st + 16 * k), m));
    _mm512_storeu_ps(st + 16 * k, e0);
    l0 = _mm512_add_ps(l0, e0);
  }
  __m512 o[16];
  for (int d = 0; d < 16; ++d) o[d] = _mm512_setzero_ps();
  for (k = 0; k < Kc; ++k) {
    const __m512 p = _mm512_loadu_ps(st + 16 * k);
    for (int d = 0; d < 16; ++d) o[d] = _mm512_fmadd_ps(_mm512_set1_ps(vr[16 * k + d]), p, o[d]);
  }
  const __m512 inv = _mm512_div_ps(_mm512_set1_ps(1.f), _mm512_add_ps(l0, l1));
  for (int d = 0; d < 16; ++d) o[d] = _mm512_mul_ps(o[d], inv);
  transpose16(o);
  for (int i = 0; i < 16; ++i) _mm512_storeu_ps(out + i * ld, o[i]);
}

// The keys and values of one block: per group, each scene's keys transposed into a (16, Kp)
// block per head (for tiles of a few query rows), and its keys and values as (Kp, 16) rows
// per head (Kp: the scene's keys padded to 16 columns).
struct Keys {
  int64_t G = 0, nK = 0, H = 0, scenes = 0, width = 0;  // width: padded key columns per group
  const int32_t* k_scene = nullptr;                      // (G, nK)
  std::vector<Ranges> ranges;
  std::vector<float> kT, kr, vr;  // (G, H, 16 * width); (G, H, width, 16) twice (grown, kept)

  // The scenes' key ranges and the scratch; false when the scene ids do not ascend.
  bool index(int64_t G_, int64_t nK_, int64_t H_, int64_t scenes_, const int32_t* k_scene_) {
    G = G_, nK = nK_, H = H_, scenes = scenes_, k_scene = k_scene_;
    ranges.resize(G);
    width = 0;
    for (int64_t g = 0; g < G; ++g) {
      Ranges& R = ranges[g];
      for (auto* v : {&R.k0, &R.k1, &R.col}) v->assign(scenes, 0);
      const int32_t* ks = k_scene + g * nK;
      int64_t k = 0, col = 0;
      for (int64_t s = 0; s < scenes; ++s) {
        R.k0[s] = k, R.col[s] = col;
        while (k < nK && ks[k] == s) ++k;
        R.k1[s] = k;
        col += pad16(k - R.k0[s]);
      }
      for (; k < nK; ++k)
        if (ks[k] >= 0 && ks[k] < scenes) return false;
      width = std::max(width, col);
    }
    // uninitialized but for the key blocks' padding columns (their scores must be finite);
    // no key or value row past a scene's keys is read
    const size_t size = G * H * 16 * width;
    for (auto* v : {&kT, &kr, &vr})
      if (v->size() < size) v->resize(size);
    for (int64_t g = 0; g < G; ++g)
      for (int64_t s = 0; s < scenes; ++s) {
        const Ranges& R = ranges[g];
        const int64_t Kc = R.k1[s] - R.k0[s], Kp = pad16(Kc);
        for (int64_t h = 0; h < H; ++h)
          for (int d = 0; d < 16; ++d) {
            float* row = kT.data() + (g * H + h) * 16 * width + 16 * R.col[s] + d * Kp;
            std::fill(row + Kc, row + Kp, 0.f);
          }
      }
    return true;
  }

  // The scratch back to the allocator when it has grown past kKeep floats (a large batch's), so
  // that a thread keeps only a small call's between calls.
  void trim() {
    constexpr size_t kKeep = size_t(1) << 20;
    for (auto* v : {&kT, &kr, &vr})
      if (v->size() > kKeep) std::vector<float>().swap(*v);
  }

  // Keys and values of key rows [j0, j1) of group g (src: its (nK, D) rows) into their
  // scene's blocks, with the consuming block's Wk, Wv and bv.
  void project(int64_t g, int64_t j0, int64_t j1, const float* src, const float* const* w) {
    const int64_t T = j1 - j0, D = H * 16;
    float *kp = scratch(5, T * D), *vp = scratch(6, T * D);
    matmul(src + j0 * D, D, T, D, w[Wk], D, kp, D);
    matmul(src + j0 * D, D, T, D, w[Wv], D, vp, D);
    const Ranges& R = ranges[g];
    const int32_t* ks = k_scene + g * nK;
    for (int64_t t = 0; t < T;) {  // runs of rows of one scene: consecutive key columns
      const int64_t s = ks[j0 + t];
      int64_t e = t + 1;
      while (e < T && ks[j0 + e] == s) ++e;
      if (s >= 0 && s < scenes) {
        const int64_t Kp = pad16(R.k1[s] - R.k0[s]), c0 = j0 + t - R.k0[s];
        for (int64_t h = 0; h < H; ++h) {
          float* kt = kT.data() + (g * H + h) * 16 * width + 16 * R.col[s] + c0;
          for (int d = 0; d < 16; ++d)
            for (int64_t i = t; i < e; ++i) kt[d * Kp + i - t] = kp[i * D + h * 16 + d];
          const __m512 bias = _mm512_loadu_ps(w[Bv] + h * 16);
          const int64_t at = ((g * H + h) * width + R.col[s] + c0) * 16;
          for (int64_t i = t; i < e; ++i) {
            _mm512_storeu_ps(kr.data() + at + (i - t) * 16, _mm512_loadu_ps(kp + i * D + h * 16));
            _mm512_storeu_ps(vr.data() + at + (i - t) * 16, _mm512_add_ps(_mm512_loadu_ps(vp + i * D + h * 16), bias));
          }
        }
      }
      t = e;
    }
  }
};

// Whether each group's (G, n) scene ids ascend.
inline bool ascending(const int32_t* scene, int64_t G, int64_t n) {
  for (int64_t g = 0; g < G; ++g)
    for (int64_t q = 1; q < n; ++q)
      if (scene[g * n + q] < scene[g * n + q - 1]) return false;
  return true;
}

// One block's query side: its weights (kWeights arrays of D or D x D floats).
struct Block {
  int64_t D, H;
  const float* w[kWeights];

  // Head h of the context of the chunk's rows r .. r + Rn - 1 (all of scene s; qs their
  // scaled queries) into ctx (T, D).
  template <int Rn>
  void attend(const Keys& K, int64_t g, int64_t s, int64_t h, int64_t r, const float* qs, float* ctx,
              float* sc) const {
    const Ranges& R = K.ranges[g];
    const int64_t Kc = R.k1[s] - R.k0[s], Kp = pad16(Kc);
    alignas(64) float qh[Rn * 16];
    for (int i = 0; i < Rn; ++i) std::memcpy(qh + 16 * i, qs + (r + i) * D + h * 16, 64);
    const float* kt = K.kT.data() + (g * H + h) * 16 * K.width + 16 * R.col[s];
    const float* vv = K.vr.data() + ((g * H + h) * K.width + R.col[s]) * 16;
    dots<Rn>(qh, kt, Kp, sc);
    float inv[Rn];
    exp_rows<Rn>(sc, Kc, Kp, inv);
    __m512 o[Rn];
    weighted_rows<Rn>(sc, Kp, vv, Kc, o);
    for (int i = 0; i < Rn; ++i)
      _mm512_storeu_ps(ctx + (r + i) * D + h * 16, _mm512_mul_ps(o[i], _mm512_set1_ps(inv[i])));
  }

  // Query rows [i0, i1) of group g (x its (nQ, D) rows, q_scene their scenes), from their
  // projection to the block's output rows in out (which may be x: a chunk reads its rows
  // before it writes them).
  void queries(const Keys& K, const int32_t* q_scene, const float* x, float* out, int64_t i0, int64_t i1,
               int64_t g) const {
    const int64_t T = i1 - i0;
    const float* xs = x + i0 * D;
    float *qs = scratch(0, T * D), *ctx = scratch(1, T * D), *y = scratch(2, T * D), *hmid = scratch(3, T * D);
    std::fill(ctx, ctx + T * D, 0.f);
    matmul(xs, D, T, D, w[Wq], D, qs, D);
    for (int64_t t = 0; t < T; ++t)
      for (int64_t i = 0; i < D; ++i) qs[t * D + i] = (qs[t * D + i] + w[Bq][i]) * 0.25f;
    const Ranges& R = K.ranges[g];
    for (int64_t t = 0; t < T;) {  // runs of rows of one scene
      const int64_t s = q_scene[i0 + t];
      int64_t e = t + 1;
      while (e < T && q_scene[i0 + e] == s) ++e;
      if (s >= 0 && s < K.scenes && R.k1[s] > R.k0[s]) {
        const int64_t Kc = R.k1[s] - R.k0[s];
        float* sc = scratch(4, std::max(kTile * pad16(Kc), 16 * Kc));
        for (int64_t h = 0; h < H; ++h) {  // a head's keys and values stay in L1 across the rows
          const int64_t at = ((g * H + h) * K.width + R.col[s]) * 16;
          int64_t r = t;
          for (; r + 16 <= e; r += 16)
            attend16(qs + r * D + h * 16, D, K.kr.data() + at, K.vr.data() + at, Kc, sc,
                     ctx + r * D + h * 16);
          for (; r + kTile <= e; r += kTile) attend<kTile>(K, g, s, h, r, qs, ctx, sc);
          switch (e - r) {
            case 3: attend<3>(K, g, s, h, r, qs, ctx, sc); break;
            case 2: attend<2>(K, g, s, h, r, qs, ctx, sc); break;
            case 1: attend<1>(K, g, s, h, r, qs, ctx, sc); break;
            default: break;
          }
        }
      }
      t = e;
    }
    matmul(ctx, D, T, D, w[Wo], D, y, D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = y + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] = (row[i] + w[Bo][i]) + xs[t * D + i];
    }
    layer_norm_all(y, D, T, D, w[N1s], w[N1b], kEps, false);
    matmul(y, D, T, D, w[W1], D, hmid, D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = hmid + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] += w[B1][i];
    }
    layer_norm_all(hmid, D, T, D, w[Nfs], w[Nfb], kEps, true);
    float* o = out + i0 * D;
    matmul(hmid, D, T, D, w[W2], D, o, D);
    for (int64_t t = 0; t < T; ++t) {
      float* row = o + t * D;
      for (int64_t i = 0; i < D; ++i) row[i] = (row[i] + w[B2][i]) + y[t * D + i];
    }
    layer_norm_all(o, D, T, D, w[N2s], w[N2b], kEps, false);
  }
};

// How G groups of n rows are split into chunks: per group a multiple of the threads (one
// chunk each where they get at most `most` rows), of sizes that differ by at most one row. A
// chunk reads each of its block's weights once, so that the fewest chunks that keep every
// thread busy are the fastest: for one scene's interaction (150 lanes, 20 agents, 2 threads)
// 1.12x faster than chunks of 16 query rows (docs/performance.md).
struct Chunks {
  int64_t n, count;

  static Chunks split(int64_t n, int64_t threads, int64_t most = kChunkRows) {
    const int64_t per = std::max<int64_t>(1, threads) * most;
    return {n, std::max<int64_t>(1, std::min(n, std::max<int64_t>(1, threads) * ((n + per - 1) / per)))};
  }

  int64_t total(int64_t G) const { return G * count; }

  // chunk c: group c / count, rows [i0, i1)
  void at(int64_t c, int64_t* g, int64_t* i0, int64_t* i1) const {
    const int64_t k = c % count;
    *g = c / count;
    *i0 = k * n / count, *i1 = (k + 1) * n / count;
  }
};

// The weights of `count` blocks of kWeights arrays each, checked: (D, D) or (D,).
ffi::Error block_weights(ffi::RemainingArgs& weights, size_t first, size_t count, int64_t D, std::vector<Block>& out) {
  if (weights.size() != first + count * kWeights)
    return ffi::Error::InvalidArgument("attention blocks: 17 weight arrays per block expected");
  out.resize(count);
  for (size_t b = 0; b < count; ++b) {
    out[b].D = D, out[b].H = D / 16;
    for (int i = 0; i < kWeights; ++i) {
      auto a = weights.get<ffi::Buffer<ffi::F32>>(first + b * kWeights + i);
      if (a.has_error()) return a.error();
      const bool matrix = i == Wq || i == Wk || i == Wv || i == Wo || i == W1 || i == W2;
      if (a->element_count() != static_cast<size_t>(matrix ? D * D : D))
        return ffi::Error::InvalidArgument("attention block: weights of (D, D) and (D,) expected");
      out[b].w[i] = a->typed_data();
    }
  }
  return ffi::Error::Success();
}

// The interaction's schedule in place on packed rows: ap (G, nA, D), lp (G, nL, D) and their
// scene ids as, ls (G, nA), (G, nL); blocks in schedule order (LA, LL, AL, AA, `depth` times).
ffi::Error interact(int64_t G, int64_t nA, int64_t nL, int64_t D, float* ap, float* lp, const int32_t* as,
                    const int32_t* ls, int64_t scenes, const std::vector<Block>& blocks, int64_t threads) {
  const size_t count = blocks.size();
  // each block's keys: LA reads agents, LL and AL lanes, AA agents; two scratch sets per
  // kind, since a block writes the next one's keys while it reads its own
  static thread_local Keys kept[4];  // their scratch kept for the thread's next call
  Keys* keys = kept;  // LA, LL, AL, AA (the helpers' chunks must see the caller's)
  for (int k = 0; k < 4; ++k)
    if (!keys[k].index(G, k == 0 || k == 3 ? nA : nL, D / 16, scenes, k == 0 || k == 3 ? as : ls))
      return ffi::Error::InvalidArgument("interaction: the rows' scene ids must ascend");
  if (!ascending(as, G, nA) || !ascending(ls, G, nL))
    return ffi::Error::InvalidArgument("interaction: the rows' scene ids must ascend");
  const Chunks ac = Chunks::split(nA, threads), lc = Chunks::split(nL, threads);
  std::vector<int64_t> totals(1 + count);
  totals[0] = ac.total(G);
  for (size_t b = 0; b < count; ++b) totals[1 + b] = (b % 4 < 2 ? lc : ac).total(G);  // LA, LL query lanes
  Team::run(threads, static_cast<int>(1 + count), totals.data(), [&](int phase, int64_t c) {
    int64_t g, i0, i1;
    if (phase == 0) {  // the first block's keys: the agents
      ac.at(c, &g, &i0, &i1);
      keys[0].project(g, i0, i1, ap + g * nA * D, blocks[0].w);
      return;
    }
    const size_t b = phase - 1, kind = b % 4;
    const bool on_lanes = kind < 2;
    const int64_t n = on_lanes ? nL : nA;
    (on_lanes ? lc : ac).at(c, &g, &i0, &i1);
    float* rows = (on_lanes ? lp : ap) + g * n * D;
    blocks[b].queries(keys[kind], (on_lanes ? ls : as) + g * n, rows, rows, i0, i1, g);
    if (b + 1 < count) keys[(kind + 1) % 4].project(g, i0, i1, rows, blocks[b + 1].w);
  });
  for (int k = 0; k < 4; ++k) keys[k].trim();
  return ffi::Error::Success();
}

// The blocks' weights (17 per block, 4, 8 or 12 blocks).
ffi::Error schedule_weights(ffi::RemainingArgs& weights, int64_t D, std::vector<Block>& blocks) {
  const size_t count = weights.size() / kWeights;
  if (count == 0 || count % 4 || 1 + count > static_cast<size_t>(Team::kMaxPhases))
    return ffi::Error::InvalidArgument("interaction: 4, 8 or 12 blocks (LA, LL, AL, AA per round) expected");
  return block_weights(weights, 0, count, D, blocks);
}

}  // namespace

// The interaction on padded rows: agents (B, A, D), lanes (B, L, D) and their masks (B, A), (B, L);
// weights: 17 per block in schedule order (LA, LL, AL, AA; `depth` times) -> the agents and lanes after it, 0 in the padded slots. The call
// packs the real rows of all B scenes itself (one group, in scene order), so that no XLA op
// gathers or scatters them.
static ffi::Error InteractionPaddedInfer(ffi::Buffer<ffi::F32> agents, ffi::Buffer<ffi::F32> lanes,
                                         ffi::Buffer<ffi::PRED> agent_mask, ffi::Buffer<ffi::PRED> lane_mask,
                                         ffi::RemainingArgs weights, int64_t threads,
                                         ffi::ResultBuffer<ffi::F32> agents_out, ffi::ResultBuffer<ffi::F32> lanes_out) {
  const auto da = agents.dimensions(), dl = lanes.dimensions(), dma = agent_mask.dimensions(),
             dml = lane_mask.dimensions();
  if (da.size() != 3 || dl.size() != 3 || da[0] != dl[0] || da[2] != dl[2] || da[2] % 16 || dma.size() != 2 ||
      dml.size() != 2 || dma[0] != da[0] || dma[1] != da[1] || dml[0] != dl[0] || dml[1] != dl[1])
    return ffi::Error::InvalidArgument(
        "interaction: agents (B, A, D), lanes (B, L, D) with D a multiple of 16 and masks (B, A), (B, L)");
  const int64_t B = da[0], A = da[1], L = dl[1], D = da[2];
  std::vector<Block> blocks;
  if (auto err = schedule_weights(weights, D, blocks); err.failure()) return err;
  // the packed rows (at least one: an unused row has scene id B) and their slots
  struct Packed {
    std::vector<float> rows;
    std::vector<int32_t> scene;
    std::vector<int64_t> slot;
    int64_t n = 0;

    void pack(const float* x, const bool* mask, int64_t B, int64_t S, int64_t D) {
      slot.clear();
      for (int64_t i = 0; i < B * S; ++i)
        if (mask[i]) slot.push_back(i);
      n = std::max<int64_t>(1, static_cast<int64_t>(slot.size()));
      if (static_cast<int64_t>(rows.size()) < n * D) rows.resize(n * D);
      scene.assign(n, static_cast<int32_t>(B));
      for (size_t r = 0; r < slot.size(); ++r) {
        scene[r] = static_cast<int32_t>(slot[r] / S);
        std::memcpy(rows.data() + r * D, x + slot[r] * D, D * sizeof(float));
      }
      if (slot.empty()) std::fill(rows.begin(), rows.begin() + D, 0.f);
    }

    void unpack(float* out, int64_t B, int64_t S, int64_t D) const {
      std::fill(out, out + B * S * D, 0.f);
      for (size_t r = 0; r < slot.size(); ++r) std::memcpy(out + slot[r] * D, rows.data() + r * D, D * sizeof(float));
    }
  };
  static thread_local Packed kept[2];  // kept for the thread's next call
  Packed &pa = kept[0], &pl = kept[1];
  pa.pack(agents.typed_data(), agent_mask.typed_data(), B, A, D);
  pl.pack(lanes.typed_data(), lane_mask.typed_data(), B, L, D);
  auto err = interact(1, pa.n, pl.n, D, pa.rows.data(), pl.rows.data(), pa.scene.data(), pl.scene.data(), B, blocks,
                      threads);
  if (err.failure()) return err;
  pa.unpack(agents_out->typed_data(), B, A, D);
  pl.unpack(lanes_out->typed_data(), B, L, D);
  for (Packed* p : {&pa, &pl})  // a large batch's rows back to the allocator
    if (p->rows.size() > (size_t(1) << 20)) std::vector<float>().swap(p->rows);
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptInteractionPaddedInfer, InteractionPaddedInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .RemainingArgs()
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
