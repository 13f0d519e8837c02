"""Dropout whose mask is a counter-based hash, fused into the surrounding elementwise ops.

`jax.random.bernoulli` on XLA-CPU runs threefry (20 rounds of 32-bit mixing per word) as
separate, poorly vectorized kernels: on the (16, 8, 200, 200) attention probabilities of a
batch-16 lane→lane block it took 60–130 ms, against 4 ms for this mask (docs/performance.md).
Here each element's 32 random bits are a hash of its flat index and two 32-bit seeds drawn
from the module's PRNG key (threefry, 2 words):

    bits = fmix32(fmix32(index · φ + seed0) ^ seed1)

where fmix32 is MurmurHash3's finalizer (a bijection of uint32 with full avalanche) and
φ = 0x9E3779B9. An element is kept when bits ≥ round(rate · 2³²), so the drop probability is
`rate` to within 2⁻³², and kept values are scaled by 1 / (1 − rate) as in `nn.Dropout`.
The masks are deterministic in the key, so resume stays exact; they are statistically
independent for practical purposes (tests/test_model.py checks rate, independence between
keys and between neighbouring elements), not cryptographically.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_PHI = np.uint32(0x9E3779B9)


def _fmix32(h: jax.Array) -> jax.Array:
    h = h ^ (h >> 16)
    h = h * np.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * np.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def hash_seeds(key: jax.Array) -> jax.Array:
    """The two uint32 seeds of `hash_bits` (also the C++ attention kernel's)."""
    return jax.random.bits(key, (2,), jnp.uint32)


def hash_bits(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """uint32 bits of `shape`, a deterministic function of `key` (a jax PRNG key)."""
    n = int(np.prod(shape, dtype=np.int64))
    if n >= 2**32:
        raise ValueError(f"hash_bits: {n} elements exceed the 32-bit counter")
    seeds = hash_seeds(key)
    index = jax.lax.iota(jnp.uint32, n).reshape(shape)
    return _fmix32(_fmix32(index * _PHI + seeds[0]) ^ seeds[1])


def dropout(x: jax.Array, rate: float, key: jax.Array) -> jax.Array:
    """Zeroes each element of x with probability `rate`, scales the rest by 1/(1-rate)."""
    if rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    threshold = np.uint32(min(round(rate * 2.0**32), 2**32 - 1))
    keep = hash_bits(key, x.shape) >= threshold
    return jnp.where(keep, x / jnp.asarray(1.0 - rate, x.dtype), jnp.zeros((), x.dtype))


class Dropout(nn.Module):
    """`nn.Dropout` semantics (rng stream "dropout", `deterministic` switch), hashed mask."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        if deterministic or self.rate == 0.0:
            return x
        return dropout(x, self.rate, self.make_rng("dropout"))
