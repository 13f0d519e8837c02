// The forward pass of adapt_jax/model/decoder.py (model.cpu_kernels, inference) on the agent
// rows a mask selects (padded or packed; the others get 0), in one call whose chunks of
// agents the process's helper threads share (dense.h). With f = [agent feature, meta]
// (F = D + 5) per agent and e_k its K endpoints:
//   adaptive head: w = MLP_res(f); W1, b1, W2, b2 = linear maps of w;
//                  e = W2 relu(LN(W1 f + b1)) + b2       static head: e = MLP_res(f)
//   refiner:       e'_k = e_k + MLP_res([f, e_k]),
//   trajectory:    MLP_res([f, e'_k]) as T - 1 points, then e'_k; logit: MLP_res([f, e'_k]),
// where MLP_res(x) = W_b [relu(LN(W_a x + b_a)), x] + b_b, and the f rows of each product with
// [f, e_k] are taken once per agent, as the flax code does.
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

constexpr int64_t kAgents = 4;  // agents per chunk
constexpr float kEps = 1e-5f;

// sum_i (w[i] + b[i]) * x[i], i < n: a generated weight row plus its bias, times x.
inline float dot_sum(const float* w, const float* b, const float* x, int64_t n) {
  __m512 acc = _mm512_setzero_ps();
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 m = n - i >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << (n - i)) - 1u);
    acc = _mm512_fmadd_ps(_mm512_add_ps(_mm512_maskz_loadu_ps(m, w + i), _mm512_maskz_loadu_ps(m, b + i)),
                          _mm512_maskz_loadu_ps(m, x + i), acc);
  }
  return _mm512_reduce_add_ps(acc);
}

// A residual MLP: a (in, M), norm, b (M + in, out).
struct Mlp {
  const float *a, *ba, *s, *sb, *b, *bb;
  int64_t in, M, out;
};

struct Decoder {
  int64_t G, n, D, F, K, T;  // agents (G, n, D), meta (G, n, 5); F = D + 5
  bool adaptive;
  const float *agents, *meta;
  Mlp head_mlp, refiner, trajectory, prob;  // head_mlp: the adaptive head's w, or the static head
  const float *w1, *bw1, *wb1, *bb1, *w2, *bw2, *wb2, *bb2, *n1s, *n1b;  // the adaptive head's maps
  float *traj, *logits, *endpoints;

  // y (rows, m.out) = MLP_res(x (rows, m.in)).
  static void mlp(const Mlp& m, const float* x, int64_t rows, float* y) {
    float *h = scratch(10, rows * m.M), *z = scratch(11, rows * m.out);
    matmul_any(x, m.in, rows, m.in, m.a, m.M, h, m.M);
    for (int64_t r = 0; r < rows; ++r) {
      float* row = h + r * m.M;
      for (int64_t i = 0; i < m.M; ++i) row[i] += m.ba[i];
    }
    layer_norm_all(h, m.M, rows, m.M, m.s, m.sb, kEps, true);
    matmul_any(h, m.M, rows, m.M, m.b, m.out, y, m.out);
    matmul_any(x, m.in, rows, m.in, m.b + m.M * m.out, m.out, z, m.out);
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t i = 0; i < m.out; ++i) y[r * m.out + i] = (m.bb[i] + y[r * m.out + i]) + z[r * m.out + i];
  }

  // MLP_res([f, e_k]) for A agents' K modes: f (A, F) once per agent, e (A, K, 2) -> y (A, K, out).
  void mode_mlp(const Mlp& m, const float* f, int64_t A, const float* e, float* y) const {
    const int64_t R = A * K, M = m.M, O = m.out;
    float *hf = scratch(10, A * M), *h = scratch(11, R * M), *yh = scratch(12, R * O), *yf = scratch(13, A * O);
    matmul_any(f, F, A, F, m.a, M, hf, M);
    for (int64_t r = 0; r < R; ++r) {  // (b + f W[:F]) + e W[F:]
      const float* ek = e + r * 2;
      float* row = h + r * M;
      const float* fr = hf + (r / K) * M;
      for (int64_t i = 0; i < M; ++i)
        row[i] = (m.ba[i] + fr[i]) + (ek[0] * m.a[F * M + i] + ek[1] * m.a[(F + 1) * M + i]);
    }
    layer_norm_all(h, M, R, M, m.s, m.sb, kEps, true);
    matmul_any(h, M, R, M, m.b, O, yh, O);  // ((b + h W[:M]) + f W[M:M+F]) + e W[M+F:]
    matmul_any(f, F, A, F, m.b + M * O, O, yf, O);
    for (int64_t r = 0; r < R; ++r) {
      const float* ek = e + r * 2;
      for (int64_t i = 0; i < O; ++i)
        y[r * O + i] = ((m.bb[i] + yh[r * O + i]) + yf[(r / K) * O + i]) +
                       (ek[0] * m.b[(M + F) * O + i] + ek[1] * m.b[(M + F + 1) * O + i]);
    }
  }

  // Agent rows idx[0 .. A) of the flattened (G * n) rows.
  void chunk(const int64_t* idx, int64_t A) const {
    const int64_t E = 2 * K;
    float *f = scratch(0, A * F), *e = scratch(1, A * E), *r = scratch(2, A * E), *body = scratch(3, A * K * 2 * (T - 1)),
          *lg = scratch(4, A * K);
    for (int64_t a = 0; a < A; ++a) {
      std::memcpy(f + a * F, agents + idx[a] * D, D * sizeof(float));
      std::memcpy(f + a * F + D, meta + idx[a] * 5, 5 * sizeof(float));
    }
    if (adaptive) {
      const int64_t H = head_mlp.out;  // = F
      float *w = scratch(5, A * H), *W1 = scratch(6, A * E * F), *b1 = scratch(7, A * E), *W2 = scratch(8, A * E * E),
            *b2 = scratch(9, A * E);
      mlp(head_mlp, f, A, w);
      matmul_any(w, H, A, H, w1, E * F, W1, E * F);
      matmul_any(w, H, A, H, wb1, E, b1, E);
      matmul_any(w, H, A, H, w2, E * E, W2, E * E);
      matmul_any(w, H, A, H, wb2, E, b2, E);
      for (int64_t a = 0; a < A; ++a) {
        float hh[64], out[64];
        const float* fa = f + a * F;
        for (int64_t o = 0; o < E; ++o)
          hh[o] = dot_sum(W1 + (a * E + o) * F, bw1 + o * F, fa, F) + (b1[a * E + o] + bb1[o]);
        layer_norm_rows<1>(hh, hh, E, E, n1s, n1b, kEps, true);
        for (int64_t o = 0; o < E; ++o)
          out[o] = dot_sum(W2 + (a * E + o) * E, bw2 + o * E, hh, E) + (b2[a * E + o] + bb2[o]);
        std::memcpy(e + a * E, out, E * sizeof(float));
      }
    } else {
      mlp(head_mlp, f, A, e);
    }
    mode_mlp(refiner, f, A, e, r);  // (A, K, 2)
    for (int64_t i = 0; i < A * E; ++i) r[i] = e[i] + r[i];
    mode_mlp(trajectory, f, A, r, body);
    mode_mlp(prob, f, A, r, lg);
    for (int64_t a = 0; a < A; ++a) {
      const int64_t row = idx[a];
      std::memcpy(endpoints + row * E, e + a * E, E * sizeof(float));
      std::memcpy(logits + row * K, lg + a * K, K * sizeof(float));
      for (int64_t k = 0; k < K; ++k) {
        float* tr = traj + (row * K + k) * T * 2;
        std::memcpy(tr, body + (a * K + k) * 2 * (T - 1), 2 * (T - 1) * sizeof(float));
        tr[2 * (T - 1)] = r[a * E + 2 * k], tr[2 * (T - 1) + 1] = r[a * E + 2 * k + 1];
      }
    }
  }
};

}  // namespace

// weights: the head's (adaptive: mlp a, ba, s, sb, b, bb, then weight_layer1, bias1,
// weight_layer2, bias2 kernels and biases, norm1 scale and bias = 16; static: its MLP's 6),
// then the refiner's, get_trajectory's and get_prob's 6 each.
static ffi::Error DecoderInfer(ffi::Buffer<ffi::F32> agents, ffi::Buffer<ffi::F32> meta, ffi::Buffer<ffi::PRED> mask,
                               ffi::RemainingArgs weights,
                               int64_t modes, int64_t steps, int64_t threads, ffi::ResultBuffer<ffi::F32> traj,
                               ffi::ResultBuffer<ffi::F32> logits, ffi::ResultBuffer<ffi::F32> endpoints) {
  const auto da = agents.dimensions(), dm = meta.dimensions(), dk = mask.dimensions();
  if (da.size() != 3 || dm.size() != 3 || dm[0] != da[0] || dm[1] != da[1] || dm[2] != 5 || dk.size() != 2 ||
      dk[0] != da[0] || dk[1] != da[1] || 2 * modes > 64)
    return ffi::Error::InvalidArgument("decoder: agents (G, n, D), meta (G, n, 5), mask (G, n), at most 32 modes");
  const size_t nw = weights.size();
  if (nw != 16 + 18 && nw != 6 + 18) return ffi::Error::InvalidArgument("decoder: 34 (adaptive) or 24 weight arrays");
  std::vector<const float*> w(nw);
  std::vector<std::vector<int64_t>> dims(nw);
  for (size_t i = 0; i < nw; ++i) {
    auto a = weights.get<ffi::Buffer<ffi::F32>>(i);
    if (a.has_error()) return a.error();
    w[i] = a->typed_data();
    dims[i].assign(a->dimensions().begin(), a->dimensions().end());
  }
  Decoder d;
  d.G = da[0], d.n = da[1], d.D = da[2], d.F = da[2] + 5, d.K = modes, d.T = steps;
  d.adaptive = nw == 34;
  d.agents = agents.typed_data(), d.meta = meta.typed_data();
  d.traj = traj->typed_data(), d.logits = logits->typed_data(), d.endpoints = endpoints->typed_data();
  size_t at = 0;
  auto size = [&](size_t i) {
    int64_t n = 1;
    for (int64_t d : dims[i]) n *= d;
    return n;
  };
  auto mlp = [&](Mlp& m) {
    if (dims[at].size() != 2 || dims[at + 4].size() != 2) return false;
    m.a = w[at], m.ba = w[at + 1], m.s = w[at + 2], m.sb = w[at + 3], m.b = w[at + 4], m.bb = w[at + 5];
    m.in = dims[at][0], m.M = dims[at][1], m.out = dims[at + 4][1];
    const bool ok = dims[at + 4][0] == m.M + m.in && size(at + 1) == m.M && size(at + 2) == m.M &&
                    size(at + 3) == m.M && size(at + 5) == m.out;
    at += 6;
    return ok;
  };
  bool ok = mlp(d.head_mlp);
  if (d.adaptive) {
    d.w1 = w[at], d.bw1 = w[at + 1], d.wb1 = w[at + 2], d.bb1 = w[at + 3];
    d.w2 = w[at + 4], d.bw2 = w[at + 5], d.wb2 = w[at + 6], d.bb2 = w[at + 7], d.n1s = w[at + 8], d.n1b = w[at + 9];
    const int64_t E = 2 * modes, H = d.head_mlp.out;
    ok = ok && H == d.F && size(at) == H * E * d.F && size(at + 1) == E * d.F && size(at + 2) == H * E &&
         size(at + 3) == E && size(at + 4) == H * E * E && size(at + 5) == E * E && size(at + 6) == H * E &&
         size(at + 7) == E && size(at + 8) == E && size(at + 9) == E;
    at += 10;
  } else {
    ok = ok && d.head_mlp.out == 2 * modes;
  }
  ok = mlp(d.refiner) && ok;
  ok = mlp(d.trajectory) && ok;
  ok = mlp(d.prob) && ok;
  ok = ok && d.head_mlp.in == d.F && d.refiner.in == d.F + 2 && d.refiner.out == 2 && d.trajectory.out == 2 * (steps - 1) &&
       d.prob.out == 1;
  if (!ok) return ffi::Error::InvalidArgument("decoder: weight shapes do not fit the agents' width, modes and steps");
  std::vector<int64_t> rows;  // the selected rows, in chunks of kAgents
  const bool* m = mask.typed_data();
  for (int64_t i = 0; i < d.G * d.n; ++i)
    if (m[i]) rows.push_back(i);
  for (auto* o : {&traj, &logits, &endpoints}) std::fill((*o)->typed_data(), (*o)->typed_data() + (*o)->element_count(), 0.f);
  const int64_t R = static_cast<int64_t>(rows.size()), total = (R + kAgents - 1) / kAgents;
  Team::run(threads, 1, &total, [&d, &rows, R](int, int64_t c) {
    const int64_t a0 = c * kAgents;
    d.chunk(rows.data() + a0, std::min(R, a0 + kAgents) - a0);
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(AdaptDecoderInfer, DecoderInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .RemainingArgs()
                                  .Attr<int64_t>("modes")
                                  .Attr<int64_t>("steps")
                                  .Attr<int64_t>("threads")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
