"""VectorNet polyline subgraph: vectors of one polyline → one 128-wide polyline feature.

Each of the 3 layers maps every vector to 64 features (MLP(128→64)), max-pools them over
the polyline's real vectors (clamped below at 0), and appends the pooled feature to every
vector (→128). The polyline feature is the max over real vectors of the last layer's output.
A polyline without real vectors (a padded slot) gets the zero feature.

The appended pooled feature is the same for every vector of a polyline, so it is passed to
the next layer as a broadcast part (multiplied once per polyline, never copied per vector),
and the final max of [h, pooled] over vectors is [max h, pooled].
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from adapt_jax.model.mlp import MLP


def masked_max(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Max over axis -2 of x (..., V, D) where mask (..., V) holds; -inf where none does."""
    return jnp.max(jnp.where(mask[..., None], x, -jnp.inf), axis=-2)


class PolylineSubgraph(nn.Module):
    hidden: int = 128
    depth: int = 3

    def setup(self):
        self.layers = [MLP(self.hidden // 2) for _ in range(self.depth)]

    def __call__(self, vectors: jax.Array, mask: jax.Array) -> jax.Array:
        """vectors (..., P, V, F), mask (..., P, V) bool -> features (..., P, hidden)."""
        parts = (vectors,)
        for layer in self.layers:
            h = layer(parts)  # (..., P, V, hidden/2)
            pooled = jnp.maximum(masked_max(h, mask), 0.0)  # (..., P, hidden/2)
            parts = (h, pooled[..., None, :])  # = concat([h, broadcast(pooled)])
        out = jnp.concatenate([masked_max(h, mask), pooled], axis=-1)
        return jnp.where(jnp.any(mask, axis=-1, keepdims=True), out, 0.0)
