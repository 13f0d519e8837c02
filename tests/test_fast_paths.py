"""The speed-ups compute the same function: the hand-written LayerNorm VJP, the hashed
dropout mask, and the packed subgraphs (real vectors only) against the dense layout."""
import warnings

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax.loss import adapt_loss
from adapt_jax.model import ADAPT, ModelConfig, PackBudget
from adapt_jax.model.adapt import PackedStep
from adapt_jax.model.dropout import Dropout, dropout, hash_bits
from adapt_jax.model.mlp import LayerNorm
from adapt_jax.model.subgraph import PolylineSubgraph, pack_budget, round_up_budget
from scenes import random_batch, synthetic_scene_dicts


# ------------------------------------------------------------------ LayerNorm


@pytest.mark.parametrize("shape", [(7, 128), (3, 5, 4, 64), (133,)])
def test_layer_norm_matches_flax_values_and_gradients(shape):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(3.0, 2.0, size=shape), jnp.float32)
    dy = jnp.asarray(rng.normal(size=shape), jnp.float32)
    ref = nn.LayerNorm(epsilon=1e-5, use_fast_variance=False)
    ours = LayerNorm()
    params = {"params": {"scale": jnp.asarray(rng.normal(1, 0.3, shape[-1]), jnp.float32),
                         "bias": jnp.asarray(rng.normal(0, 0.3, shape[-1]), jnp.float32)}}
    assert jax.tree.structure(ours.init(jax.random.PRNGKey(0), x)) == jax.tree.structure(params)

    def loss(mod):
        return lambda p, x: jnp.sum(mod.apply(p, x) * dy)

    np.testing.assert_allclose(ours.apply(params, x), ref.apply(params, x), rtol=0, atol=2e-6)
    (gp_ours, gx_ours), (gp_ref, gx_ref) = (jax.grad(loss(m), argnums=(0, 1))(params, x) for m in (ours, ref))
    np.testing.assert_allclose(gx_ours, gx_ref, rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(gx_ref))))
    for k in ("scale", "bias"):
        g = gp_ref["params"][k]
        np.testing.assert_allclose(gp_ours["params"][k], g, rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(g))))


# ------------------------------------------------------------------ dropout


def test_hashed_dropout_rate_scale_and_determinism():
    x = jnp.ones((1000, 1000), jnp.float32)
    key = jax.random.PRNGKey(3)
    y = jax.jit(lambda x, k: dropout(x, 0.1, k))(x, key)
    kept = np.asarray(y != 0)
    rate = 1 - kept.mean()
    assert abs(rate - 0.1) < 5 * np.sqrt(0.09 / kept.size)  # 5 sigma
    np.testing.assert_allclose(np.asarray(y)[kept], 1 / 0.9, rtol=1e-6)
    np.testing.assert_array_equal(y, dropout(x, 0.1, key))  # a function of the key (eager == jit)
    assert dropout(x, 0.0, key) is x


def test_hashed_dropout_masks_are_independent_across_keys_and_neighbours():
    n = 1 << 20
    a = np.asarray(hash_bits(jax.random.PRNGKey(0), (n,)))
    b = np.asarray(hash_bits(jax.random.PRNGKey(1), (n,)))
    c = np.asarray(hash_bits(jax.random.fold_in(jax.random.PRNGKey(0), 1), (n,)))
    thr = np.uint32(round(0.1 * 2**32))
    da, db, dc = a < thr, b < thr, c < thr
    sigma = np.sqrt(0.01 * 0.99 / n)
    for u, v in ((da, db), (da, dc), (da[:-1], da[1:]), (da[:-1024], da[1024:])):
        assert abs((u & v).mean() - 0.01) < 6 * sigma  # P(both dropped) = 0.1 * 0.1
    # every bit is balanced (a stuck or biased bit would show here)
    bits = (a[:, None] >> np.arange(32, dtype=np.uint32)) & 1
    assert np.all(np.abs(bits.mean(0) - 0.5) < 6 * np.sqrt(0.25 / n))


def test_dropout_module_needs_the_rng_only_when_active():
    x = jnp.ones((4, 8))
    mod = Dropout(0.5)
    assert mod.apply({}, x, True) is x
    y = mod.apply({}, x, False, rngs={"dropout": jax.random.PRNGKey(0)})
    assert 0 < int(jnp.sum(y == 0)) < x.size


# ------------------------------------------------------------------ packed subgraphs


def test_round_up_budget_and_pack_budget():
    assert [round_up_budget(n) for n in (1, 64, 65, 100, 1000, 1025, 10000)] == [64, 64, 72, 104, 1024, 1152, 10240]
    sizes = set()
    for n in range(1, 5000, 7):
        r = round_up_budget(n)
        sizes.add(r)
        assert r >= n and (r <= 1.125 * n or r == 64)
    assert len(sizes) == 51  # 8 per octave from 64 to 4095 (64, 72, ..., 3840), then 4096, 4608, 5120
    mask = np.zeros((4, 30, 5), bool)  # 66 real vectors: 65 in scenes 0-1, 1 in scenes 2-3
    mask[0, 0, :5] = True
    mask[1, :, :2] = True
    mask[3, 2, :1] = True
    assert pack_budget(mask, 1) == (1, 72) and pack_budget(mask, 2) == (2, 72)
    assert pack_budget(np.ones((2, 3, 5), bool), 1) == (1, 30)  # never above the dense size
    with pytest.raises(ValueError, match="divisible"):
        pack_budget(mask, 3)


def test_packed_subgraph_equals_dense_and_rejects_a_short_budget():
    rng = np.random.default_rng(1)
    B, P, V, F = 4, 6, 5, 128
    mask = rng.random((B, P, V)) < 0.5
    mask[0] = False  # a scene without polylines
    mask[1, 2] = False  # an empty polyline slot
    x = np.where(mask[..., None], rng.normal(size=(B, P, V, F)), 0).astype(np.float32)
    sub = PolylineSubgraph(hidden=32, depth=3)
    params = sub.init(jax.random.PRNGKey(0), x, mask)
    dense = sub.apply(params, x, mask)
    for groups in (1, 2, 4):
        pk = pack_budget(mask, groups)
        packed = jax.jit(lambda p, x, m: sub.apply(p, x, m, pk))(params, x, mask)
        np.testing.assert_allclose(packed, dense, rtol=0, atol=1e-6)
    assert np.all(np.asarray(dense)[0] == 0) and np.all(np.asarray(dense)[1, 2] == 0)
    with pytest.raises(ValueError, match="below the real vector count"):
        sub.apply(params, x, mask, (1, int(mask.sum()) - 1))


@pytest.mark.parametrize("head", ["adaptive", "static"])
def test_packed_model_equals_dense_forward_and_gradients(head):
    batch = random_batch(np.random.default_rng(2), [(7, 12), (1, 0), (4, 9), (6, 3)], pad=(2, 1, 3, 1), Va=6, Vl=5)
    model = ADAPT(ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2, head=head, dropout=0.0))
    variables = model.init(jax.random.PRNGKey(0), batch)

    def loss(params, pack):
        out = model.apply({**variables, "params": params}, batch, pack=pack)
        return adapt_loss(out, batch, head == "adaptive")[0], out

    f = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)
    (l_d, out_d), g_d = f(variables["params"], None)
    for groups in (1, 2):
        (l_p, out_p), g_p = f(variables["params"], PackBudget.of(batch, groups))
        np.testing.assert_allclose(out_p.trajectories, out_d.trajectories, rtol=0,
                                   atol=1e-5 * float(jnp.max(jnp.abs(out_d.trajectories))))
        np.testing.assert_allclose(out_p.logits, out_d.logits, rtol=0, atol=1e-5 * float(jnp.max(jnp.abs(out_d.logits))))
        np.testing.assert_allclose(l_p, l_d, rtol=1e-5)
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(g_d)[0], jax.tree.leaves(g_p)):
            if "get_prob" in jax.tree_util.keystr(path) and "layer2" in jax.tree_util.keystr(path) \
                    and "bias" in jax.tree_util.keystr(path):
                continue  # its exact gradient is 0 (softmax shift invariance): rounding noise only
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-4 * float(jnp.max(jnp.abs(a))) + 1e-12,
                                       err_msg=jax.tree_util.keystr(path))


def test_packed_step_computes_its_budget_from_the_batch():
    batch = random_batch(np.random.default_rng(3), [(3, 5), (2, 4)], Va=4, Vl=3)
    seen = []
    step = PackedStep(lambda b, pack: seen.append(pack) or 0, groups=2)
    step(batch)
    step(batch, pack=None)
    assert seen == [PackBudget.of(batch, 2), None]
    assert PackedStep(lambda b, pack: pack, enabled=False)(batch) is None


def test_packed_step_without_a_plan_packs_each_batch_by_its_own_need():
    big = random_batch(np.random.default_rng(4), [(6, 9), (5, 8)], Va=9, Vl=9)
    small = random_batch(np.random.default_rng(5), [(1, 1), (1, 1)], pad=(5, 0, 8, 0), Va=9, Vl=9)
    assert small.shape == big.shape and PackBudget.of(small) != PackBudget.of(big)
    step = PackedStep(lambda b, pack: pack)
    assert step(big) == PackBudget.of(big) and step(small) == PackBudget.of(small)  # no state between calls
    rows = PackBudget.of(big, rows=True)
    assert rows[:2] == PackBudget.of(big)[:2] and rows.agent_rows[0] == 1
    assert rows.agent_rows[1] >= 11 and rows.lane_rows[1] >= 17  # the batch's real agents and lanes
    assert PackBudget.of(big, 2, rows=True).per_device().lane_rows == (1, PackBudget.of(big, 2, rows=True).lane_rows[1])
    assert PackedStep(lambda b, pack: pack, rows=True)(big) == rows


def _vectorized_scenes(n: int, seed: int = 0):
    from adapt_jax import data

    return [data.vectorize(s, frame="scene") for s in data.load("synthetic", num_scenes=n, seed=seed)]


@pytest.mark.parametrize("groups, microbatches, rows", [(2, 2, True), (1, 1, False)])
def test_pack_plan_gives_each_batch_shape_one_budget_that_holds_its_batches(groups, microbatches, rows):
    # the training pipeline's batches over 3 epochs (balanced when there are several groups):
    # every batch of a shape gets that shape's budget, which holds its real counts and is at
    # most the padded group and the most that any group of k scenes can hold
    from adapt_jax.data import BucketSpec, PrefetchIterator
    from adapt_jax.data.batching import scene_counts
    from adapt_jax.input_pipeline import PackPlan

    ds = _vectorized_scenes(60)
    spec, B = BucketSpec(), 8
    step = PackedStep(lambda b, pack: pack, groups=groups, microbatches=microbatches, rows=rows)
    balance = step.slot_groups(B)
    plan = PackPlan.of(ds, spec, step, B, balanced=balance is not None)
    planned = step.with_plan(plan)
    k = B // (groups * microbatches)  # scenes per group; the most any group can hold:
    worst = -np.sort(-np.stack([scene_counts(vs) for vs in ds]), axis=0)[:k].sum(axis=0)
    seen: dict = {}
    with PrefetchIterator(ds, B, spec, seed=1, drop_last=True, epochs=3, balance=balance) as it:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no batch above its budget
            for batch in it:
                got, need = planned(batch), PackBudget.of(batch, groups, microbatches, rows, rounded=False)
                shape = batch.shape
                key = (shape["A"], shape["Va"], shape["L"], shape["Vl"])
                assert seen.setdefault(key, got) == got
                got, need = [g for g in got if g is not None], [n for n in need if n is not None]
                assert all(n[1] <= g[1] for n, g in zip(need, got)) and len(got) == (4 if rows else 2)
                dense = np.array([shape["A"] * shape["Va"], shape["L"] * shape["Vl"], shape["A"], shape["L"]])
                n = np.array([g[1] for g in got])
                assert np.all(n <= np.minimum(dense * k, worst)[:len(n)])
                assert all(g[0] == groups for g in got)
    assert seen
    assert PackPlan.of(ds, spec, PackedStep(lambda b, pack: pack, enabled=False), B) is None


def test_a_batch_above_its_planned_budget_runs_with_its_own_need_and_warns_once():
    import dataclasses

    from adapt_jax.data import BucketSpec, collate
    from adapt_jax.input_pipeline import PackPlan

    ds = _vectorized_scenes(20, seed=3)
    step = PackedStep(lambda b, pack: pack)
    plan = dataclasses.replace(PackPlan.of(ds, BucketSpec(), step, 4), margin=-3.0)  # budgets below the mean
    batch = collate(sorted(ds, key=lambda vs: -int(vs.agent_vector_mask.sum()))[:4], BucketSpec())
    need = PackBudget.of(batch)
    with pytest.warns(UserWarning, match="above the pack budgets .* planned from the dataset"):
        got = step.with_plan(plan)(batch)
    shape = batch.shape
    assert got == need.merge(plan.planned((shape["A"], shape["Va"], shape["L"], shape["Vl"])))
    assert got[0][1] == need[0][1] or got[1][1] == need[1][1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert step.with_plan(plan)(batch) == got  # warned once


def _loss_and_grads(model, variables, batch, pack):
    """((multi-agent loss, outputs), its gradient in the params) of `model` on `batch`."""
    def f(params):
        out = model.apply({**variables, "params": params}, batch, pack=pack)
        return adapt_loss(out, batch, True)[0], out
    return jax.jit(jax.value_and_grad(f, has_aux=True))(variables["params"])


def test_a_narrow_batch_gives_the_wide_batchs_outputs_and_gradients():
    # Batch.narrowed / official.collate(narrow=True): only the official columns, the same
    # function for a model with input_columns="official" (packed: loss and gradients; dense
    # and packed: the outputs)
    from adapt_jax.interop import official

    scenes = synthetic_scene_dicts(3, seed=5)
    wide = official.collate(scenes)
    narrow = official.collate(scenes, narrow=True)
    assert narrow.narrow and not wide.narrow
    assert narrow.agent_vectors.shape[-1] == 10 and narrow.lane_vectors.shape[-1] == 18
    for key in wide.keys():
        np.testing.assert_array_equal(getattr(narrow, key), getattr(wide.narrowed(), key), err_msg=key)
    narrow.validate()
    small = dict(hidden=32, num_heads=4, depth=1, subgraph_depth=2, head="adaptive", dropout=0.0)
    model = ADAPT(ModelConfig(**small, input_columns="official"))
    variables = model.init(jax.random.PRNGKey(0), wide)
    assert jax.tree.structure(model.init(jax.random.PRNGKey(0), narrow)) == jax.tree.structure(variables)

    pack = PackBudget.of(wide, 1)
    (l0, out0), g0 = _loss_and_grads(model, variables, wide, pack)
    (l1, out1), g1 = _loss_and_grads(model, variables, narrow, pack)
    np.testing.assert_allclose(l1, l0, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-5 * float(jnp.max(jnp.abs(a))) + 1e-12)
    dense = [jax.jit(lambda b: model.apply(variables, b).trajectories)(b) for b in (wide, narrow)]
    for got, want in ((out1.trajectories, out0.trajectories), (dense[1], dense[0])):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * float(jnp.max(jnp.abs(want))))
    with pytest.raises(ValueError, match="input_columns='official'"):
        ADAPT(ModelConfig(**small)).init(jax.random.PRNGKey(0), narrow)
    with pytest.raises(ValueError, match="128 or narrow"):
        wide.replace(agent_vectors=wide.agent_vectors[..., :64], lane_vectors=wide.lane_vectors[..., :64]).validate()


def test_official_input_columns_read_only_the_filled_columns_and_compute_the_same_function():
    from adapt_jax.batch import OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
    from adapt_jax.interop import official

    batch = official.collate(synthetic_scene_dicts(4, seed=4))
    for vectors, (lo, hi) in ((batch.agent_vectors, OFFICIAL_AGENT_COLUMNS), (batch.lane_vectors, OFFICIAL_LANE_COLUMNS)):
        v = np.asarray(vectors)
        assert not np.any(v[..., :lo]) and not np.any(v[..., hi:])  # the layout leaves them 0
    small = dict(hidden=32, num_heads=4, depth=1, subgraph_depth=2, head="adaptive", dropout=0.0)
    full, sliced = (ADAPT(ModelConfig(**small, input_columns=c)) for c in ("all", "official"))
    variables = full.init(jax.random.PRNGKey(0), batch)
    assert jax.tree.structure(sliced.init(jax.random.PRNGKey(0), batch)) == jax.tree.structure(variables)

    (l0, out0), g0 = _loss_and_grads(full, variables, batch, PackBudget.of(batch, 2))  # packed: loss and gradients
    (l1, out1), g1 = _loss_and_grads(sliced, variables, batch, PackBudget.of(batch, 2))
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(g0)[0], jax.tree.leaves(g1)):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-4 * float(jnp.max(jnp.abs(a))) + 1e-12,
                                   err_msg=jax.tree_util.keystr(path))
    dense = [m.apply(variables, batch).trajectories for m in (full, sliced)]  # dense: the outputs
    for got, want in ((out1.trajectories, out0.trajectories), (dense[1], dense[0])):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * float(jnp.max(jnp.abs(want))))
    # the contract: a value in a column the layout leaves 0 is ignored by "official" only
    odd = batch.replace(lane_vectors=np.asarray(batch.lane_vectors).copy())
    odd.lane_vectors[..., 50] = 1.0
    a, b = (m.apply(variables, odd).trajectories for m in (full, sliced))
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3
    np.testing.assert_allclose(b, dense[1], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="input_columns"):
        ModelConfig(input_columns="some").validate()
