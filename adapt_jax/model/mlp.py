"""The MLP block every ADAPT module is built from.

`MLP(out, residual)`: Linear(in→hidden) → LayerNorm → ReLU → Linear(→out), where the second
Linear reads concat([h, x]) (h first) when `residual`. hidden defaults to the input width.
Parameter names (layer1, norm, layer2) mirror the official state_dict.
"""
from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

LN_EPS = 1e-5  # torch's LayerNorm default


def layer_norm(name: Optional[str] = None) -> nn.LayerNorm:
    # use_fast_variance=False computes E[(x-mean)^2] like torch, not E[x^2]-mean^2.
    return nn.LayerNorm(epsilon=LN_EPS, use_fast_variance=False, name=name)


class MLP(nn.Module):
    out_dim: int
    hidden_dim: Optional[int] = None
    residual: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (..., in) -> (..., out)
        hidden = self.hidden_dim or x.shape[-1]
        h = nn.Dense(hidden, name="layer1")(x)
        h = nn.relu(layer_norm("norm")(h))
        if self.residual:
            h = jnp.concatenate([h, x], axis=-1)
        return nn.Dense(self.out_dim, name="layer2")(h)
