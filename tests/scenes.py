"""Random padded batches for model tests (values in the ranges real scenes have)."""
from __future__ import annotations

import numpy as np

from adapt_jax.batch import NUM_FUTURE, Batch, empty_batch


def random_batch(rng: np.random.Generator, sizes, *, pad=(0, 0, 0, 0), Va=None, Vl=None,
                 scored_p=0.6) -> Batch:
    """sizes: list of (num_agents, num_lanes) per scene. Each agent gets 1..Va vectors
    (agent 0 the full Va), each lane 1..Vl; `pad` adds extra empty (A, Va, L, Vl) slots."""
    Va = Va or 19
    Vl = Vl or 9
    A = max(a for a, _ in sizes) + pad[0]
    L = max(max(l for _, l in sizes), 1) + pad[2]
    b = empty_batch(len(sizes), A, Va + pad[1], L, Vl + pad[3])
    d = {k: np.array(v) for k, v in b.items()}
    for s, (na, nl) in enumerate(sizes):
        for i in range(na):
            n = Va if i == 0 else int(rng.integers(1, Va + 1))
            pts = np.cumsum(rng.normal(0, 1.5, (n + 1, 2)), 0) + rng.uniform(-30, 30, 2)
            v = d["agent_vectors"][s, i, :n]
            v[:, 0:2], v[:, 2:4] = pts[:-1], pts[1:]
            v[:, 4] = np.arange(1, n + 1) * 0.1
            v[:, 5 + (0 if i == 1 else 1 if i == 0 else 2)] = 1
            v[:, 8], v[:, 9] = i, np.arange(1, n + 1)
            d["agent_vector_mask"][s, i, :n] = True
            dx, dy = pts[-1] - pts[-2]
            d["meta"][s, i] = [np.arctan2(dy, dx), *pts[-1], *pts[-2]]
            d["targets"][s, i] = pts[-1] + np.cumsum(rng.normal(0.5, 1.0, (NUM_FUTURE, 2)), 0)
            d["target_valid"][s, i] = rng.random(NUM_FUTURE) > (0.0 if i == 0 else 0.2)
            d["scored"][s, i] = i == 0 or rng.random() < scored_p
        for j in range(nl):
            n = int(rng.integers(1, Vl + 1))
            pts = np.cumsum(rng.normal(0, 2.0, (n + 2, 2)), 0) + rng.uniform(-50, 50, 2)
            v = d["lane_vectors"][s, j, :n]
            v[:, -1], v[:, -2] = pts[1:-1, 0], pts[1:-1, 1]
            v[:, -3], v[:, -4] = pts[2:, 0], pts[2:, 1]
            v[:, -5], v[:, -6], v[:, -7] = 1, np.arange(1, n + 1), na + j
            v[:, -8:-11:-1] = rng.choice([-1, 0, 1], size=(1, 3))
            v[:, -17], v[:, -18] = pts[:-2, 0], pts[:-2, 1]
            d["lane_vector_mask"][s, j, :n] = True
        d["targets"][s] *= d["target_valid"][s][..., None]
    d["agent_mask"] = d["agent_vector_mask"].any(-1)
    d["lane_mask"] = d["lane_vector_mask"].any(-1)
    return Batch(**d)


def synthetic_scene_dicts(n: int, seed: int, agents: tuple[int, int] = (3, 6)) -> list[dict]:
    """`n` scenes of `adapt_jax.data.synthetic` (agent frame) as official preprocessed dicts."""
    from adapt_jax import data
    from adapt_jax.interop import official

    scenes = data.load("synthetic", num_scenes=n, seed=seed, min_agents=agents[0], max_agents=agents[1])
    return [official.scene_dict(data.vectorize(s)) for s in scenes]
