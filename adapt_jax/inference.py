"""Inference: the model's deterministic forward pass, as `predict` and `eval` run it.

Two implementations of the same function:
- the flax modules, `ADAPT.apply(variables, batch, deterministic=True, pack=pack)`;
- `fused_forward` (model.cpu_kernels): each stage's whole forward pass in one C++ call of
  `adapt_jax.kernels`, reading the flax parameters: the subgraphs, the interaction (the
  call packs the real rows of the padded scenes itself) and the decoder. It needs no pack
  budget and is not differentiable; tests/test_kernels.py checks it against the modules.

`forward` takes the fused passes where `fused_unsupported(config)` is None. Outputs at padded
agent slots are zeros on the fused path and not defined on the modules' path.
"""
from __future__ import annotations

from typing import Optional

from adapt_jax.batch import OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS, Batch
from adapt_jax.model import ops
from adapt_jax.model.adapt import ADAPT, ModelConfig, ModelOutput, PackBudget
from adapt_jax.model.interaction import ORDER
from adapt_jax.model.subgraph import held_columns

MAX_FUSED_DEPTH = 3  # the interaction call's 1 + 4·depth phases (kernels/dense.h: Team)
MAX_FUSED_OUTPUTS = 64  # the decoder call's endpoint head: 2·num_modes outputs at most


def fused_unsupported(cfg: ModelConfig) -> Optional[str]:
    """None when `fused_forward` computes `cfg`'s model, else why not."""
    if not cfg.cpu_kernels:
        return "model.cpu_kernels is off"
    if cfg.hidden % 32:
        return f"the subgraph call needs hidden a multiple of 32, got {cfg.hidden}"
    if cfg.interaction_order != "iterative" or cfg.depth > MAX_FUSED_DEPTH:
        return f"the interaction call runs the iterative order up to depth {MAX_FUSED_DEPTH}"
    if not cfg.refinement or 2 * cfg.num_modes > MAX_FUSED_OUTPUTS or cfg.num_future < 2:
        return "the decoder call needs refinement, at most 32 modes and at least 2 future steps"
    return ops.status()


def fused_forward(cfg: ModelConfig, params: dict, batch: Batch) -> ModelOutput:
    """`ADAPT(cfg).apply({"params": params}, batch, deterministic=True)` in C++ calls;
    `batch` with any leading shape (..., A, ...), as the model takes it."""
    from adapt_jax import kernels

    official = cfg.input_columns == "official"
    if batch.narrow and not official:
        raise ValueError("a narrow batch (the official columns only) needs model.input_columns='official'")
    lead = batch.agent_mask.shape[:-1]

    def encode(name, vectors, mask, columns):  # (..., P, V, F) -> (B, P, hidden)
        *_, P, V, F = vectors.shape
        out = kernels.polyline_subgraph(params[name], vectors.reshape(1, -1, V, F), mask.reshape(1, -1, V),
                                        cfg.hidden, held_columns(F, columns), columns[0] if columns else 0)
        return out.reshape(-1, P, cfg.hidden)

    agent_encoder = "agent_subgraph" if cfg.subgraphs == "dual" else "lane_subgraph"
    agents = encode(agent_encoder, batch.agent_vectors, batch.agent_vector_mask,
                    OFFICIAL_AGENT_COLUMNS if official else None)
    lanes = encode("lane_subgraph", batch.lane_vectors, batch.lane_vector_mask,
                   OFFICIAL_LANE_COLUMNS if official else None)
    agent_mask = batch.agent_mask.reshape(-1, batch.agent_mask.shape[-1])
    lane_mask = batch.lane_mask.reshape(-1, batch.lane_mask.shape[-1])
    blocks = [params["interaction_module"][f"{kind}_{layer}"] for layer in range(cfg.depth) for kind in ORDER]
    agents, _ = kernels.interaction_padded(blocks, agents, lanes, agent_mask, lane_mask)
    meta = batch.meta.reshape(-1, *batch.meta.shape[-2:])
    out = kernels.trajectory_decoder(params["trajectory_decoder"], agents, meta, cfg.num_modes, cfg.num_future,
                                     agent_mask)
    return ModelOutput(*(o.reshape(*lead, *o.shape[1:]) for o in out))


def forward(model: ADAPT, variables: dict, batch: Batch, pack: Optional[PackBudget] = None) -> ModelOutput:
    """The deterministic forward pass: `fused_forward` where it applies (`pack` unused),
    else the modules with `pack`."""
    if fused_unsupported(model.config) is None:
        return fused_forward(model.config, variables["params"], batch)
    return model.apply(variables, batch, deterministic=True, pack=pack)


def uses_pack(cfg: ModelConfig) -> bool:
    """Whether `forward` reads its `pack` (the fused passes do not)."""
    return fused_unsupported(cfg) is not None

