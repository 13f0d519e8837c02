"""The MLP block every ADAPT module is built from.

`MLP(out, residual)`: Linear(in→hidden) → LayerNorm → ReLU → Linear(→out), where the second
Linear reads concat([h, x]) (h first) when `residual`. hidden defaults to the input width.
Parameter names (layer1, norm, layer2; kernel, bias, scale) mirror the official state_dict.

The input may be given as a tuple of parts whose last axes concatenate to x, broadcasting
against each other (e.g. a per-polyline feature of shape (..., 1, D) beside per-vector
features (..., V, D)). Each part meets its own rows of the kernel, so a broadcast part is
multiplied once instead of once per copy; the result equals the concatenated product.
A part may also be `Gathered(table, index)`: the rows `table[..., index, :]`, multiplied
before the gather (once per table row), or `Slab(x, offset, width)`: the only nonzero
columns of a wider part, multiplied by their kernel rows only.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp

from adapt_jax.model.ops import ops_for


@dataclasses.dataclass(frozen=True)
class Gathered:
    """The part table (..., S, D) taken at index (..., n) along axis -2 -> (..., n, D);
    every index in [0, S) (unchecked: XLA then gathers without bounds tests)."""

    table: jax.Array
    index: jax.Array

    @property
    def width(self) -> int:
        return self.table.shape[-1]

    def times(self, kernel: jax.Array, matmul=jnp.matmul) -> jax.Array:
        return jnp.take_along_axis(matmul(self.table, kernel), self.index[..., None], axis=-2,
                                   mode="promise_in_bounds")


@dataclasses.dataclass(frozen=True)
class Slab:
    """The columns [offset, offset + D) of a `width`-wide part whose other columns are 0:
    x (..., D); it meets only its own rows of the kernel."""

    x: jax.Array
    offset: int
    width: int

    def times(self, kernel: jax.Array, matmul=jnp.matmul) -> jax.Array:
        return matmul(self.x, kernel[self.offset:self.offset + self.x.shape[-1]])


Part = Union[jax.Array, Gathered, Slab]
Parts = Union[Part, Sequence[Part]]


class LayerNorm(nn.Module):
    """nn.LayerNorm(epsilon=1e-5, use_fast_variance=False) with the same parameters
    ("scale" ones, "bias" zeros) and a hand-fused backward pass (about 10 XLA passes
    over the activations become 3; see docs/performance.md). `kernel`: the C++ LayerNorm
    instead (model.cpu_kernels)."""

    kernel: bool = False
    relu: bool = False  # relu(LayerNorm(x)), one C++ pass with `kernel`

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones_init(), (d,))
        bias = self.param("bias", nn.initializers.zeros_init(), (d,))
        ops = ops_for(self.kernel)
        return (ops.layer_norm_relu if self.relu else ops.layer_norm)(x, scale, bias)


def layer_norm(name: Optional[str] = None, kernel: bool = False, relu: bool = False) -> LayerNorm:
    return LayerNorm(kernel, relu, name=name)


def _parts(x: Parts) -> tuple[Part, ...]:
    return (x,) if isinstance(x, (jax.Array, Gathered, Slab)) or hasattr(x, "shape") else tuple(x)


def _width(p: Part) -> int:
    return p.width if isinstance(p, (Gathered, Slab)) else p.shape[-1]


class Linear(nn.Module):
    """nn.Dense (same parameters and init) applied to concat(parts) without building it.
    `kernel_grad`: the weight gradient in C++ (model.cpu_kernels)."""

    features: int
    use_bias: bool = True
    kernel_grad: bool = False

    @nn.compact
    def __call__(self, x: Parts) -> jax.Array:
        parts = _parts(x)
        d_in = sum(_width(p) for p in parts)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (d_in, self.features))
        out = self.param("bias", nn.initializers.zeros_init(), (self.features,)) if self.use_bias else None
        matmul = ops_for(self.kernel_grad).matmul
        start = 0
        for p in parts:
            k = kernel[start:start + _width(p)]
            y = p.times(k, matmul) if isinstance(p, (Gathered, Slab)) else matmul(p, k)
            out = y if out is None else out + y
            start += _width(p)
        return out


class MLP(nn.Module):
    out_dim: int
    hidden_dim: Optional[int] = None
    residual: bool = False
    kernels: bool = False  # its LayerNorm and weight gradients in C++ (model.cpu_kernels)

    @nn.compact
    def __call__(self, x: Parts) -> jax.Array:  # (..., in) -> (..., out)
        parts = _parts(x)
        hidden = self.hidden_dim or sum(_width(p) for p in parts)
        h = Linear(hidden, kernel_grad=self.kernels, name="layer1")(parts)
        h = layer_norm("norm", self.kernels, relu=True)(h)
        return Linear(self.out_dim, kernel_grad=self.kernels, name="layer2")((h, *parts) if self.residual else h)
