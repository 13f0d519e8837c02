"""The official training augmentations on `VectorizedScene`s (numpy, seeded).

- coordinates scaled by one factor per scene drawn from [0.75, 1.25];
- each non-focal agent that moved under 1 m over the observed window is dropped with
  probability 0.1;
- extended data: other fully observed agents that moved over 6 m become extra focals.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from adapt_jax.data.scene import Scene
from adapt_jax.data.vectorize import (
    A_PRE_X,
    A_PRE_Y,
    A_X,
    A_Y,
    L_PRE_X,
    L_PRE_Y,
    L_PREPRE_X,
    L_PREPRE_Y,
    L_X,
    L_Y,
    VectorizedScene,
)

# Lane columns holding coordinates: -4..-1 (x, y, pre) and -18, -17 (prepre).
_LANE_XY_COLS = [L_Y, L_X, L_PRE_Y, L_PRE_X, L_PREPRE_Y, L_PREPRE_X]


def scale(vs: VectorizedScene, factor: float) -> VectorizedScene:
    """All coordinates (agent columns 0-3, lane columns -4..-1 and -18, -17, meta x/y,
    targets) multiplied by `factor`; headings, timestamps and indices unchanged.
    Padded entries stay 0. Returns a new scene."""
    f = np.float32(factor)
    agent = vs.agent_vectors.copy()
    agent[..., A_PRE_X : A_Y + 1] *= f
    lane = vs.lane_vectors.copy()
    lane[..., _LANE_XY_COLS] *= f
    meta = vs.meta.copy()
    meta[:, 1:] *= f
    return dataclasses.replace(vs, agent_vectors=agent, lane_vectors=lane, meta=meta, targets=vs.targets * f)


def random_scale(
    vs: VectorizedScene, rng: np.random.Generator, low: float = 0.75, high: float = 1.25
) -> VectorizedScene:
    """`scale` by a factor drawn uniformly from [low, high)."""
    return scale(vs, float(rng.uniform(low, high)))


def observed_displacement(vs: VectorizedScene) -> np.ndarray:
    """(A',) distance from the start of each agent's first vector to the end of its last."""
    first = vs.agent_vectors[:, 0, A_PRE_X : A_PRE_Y + 1]  # (A', 2)
    last_k = vs.agent_vector_mask.sum(axis=1) - 1  # (A',)
    last = vs.agent_vectors[np.arange(vs.num_agents), last_k, A_X : A_Y + 1]
    return np.linalg.norm(last.astype(np.float64) - first, axis=-1)


def drop_static_agents(
    vs: VectorizedScene, rng: np.random.Generator, p: float = 0.1, min_disp: float = 1.0
) -> VectorizedScene:
    """Drops each agent that moved less than `min_disp` over the observed window with
    probability `p`, never the focal agent (index 0 when `vs.has_focal`). As in the official
    dataset, the remaining vectors keep their polyline indices (agent column 8, lane column
    -7); nothing is renumbered. One uniform draw per agent."""
    draw = rng.random(vs.num_agents)  # (A',)
    drop = (observed_displacement(vs) < min_disp) & (draw < p)
    if vs.has_focal:
        drop[0] = False
    if not drop.any():
        return vs
    keep = ~drop
    if not keep.any():  # no focal and everyone drawn: keep the first agent
        keep[0] = True
    return dataclasses.replace(
        vs,
        agent_vectors=vs.agent_vectors[keep],
        agent_vector_mask=vs.agent_vector_mask[keep],
        meta=vs.meta[keep],
        targets=vs.targets[keep],
        target_valid=vs.target_valid[keep],
        scored=vs.scored[keep],
        agent_index=vs.agent_index[keep],
        agent_ids=vs.agent_ids[keep],
    )


def augment(vs: VectorizedScene, rng: np.random.Generator) -> VectorizedScene:
    """The official per-scene training augmentation: static-agent drop, then random scale."""
    return random_scale(drop_static_agents(vs, rng), rng)


def extra_focal_indices(scene: Scene, min_disp: float = 6.0) -> list[int]:
    """Indices of the agents other than `scene.focal` that are valid at every step and
    moved more than `min_disp` between the first and the last observed step; each can be
    vectorized as an extra focal sample with `vectorize(scene, focal=j)`."""
    full = np.asarray(scene.valid, dtype=bool).all(axis=1)  # (A,)
    if not full.any():
        return []
    T_obs = scene.num_observed
    disp = np.linalg.norm(scene.positions[:, T_obs - 1] - scene.positions[:, 0], axis=-1)
    pick = full & (np.where(full, disp, 0.0) > min_disp)
    if scene.focal is not None:
        pick[scene.focal] = False
    return [int(i) for i in np.flatnonzero(pick)]
