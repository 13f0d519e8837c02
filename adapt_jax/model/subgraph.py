"""VectorNet polyline subgraph: vectors of one polyline → one 128-wide polyline feature.

Each of the 3 layers maps every vector to 64 features (MLP(128→64)), max-pools them over
the polyline's real vectors (clamped below at 0), and appends the pooled feature to every
vector (→128). The polyline feature is the max over real vectors of the last layer's output.
A polyline without real vectors (a padded slot) gets the zero feature.

The appended pooled feature is the same for every vector of a polyline, so it is passed to
the next layer as a broadcast part (multiplied once per polyline, never copied per vector),
and the final max of [h, pooled] over vectors is [max h, pooled].

Two layouts compute the same function:
- dense: the padded (..., P, V, F) tensor, max over V under the mask;
- packed (`pack=(G, n)`): the batch's scenes are split into G equal groups (one per device
  under data parallelism), each group's real vectors are gathered into n slots (in order,
  so a polyline's vectors stay contiguous), and pooling is a segment max over polyline ids.
  Only real vectors are computed on, as in the official code; n comes from
  `pack_budget` on the host. The real fraction of vector slots is 35–40 % on
  Argoverse-like scenes, so this is most of the subgraphs' work saved.
"""
from __future__ import annotations

import math
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from adapt_jax.batch import VECTOR_WIDTH
from adapt_jax.model.mlp import MLP, Gathered, Slab
from adapt_jax.model.ops import ops_for

Pack = tuple[int, int]  # (groups G, vector slots n per group)


def masked_max(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Max over axis -2 of x (..., V, D) where mask (..., V) holds; -inf where none does."""
    return jnp.max(jnp.where(mask[..., None], x, -jnp.inf), axis=-2)


def round_up_budget(n: int, minimum: int = 64) -> int:
    """n rounded up to one of 8 sizes per octave (m · 2^k, m = 8..15): at most 12.5 % waste,
    and few distinct sizes (each one a compilation) across a dataset's batches."""
    n = max(int(n), minimum)
    k = max(int(math.floor(math.log2(n))) - 3, 0)
    return int(math.ceil(n / 2**k) * 2**k)


def check_budget(flat: jax.Array, n: int, what: str) -> None:
    """Raise when a group of the (G, slots) mask has more than n real entries; eager calls
    only (under jit the budget is the caller's contract)."""
    try:
        short = int(np.max(np.sum(np.asarray(flat), axis=1))) > n
    except jax.errors.TracerArrayConversionError:
        return
    if short:
        raise ValueError(f"pack budget n={n} is below the real {what} count of a group")


def slot_groups(batch_size: int, groups: int = 1, microbatches: int = 1) -> np.ndarray:
    """(B,) the pack group of each batch slot, as `pack_budget` counts them: slot i is in
    microbatch j = i mod M (train.split_microbatches) and on device d = i // (B/G) (the
    batch is sharded on its leading axis), group j·G + d."""
    B, G, M = int(batch_size), int(groups), int(microbatches)
    if B % (G * M):
        raise ValueError(f"batch of {B} scenes is not divisible into {M} microbatches of {G} groups")
    i = np.arange(B)
    return (i % M) * G + i // (B // G)


def pack_budget(vector_mask: np.ndarray, groups: int = 1, microbatches: int = 1, rounded: bool = True) -> Pack:
    """(G, n) for a host mask (B, P, V): n = the largest group's real-vector count, rounded
    up with `round_up_budget` unless not `rounded` (never above the group's dense size
    P·V·B/G). With
    `microbatches` M the model sees M microbatches of B/M scenes (scene i·M + j in microbatch
    j, see train.split_microbatches), each split into G groups: n holds every one."""
    m = np.asarray(vector_mask)
    B = m.shape[0]
    if B % (groups * microbatches):
        raise ValueError(f"batch of {B} scenes is not divisible into {microbatches} microbatches "
                         f"of {groups} groups")
    m = np.swapaxes(m.reshape(B // microbatches, microbatches, *m.shape[1:]), 0, 1)
    per_group = m.reshape(groups * microbatches, -1)
    n = int(per_group.sum(axis=1).max())
    return groups, min(round_up_budget(n) if rounded else n, per_group.shape[1])


def held_columns(width: int, columns: Optional[tuple[int, int]]) -> tuple[int, int]:
    """Which of a vector array's `width` columns hold `columns` [start, stop) of the
    VECTOR_WIDTH-wide layout: those columns themselves, or all of them when the array is
    exactly that wide (a narrow batch, `Batch.narrowed`)."""
    if columns is None:
        return 0, width
    if width == columns[1] - columns[0]:
        return 0, width
    if width != VECTOR_WIDTH:
        raise ValueError(f"vectors {width} wide hold neither the {VECTOR_WIDTH}-wide layout nor only "
                         f"its columns {columns}")
    return columns


def _slab(vectors: jax.Array, columns: Optional[tuple[int, int]]):
    if columns is None:
        return vectors
    lo, hi = held_columns(vectors.shape[-1], columns)
    return Slab(vectors[..., lo:hi], columns[0], VECTOR_WIDTH)


class PolylineSubgraph(nn.Module):
    hidden: int = 128
    depth: int = 3
    kernels: bool = False  # C++ LayerNorms and segment max (model.cpu_kernels)

    def setup(self):
        self.layers = [MLP(self.hidden // 2, kernels=self.kernels) for _ in range(self.depth)]

    def __call__(self, vectors: jax.Array, mask: jax.Array, pack: Optional[Pack] = None,
                 columns: Optional[tuple[int, int]] = None) -> jax.Array:
        """vectors (..., P, V, F), mask (..., P, V) bool -> features (..., P, hidden).
        `columns` [start, stop): the only columns of the 128-wide layout that may be nonzero;
        the first layer reads just those (model.input_columns), from 128-wide vectors or from
        vectors that hold only them (F = stop - start)."""
        if pack is not None:
            return self._packed(vectors, mask, *pack, columns)
        parts = (_slab(vectors, columns),)
        for layer in self.layers:
            h = layer(parts)  # (..., P, V, hidden/2)
            pooled = jnp.maximum(masked_max(h, mask), 0.0)  # (..., P, hidden/2)
            parts = (h, pooled[..., None, :])  # = concat([h, broadcast(pooled)])
        out = jnp.concatenate([masked_max(h, mask), pooled], axis=-1)
        return jnp.where(jnp.any(mask, axis=-1, keepdims=True), out, 0.0)

    def _packed(self, vectors: jax.Array, mask: jax.Array, G: int, n: int,
                columns: Optional[tuple[int, int]] = None) -> jax.Array:
        x, seg, S = _pack_vectors(vectors, mask, G, n, columns)

        def seg_max(h):  # (G, n, D) -> (G, S + 1, D)
            return ops_for(self.kernels).segment_max(h, seg, S + 1)

        parts = (Slab(x, columns[0], VECTOR_WIDTH) if columns else x,)
        for layer in self.layers:
            h = layer(parts)  # (G, n, hidden/2)
            pooled = jnp.maximum(seg_max(h), 0.0)  # (G, S + 1, hidden/2)
            parts = (h, Gathered(pooled, seg))
        out = jnp.concatenate([seg_max(h), pooled], axis=-1)[:, :S]  # (G, S, hidden)
        out = out.reshape(*vectors.shape[:-2], self.hidden)
        return jnp.where(jnp.any(mask, axis=-1, keepdims=True), out, 0.0)


def _pack_vectors(vectors, mask, G: int, n: int, columns):
    """The real vectors of (..., P, V, F) under mask (..., P, V) in G groups of n slots ->
    x (G, n, F or the columns' width), seg (G, n) their polyline in the group (S for unused
    slots), S the polylines per group."""
    *lead, P, V, F = vectors.shape
    B = int(np.prod(lead, dtype=np.int64))
    if B % G:
        raise ValueError(f"pack: {B} scenes are not divisible into {G} groups")
    S = B // G * P  # polylines per group; segment S collects the unused slots
    flat = mask.reshape(G, S * V)
    check_budget(flat, n, "vector")
    idx = jax.vmap(lambda m: jnp.nonzero(m, size=n, fill_value=S * V)[0])(flat)  # (G, n)
    lo, hi = held_columns(F, columns)
    x = jnp.take_along_axis(vectors.reshape(G, S * V, F)[..., lo:hi], idx[..., None], axis=1, mode="clip")
    return x, jax.lax.div(idx.astype(jnp.int32), jnp.int32(V)), S  # idx >= 0: no floor-division fix-ups

