"""model.trajectory_form="line_offsets": the official decoder's points read as offsets from a line."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from adapt_jax.model import ADAPT, ModelConfig
from scenes import random_batch

SMALL = ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2, head="adaptive", dropout=0.0)
LINE = dataclasses.replace(SMALL, trajectory_form="line_offsets")


def _setup():
    batch = random_batch(np.random.default_rng(3), [(5, 6), (3, 4)], pad=(1, 0, 1, 0))
    variables = ADAPT(SMALL).init(jax.random.PRNGKey(0), batch)
    return batch, variables


def test_same_parameters_and_the_line_added_to_the_official_points():
    batch, variables = _setup()
    assert jax.tree.structure(ADAPT(LINE).init(jax.random.PRNGKey(0), batch)) == jax.tree.structure(variables)
    official = ADAPT(SMALL).apply(variables, batch)
    line = ADAPT(LINE).apply(variables, batch)
    np.testing.assert_array_equal(line.logits, official.logits)
    np.testing.assert_array_equal(line.endpoints, official.endpoints)
    np.testing.assert_array_equal(line.trajectories[..., -1, :], official.trajectories[..., -1, :])
    # by hand: point t of 29 gains c + t/30 (e - c), c the current position (meta x, y), e the final point
    meta = np.asarray(batch.meta, np.float64)
    c = meta[:, :, None, None, 1:3]
    e = np.asarray(official.trajectories, np.float64)[..., -1:, :]
    t = np.arange(1, 30)[:, None] / 30.0
    want = np.asarray(official.trajectories, np.float64)[..., :-1, :] + c + t * (e - c)
    real = np.asarray(batch.agent_mask)
    np.testing.assert_allclose(np.asarray(line.trajectories)[..., :-1, :][real], want[real], rtol=1e-5, atol=1e-4)


def test_the_line_stops_the_gradient_to_the_endpoint():
    """As the official decoder detaches the endpoint it feeds to get_trajectory, the line's
    endpoint is detached: the head gets no gradient from the 29 intermediate points."""
    batch, variables = _setup()

    def inner_points(params, cfg):
        out = ADAPT(cfg).apply({"params": params}, batch)
        return jnp.sum(out.trajectories[..., :-1, :] ** 2)

    g = jax.grad(inner_points)(variables["params"], LINE)
    head = g["trajectory_decoder"]["endpoint_predictor"]
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(head))
    traj = g["trajectory_decoder"]["get_trajectory"]
    assert any(float(jnp.abs(x).max()) > 0.0 for x in jax.tree.leaves(traj))
