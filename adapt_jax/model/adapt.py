"""ADAPT: subgraphs → interaction → decoder, on a padded `Batch`.

All modules act on trailing axes, so the model takes a batch with any leading batch shape
(including none: a single scene), and `jax.vmap` over scenes equals the batched call.

`pack` (static, from `PackBudget.of(batch)` on the host) runs the subgraphs on the real
vectors only (model/subgraph.py); the result is the same function as the dense call. With
`model.cpu_kernels`, its row budgets (`PackBudget.of(batch, rows=True)`) run the
interaction and the decoder on the real agents and lanes only (model/interaction.py).
Outputs at padded agent slots are not defined (the packed rows give them zeros). Inference
with the kernels runs each stage in one C++ call instead (adapt_jax/inference.py).
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable, NamedTuple, Optional

import flax.linen as nn
import jax
import numpy as np

from adapt_jax.batch import OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS, Batch
from adapt_jax.model import ops
from adapt_jax.model.decoder import TrajectoryDecoder
from adapt_jax.model.interaction import InteractionModule, pack_rows, unpack_rows
from adapt_jax.model.subgraph import Pack, PolylineSubgraph, pack_budget, slot_groups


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
    init: str = "torch"  # U(±1/sqrt(fan_in)) weights and biases as the official model | "flax" (lecun_normal, 0)
    # LayerNorms, attention cores and dense layers' weight gradients in C++ (adapt_jax.model.ops):
    # the same function, faster on an AVX-512 CPU; needs hidden / num_heads == 16 and g++.
    # None ("auto"): on where they can run (`resolve_cpu_kernels`; the module itself reads
    # None as off)
    cpu_kernels: Optional[bool] = False
    # "official": the subgraphs' first layer reads only the columns the official vector layout
    # fills (batch.OFFICIAL_*_COLUMNS; agents 10 of 128, lanes 18), the same function when
    # the others are 0, as every loader here writes them. "all": every column (any vectors).
    input_columns: str = "all"

    def validate(self) -> "ModelConfig":
        choices = dict(head=("adaptive", "static"), interaction_order=("iterative", "sequential"),
                       subgraphs=("dual", "shared"), init=("flax", "torch"), input_columns=("all", "official"))
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"model.{key} must be one of {allowed}, got {getattr(self, key)!r}")
        if self.hidden % self.num_heads:
            raise ValueError(f"model.hidden={self.hidden} is not divisible by num_heads={self.num_heads}")
        if self.cpu_kernels and self.hidden // self.num_heads != 16:
            raise ValueError(f"model.cpu_kernels needs heads of 16 features; hidden={self.hidden} / "
                             f"num_heads={self.num_heads} = {self.hidden // self.num_heads}")
        return self


class ModelOutput(NamedTuple):
    trajectories: jax.Array  # (..., A, K, T, 2) normalized frame
    logits: jax.Array  # (..., A, K)
    endpoints: jax.Array  # (..., A, K, 2) head endpoints before refinement


class PackBudget(NamedTuple):
    """Static packing sizes of one batch: (groups, vector slots per group) per subgraph, and
    (groups, rows per group) of real agents and lanes for the interaction (None: padded)."""

    agents: Pack
    lanes: Pack
    agent_rows: Optional[Pack] = None
    lane_rows: Optional[Pack] = None

    @classmethod
    def of(cls, batch: Batch, groups: int = 1, microbatches: int = 1, rows: bool = False,
           rounded: bool = True) -> "PackBudget":
        """From a host (numpy) batch; `groups` = the number of devices the batch is split on,
        `microbatches` = the number of slices a train step accumulates gradients over; `rows`:
        also the interaction's row budgets (used by the C++ kernels); `rounded=False`: the
        exact counts (`pack_budget`)."""
        def of(mask):
            return pack_budget(mask, groups, microbatches, rounded)

        vectors = (of(batch.agent_vector_mask), of(batch.lane_vector_mask))
        if not rows:
            return cls(*vectors)
        return cls(*vectors, of(np.asarray(batch.agent_mask)[..., None]), of(np.asarray(batch.lane_mask)[..., None]))

    def per_device(self) -> "PackBudget":
        """The budget of one device's rows (one group), for code under `jax.shard_map`."""
        return PackBudget(*(None if p is None else (1, p[1]) for p in self))

    def merge(self, other: "PackBudget") -> "PackBudget":
        """The elementwise max (a budget missing in one is the other's)."""
        return PackBudget(*(b if a is None else a if b is None else max(a, b) for a, b in zip(self, other)))


_AUTO = object()


class PackedStep:
    """A jitted `fn(*args, pack)` (pack static, last) called as `step(*args)`: the pack is
    `pack_for(args[-1])` (the batch; host numpy preferred) unless given with `pack=`.
    `groups`: the devices the batch is sharded on; `microbatches`: the slices the step runs
    the model on one after another; `enabled=False` runs dense; `rows`: also the
    interaction's row budgets (a model with cpu_kernels).

    Each distinct pack is a compilation. `plan` (`adapt_jax.input_pipeline.PackPlan`, see
    `with_plan`) fixes one budget per padded batch shape from a dataset's statistics;
    without one, each batch gets its own need (`PackBudget.of`)."""

    def __init__(self, fn: Callable, groups: int = 1, enabled: bool = True, microbatches: int = 1,
                 rows: bool = False, plan: Any = None):
        self.fn, self.groups, self.enabled, self.microbatches = fn, groups, enabled, microbatches
        self.rows, self.plan = rows, plan

    def with_plan(self, plan: Any) -> "PackedStep":
        """This step (the same jitted function and compilations) with `plan`'s budgets."""
        return PackedStep(self.fn, self.groups, self.enabled, self.microbatches, self.rows, plan)

    def pack_for(self, batch: Batch) -> Optional[PackBudget]:
        if not self.enabled:
            return None
        if self.plan is not None:
            return self.plan.budget(batch)
        return PackBudget.of(batch, self.groups, self.microbatches, self.rows)

    def slot_groups(self, batch_size: int) -> Optional[np.ndarray]:
        """(B,) the pack group of each slot of a batch (`subgraph.slot_groups`), for
        `data.batching.balance_order`; None when packing is off or there is one group."""
        if not self.enabled or self.groups * self.microbatches == 1:
            return None
        return slot_groups(batch_size, self.groups, self.microbatches)

    def __call__(self, *args, pack: Any = _AUTO):
        return self.fn(*args, self.pack_for(args[-1]) if pack is _AUTO else pack)


def resolve_cpu_kernels(cfg: ModelConfig, *, say: bool = True) -> tuple[ModelConfig, Optional[str]]:
    """`cfg` with `cpu_kernels` decided: None (auto) becomes True where the kernels can run
    (a CPU backend, heads of 16 features, an x86-64 AVX-512 CPU and a compiler that builds
    them), else False; True stays True only where they can run. Returns (config, the reason
    they are off or None). `say`: one warning line when the machine rules them out."""
    if cfg.cpu_kernels is False:
        return cfg, "off in the config (model.cpu_kernels=false)"
    auto = cfg.cpu_kernels is None
    reason: Optional[str] = None
    if cfg.hidden // cfg.num_heads != 16 or cfg.hidden % cfg.num_heads:
        reason = f"they need heads of 16 features (hidden {cfg.hidden} / {cfg.num_heads} heads)"
        if not auto:
            cfg.validate()  # raises: an explicit request that cannot be met
    elif jax.default_backend() != "cpu":
        reason = f"they run on the CPU only (the backend is {jax.default_backend()})"
    else:
        reason = ops.status()
    if reason is not None and say and not reason.startswith("they need heads"):
        setting = "auto" if auto else "true"
        warnings.warn(f"model.cpu_kernels={setting}: off, {reason}", stacklevel=2)
    return dataclasses.replace(cfg, cpu_kernels=reason is None), reason


def kernels_usable() -> bool:
    """Whether the C++ kernels can run here; if not, a warning says why (the model then
    computes the same function in XLA)."""
    reason = ops.status()
    if reason is not None:
        warnings.warn(f"model.cpu_kernels: {reason}; running the model without them", stacklevel=2)
    return reason is None


class ADAPT(nn.Module):
    config: ModelConfig = ModelConfig()

    def setup(self):
        c = self.config.validate()
        cpp = bool(c.cpu_kernels) and kernels_usable()
        self.lane_subgraph = PolylineSubgraph(c.hidden, c.subgraph_depth, cpp)
        if c.subgraphs == "dual":
            self.agent_subgraph = PolylineSubgraph(c.hidden, c.subgraph_depth, cpp)
        self.interaction_module = InteractionModule(c.hidden, c.num_heads, c.depth, c.dropout,
                                                    c.interaction_order, cpp)
        self.trajectory_decoder = TrajectoryDecoder(c.head, c.num_modes, c.num_future,
                                                    c.stop_gradient, c.refinement, cpp)

    def __call__(self, batch: Batch, deterministic: bool = True,
                 pack: Optional[PackBudget] = None) -> ModelOutput:
        agent_encoder = self.agent_subgraph if self.config.subgraphs == "dual" else self.lane_subgraph
        official = self.config.input_columns == "official"
        if batch.narrow and not official:
            raise ValueError("a narrow batch (the official columns only) needs model.input_columns='official'")
        agents = agent_encoder(batch.agent_vectors, batch.agent_vector_mask, pack and pack.agents,
                               OFFICIAL_AGENT_COLUMNS if official else None)  # (..., A, D)
        lanes = self.lane_subgraph(batch.lane_vectors, batch.lane_vector_mask, pack and pack.lanes,
                                   OFFICIAL_LANE_COLUMNS if official else None)  # (..., L, D)
        if pack is not None and pack.agent_rows is not None and self.interaction_module.kernels:
            agents, agent_rows = pack_rows(agents, batch.agent_mask, *pack.agent_rows)  # (G, nA, D)
            lanes, lane_rows = pack_rows(lanes, batch.lane_mask, *pack.lane_rows)
            agents, _ = self.interaction_module(agents, lanes, agent_rows, lane_rows, deterministic)
            meta, _ = pack_rows(batch.meta, batch.agent_mask, *pack.agent_rows)
            out = self.trajectory_decoder(agents, meta)
            return ModelOutput(*(unpack_rows(o, batch.agent_mask) for o in out))
        agents, _ = self.interaction_module(agents, lanes, batch.agent_mask, batch.lane_mask,
                                            deterministic)
        return ModelOutput(*self.trajectory_decoder(agents, batch.meta))
