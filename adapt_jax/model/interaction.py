"""The interaction module: lane→agent (LA), lane→lane (LL), agent→lane (AL) and
agent→agent (AA) attention blocks.

"iterative" (ADAPT): for each of `depth` rounds, LA, LL, AL, AA in that order.
"sequential" (LaneGCN-style ablation): LA `depth` times, then LL, AL, AA likewise.
Names read query←key: LA updates lanes from agents. Only real×real pairs of one scene attend.
"""
from __future__ import annotations

import flax.linen as nn
import jax

from adapt_jax.model.attention import AttentionBlock

ORDER = ("LA", "LL", "AL", "AA")


def pair_mask(q_mask: jax.Array, k_mask: jax.Array) -> jax.Array:
    """(..., Q), (..., K) bool -> (..., Q, K) bool."""
    return q_mask[..., :, None] & k_mask[..., None, :]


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

    def __call__(self, agents: jax.Array, lanes: jax.Array, agent_mask: jax.Array,
                 lane_mask: jax.Array, deterministic: bool = True):
        """agents (..., A, D), lanes (..., L, D), masks (..., A), (..., L) -> same shapes."""
        masks = dict(LA=pair_mask(lane_mask, agent_mask), LL=pair_mask(lane_mask, lane_mask),
                     AL=pair_mask(agent_mask, lane_mask), AA=pair_mask(agent_mask, agent_mask))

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
