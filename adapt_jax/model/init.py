"""Parameter initialization as in the official PyTorch model.

Flax's `nn.Dense` draws kernels from lecun_normal (std 1/sqrt(fan_in)) with zero biases;
torch's `nn.Linear`, which every official layer is, draws both the weight and the bias from
U(-1/sqrt(fan_in), 1/sqrt(fan_in)). `torch_like(params, key)` redraws every Dense/Linear
(each dict holding a "kernel" (fan_in, out) and maybe a "bias") that way; LayerNorm
parameters (ones and zeros in both libraries) are kept.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import traverse_util


def torch_like(params: dict, key: jax.Array) -> dict:
    """`params` with every kernel and its bias redrawn from U(±1/sqrt(fan_in))."""
    flat = traverse_util.flatten_dict(params)
    out = dict(flat)
    layers = sorted({path[:-1] for path in flat if path[-1] == "kernel"})
    for i, layer in enumerate(layers):
        kernel = flat[layer + ("kernel",)]
        bound = 1.0 / jnp.sqrt(jnp.asarray(kernel.shape[0], kernel.dtype))
        k_kernel, k_bias = jax.random.split(jax.random.fold_in(key, i))
        out[layer + ("kernel",)] = jax.random.uniform(k_kernel, kernel.shape, kernel.dtype, -bound, bound)
        if layer + ("bias",) in flat:
            bias = flat[layer + ("bias",)]
            out[layer + ("bias",)] = jax.random.uniform(k_bias, bias.shape, bias.dtype, -bound, bound)
    return traverse_util.unflatten_dict(out)
