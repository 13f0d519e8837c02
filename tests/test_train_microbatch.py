"""Gradient accumulation over microbatches: the same loss, terms and gradient as the whole
batch (up to float32 rounding; scenes weighted by their scored agents), the packing budget
that holds every microbatch, the split/merge layout, the config check and the step of
`make_train_step`."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax import train as T
from adapt_jax.config import ConfigError, validate_config as validate
from adapt_jax.loss import adapt_loss, scored_mask
from adapt_jax.model import ADAPT, PackBudget
from adapt_jax.model.adapt import ModelConfig, PackedStep
from adapt_jax.model.subgraph import pack_budget
from scenes import random_batch
from test_train import _batches, tiny_config

SMALL = ModelConfig(hidden=16, num_heads=2, depth=1, subgraph_depth=1, dropout=0.0)
# agents/lanes per scene: different sizes, a scene with one agent, one without lanes
SIZES = [(5, 12), (1, 7), (3, 0), (6, 15), (2, 9), (4, 11), (6, 3), (3, 14)]


@pytest.fixture(scope="module")
def setup():
    """(model, params, batch, grads(batch, M) -> ((loss, terms), grads)): one jitted
    function per M, so that tests on batches of one shape share its compilation."""
    batch = random_batch(np.random.default_rng(3), SIZES)
    model = ADAPT(SMALL)
    params = jax.jit(model.init)(jax.random.PRNGKey(1), batch)["params"]
    fns = {}

    def grads(b, microbatches):
        pack = PackBudget.of(b, 1, microbatches)
        if (microbatches, pack) not in fns:
            def loss_fn(p, mb, rng):
                out = model.apply({"params": p}, mb, deterministic=True, pack=pack)
                loss, terms = adapt_loss(out, mb, True)
                return loss, (terms, scored_mask(mb, True).sum().astype(jnp.float32))

            fns[microbatches, pack] = jax.jit(lambda p, mb: T.accumulated_value_and_grad(
                loss_fn, p, mb, jax.random.PRNGKey(0), microbatches))
        return fns[microbatches, pack](params, b)

    return model, params, batch, grads


def test_microbatched_gradient_equals_the_whole_batch_gradient(setup):
    _, _, batch, grads = setup
    (l1, t1), g1 = grads(batch, 1)
    (lm, tm), gm = grads(batch, 4)
    assert float(l1) > 0
    np.testing.assert_allclose(float(lm), float(l1), rtol=1e-6)
    for k in t1:
        np.testing.assert_allclose(float(tm[k]), float(t1[k]), rtol=1e-6, err_msg=k)
    flat1 = jax.tree_util.tree_flatten_with_path(g1)[0]
    scale = max(float(jnp.max(jnp.abs(g))) for _, g in flat1)
    assert len(flat1) > 20 and scale > 0
    for (path, a), b in zip(flat1, jax.tree.leaves(gm)):
        # per leaf: 1e-5 of its own size, or of the largest gradient for leaves that are 0 in
        # exact arithmetic (the mode-score output bias: log_softmax is shift-invariant)
        tol = 1e-5 * max(float(jnp.max(jnp.abs(a))), 1e-3 * scale)
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=tol,
                                   err_msg=jax.tree_util.keystr(path))


def test_microbatches_weigh_scenes_by_their_scored_agents(setup):
    _, _, batch, grads = setup
    # microbatch 1 (scenes 1 and 5) without scored agents: the loss is the other three's
    # weighted mean, not a mean over four microbatches
    scored = np.array(batch.scored)
    scored[[1, 5]] = False
    (l_some, _), _ = grads(batch.replace(scored=scored), 4)
    (l_ref, _), _ = grads(batch.replace(scored=scored), 1)
    np.testing.assert_allclose(float(l_some), float(l_ref), rtol=1e-6)
    (loss, _), g = grads(batch.replace(scored=np.zeros_like(batch.scored)), 4)
    assert float(loss) == 0.0
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g))


def test_split_puts_scene_i_m_plus_j_in_microbatch_j_and_merge_inverts_it():
    x = np.arange(12 * 3).reshape(12, 3)
    parts = T.split_microbatches({"x": x}, 4)["x"]
    assert parts.shape == (4, 3, 3)
    for j in range(4):
        np.testing.assert_array_equal(parts[j], x[j::4])
    np.testing.assert_array_equal(T.merge_microbatches({"x": parts})["x"], x)
    take = jax.jit(T.microbatch, static_argnums=2)
    for j in range(4):  # the scan's traced-index accessor takes the same rows
        np.testing.assert_array_equal(take({"x": x}, jnp.int32(j), 4)["x"], x[j::4])


def test_pack_budget_holds_every_microbatch_of_every_group():
    rng = np.random.default_rng(0)
    mask = rng.random((16, 10, 9)) < rng.random((16, 1, 1))  # scenes of very different fill
    G, n = pack_budget(mask, groups=2, microbatches=4)
    assert G == 2
    for j in range(4):  # microbatch j, then its 2 device groups of 2 scenes
        mb = mask[j::4]
        for g in range(2):
            assert mb[2 * g:2 * g + 2].sum() <= n
    need = max(mask[j::4][2 * g:2 * g + 2].sum() for j in range(4) for g in range(2))
    assert n < 1.26 * max(need, 64)  # rounded up, not the dense size
    with pytest.raises(ValueError, match="not divisible into 3 microbatches"):
        pack_budget(mask, groups=2, microbatches=3)


def test_packed_step_sizes_its_budget_for_one_microbatch(setup):
    batch = setup[2]
    step = PackedStep(lambda *args: None, groups=1, microbatches=4)
    assert step.pack_for(batch) == PackBudget.of(batch, 1, 4) != PackBudget.of(batch)
    assert step.pack_for(batch).lanes[1] < PackBudget.of(batch).lanes[1]


def test_microbatch_size_must_divide_the_batch():
    cfg = tiny_config(batch_size=8, microbatch_size=3)
    with pytest.raises(ConfigError, match="microbatch_size must divide train.batch_size=8"):
        validate(cfg)
    validate(tiny_config(batch_size=8, microbatch_size=4))


def test_train_step_accumulates_over_the_configured_microbatches(monkeypatch):
    used = []
    real = T.accumulated_value_and_grad

    def spy(loss_fn, params, batch, rng, microbatches):
        used.append(microbatches)
        return real(loss_fn, params, batch, rng, microbatches)

    monkeypatch.setattr(T, "accumulated_value_and_grad", spy)
    cfg = tiny_config(batch_size=4, microbatch_size=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dropout=0.0))
    batch, = _batches(cfg, 1)
    mesh = T.make_mesh()
    steps = T.compiled_steps.__wrapped__(cfg.model, T._step_key(cfg.train), mesh)  # fresh, traced here
    assert steps.train_step.microbatches == 2
    state = T.init_state(steps.model, steps.tx, 0, mesh, steps.init)
    state, m = steps.train_step(state, T.batch_putter(mesh)(batch))
    m = jax.device_get(m)
    assert used == [2]  # traced once, with the configured 2 microbatches
    assert bool(m["finite"]) and int(state.step) == 1 and m["grad_norm"] > 0
    assert m["loss"] == pytest.approx(m["loss_reg"] + m["loss_cls"] + m["loss_end"], rel=1e-5)
