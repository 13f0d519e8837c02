"""Optional C++ CPU kernels for the pieces of the model XLA-CPU runs slowest, called from
XLA through `jax.ffi` (`model.cpu_kernels=true`):

- `layer_norm`: LayerNorm forward and backward, one pass over the rows each way, the
  formulas of `adapt_jax.model.ops.layer_norm_fn`; `layer_norm_relu` with the MLP's ReLU;
- `attention_core`: scores, additive key mask, softmax, the hashed dropout of
  `adapt_jax.model.dropout` and probabilities times values, forward and backward, per head
  in AVX-512 register tiles of 4 query rows, without storing the (Q, K) probabilities (on
  packed rows the backward pass reads the forward's dropout decisions, a bit per pair), and
  only over the keys and queries of each scene that the mask lets meet;
- `matmul`: x @ w with XLA's product and input gradient, and the weight gradient xᵀ g in
  AVX-512 register blocks (XLA runs that transposed product at about half its rate);
- `segment_max`: the packed subgraph's per-polyline max and its gradient;
- inference (adapt_jax/inference.py): `polyline_subgraph`, `interaction_padded` (all of the
  interaction module's blocks, on the real rows of padded scenes, which it packs itself) and
  `trajectory_decoder`, each stage's whole forward pass in one call that splits its rows
  into chunks and shares them with helper threads (dense.h) when a CPU is free for them
  (`call_threads`). They are not differentiable.

They compute the same functions as the flax code to float32 rounding (tests/test_kernels.py)
and make the full-size batch-64 train step about 2× faster and one scene's prediction about
1.7× faster on a 2-core AVX-512 CPU (docs/performance.md has the current figures). The
sources are compiled
with g++ on first use into a cache folder (`$ADAPT_KERNEL_CACHE`, default
`$XDG_CACHE_HOME/adapt_jax` or `~/.cache/adapt_jax`), keyed by a hash of the sources and
their headers, the flags and the jaxlib version, and written atomically.
`status()` says why they cannot be used (no x86-64 Linux with AVX-512, no compiler, a failed
build). Each device runs its own calls: a sharded train step uses `jax.shard_map`
(`train.flat_all_reduce`); under XLA's automatic partitioning the calls' inputs are
gathered and every device computes the whole batch.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.metadata
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

LN_EPS = 1e-5  # the LayerNorm's epsilon: torch's default, as adapt_jax.model.ops.LN_EPS

FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp-simd", "-std=c++17", "-fPIC", "-w")
# source -> (its extra compile flags, its XLA FFI handlers). No -ffast-math anywhere: its
# crtfastmath would flush subnormals to zero in the whole process (the attention kernel
# has its own inline exp instead of libmvec's, which needed it).
SOURCES = {"layer_norm.cc": ((), ("AdaptLnForward", "AdaptLnBackward", "AdaptLnReluBackward")),
           "attention.cc": ((), ("AdaptAttnForward", "AdaptAttnBackward", "AdaptRaggedAttnForward",
                                 "AdaptRaggedAttnBackward")),
           "weight_grad.cc": ((), ("AdaptWeightGrad",)),
           "segment_max.cc": ((), ("AdaptSegMaxForward", "AdaptSegMaxBackward")),
           "block.cc": ((), ("AdaptInteractionPaddedInfer",)),
           "subgraph.cc": ((), ("AdaptSubgraphInfer",)),
           "decoder.cc": ((), ("AdaptDecoderInfer",))}


def _cache_dir() -> Path:
    if os.environ.get("ADAPT_KERNEL_CACHE"):
        return Path(os.environ["ADAPT_KERNEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "adapt_jax"


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@functools.lru_cache(maxsize=None)
def status() -> Optional[str]:
    """None once the kernels are built and registered with XLA (first call only), else why
    they cannot be used."""
    if jax.default_backend() != "cpu":
        return f"the C++ kernels run on the CPU backend only, not {jax.default_backend()}"
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return f"the C++ kernels need x86-64 Linux, not {platform.system()} {platform.machine()}"
    if not {"avx512f", "avx512bw", "avx512dq", "avx512vl"} <= _cpu_flags():
        return "the C++ kernels need a CPU with AVX-512 (no avx512f in /proc/cpuinfo)"
    cxx = os.environ.get("CXX") or shutil.which("g++")
    if not cxx:
        return "the C++ kernels need a C++ compiler: no g++ on PATH (or set CXX)"
    for source, (extra, targets) in SOURCES.items():
        try:
            lib = _build(cxx, source, extra)
        except OSError as e:  # e.g. an unwritable cache folder
            return f"building the C++ kernels failed: {e}"
        if isinstance(lib, str):
            return lib
        so = ctypes.cdll.LoadLibrary(str(lib))
        for name in targets:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(so, name)), platform="cpu")
    return None


def _build(cxx: str, source: str, extra: tuple[str, ...]):
    """The shared library of `source` in the cache (built when missing) -> its path, or
    the reason it could not be built."""
    path = Path(__file__).with_name(source)
    flags = (*FLAGS, *extra, f"-I{jax.ffi.include_dir()}")
    key = hashlib.sha256(path.read_bytes())
    for header in sorted(path.parent.glob("*.h")):  # the sources' shared pieces
        key.update(header.read_bytes())
    # -march=native: the CPU's features are part of what was built
    key.update(" ".join((cxx, *flags, importlib.metadata.version("jaxlib"), *sorted(_cpu_flags()))).encode())
    lib = _cache_dir() / f"{path.stem}-{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        obj, so = Path(tmp) / "k.o", Path(tmp) / "k.so"
        for cmd in ([cxx, *flags, "-c", str(path), "-o", str(obj)], [cxx, "-shared", str(obj), "-o", str(so)]):
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                return f"building {path.name} with {cxx} failed: {compiler_error(done.stderr)}"
        os.replace(so, lib)  # atomic: a concurrent build writes the same bytes
    return lib


def compiler_error(stderr: str) -> str:
    """The first line of a compiler's output that says `error:` (else its last line)."""
    lines = [line.strip() for line in stderr.strip().splitlines() if line.strip()]
    first = next((line for line in lines if "error:" in line), None)
    return first or (lines[-1] if lines else "(no output)")


def _ffi_call(target: str, result, *args, **attrs):
    """jax.ffi.ffi_call(target, result)(*args, **attrs), once the kernels are registered.
    Under `jax.vmap` a call runs once per batch element: the kernels read their weights and
    reduce over all rows, so a batch axis cannot simply be prepended to their inputs."""
    reason = status()
    if reason is not None:
        raise RuntimeError(f"adapt_jax.kernels: {reason}")
    return jax.ffi.ffi_call(target, result, vmap_method="sequential")(*args, **attrs)


# --------------------------------------------------------------------------- LayerNorm


def _ln_call(x, scale, bias, relu: bool):
    out = (jax.ShapeDtypeStruct(x.shape, x.dtype), jax.ShapeDtypeStruct(x.shape[:-1], x.dtype))
    return _ffi_call("AdaptLnForward", out, x, scale, bias, eps=np.float32(LN_EPS), relu=relu)


def _ln_forward(x, scale, bias):
    y, rstd = _ln_call(x, scale, bias, False)
    return y, (x, rstd, scale)


def _ln_backward(res, dy):
    x, rstd, scale = res
    d = jax.ShapeDtypeStruct(scale.shape, x.dtype)
    return tuple(_ffi_call("AdaptLnBackward", (jax.ShapeDtypeStruct(x.shape, x.dtype), d, d), x, rstd, scale, dy))


@jax.custom_vjp
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """`adapt_jax.model.ops.layer_norm_fn` in C++: x (..., D), scale and bias (D,)."""
    return _ln_forward(x, scale, bias)[0]


layer_norm.defvjp(_ln_forward, _ln_backward)


def _ln_relu_forward(x, scale, bias):
    y, rstd = _ln_call(x, scale, bias, True)
    return y, (x, rstd, scale, y)  # y: the next layer's input, kept by XLA anyway


def _ln_relu_backward(res, dy):
    x, rstd, scale, y = res
    d = jax.ShapeDtypeStruct(scale.shape, x.dtype)
    return tuple(_ffi_call("AdaptLnReluBackward", (jax.ShapeDtypeStruct(x.shape, x.dtype), d, d),
                           x, rstd, scale, y, dy))


@jax.custom_vjp
def layer_norm_relu(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """`jax.nn.relu(layer_norm(x, scale, bias))` in one C++ pass each way (the MLP's)."""
    return _ln_relu_forward(x, scale, bias)[0]


layer_norm_relu.defvjp(_ln_relu_forward, _ln_relu_backward)


# --------------------------------------------------------------------------- attention


def _attn_forward(q, k, v, mask, seeds, rate, train):
    N, Q, H, _ = q.shape
    stats = jax.ShapeDtypeStruct((N, H, Q), q.dtype)
    out = (jax.ShapeDtypeStruct(q.shape, q.dtype), stats, stats)
    ctx, row_max, row_sum = _ffi_call("AdaptAttnForward", out, q, k, v, mask, seeds,
                                      rate=np.float32(rate), train=bool(train))
    return ctx, (q, k, v, mask, seeds, row_max, row_sum)


def _attn_backward(rate, train, res, g):
    q, k, v, mask, seeds, row_max, row_sum = res
    out = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (q, k, v))
    dq, dk, dv = _ffi_call("AdaptAttnBackward", out, q, k, v, mask, seeds, row_max, row_sum, g,
                           rate=np.float32(rate), train=bool(train))
    return dq, dk, dv, None, None


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def attention_core(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, seeds: jax.Array,
                   rate: float, train: bool) -> jax.Array:
    """softmax(q kᵀ / √16 + (1 − mask)·(−10000)) with hashed dropout (`rate`, when `train`),
    times v: q (N, Q, H, 16), k and v (N, K, H, 16), mask (N, Q, K) bool, seeds (2,) uint32
    (`adapt_jax.model.dropout.hash_bits`'s) -> (N, Q, H, 16). A query row without any
    real key gets 0 (the model zeroes those rows anyway)."""
    return _attn_forward(q, k, v, mask, seeds, rate, train)[0]


attention_core.defvjp(_attn_forward, _attn_backward)


# --------------------------------------------------------------------------- dense layers


def _weight_grad(x, g):
    """xᵀ g over all leading axes: x (..., I), g (..., O) -> (I, O)."""
    x2, g2 = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    I, O = x2.shape[1], g2.shape[1]
    if O < 64 <= I:  # narrow outputs (the decoder's heads) run ~2-5x faster as (gᵀ x)ᵀ: same sums
        return _ffi_call("AdaptWeightGrad", jax.ShapeDtypeStruct((O, I), x.dtype), g2, x2).T
    return _ffi_call("AdaptWeightGrad", jax.ShapeDtypeStruct((I, O), x.dtype), x2, g2)


def _matmul_forward(x, w):
    return x @ w, (x, w)


def _matmul_backward(res, g):
    x, w = res
    return g @ w.T, _weight_grad(x, g)


@jax.custom_vjp
def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x @ w, x (..., I), w (I, O), whose weight gradient xᵀ g is computed in C++ (XLA's
    product and input gradient are kept)."""
    return x @ w


matmul.defvjp(_matmul_forward, _matmul_backward)


# --------------------------------------------------------------------------- segment max


def _segment_max_forward(h, seg, segments):
    out = _ffi_call("AdaptSegMaxForward", jax.ShapeDtypeStruct((h.shape[0], segments, h.shape[2]), h.dtype), h, seg,
                    segments=np.int64(segments))
    return out, (h, seg, out)


def _segment_max_backward(segments, res, g):
    h, seg, out = res
    return _ffi_call("AdaptSegMaxBackward", jax.ShapeDtypeStruct(h.shape, h.dtype), h, seg, out, g), None


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def segment_max(h: jax.Array, seg: jax.Array, segments: int) -> jax.Array:
    """`jax.ops.segment_max` per group, with its gradient (ties share it equally): h (G, n,
    D) with D a multiple of 16, seg (G, n) int32 in [0, segments) -> (G, segments, D), -inf
    for empty segments."""
    return _segment_max_forward(h, seg, segments)[0]


segment_max.defvjp(_segment_max_forward, _segment_max_backward)


# --------------------------------------------------------------------------- packed attention


def _ragged_forward(q, k, v, q_scene, k_scene, q_slot, k_slot, seeds, scenes, qpad, kpad, rate, train):
    G, nQ, H, _ = q.shape
    stats = jax.ShapeDtypeStruct((G, H, nQ), q.dtype)
    # the dropout decisions, 16 keys a word, kept for the backward pass (which would
    # otherwise hash them again: 10-15 % of its time)
    kept = (G, H, nQ, -(-kpad // 16)) if train and rate > 0.0 else (1,)
    out = (jax.ShapeDtypeStruct(q.shape, q.dtype), stats, stats, jax.ShapeDtypeStruct(kept, jnp.uint16))
    ctx, row_max, row_sum, keep = _ffi_call("AdaptRaggedAttnForward", out, q, k, v, q_scene, k_scene, q_slot, k_slot,
                                            seeds, scenes=np.int64(scenes), qpad=np.int64(qpad), kpad=np.int64(kpad),
                                            rate=np.float32(rate), train=bool(train))
    return ctx, (q, k, v, q_scene, k_scene, q_slot, k_slot, seeds, row_max, row_sum, keep)


def _ragged_backward(scenes, qpad, kpad, rate, train, res, g):
    q, k, v, q_scene, k_scene, q_slot, k_slot, seeds, row_max, row_sum, keep = res
    out = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (q, k, v))
    dq, dk, dv = _ffi_call("AdaptRaggedAttnBackward", out, q, k, v, q_scene, k_scene, q_slot, k_slot, seeds,
                           row_max, row_sum, g, keep, scenes=np.int64(scenes), qpad=np.int64(qpad),
                           kpad=np.int64(kpad), rate=np.float32(rate), train=bool(train))
    return dq, dk, dv, None, None, None, None, None


@functools.partial(jax.custom_vjp, nondiff_argnums=(8, 9, 10, 11, 12))
def ragged_attention_core(q: jax.Array, k: jax.Array, v: jax.Array, q_scene: jax.Array, k_scene: jax.Array,
                          q_slot: jax.Array, k_slot: jax.Array, seeds: jax.Array, scenes: int, qpad: int, kpad: int,
                          rate: float, train: bool) -> jax.Array:
    """`attention_core` on packed rows: every query attends to every key of its scene.
    q (G, nQ, H, 16), k and v (G, nK, H, 16): the real rows of `scenes` scenes per group;
    q_scene (G, nQ), k_scene (G, nK) int32 their scene in the group, ascending (ids ≥
    `scenes` are unused rows); q_slot, k_slot int32 their slots in the padded scenes of
    `qpad` and `kpad` rows, so that the dropout masks are those `attention_core` draws on the
    padded (G·scenes, qpad, kpad) call. -> (G, nQ, H, 16), 0 for rows without keys."""
    return _ragged_forward(q, k, v, q_scene, k_scene, q_slot, k_slot, seeds, scenes, qpad, kpad, rate, train)[0]


ragged_attention_core.defvjp(_ragged_forward, _ragged_backward)


# --------------------------------------------------------------------------- fused inference


def call_threads() -> int:
    """The threads one fused call may use (its own and helper threads): this process's CPUs
    divided among the devices that run the computation at once (the manual axes of an
    enclosing `jax.shard_map`): with a helper on a core that another device's work holds,
    batch-64 prediction on 2 devices took 233.7 ms, without it 190.5 ms.
    The helper pool has a thread per CPU beyond the first, or $ADAPT_KERNEL_THREADS - 1."""
    mesh = jax.sharding.get_abstract_mesh()
    devices = 1
    if not mesh.empty:
        devices = int(np.prod([mesh.shape[a] for a in mesh.manual_axes], dtype=np.int64))
    return max(1, len(os.sched_getaffinity(0)) // max(devices, 1))


BLOCK_WEIGHTS = ("multiheadattention/query/kernel", "multiheadattention/query/bias", "multiheadattention/key/kernel",
                 "multiheadattention/value/kernel", "multiheadattention/value/bias",
                 "multiheadattention/last_projection/kernel", "multiheadattention/last_projection/bias",
                 "norm1/scale", "norm1/bias", "ffn_layer/layer1/kernel", "ffn_layer/layer1/bias",
                 "ffn_layer/norm/scale", "ffn_layer/norm/bias", "ffn_layer/layer2/kernel", "ffn_layer/layer2/bias",
                 "norm2/scale", "norm2/bias")


def interaction_padded(blocks, agents: jax.Array, lanes: jax.Array, agent_mask: jax.Array,
                       lane_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The forward pass of `adapt_jax.model.interaction.InteractionModule` in its iterative
    order without dropout, in one C++ call (each block's keys are projected by the chunks of
    the block before it, which wrote their rows): blocks the blocks' parameters in schedule
    order (LA, LL, AL, AA per round, `BLOCK_WEIGHTS` each), agents (B, A, D), lanes (B, L, D)
    and their masks (B, A), (B, L); the call packs the real rows of the B scenes itself ->
    (agents, lanes) after the last block, 0 in the padded slots."""
    weights = [_get(p, path) for p in blocks for path in BLOCK_WEIGHTS]
    out = (jax.ShapeDtypeStruct(agents.shape, agents.dtype), jax.ShapeDtypeStruct(lanes.shape, lanes.dtype))
    return tuple(_ffi_call("AdaptInteractionPaddedInfer", out, agents, lanes, agent_mask, lane_mask, *weights,
                           threads=np.int64(call_threads())))


def _get(params, path: str):
    for name in path.split("/"):
        params = params[name]
    return params


def polyline_subgraph(params, vectors: jax.Array, mask: jax.Array, hidden: int,
                      held: tuple[int, int], row0: int = 0) -> jax.Array:
    """The forward pass of `adapt_jax.model.subgraph.PolylineSubgraph` in one C++ call shared
    with the helper threads: params its parameters (layers_0 ...), vectors (G, S, V, F) and
    mask (G, S, V) the padded polylines of G groups (the call gathers the real vectors), the
    first layer reading only the columns held = [lo, hi) of F, which meet its rows from
    `row0` on -> (G, S, hidden), 0 for polylines without vectors. Not differentiable by
    itself."""
    G, S, V, F = vectors.shape
    lo, hi = held
    weights = []  # whole kernels: the call reads their row blocks in place (no slices to wait for)
    for i in range(len(params)):
        layer = params[f"layers_{i}"]
        weights += [layer["layer1"]["kernel"], layer["layer1"]["bias"], layer["norm"]["scale"], layer["norm"]["bias"],
                    layer["layer2"]["kernel"], layer["layer2"]["bias"]]
    out = jax.ShapeDtypeStruct((G, S, hidden), vectors.dtype)
    return _ffi_call("AdaptSubgraphInfer", out, vectors.reshape(G, S * V, F), mask.reshape(G, S * V), *weights,
                     vectors=np.int64(V), lo=np.int64(lo), hi=np.int64(hi), row0=np.int64(row0),
                     threads=np.int64(call_threads()))


def _mlp_weights(p) -> list:
    return [p["layer1"]["kernel"], p["layer1"]["bias"], p["norm"]["scale"], p["norm"]["bias"],
            p["layer2"]["kernel"], p["layer2"]["bias"]]


def trajectory_decoder(params, agents: jax.Array, meta: jax.Array, modes: int, steps: int,
                       mask: Optional[jax.Array] = None):
    """The forward pass of `adapt_jax.model.decoder.TrajectoryDecoder` (with refinement) in
    one C++ call shared with the helper threads: params its parameters, agents (G, n, D) and
    meta (G, n, 5) agent rows (packed or padded), mask (G, n) the rows to decode (default:
    all) -> trajectories (G, n, K, T, 2), logits (G, n, K), endpoints (G, n, K, 2), 0 in the
    rows the mask leaves out. Not differentiable by itself."""
    head = params["endpoint_predictor"]
    if "weight_layer1" in head:  # the adaptive head
        weights = _mlp_weights(head["mlp"]) + [head[k][n] for k in ("weight_layer1", "bias1", "weight_layer2", "bias2")
                                               for n in ("kernel", "bias")] + [head["norm1"]["scale"], head["norm1"]["bias"]]
    else:
        weights = _mlp_weights(head)
    for name in ("endpoint_refiner", "get_trajectory", "get_prob"):
        weights += _mlp_weights(params[name])
    G, n, _ = agents.shape
    mask = jnp.ones((G, n), bool) if mask is None else mask
    out = (jax.ShapeDtypeStruct((G, n, modes, steps, 2), agents.dtype), jax.ShapeDtypeStruct((G, n, modes), agents.dtype),
           jax.ShapeDtypeStruct((G, n, modes, 2), agents.dtype))
    return _ffi_call("AdaptDecoderInfer", out, agents, meta, mask, *weights, modes=np.int64(modes), steps=np.int64(steps),
                     threads=np.int64(call_threads()))
