"""The MLP block every ADAPT module is built from.

`MLP(out, residual)`: Linear(in→hidden) → LayerNorm → ReLU → Linear(→out), where the second
Linear reads concat([h, x]) (h first) when `residual`. hidden defaults to the input width.
Parameter names (layer1, norm, layer2; kernel, bias, scale) mirror the official state_dict.

The input may be given as a tuple of parts whose last axes concatenate to x, broadcasting
against each other (e.g. a per-polyline feature of shape (..., 1, D) beside per-vector
features (..., V, D)). Each part meets its own rows of the kernel, so a broadcast part is
multiplied once instead of once per copy; the result equals the concatenated product.
"""
from __future__ import annotations

from typing import Optional, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp

LN_EPS = 1e-5  # torch's LayerNorm default

Parts = Union[jax.Array, Sequence[jax.Array]]


def layer_norm(name: Optional[str] = None) -> nn.LayerNorm:
    # use_fast_variance=False computes E[(x-mean)^2] like torch, not E[x^2]-mean^2.
    return nn.LayerNorm(epsilon=LN_EPS, use_fast_variance=False, name=name)


def _parts(x: Parts) -> tuple[jax.Array, ...]:
    return (x,) if isinstance(x, jax.Array) or hasattr(x, "shape") else tuple(x)


class Linear(nn.Module):
    """nn.Dense (same parameters and init) applied to concat(parts) without building it."""

    features: int

    @nn.compact
    def __call__(self, x: Parts) -> jax.Array:
        parts = _parts(x)
        d_in = sum(p.shape[-1] for p in parts)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (d_in, self.features))
        out = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        start = 0
        for p in parts:
            out = out + p @ kernel[start:start + p.shape[-1]]
            start += p.shape[-1]
        return out


class MLP(nn.Module):
    out_dim: int
    hidden_dim: Optional[int] = None
    residual: bool = False

    @nn.compact
    def __call__(self, x: Parts) -> jax.Array:  # (..., in) -> (..., out)
        parts = _parts(x)
        hidden = self.hidden_dim or sum(p.shape[-1] for p in parts)
        h = nn.relu(layer_norm("norm")(Linear(hidden, name="layer1")(parts)))
        return Linear(self.out_dim, name="layer2")((h, *parts) if self.residual else h)
