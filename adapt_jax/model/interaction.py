"""The interaction module: lane→agent (LA), lane→lane (LL), agent→lane (AL) and
agent→agent (AA) attention blocks.

"iterative" (ADAPT): for each of `depth` rounds, LA, LL, AL, AA in that order.
"sequential" (LaneGCN-style ablation): LA `depth` times, then LL, AL, AA likewise.
Names read query←key: LA updates lanes from agents. Only real×real pairs of one scene attend.

With the C++ kernels the module also runs on packed rows (`pack_rows`, with the row budgets
of `PackBudget`): the real agents and lanes of each group in a fixed budget, so that every
dense layer and LayerNorm sees only those; the attention pairs the rows of each scene. Real
rows get the values they get on the padded tensors.
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from adapt_jax.model.attention import AttentionBlock
from adapt_jax.model.subgraph import check_budget

ORDER = ("LA", "LL", "AL", "AA")


def pair_mask(q_mask: jax.Array, k_mask: jax.Array) -> jax.Array:
    """(..., Q), (..., K) bool -> (..., Q, K) bool."""
    return q_mask[..., :, None] & k_mask[..., None, :]


@dataclasses.dataclass(frozen=True)
class PackedRows:
    """The real rows of G groups of `scenes` padded scenes of `pad` slots, packed into a
    budget of n rows per group: scene (G, n) int32, the row's scene in its group (`scenes` for
    unused budget rows), ascending; slot (G, n) int32, its slot in the padded scene."""

    scene: jax.Array
    slot: jax.Array
    scenes: int
    pad: int


def pack_rows(x: jax.Array, mask: jax.Array, G: int, n: int) -> tuple[jax.Array, PackedRows]:
    """x (..., S, D), mask (..., S) -> the real rows (G, n, D) and where they came from."""
    *lead, S, D = x.shape
    B = int(np.prod(lead, dtype=np.int64))
    if B % G:
        raise ValueError(f"row pack: {B} scenes are not divisible into {G} groups")
    flat = mask.reshape(G, B // G * S)
    check_budget(flat, n, "row")
    idx = jax.vmap(lambda m: jnp.nonzero(m, size=n, fill_value=flat.shape[1])[0])(flat)  # (G, n)
    rows = jnp.take_along_axis(x.reshape(G, -1, D), idx[..., None], axis=1, mode="clip")
    return rows, PackedRows((idx // S).astype(jnp.int32), (idx % S).astype(jnp.int32), B // G, S)


def unpack_rows(rows: jax.Array, mask: jax.Array) -> jax.Array:
    """`pack_rows`'s rows (G, n, ...) back to (..., S, ...) under mask (..., S); padded
    slots 0."""
    G, n, *feat = rows.shape
    flat = mask.reshape(G, -1)
    pos = jnp.maximum(jnp.cumsum(flat, axis=1) - 1, 0)  # a real slot's row in the pack
    out = jnp.take_along_axis(rows.reshape(G, n, -1), pos[..., None], axis=1)
    return jnp.where(flat[..., None], out, 0.0).reshape(*mask.shape, *feat)


class InteractionModule(nn.Module):
    hidden: int = 128
    num_heads: int = 8
    depth: int = 3
    dropout: float = 0.1
    order: str = "iterative"
    kernels: bool = False  # C++ attention cores and LayerNorms (model.cpu_kernels)

    def setup(self):
        def blocks():
            return [AttentionBlock(self.hidden, self.num_heads, self.dropout, self.kernels)
                    for _ in range(self.depth)]
        self.LA, self.LL, self.AL, self.AA = blocks(), blocks(), blocks(), blocks()

    def __call__(self, agents: jax.Array, lanes: jax.Array, agent_mask, lane_mask,
                 deterministic: bool = True):
        """agents (..., A, D), lanes (..., L, D), masks (..., A), (..., L) -> same shapes; or
        (with `kernels`) packed rows agents (G, nA, D), lanes (G, nL, D) with their
        `PackedRows` in place of the masks."""
        if isinstance(agent_mask, PackedRows):
            if not self.kernels:
                raise ValueError("packed rows need the C++ kernels (model.cpu_kernels)")
            ra, rl = agent_mask, lane_mask
            masks = dict(LA=(rl, ra), LL=(rl, rl), AL=(ra, rl), AA=(ra, ra))
            return self._run(agents, lanes, masks, deterministic)
        masks = dict(LA=pair_mask(lane_mask, agent_mask), LL=pair_mask(lane_mask, lane_mask),
                     AL=pair_mask(agent_mask, lane_mask), AA=pair_mask(agent_mask, agent_mask))
        return self._run(agents, lanes, masks, deterministic)

    def _run(self, agents, lanes, masks, deterministic):
        def step(kind, layer, agents, lanes):
            block = getattr(self, kind)[layer]
            if kind == "LA":
                lanes = block(lanes, agents, masks[kind], deterministic)
            elif kind == "LL":
                lanes = block(lanes, lanes, masks[kind], deterministic)
            elif kind == "AL":
                agents = block(agents, lanes, masks[kind], deterministic)
            else:
                agents = block(agents, agents, masks[kind], deterministic)
            return agents, lanes

        if self.order == "iterative":
            schedule = [(kind, l) for l in range(self.depth) for kind in ORDER]
        elif self.order == "sequential":
            schedule = [(kind, l) for kind in ORDER for l in range(self.depth)]
        else:
            raise ValueError(f"interaction_order must be 'iterative' or 'sequential', got {self.order!r}")
        for kind, layer in schedule:
            agents, lanes = step(kind, layer, agents, lanes)
        return agents, lanes

