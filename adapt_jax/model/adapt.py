"""ADAPT: subgraphs → interaction → decoder, on a padded `Batch`.

All modules act on trailing axes, so the model takes a batch with any leading batch shape
(including none: a single scene), and `jax.vmap` over scenes equals the batched call.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax

from adapt_jax.batch import Batch
from adapt_jax.model.decoder import TrajectoryDecoder
from adapt_jax.model.interaction import InteractionModule
from adapt_jax.model.subgraph import PolylineSubgraph


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    hidden: int = 128
    num_heads: int = 8
    depth: int = 3  # interaction rounds
    subgraph_depth: int = 3
    num_modes: int = 6
    num_future: int = 30
    dropout: float = 0.1  # on attention probabilities
    head: str = "adaptive"  # "adaptive" (multi-agent, scene frame) | "static" (agent frame)
    stop_gradient: bool = True
    refinement: bool = True
    interaction_order: str = "iterative"  # | "sequential"
    subgraphs: str = "dual"  # | "shared": one polyline encoder for agents and lanes

    def validate(self) -> "ModelConfig":
        choices = dict(head=("adaptive", "static"), interaction_order=("iterative", "sequential"),
                       subgraphs=("dual", "shared"))
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"model.{key} must be one of {allowed}, got {getattr(self, key)!r}")
        if self.hidden % self.num_heads:
            raise ValueError(f"model.hidden={self.hidden} is not divisible by num_heads={self.num_heads}")
        return self


class ModelOutput(NamedTuple):
    trajectories: jax.Array  # (..., A, K, T, 2) normalized frame
    logits: jax.Array  # (..., A, K)
    endpoints: jax.Array  # (..., A, K, 2) head endpoints before refinement


class ADAPT(nn.Module):
    config: ModelConfig = ModelConfig()

    def setup(self):
        c = self.config.validate()
        self.lane_subgraph = PolylineSubgraph(c.hidden, c.subgraph_depth)
        if c.subgraphs == "dual":
            self.agent_subgraph = PolylineSubgraph(c.hidden, c.subgraph_depth)
        self.interaction_module = InteractionModule(c.hidden, c.num_heads, c.depth, c.dropout,
                                                    c.interaction_order)
        self.trajectory_decoder = TrajectoryDecoder(c.head, c.num_modes, c.num_future,
                                                    c.stop_gradient, c.refinement)

    def __call__(self, batch: Batch, deterministic: bool = True) -> ModelOutput:
        agent_encoder = self.agent_subgraph if self.config.subgraphs == "dual" else self.lane_subgraph
        agents = agent_encoder(batch.agent_vectors, batch.agent_vector_mask)  # (..., A, D)
        lanes = self.lane_subgraph(batch.lane_vectors, batch.lane_vector_mask)  # (..., L, D)
        agents, _ = self.interaction_module(agents, lanes, batch.agent_mask, batch.lane_mask,
                                            deterministic)
        return ModelOutput(*self.trajectory_decoder(agents, batch.meta))
