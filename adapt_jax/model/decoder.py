"""Trajectory decoder: endpoints → refined endpoints → trajectories and mode scores.

f = concat(agent feature, meta) (..., A, 133). Per mode k, with e_k the head's endpoint:
    e'_k  = e_k + refiner(concat(f, sg(e_k)))            (refinement)
    traj  = concat(get_trajectory(concat(f, sg(e'_k))).reshape(29, 2), e'_k)
    logit = get_prob(concat(f, sg(e'_k)))
sg = stop_gradient (the official `detach`); the appended e'_k is not detached, so the
endpoint head learns only from the terms on the final point.
"""
from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from adapt_jax.model.heads import AdaptiveHead, StaticHead
from adapt_jax.model.mlp import MLP


class TrajectoryDecoder(nn.Module):
    head: str = "static"  # "static" | "adaptive"
    num_modes: int = 6
    num_future: int = 30
    stop_gradient: bool = True
    refinement: bool = True
    kernels: bool = False  # LayerNorms and weight gradients in C++ (model.cpu_kernels)

    @nn.compact
    def __call__(self, agent_features: jax.Array, meta: jax.Array, mask: Optional[jax.Array] = None):
        """agent_features (..., A, D), meta (..., A, 5) ->
        trajectories (..., A, K, T, 2), logits (..., A, K), raw endpoints (..., A, K, 2); with
        `mask` (..., A), 0 for the agents it leaves out."""
        K, T = self.num_modes, self.num_future
        sg = jax.lax.stop_gradient if self.stop_gradient else (lambda x: x)
        f = jnp.concatenate([agent_features, meta], axis=-1)  # (..., A, 133)
        if self.head == "static":
            raw = StaticHead(2 * K, kernels=self.kernels, name="endpoint_predictor")(f)
        elif self.head == "adaptive":
            raw = AdaptiveHead(2 * K, self.kernels, name="endpoint_predictor")(f)
        else:
            raise ValueError(f"head must be 'static' or 'adaptive', got {self.head!r}")
        endpoints = raw.reshape(*raw.shape[:-1], K, 2)  # (..., A, K, 2)
        fk = f[..., None, :]  # (..., A, 1, 133): shared by the K modes (a broadcast part)
        refined = endpoints
        if self.refinement:
            refiner = MLP(2, residual=True, kernels=self.kernels, name="endpoint_refiner")
            refined = endpoints + refiner((fk, sg(endpoints)))
        g = (fk, sg(refined))  # = concat([f, e'_k]) per mode, (..., A, K, 135)
        body = MLP(2 * (T - 1), residual=True, kernels=self.kernels, name="get_trajectory")(g)
        body = body.reshape(*body.shape[:-1], T - 1, 2)
        logits = MLP(1, residual=True, kernels=self.kernels, name="get_prob")(g)[..., 0]
        trajectories = jnp.concatenate([body, refined[..., None, :]], axis=-2)
        if mask is None:
            return trajectories, logits, endpoints
        return tuple(jnp.where(mask.reshape(mask.shape + (1,) * (o.ndim - mask.ndim)), o, 0.0)
                     for o in (trajectories, logits, endpoints))

