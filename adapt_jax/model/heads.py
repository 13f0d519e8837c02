"""Endpoint heads: f (..., A, 133) → 6 endpoints flattened (..., A, 12).

StaticHead: one residual MLP shared by all agents (agent-centric frame, single agent).
AdaptiveHead: a hypernetwork generates, per agent, the weights of a 2-layer network from
the agent's own features f (agent feature + its current state, the meta info):
    w  = MLP_res(f)                         (..., A, 133)
    W1 = weight_layer1(w).reshape(12, 133)  b1 = bias1(w)    (row-major, as torch's view)
    W2 = weight_layer2(w).reshape(12, 12)   b2 = bias2(w)
    out = W2 · ReLU(LN(W1 · f + b1)) + b2
applied with one einsum over all agents of all scenes.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from adapt_jax.model.mlp import MLP, Linear, layer_norm


class StaticHead(MLP):
    """The official static head is exactly a residual MLP(133 → 12)."""

    out_dim: int = 12
    residual: bool = True


class AdaptiveHead(nn.Module):
    out_dim: int = 12
    kernels: bool = False  # LayerNorms and weight gradients in C++ (model.cpu_kernels)

    @nn.compact
    def __call__(self, f: jax.Array) -> jax.Array:
        d_in, d_out = f.shape[-1], self.out_dim

        def dense(n, name):
            return Linear(n, kernel_grad=self.kernels, name=name)

        w = MLP(d_in, residual=True, kernels=self.kernels, name="mlp")(f)
        W1 = dense(d_in * d_out, "weight_layer1")(w).reshape(*w.shape[:-1], d_out, d_in)
        b1 = dense(d_out, "bias1")(w)
        W2 = dense(d_out * d_out, "weight_layer2")(w).reshape(*w.shape[:-1], d_out, d_out)
        b2 = dense(d_out, "bias2")(w)
        self.sow("intermediates", "W1", W1)
        self.sow("intermediates", "W2", W2)
        h = jnp.einsum("...oi,...i->...o", W1, f) + b1
        h = layer_norm("norm1", self.kernels, relu=True)(h)
        return jnp.einsum("...oi,...i->...o", W2, h) + b2
