"""The model's primitive ops, and its one seam to the C++ kernels.

`Ops` is the record of the ops the flax modules call, in two implementations: `XLA`
(jax.numpy) and `cpp()`, the C++ kernels of `adapt_jax.kernels` (model.cpu_kernels). A
module picks one with `ops_for(self.kernels)`; no other file under `adapt_jax/model/`
refers to the kernels. The C++ record also has the attention core on padded and packed rows,
which XLA runs as the attention module's own code (`None` in `XLA`). The fused inference
passes (a stage's whole forward pass in one call) are not model ops: adapt_jax/inference.py.

Shapes: x (..., D); h (G, n, D) packed rows of G groups with seg (G, n) their segment.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp

LN_EPS = 1e-5  # torch's LayerNorm default


@jax.custom_vjp
def layer_norm_fn(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """LayerNorm over the last axis, (..., D) with scale, bias (D,); torch's two-pass
    variance E[(x - mean)^2] and eps, in flax's rounding order ((x - mean) * (rstd * scale))."""
    return _ln_forward(x, scale, bias)[0]


def _ln_forward(x, scale, bias):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    xc = x - mean
    rstd = jax.lax.rsqrt(jnp.mean(xc * xc, axis=-1, keepdims=True) + LN_EPS)
    return xc * (rstd * scale) + bias, (xc * rstd, rstd, scale)


def _ln_bwd(res, dy):
    # One pass over dy instead of autodiff's chain through mean and variance:
    # dx = rstd * (g - mean(g) - x̂ * mean(g * x̂)), g = dy * scale.
    xhat, rstd, scale = res
    g = dy * scale
    dx = rstd * (g - jnp.mean(g, axis=-1, keepdims=True)
                 - xhat * jnp.mean(g * xhat, axis=-1, keepdims=True))
    lead = tuple(range(dy.ndim - 1))
    return dx, jnp.sum(dy * xhat, axis=lead), jnp.sum(dy, axis=lead)


layer_norm_fn.defvjp(_ln_forward, _ln_bwd)


def _layer_norm_relu(x, scale, bias):
    return jax.nn.relu(layer_norm_fn(x, scale, bias))


def _segment_max(h: jax.Array, seg: jax.Array, segments: int) -> jax.Array:
    return jax.vmap(lambda h, s: jax.ops.segment_max(h, s, num_segments=segments, indices_are_sorted=True))(h, seg)


@dataclasses.dataclass(frozen=True)
class Ops:
    name: str
    layer_norm: Callable  # (x, scale, bias) -> (..., D)
    layer_norm_relu: Callable  # relu(layer_norm(x, scale, bias))
    matmul: Callable  # (x (..., I), w (I, O)) -> (..., O)
    segment_max: Callable  # (h (G, n, D), seg (G, n), segments) -> (G, segments, D), -inf if empty
    # C++ only (None: the module's own flax code):
    attention_core: Optional[Callable] = None  # kernels.attention_core
    ragged_attention_core: Optional[Callable] = None  # kernels.ragged_attention_core


XLA = Ops("xla", layer_norm_fn, _layer_norm_relu, jnp.matmul, _segment_max)


@functools.lru_cache(maxsize=None)
def cpp() -> Ops:
    """The C++ record; `status()` must have returned None (kernels built and registered)."""
    from adapt_jax import kernels

    def segment_max(h, seg, segments):  # its kernel takes rows of 16-float multiples
        return kernels.segment_max(h, seg, segments) if h.shape[-1] % 16 == 0 else _segment_max(h, seg, segments)

    return Ops("cpp", kernels.layer_norm, kernels.layer_norm_relu, kernels.matmul, segment_max,
               kernels.attention_core, kernels.ragged_attention_core)


def ops_for(cpu_kernels: bool) -> Ops:
    return cpp() if cpu_kernels else XLA


def status() -> Optional[str]:
    """None when the C++ kernels can run here (building them on first call), else why not."""
    from adapt_jax import kernels

    return kernels.status()
