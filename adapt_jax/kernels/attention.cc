// The attention core of adapt_jax/model/attention.py (scores, additive key mask, softmax,
// hashed dropout of model/dropout.py, probabilities times values) as one forward and one
// backward kernel (model.cpu_kernels, loaded by adapt_jax/kernels/__init__.py), on padded
// scenes with a mask (AdaptAttn*) or on packed rows of scenes (AdaptRaggedAttn*). Each scene
// runs over only its queries that see a key and its keys some query sees. Per head, tiles
// of 4 query rows go through AVX-512 register blocks; the (Q, K) probabilities are never
// stored: the backward pass recomputes them from the saved row max and sum (on packed rows
// it reads the forward's dropout decisions, 16 to a word, instead of hashing them again).
// Scratch rows start on cache lines. Head width 16.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include <immintrin.h>

#include "xla/ffi/api/ffi.h"
#include "attention_tiles.h"

namespace ffi = xla::ffi;

namespace {

using namespace adapt;

constexpr float kMask = -10000.f;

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

struct Common {
  int64_t N, Q, K, H;  // q (N, Q, H, 16), k and v (N, K, H, 16)
  int64_t qpad, kpad;  // the dropout hash's (scenes, H, qpad, kpad) probability tensor
  float qscale, inv_keep;
  uint32_t thr, s0, s1;
  bool drop;
  // The ragged kernels' dropout decisions, kept from the forward pass for the backward one:
  // row stat (as the row statistics count them) at keep_* + stat * W, its Kp / 16 words.
  uint16_t* keep_out = nullptr;
  const uint16_t* keep_in = nullptr;
  int64_t W = 0;
};

Common common(const Dims& D, const ffi::Buffer<ffi::U32>& seeds, float rate, bool train) {
  Common c;
  c.N = D.N, c.Q = D.Q, c.K = D.K, c.H = D.H;
  c.qpad = D.Q, c.kpad = D.K;
  c.qscale = 1.f / std::sqrt(16.f);
  c.inv_keep = 1.f / (1.f - rate);
  c.thr = static_cast<uint32_t>(std::min(std::llround(rate * 4294967296.0), 4294967295LL));
  c.s0 = seeds.typed_data()[0], c.s1 = seeds.typed_data()[1];
  c.drop = train && rate > 0.f;
  return c;
}

// One scene of a call: in group grp of the arrays, the queries that see some key (rows) and
// the keys some query may see (cols), ascending, with the additive mask between them (bias,
// (rows, Kp): the model's (1 - mask) * -10000, -3e38 on the padding to Kp). Other keys get
// probability 0 in every row; other queries have no context (0) and no gradient. Dropout
// draws from the scene's place in the padded (scenes, H, qpad, kpad) tensor: scene hscene,
// rows hrows, columns hcols.
struct Scene {
  int64_t grp = 0, hscene = 0, Kc = 0, Kp = 0;
  std::vector<int32_t> rows, cols, hrows, hcols;
  aligned_vector<float> bias;
  std::vector<uint8_t> seen;

  void pad_bias() {
    Kc = static_cast<int64_t>(cols.size());
    Kp = (Kc + 15) / 16 * 16;
    bias.resize(rows.size() * Kp);
  }

  // From group n's (Q, K) mask.
  void from_mask(const bool* mask, int64_t n, int64_t Q, int64_t K) {
    const uint8_t* m = reinterpret_cast<const uint8_t*>(mask) + n * Q * K;
    grp = hscene = n;
    seen.assign(K, 0);
    rows.clear();
    cols.clear();
    for (int64_t q = 0; q < Q; ++q) {
      uint8_t any = 0;
      const uint8_t* mq = m + q * K;
      for (int64_t j = 0; j < K; ++j) {
        seen[j] |= mq[j];
        any |= mq[j];
      }
      if (any) rows.push_back(static_cast<int32_t>(q));
    }
    for (int64_t j = 0; j < K; ++j)
      if (seen[j]) cols.push_back(static_cast<int32_t>(j));
    hrows = rows, hcols = cols;
    pad_bias();
    for (size_t r = 0; r < rows.size(); ++r) {
      const uint8_t* mq = m + rows[r] * K;
      float* b = bias.data() + r * Kp;
      for (int64_t j = 0; j < Kc; ++j) b[j] = (1.f - static_cast<float>(mq[cols[j]])) * kMask;  // the model's form
      for (int64_t j = Kc; j < Kp; ++j) b[j] = -3.0e38f;
    }
  }

  // Packed rows [q0, q1) and keys [k0, k1) of group g, all pairs real; their slots in the
  // padded scene from q_slot, k_slot.
  void from_ranges(int64_t g, int64_t scene, int64_t q0, int64_t q1, int64_t k0, int64_t k1, const int32_t* q_slot,
                   const int32_t* k_slot) {
    grp = g, hscene = scene;
    rows.resize(q1 - q0), cols.resize(k1 - k0), hrows.resize(q1 - q0), hcols.resize(k1 - k0);
    for (int64_t r = q0; r < q1; ++r) rows[r - q0] = static_cast<int32_t>(r), hrows[r - q0] = q_slot[r];
    for (int64_t j = k0; j < k1; ++j) cols[j - k0] = static_cast<int32_t>(j), hcols[j - k0] = k_slot[j];
    pad_bias();
    for (size_t r = 0; r < rows.size(); ++r) {
      float* b = bias.data() + r * Kp;
      std::fill(b, b + Kc, 0.f);
      std::fill(b + Kc, b + Kp, -3.0e38f);
    }
  }
};

inline __m512i fmix32(__m512i h) {
  h = _mm512_xor_si512(h, _mm512_srli_epi32(h, 16));
  h = _mm512_mullo_epi32(h, _mm512_set1_epi32(static_cast<int>(0x85EBCA6Bu)));
  h = _mm512_xor_si512(h, _mm512_srli_epi32(h, 13));
  h = _mm512_mullo_epi32(h, _mm512_set1_epi32(static_cast<int>(0xC2B2AE35u)));
  return _mm512_xor_si512(h, _mm512_srli_epi32(h, 16));
}

// keep[r * Kp / 16 + b]: bit i set when probability (r, 16 b + i) is kept, from the hash of
// its flat index in the padded tensor, as model/dropout.py draws it; 0 past the scene's keys.
template <int R>
inline void keep_rows(const Common& c, const Scene& S, const uint64_t* hash_rows, __mmask16* __restrict keep) {
  const int32_t* cols = S.hcols.data();
  const int64_t Kc = S.Kc, W = S.Kp / 16;
  const __m512i s0 = _mm512_set1_epi32(static_cast<int>(c.s0)), s1 = _mm512_set1_epi32(static_cast<int>(c.s1));
  const __m512i thr = _mm512_set1_epi32(static_cast<int>(c.thr)), phi = _mm512_set1_epi32(static_cast<int>(0x9E3779B9u));
  for (int r = 0; r < R; ++r) {
    const uint32_t base = static_cast<uint32_t>(hash_rows[r] * static_cast<uint64_t>(c.kpad));
    const __m512i vb = _mm512_set1_epi32(static_cast<int>(base));
    for (int64_t w = 0; w < W; ++w) {
      const int64_t left = Kc - 16 * w;
      const __mmask16 valid = left >= 16 ? static_cast<__mmask16>(0xFFFF)
                                         : static_cast<__mmask16>((1u << std::max<int64_t>(left, 0)) - 1u);
      const __m512i col = _mm512_maskz_loadu_epi32(valid, cols + 16 * w);
      const __m512i h = fmix32(_mm512_xor_si512(
          fmix32(_mm512_add_epi32(_mm512_mullo_epi32(_mm512_add_epi32(vb, col), phi), s0)), s1));
      keep[r * W + w] = valid & _mm512_cmpge_epu32_mask(h, thr);
    }
  }
}

// x[r * Kp + j] *= 1 / (1 - rate) where kept, else 0 (out may be x).
template <int R>
inline void apply_keep(const Common& c, const __mmask16* keep, int64_t Kp, const float* x, float* out) {
  const __m512 scale = _mm512_set1_ps(c.inv_keep);
  for (int64_t i = 0; i < R * Kp / 16; ++i)
    _mm512_storeu_ps(out + 16 * i, _mm512_maskz_mul_ps(keep[i], _mm512_loadu_ps(x + 16 * i), scale));
}

// The scene's keys of head h transposed and zero-padded: dst (16, Kp) from src (N, K, H, 16).
void transpose_keys(const float* src, const Common& c, const Scene& S, int64_t h, float* dst) {
  std::fill(dst, dst + 16 * S.Kp, 0.f);
  for (int64_t j = 0; j < S.Kc; ++j) {
    const float* x = src + ((S.grp * c.K + S.cols[j]) * c.H + h) * 16;
    for (int d = 0; d < 16; ++d) dst[d * S.Kp + j] = x[d];
  }
}

void gather_rows(const float* src, const Common& c, const Scene& S, int64_t h, float* dst) {  // (Kc, 16)
  for (int64_t j = 0; j < S.Kc; ++j) std::memcpy(dst + 16 * j, src + ((S.grp * c.K + S.cols[j]) * c.H + h) * 16, 64);
}

// Scene rows t .. t + R - 1 of head h: their offsets into (N, Q, H, 16), their indices into
// the (N, H, Q) row statistics, and their rows of the hashed dropout tensor.
template <int R>
inline void row_index(const Common& c, const Scene& S, int64_t h, size_t t, int64_t* at, int64_t* stat,
                      uint64_t* hash) {
  for (int r = 0; r < R; ++r) {
    const int64_t q = S.rows[t + r];
    at[r] = ((S.grp * c.Q + q) * c.H + h) * 16;
    stat[r] = (S.grp * c.H + h) * c.Q + q;
    hash[r] = static_cast<uint64_t>((S.hscene * c.H + h) * c.qpad + S.hrows[t + r]);
  }
}

template <int R>
__attribute__((noinline)) void forward_rows(const Common& c, const Scene& S, int64_t h, size_t t, const float* qp, const float* kT,
                  const float* vc, float* s, __mmask16* keep, float* out, float* mx, float* sm) {
  int64_t at[R], stat[R];
  uint64_t hash[R];
  row_index<R>(c, S, h, t, at, stat, hash);
  alignas(64) float qs[R * 16];
  for (int r = 0; r < R; ++r)
    for (int d = 0; d < 16; ++d) qs[r * 16 + d] = qp[at[r] + d] * c.qscale;
  dots<R>(qs, kT, S.Kp, s);
  float m[R], l[R];
  softmax_rows<R>(s, S.bias.data() + t * S.Kp, S.Kp, m, l, false);
  if (c.drop) {
    keep_rows<R>(c, S, hash, keep);
    if (c.keep_out)
      for (int r = 0; r < R; ++r) std::memcpy(c.keep_out + stat[r] * c.W, keep + r * (S.Kp / 16), S.Kp / 8);
    apply_keep<R>(c, keep, S.Kp, s, s);
  }
  __m512 o[R];
  weighted_rows<R>(s, S.Kp, vc, S.Kc, o);
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(out + at[r], o[r]);
    mx[stat[r]] = m[r];
    sm[stat[r]] = l[r];
  }
}

template <int R>
__attribute__((noinline)) void backward_rows(const Common& c, const Scene& S, int64_t h, size_t t, const float* qp, const float* gp,
                   const float* mxp, const float* smp, const float* kT, const float* vT, const float* kc, float* p,
                   __mmask16* keep, float* dp, float* dkh, float* dvh, float* dq) {
  int64_t at[R], stat[R];
  uint64_t hash[R];
  row_index<R>(c, S, h, t, at, stat, hash);
  const int64_t Kp = S.Kp;
  alignas(64) float qs[R * 16], gs[R * 16];
  __m512 qv[R], gv[R];
  float m[R], l[R];
  for (int r = 0; r < R; ++r) {
    for (int d = 0; d < 16; ++d) qs[r * 16 + d] = qp[at[r] + d] * c.qscale;
    std::memcpy(gs + r * 16, gp + at[r], 64);
    qv[r] = _mm512_loadu_ps(qp + at[r]);
    gv[r] = _mm512_loadu_ps(gp + at[r]);
    m[r] = mxp[stat[r]];
    l[r] = smp[stat[r]];
  }
  dots<R>(qs, kT, Kp, p);
  softmax_rows<R>(p, S.bias.data() + t * Kp, Kp, m, l, true);
  if (c.drop) {  // dv_j += (p keep)_rj g_r, with dp as scratch for p keep
    if (c.keep_in)
      for (int r = 0; r < R; ++r) std::memcpy(keep + r * (Kp / 16), c.keep_in + stat[r] * c.W, Kp / 8);
    else
      keep_rows<R>(c, S, hash, keep);
    apply_keep<R>(c, keep, Kp, p, dp);
    add_outer<R>(dp, Kp, gv, S.Kc, dvh);
  } else {
    add_outer<R>(p, Kp, gv, S.Kc, dvh);
  }
  dots<R>(gs, vT, Kp, dp);  // g_r . v_j
  if (c.drop) apply_keep<R>(c, keep, Kp, dp, dp);
  for (int r = 0; r < R; ++r) {
    float* pr = p + r * Kp;
    float* dr = dp + r * Kp;
    float dsum = 0.f;
#pragma omp simd reduction(+ : dsum)
    for (int64_t j = 0; j < Kp; ++j) dsum += pr[j] * dr[j];
#pragma omp simd
    for (int64_t j = 0; j < Kp; ++j) dr[j] = pr[j] * (dr[j] - dsum) * c.qscale;
  }
  __m512 o[R];
  weighted_rows<R>(dp, Kp, kc, S.Kc, o);
  for (int r = 0; r < R; ++r) _mm512_storeu_ps(dq + at[r], o[r]);
  add_outer<R>(dp, Kp, qv, S.Kc, dkh);
}

constexpr int kRows = 4;  // query rows per tile

struct Forward {
  const Common& c;
  const float *q, *k, *v;
  float *out, *mx, *sm;
  aligned_vector<float> kT, vc, s;
  aligned_vector<__mmask16> keep;

  void zero() {  // queries without a key keep these
    std::fill(out, out + c.N * c.Q * c.H * 16, 0.f);
    std::fill(mx, mx + c.N * c.H * c.Q, 0.f);
    std::fill(sm, sm + c.N * c.H * c.Q, 1.f);
  }

  void scene(const Scene& S) {
    if (S.rows.empty()) return;
    kT.resize(16 * S.Kp), vc.resize(16 * S.Kc), s.resize(kRows * S.Kp), keep.resize(kRows * S.Kp / 16);
    for (int64_t h = 0; h < c.H; ++h) {
      transpose_keys(k, c, S, h, kT.data());
      gather_rows(v, c, S, h, vc.data());
      size_t t = 0;
      for (; t + kRows <= S.rows.size(); t += kRows)
        forward_rows<kRows>(c, S, h, t, q, kT.data(), vc.data(), s.data(), keep.data(), out, mx, sm);
      for (; t < S.rows.size(); ++t)
        forward_rows<1>(c, S, h, t, q, kT.data(), vc.data(), s.data(), keep.data(), out, mx, sm);
    }
  }
};

struct Backward {
  const Common& c;
  const float *q, *k, *v, *mx, *sm, *g;
  float *dq, *dk, *dv;
  aligned_vector<float> kT, vT, kc, p, dp, dkh, dvh;
  aligned_vector<__mmask16> keep;

  void zero() {
    std::fill(dq, dq + c.N * c.Q * c.H * 16, 0.f);
    std::fill(dk, dk + c.N * c.K * c.H * 16, 0.f);
    std::fill(dv, dv + c.N * c.K * c.H * 16, 0.f);
  }

  void scene(const Scene& S) {
    if (S.rows.empty()) return;
    kT.resize(16 * S.Kp), vT.resize(16 * S.Kp), kc.resize(16 * S.Kc), p.resize(kRows * S.Kp),
        keep.resize(kRows * S.Kp / 16), dp.resize(kRows * S.Kp), dkh.resize(16 * S.Kc), dvh.resize(16 * S.Kc);
    for (int64_t h = 0; h < c.H; ++h) {
      transpose_keys(k, c, S, h, kT.data());
      transpose_keys(v, c, S, h, vT.data());
      gather_rows(k, c, S, h, kc.data());
      std::fill(dkh.begin(), dkh.end(), 0.f);
      std::fill(dvh.begin(), dvh.end(), 0.f);
      size_t t = 0;
      for (; t + kRows <= S.rows.size(); t += kRows)
        backward_rows<kRows>(c, S, h, t, q, g, mx, sm, kT.data(), vT.data(), kc.data(), p.data(), keep.data(),
                             dp.data(), dkh.data(), dvh.data(), dq);
      for (; t < S.rows.size(); ++t)
        backward_rows<1>(c, S, h, t, q, g, mx, sm, kT.data(), vT.data(), kc.data(), p.data(), keep.data(),
                         dp.data(), dkh.data(), dvh.data(), dq);
      for (int64_t j = 0; j < S.Kc; ++j) {
        std::memcpy(dk + ((S.grp * c.K + S.cols[j]) * c.H + h) * 16, dkh.data() + 16 * j, 64);
        std::memcpy(dv + ((S.grp * c.K + S.cols[j]) * c.H + h) * 16, dvh.data() + 16 * j, 64);
      }
    }
  }
};

// The scenes of a ragged call: per group g, the packed query and key rows are sorted by
// scene (ids 0 .. scenes - 1; larger ids are unused slots). False when a scene has more keys
// than its kpad slots (the kept dropout decisions' rows would not hold them).
template <class Run>
bool each_ragged_scene(const Common& c, int64_t scenes, const int32_t* q_scene, const int32_t* k_scene,
                       const int32_t* q_slot, const int32_t* k_slot, Run& run) {
  Scene S;
  for (int64_t g = 0; g < c.N; ++g) {
    const int32_t *qs = q_scene + g * c.Q, *ks = k_scene + g * c.K;
    int64_t q0 = 0, k0 = 0;
    for (int64_t s = 0; s < scenes; ++s) {
      int64_t q1 = q0, k1 = k0;
      while (q1 < c.Q && qs[q1] == s) ++q1;
      while (k1 < c.K && ks[k1] == s) ++k1;
      if (k1 - k0 > c.kpad) return false;
      if (q1 > q0 && k1 > k0) {
        S.from_ranges(g, g * scenes + s, q0, q1, k0, k1, q_slot + g * c.Q, k_slot + g * c.K);
        run.scene(S);
      }
      q0 = q1, k0 = k1;
    }
  }
  return true;
}

ffi::Error too_many_keys() {
  return ffi::Error(ffi::ErrorCode::kInvalidArgument, "a scene of the packed keys has more rows than kpad");
}

}  // namespace

static ffi::Error AttnForward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                              ffi::Buffer<ffi::PRED> mask, ffi::Buffer<ffi::U32> seeds, float rate, bool train,
                              ffi::ResultBuffer<ffi::F32> ctx, ffi::ResultBuffer<ffi::F32> row_max,
                              ffi::ResultBuffer<ffi::F32> row_sum) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  const Common c = common(D, seeds, rate, train);
  Forward run{c, q.typed_data(), k.typed_data(), v.typed_data(), ctx->typed_data(), row_max->typed_data(),
              row_sum->typed_data()};
  run.zero();
  Scene S;
  for (int64_t n = 0; n < c.N; ++n) {
    S.from_mask(mask.typed_data(), n, c.Q, c.K);
    run.scene(S);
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
  const Common c = common(D, seeds, rate, train);
  Backward run{c, q.typed_data(), k.typed_data(), v.typed_data(), row_max.typed_data(), row_sum.typed_data(),
               dctx.typed_data(), dq->typed_data(), dk->typed_data(), dv->typed_data()};
  run.zero();
  Scene S;
  for (int64_t n = 0; n < c.N; ++n) {
    S.from_mask(mask.typed_data(), n, c.Q, c.K);
    run.scene(S);
  }
  return ffi::Error::Success();
}

// Ragged: q (G, nQ, H, 16), k and v (G, nK, H, 16) packed rows of `scenes` scenes per group,
// q_scene (G, nQ) and k_scene (G, nK) their scene ids (sorted), q_slot and k_slot their
// slots in the padded scenes of qpad and kpad rows (for the dropout hash).
Common ragged_common(const Dims& D, const ffi::Buffer<ffi::U32>& seeds, float rate, bool train, int64_t qpad,
                     int64_t kpad) {
  Common c = common(D, seeds, rate, train);
  c.qpad = qpad, c.kpad = kpad;
  c.W = (kpad + 15) / 16;  // a scene's keys fit its kpad slots
  return c;
}

// The kept decisions: (G, H, nQ, W) words when dropping, else any size.
ffi::Error keep_layout(const Common& c, size_t count) {
  if (c.drop && count != static_cast<size_t>(c.N * c.H * c.Q * c.W))
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "the kept dropout decisions must be (G, H, nQ, ceil(kpad / 16))");
  return ffi::Error::Success();
}

static ffi::Error RaggedForward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                                ffi::Buffer<ffi::S32> q_scene, ffi::Buffer<ffi::S32> k_scene,
                                ffi::Buffer<ffi::S32> q_slot, ffi::Buffer<ffi::S32> k_slot,
                                ffi::Buffer<ffi::U32> seeds, int64_t scenes, int64_t qpad, int64_t kpad, float rate,
                                bool train, ffi::ResultBuffer<ffi::F32> ctx, ffi::ResultBuffer<ffi::F32> row_max,
                                ffi::ResultBuffer<ffi::F32> row_sum, ffi::ResultBuffer<ffi::U16> keep) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  Common c = ragged_common(D, seeds, rate, train, qpad, kpad);
  if (auto e = keep_layout(c, keep->element_count()); e.failure()) return e;
  if (c.drop) c.keep_out = keep->typed_data();
  Forward run{c, q.typed_data(), k.typed_data(), v.typed_data(), ctx->typed_data(), row_max->typed_data(),
              row_sum->typed_data()};
  run.zero();
  if (!each_ragged_scene(c, scenes, q_scene.typed_data(), k_scene.typed_data(), q_slot.typed_data(),
                         k_slot.typed_data(), run))
    return too_many_keys();
  return ffi::Error::Success();
}

static ffi::Error RaggedBackward(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                                 ffi::Buffer<ffi::S32> q_scene, ffi::Buffer<ffi::S32> k_scene,
                                 ffi::Buffer<ffi::S32> q_slot, ffi::Buffer<ffi::S32> k_slot,
                                 ffi::Buffer<ffi::U32> seeds, ffi::Buffer<ffi::F32> row_max,
                                 ffi::Buffer<ffi::F32> row_sum, ffi::Buffer<ffi::F32> dctx, ffi::Buffer<ffi::U16> keep,
                                 int64_t scenes, int64_t qpad, int64_t kpad, float rate, bool train,
                                 ffi::ResultBuffer<ffi::F32> dq, ffi::ResultBuffer<ffi::F32> dk,
                                 ffi::ResultBuffer<ffi::F32> dv) {
  const Dims D = dims_of(q, k);
  if (auto e = check(D); e.failure()) return e;
  Common c = ragged_common(D, seeds, rate, train, qpad, kpad);
  if (auto e = keep_layout(c, keep.element_count()); e.failure()) return e;
  if (c.drop) c.keep_in = keep.typed_data();
  Backward run{c, q.typed_data(), k.typed_data(), v.typed_data(), row_max.typed_data(), row_sum.typed_data(),
               dctx.typed_data(), dq->typed_data(), dk->typed_data(), dv->typed_data()};
  run.zero();
  if (!each_ragged_scene(c, scenes, q_scene.typed_data(), k_scene.typed_data(), q_slot.typed_data(),
                         k_slot.typed_data(), run))
    return too_many_keys();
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptRaggedAttnForward, RaggedForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Attr<int64_t>("scenes")
                                  .Attr<int64_t>("qpad")
                                  .Attr<int64_t>("kpad")
                                  .Attr<float>("rate")
                                  .Attr<bool>("train")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::U16>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptRaggedAttnBackward, RaggedBackward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::U16>>()
                                  .Attr<int64_t>("scenes")
                                  .Attr<int64_t>("qpad")
                                  .Attr<int64_t>("kpad")
                                  .Attr<float>("rate")
                                  .Attr<bool>("train")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
