"""The C++ kernels (adapt_jax.kernels, `model.cpu_kernels`) compute the flax code's functions:
LayerNorm, the attention core with its hashed dropout, the subgraph's segment max and the
whole model, values and gradients; and the fused inference passes (polyline subgraph,
interaction, trajectory decoder, adapt_jax.inference, also on narrow batches), values.
Tolerances: float32 rounding of different summation orders (the kernels sum rows in SIMD
lanes), 1e-5 of each tensor's scale; the model's loss 1e-5 relative and its gradients 1e-4
of the largest, as the torch parity tests."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax import kernels
from adapt_jax.loss import adapt_loss
from adapt_jax.model import ADAPT, ModelConfig, PackBudget
from adapt_jax.model.attention import MultiHeadAttention
from adapt_jax.model.ops import layer_norm_fn
from scenes import random_batch, synthetic_scene_dicts

pytestmark = pytest.mark.usefixtures("cpu_kernels")

SMALL = ModelConfig(hidden=32, num_heads=2, depth=1, subgraph_depth=2, head="adaptive")


def _close(got, want, rel=1e-5):
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        g, w = np.asarray(g), np.asarray(w)
        assert g.shape == w.shape
        assert np.abs(g - w).max() <= rel * max(np.abs(w).max(), 1e-6), (np.abs(g - w).max(), np.abs(w).max())


@pytest.mark.parametrize("shape", [(8, 200, 128), (3000, 64), (5, 7, 133), (1, 12)])
def test_layer_norm_kernel_matches_the_model_layer_norm(shape):
    rng = np.random.default_rng(0)
    x, dy = (jnp.asarray(3.0 * rng.standard_normal(shape) + 1.0, jnp.float32) for _ in range(2))
    scale, bias = (jnp.asarray(rng.standard_normal(shape[-1]), jnp.float32) for _ in range(2))
    y, vjp = jax.vjp(kernels.layer_norm, x, scale, bias)
    y0, vjp0 = jax.vjp(layer_norm_fn, x, scale, bias)
    _close((y, *vjp(dy)), (y0, *vjp0(dy)))
    _close(jax.jit(kernels.layer_norm)(x, scale, bias), y0)


@pytest.mark.parametrize("shape", [(8, 200, 128), (5, 7, 133), (1, 12)])
def test_layer_norm_relu_kernel_matches_relu_of_the_model_layer_norm(shape):
    rng = np.random.default_rng(1)
    x, dy = (jnp.asarray(3.0 * rng.standard_normal(shape) + 1.0, jnp.float32) for _ in range(2))
    scale, bias = (jnp.asarray(rng.standard_normal(shape[-1]), jnp.float32) for _ in range(2))

    def want(x, scale, bias):
        return jax.nn.relu(layer_norm_fn(x, scale, bias))

    y, vjp = jax.vjp(kernels.layer_norm_relu, x, scale, bias)
    y0, vjp0 = jax.vjp(want, x, scale, bias)
    assert 0.2 < float(jnp.mean(y0 > 0)) < 0.8  # both sides of the ReLU are tested
    _close((y, *vjp(dy)), (y0, *vjp0(dy)))
    np.testing.assert_array_equal(np.asarray(y) > 0, np.asarray(y0) > 0)
    _close(jax.jit(kernels.layer_norm_relu)(x, scale, bias), y0)


@pytest.mark.parametrize("x_shape, out", [((1280, 128), 128), ((7, 5), 3), ((3, 40, 133), 1596), ((2, 9, 64), 17)])
def test_matmul_kernel_weight_gradient_matches_xla(x_shape, out):
    # column counts off the kernel's 64-wide blocks and row counts off its 4-row blocks
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal(x_shape), jnp.float32)
    w = jnp.asarray(rng.standard_normal((x_shape[-1], out)), jnp.float32)
    g = jnp.asarray(rng.standard_normal((*x_shape[:-1], out)), jnp.float32)
    y, vjp = jax.vjp(kernels.matmul, x, w)
    y0, vjp0 = jax.vjp(jnp.matmul, x, w)
    _close((y, *vjp(g)), (y0, *vjp0(g)))
    x2, g2 = (np.asarray(a, np.float64).reshape(-1, a.shape[-1]) for a in (x, g))
    want = x2.T @ g2
    _close(jax.jit(lambda x, g: jax.vjp(kernels.matmul, x, w)[1](g)[1])(x, g), want)


@pytest.mark.parametrize("deterministic", [True, False])
def test_attention_kernel_matches_flax_attention_with_the_same_dropout(deterministic):
    # leading dims (2, 3); 10 queries (not a multiple of the kernel's 4-row tile), 37 keys
    # (not a multiple of 16); a query row with no real key and a scene with none at all
    rng = np.random.default_rng(1)
    q_in = jnp.asarray(rng.standard_normal((2, 3, 10, 32)), jnp.float32)
    kv_in = jnp.asarray(rng.standard_normal((2, 3, 37, 32)), jnp.float32)
    mask = rng.random((2, 3, 10, 37)) < 0.6
    mask[0, 1, 4] = False
    mask[1, 2] = False
    mask = jnp.asarray(mask)
    flax_attn = MultiHeadAttention(32, 2, dropout=0.3)
    cpp_attn = MultiHeadAttention(32, 2, dropout=0.3, kernel=True)
    variables = flax_attn.init(jax.random.PRNGKey(0), q_in, kv_in, mask)
    rngs = {"dropout": jax.random.PRNGKey(5)}

    def value_and_grads(module):
        def loss(params, q_in, kv_in):
            out = module.apply({**variables, "params": params}, q_in, kv_in, mask, deterministic, rngs=rngs)
            return (out * jnp.linspace(-1.0, 1.0, out.size).reshape(out.shape)).sum(), out

        (_, out), grads = jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True)(
            variables["params"], q_in, kv_in)
        return out, grads

    out, grads = jax.jit(lambda: value_and_grads(cpp_attn))()
    out0, grads0 = jax.jit(lambda: value_and_grads(flax_attn))()
    assert float(jnp.abs(out0).max()) > 0.1
    _close(out, out0)
    _close(grads, grads0)
    assert float(jnp.abs(out[1, 2]).max()) == 0.0  # no real key: no context, as the flax code
    if not deterministic:  # the dropout did something, the same in both
        out_eval = cpp_attn.apply(variables, q_in, kv_in, mask, True)
        assert float(jnp.abs(out_eval - out).max()) > 1e-3


@pytest.mark.parametrize("packed", [None, 1, 2], ids=["padded", "rows-1-group", "rows-2-groups"])
def test_model_with_cpu_kernels_computes_the_same_function(packed):
    # packed: the interaction and decoder on the real rows (PackBudget row budgets of 1 or 2
    # groups); a scene without lanes among them
    batch = random_batch(np.random.default_rng(2), [(5, 12), (3, 20), (4, 0), (1, 7)], pad=(2, 1, 3, 1))
    plain, cpp = ADAPT(SMALL), ADAPT(dataclasses.replace(SMALL, cpu_kernels=True))
    variables = jax.jit(plain.init)(jax.random.PRNGKey(0), batch)
    rngs = {"dropout": jax.random.PRNGKey(3)}
    pack = packed and PackBudget.of(batch, packed, rows=True)
    pack0 = packed and PackBudget.of(batch, packed)

    def value_and_grad(model, pack):
        def loss(params):
            out = model.apply({"params": params}, batch, deterministic=False, rngs=rngs, pack=pack)
            return adapt_loss(out, batch, True)[0]

        return jax.jit(jax.value_and_grad(loss))(variables["params"])

    (l1, g1), (l0, g0) = value_and_grad(cpp, pack), value_and_grad(plain, pack0)
    assert abs(float(l1) - float(l0)) <= 1e-5 * abs(float(l0))
    scale = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(g0))
    assert max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0))) <= 1e-4 * scale
    t1 = jax.jit(lambda v: cpp.apply(v, batch, pack=pack).trajectories)(variables)
    t0 = jax.jit(lambda v: plain.apply(v, batch, pack=pack0).trajectories)(variables)
    mask = np.asarray(batch.agent_mask)
    assert np.abs(np.asarray(t1) - np.asarray(t0))[mask].max() <= 1e-4


@pytest.mark.parametrize("deterministic, Q, K", [(True, 9, 6), (False, 9, 6), (False, 30, 40)])
def test_packed_attention_kernel_matches_the_padded_one(deterministic, Q, K):
    # 2 groups of 3 scenes (one without keys, one without queries), unused budget rows at the
    # end: the packed call gives the real rows the padded call's values, dropout and gradients
    # (the backward pass reads the forward's kept dropout decisions: 1 or 3 words per row)
    rng = np.random.default_rng(4)
    G, S, H = 2, 3, 2
    q_real = rng.random((G, S, Q)) < 0.6
    k_real = rng.random((G, S, K)) < 0.7
    k_real[0, 1] = False
    q_real[1, 2] = False
    q, k, v = (jnp.asarray(rng.standard_normal((G * S, n, H, 16)), jnp.float32) for n in (Q, K, K))
    g = jnp.asarray(rng.standard_normal((G * S, Q, H, 16)), jnp.float32)
    mask = jnp.asarray(q_real.reshape(G * S, Q)[:, :, None] & k_real.reshape(G * S, K)[:, None, :])
    seeds = jnp.asarray([7, 11], jnp.uint32)
    train = not deterministic

    def pack(real, n):  # -> gather index (G, n), scene ids and slots, like model/interaction.py
        flat = real.reshape(G, -1)
        idx = np.stack([np.concatenate([np.nonzero(f)[0], np.full(n - f.sum(), flat.shape[1])]) for f in flat])
        return idx, (idx // real.shape[-1]).astype(np.int32), (idx % real.shape[-1]).astype(np.int32)

    nq, nk = int(q_real.reshape(G, -1).sum(1).max()) + 2, int(k_real.reshape(G, -1).sum(1).max()) + 1
    (qi, q_scene, q_slot), (ki, k_scene, k_slot) = pack(q_real, nq), pack(k_real, nk)

    def take(x, idx):  # (G·S, N, H, 16) -> (G, n, H, 16), unused rows from the last slot
        x = x.reshape(G, -1, H, 16)
        return jnp.take_along_axis(x, jnp.asarray(idx)[..., None, None], axis=1, mode="clip")

    def padded(q, k, v):
        return kernels.attention_core(q, k, v, mask, seeds, 0.3, train)

    def packed(q, k, v):
        return kernels.ragged_attention_core(take(q, qi), take(k, ki), take(v, ki), q_scene, k_scene, q_slot,
                                             k_slot, seeds, S, Q, K, 0.3, train)

    out0, vjp0 = jax.vjp(padded, q, k, v)
    out1, vjp1 = jax.vjp(packed, q, k, v)
    real = q_real.reshape(G, -1)
    for grp in range(G):
        rows = np.nonzero(real[grp])[0]
        want = np.asarray(out0).reshape(G, -1, H, 16)[grp, rows]
        np.testing.assert_array_equal(np.asarray(out1)[grp, :len(rows)], want)
        assert float(jnp.abs(out1[grp, len(rows):]).max()) == 0.0  # unused rows: no keys
    # the padded call's cotangent on the real rows only, the packed one's on the same rows
    g_real = jnp.where(jnp.asarray(q_real.reshape(G * S, Q))[:, :, None, None], g, 0.0)
    g_packed = take(g_real, qi) * (jnp.asarray(qi) < real.shape[1])[..., None, None]
    _close(vjp1(g_packed), vjp0(g_real))


@pytest.mark.parametrize("D", [64, 16])
def test_segment_max_kernel_matches_jax_segment_max_with_its_ties(D):
    # sorted segments as the packed subgraph has them (empty ones, unused rows in the last),
    # values on a coarse grid so that many rows tie for a segment's max: the gradient splits
    # among them as JAX's does
    rng = np.random.default_rng(6)
    G, n, S = 2, 300, 40
    seg = np.sort(rng.integers(0, S, (G, n)), axis=1).astype(np.int32)
    seg[:, -20:] = S
    seg[1, seg[1] == 3] = 4  # segment 3 of group 1 empty
    h = jnp.asarray(np.round(4 * rng.standard_normal((G, n, D))) / 4, jnp.float32)
    g = jnp.asarray(rng.standard_normal((G, S + 1, D)), jnp.float32)

    def want(h):
        return jax.vmap(lambda h, s: jax.ops.segment_max(h, s, num_segments=S + 1, indices_are_sorted=True))(h, seg)

    y0, vjp0 = jax.vjp(want, h)
    y, vjp = jax.vjp(lambda h: kernels.segment_max(h, jnp.asarray(seg), S + 1), h)
    out = np.asarray(y0)
    ties = (np.asarray(h) == np.take_along_axis(out, seg[..., None], axis=1)).reshape(G, n, D)
    assert (np.stack([np.bincount(s, minlength=S + 1) for s in seg]) > 0).sum() < G * (S + 1)  # an empty one
    assert ties.sum() > G * S * D  # more maxima than segments and columns: ties
    np.testing.assert_array_equal(np.asarray(y), out)
    np.testing.assert_array_equal(np.asarray(vjp(g)[0]), np.asarray(vjp0(g)[0]))
    np.testing.assert_array_equal(np.asarray(jax.jit(kernels.segment_max, static_argnums=2)(h, jnp.asarray(seg), S + 1)),
                                  out)
    bad = h.at[0, 0, 0].set(jnp.nan).at[0, 1, 1].set(jnp.nan)  # a NaN first or later in its segment stays
    np.testing.assert_array_equal(np.asarray(kernels.segment_max(bad, jnp.asarray(seg), S + 1)), np.asarray(want(bad)))


# --------------------------------------------------------------------------- fused inference


def _perturbed(params, rng):
    """Init parameters plus noise, so that LayerNorm scales and biases are not 1 and 0."""
    return jax.tree.map(lambda a: a + 0.1 * jnp.asarray(rng.standard_normal(a.shape), jnp.float32), params)


def _real_slots(rng, counts, pad: int) -> jnp.ndarray:
    """(B,) real slots per scene -> (B, pad) bool with the real ones at random slots (holes)."""
    mask = np.zeros((len(counts), pad), bool)
    for b, c in enumerate(counts):
        mask[b, rng.choice(pad, c, replace=False)] = True
    return jnp.asarray(mask)


# Real (agents, lanes) per padded scene, all packed by the call into one group of rows: a
# scene without lanes, one without agents. "few": runs off the 4-row tiles and the 16-key
# steps; "many": runs of a scene long enough for the 16-query path and chunks of up to 128
# rows (kChunkRows) that end inside a scene.
INTERACTION_LAYOUTS = {"few": ([9, 20, 7, 15, 0, 12], [8, 0, 11, 5, 9, 4]),
                       "many": ([150, 9, 140, 0, 300, 17], [37, 3, 150, 5, 0, 64])}


@pytest.mark.parametrize("hidden, heads, layout, depth", [(128, 8, "few", 1), (32, 2, "few", 1), (128, 8, "many", 1),
                                                          (128, 8, "few", 3)])
def test_fused_interaction_matches_the_flax_module(hidden, heads, layout, depth):
    # kernels.interaction_padded (the whole schedule in one call, which packs the real rows of
    # the padded scenes itself) against the flax module in XLA on the padded rows; padded
    # slots come out 0
    from adapt_jax.model.interaction import ORDER, InteractionModule

    rng = np.random.default_rng(9)
    na, nl = INTERACTION_LAYOUTS[layout]
    amask, lmask = _real_slots(rng, na, max(na) + 3), _real_slots(rng, nl, max(nl) + 2)
    agents, lanes = (jnp.asarray(rng.standard_normal((*m.shape, hidden)), jnp.float32) for m in (amask, lmask))
    module = InteractionModule(hidden, heads, depth, 0.1)
    params = _perturbed(module.init(jax.random.PRNGKey(0), agents, lanes, amask, lmask, True)["params"], rng)
    want = jax.jit(lambda p: module.apply({"params": p}, agents, lanes, amask, lmask, True))(params)
    blocks = [params[f"{kind}_{layer}"] for layer in range(depth) for kind in ORDER]
    call = jax.jit(kernels.interaction_padded)
    text = call.lower(blocks, agents, lanes, amask, lmask).as_text()
    assert text.count("AdaptInteractionPaddedInfer") == 1 and "gather" not in text
    got = call(blocks, agents, lanes, amask, lmask)
    for g, w, m in zip(got, want, (amask, lmask)):
        m = np.asarray(m)
        assert float(np.abs(np.asarray(w)[m]).max()) > 0.5
        _close(np.asarray(g)[m], np.asarray(w)[m])
        assert not np.any(np.asarray(g)[~m])
        np.testing.assert_array_equal(np.isfinite(np.asarray(g)), True)


@pytest.mark.parametrize("hidden, columns", [(128, None), (128, (118, 128)), (32, (0, 10))])
def test_fused_subgraph_matches_the_flax_subgraph(hidden, columns):
    # kernels.polyline_subgraph on 2 groups of 2 scenes of 30 polylines (some without vectors)
    # of up to 9 vectors: chunks of whole polylines across the kernel's 48-row target
    from adapt_jax.model.subgraph import PolylineSubgraph, held_columns, pack_budget

    rng = np.random.default_rng(7)
    B, P, V, F = 4, 30, 9, 128
    mask = np.arange(V) < rng.integers(0, V + 1, (B, P))[..., None]
    vectors = rng.standard_normal((B, P, V, F)).astype(np.float32)
    if columns is not None:
        keep = np.zeros(F, bool)
        keep[columns[0]:columns[1]] = True
        vectors *= keep
    vectors, mask = jnp.asarray(vectors * mask[..., None]), jnp.asarray(mask)
    module = PolylineSubgraph(hidden, 3, kernels=True)
    pack = pack_budget(np.asarray(mask), groups=2)
    params = _perturbed(module.init(jax.random.PRNGKey(1), vectors, mask, pack, columns)["params"], rng)
    want = jax.jit(lambda p: module.apply({"params": p}, vectors, mask, pack, columns))(params)
    held, row0 = held_columns(F, columns), columns[0] if columns else 0
    got = jax.jit(lambda p: kernels.polyline_subgraph(p, vectors.reshape(2, -1, V, F), mask.reshape(2, -1, V),
                                                      hidden, held, row0))(params).reshape(B, P, hidden)
    assert float(jnp.abs(want).max()) > 0.5
    _close(got, want)
    empty = ~np.asarray(mask).any(-1)
    assert empty.any() and float(jnp.abs(got[empty]).max()) == 0.0


@pytest.mark.parametrize("head, hidden", [("adaptive", 128), ("static", 128), ("adaptive", 32)])
def test_fused_decoder_matches_the_flax_decoder(head, hidden):
    # kernels.trajectory_decoder on 2 groups of 7 agent rows (off the kernel's 4-agent chunks),
    # 6 modes, 30 steps; the rows the mask leaves out come out 0
    from adapt_jax.model.decoder import TrajectoryDecoder

    rng = np.random.default_rng(8)
    agents = jnp.asarray(rng.standard_normal((2, 7, hidden)), jnp.float32)
    meta = jnp.asarray(rng.standard_normal((2, 7, 5)), jnp.float32)
    mask = jnp.asarray(rng.random((2, 7)) < 0.7)
    module = TrajectoryDecoder(head, 6, 30, True, True, kernels=True)
    params = _perturbed(module.init(jax.random.PRNGKey(2), agents, meta)["params"], rng)
    want = jax.jit(lambda p: module.apply({"params": p}, agents, meta, mask))(params)
    got = jax.jit(lambda p: kernels.trajectory_decoder(p, agents, meta, 6, 30, mask))(params)
    for g, w in zip(got, want):
        assert float(jnp.abs(w).max()) > 0.1
        _close(g, w)
        assert not np.any(np.asarray(g)[~np.asarray(mask)])


def test_fused_forward_gives_the_models_outputs():
    # adapt_jax.inference: with cpu_kernels, predict and eval run the three C++ stages and give
    # the model's outputs (the loss to 1e-5) on the real agents, 0 on padded ones
    from adapt_jax import inference

    batch = random_batch(np.random.default_rng(2), [(5, 12), (3, 20), (4, 0), (1, 7)], pad=(2, 1, 3, 1))
    plain, cpp = ADAPT(SMALL), ADAPT(dataclasses.replace(SMALL, cpu_kernels=True))
    variables = jax.jit(plain.init)(jax.random.PRNGKey(0), batch)
    assert inference.fused_unsupported(cpp.config) is None and not inference.uses_pack(cpp.config)
    assert inference.uses_pack(plain.config)
    run = jax.jit(lambda v, b: inference.forward(cpp, v, b))
    text = run.lower(variables, batch).as_text()
    assert all(t in text for t in ("AdaptSubgraphInfer", "AdaptInteractionPaddedInfer", "AdaptDecoderInfer"))
    out1 = run(variables, batch)
    out0 = jax.jit(lambda v: inference.forward(plain, v, batch, PackBudget.of(batch, 2)))(variables)
    l1, l0 = (float(adapt_loss(o, batch, True)[0]) for o in (out1, out0))
    assert abs(l1 - l0) <= 1e-5 * abs(l0)
    mask = np.asarray(batch.agent_mask)
    for a, b in zip(out1, out0):
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(a - b)[mask].max() <= 1e-4 * max(np.abs(b).max(), 1.0)
        assert not np.any(a[~mask])
    one = jax.tree.map(lambda x: x[1], batch)  # a scene without a batch axis: the same rows
    t = run(variables, one).trajectories
    assert t.shape == out1.trajectories.shape[1:]
    np.testing.assert_allclose(np.asarray(t)[mask[1]], np.asarray(out1.trajectories)[1][mask[1]], rtol=0, atol=1e-5)
    for cfg in (dataclasses.replace(cpp.config, interaction_order="sequential"),
                dataclasses.replace(cpp.config, refinement=False)):
        assert inference.uses_pack(cfg)  # the modules' path, with the kernels inside


def test_fused_forward_reads_a_narrow_batch_as_the_wide_one():
    # the fused subgraphs read a narrow batch's columns against the first layer's rows of the
    # official columns (row0), the whole forward equal to the wide batch's
    from adapt_jax import inference
    from adapt_jax.interop import official

    scenes = synthetic_scene_dicts(2, seed=6)
    wide, narrow = (official.collate(scenes, narrow=n) for n in (False, True))
    cfg = dataclasses.replace(SMALL, cpu_kernels=True, input_columns="official")
    params = jax.jit(ADAPT(cfg).init)(jax.random.PRNGKey(0), wide)["params"]
    run = jax.jit(lambda p, b: inference.fused_forward(cfg, p, b))
    assert run.lower(params, narrow).as_text().count("AdaptSubgraphInfer") == 2
    out0, out1 = run(params, wide), run(params, narrow)
    assert float(jnp.abs(out0.trajectories).max()) > 0.1
    np.testing.assert_array_equal(np.asarray(out1.trajectories), np.asarray(out0.trajectories))
    np.testing.assert_array_equal(np.asarray(out1.logits), np.asarray(out0.logits))
    with pytest.raises(ValueError, match="narrow batch"):
        inference.fused_forward(SMALL, params, narrow)


def test_loading_the_kernels_keeps_subnormal_floats():
    # a library linked with -ffast-math's crtfastmath would set flush-to-zero for the process
    assert kernels.status() is None
    tiny = np.float64(5e-324)
    assert tiny * np.float64(1.0) > 0.0 and np.float32(1e-45) * np.float32(1.0) > 0.0


def test_cpu_kernels_need_heads_of_16():
    with pytest.raises(ValueError, match="cpu_kernels needs heads of 16 features"):
        dataclasses.replace(SMALL, num_heads=4, cpu_kernels=True).validate()


def test_the_build_is_cached_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv("ADAPT_KERNEL_CACHE", str(tmp_path))
    cxx = kernels.shutil.which("g++")
    first = kernels._build(cxx, "layer_norm.cc", ())
    assert first.exists() and first.parent == tmp_path and first.name.startswith("layer_norm-")
    mtime = first.stat().st_mtime_ns
    assert kernels._build(cxx, "layer_norm.cc", ()) == first and first.stat().st_mtime_ns == mtime
    assert kernels._build(cxx, "layer_norm.cc", ("-DUNUSED",)) != first  # other flags, another file
    assert len(list(tmp_path.iterdir())) == 2  # no temporary file left behind


def test_calls_under_vmap_run_once_per_element():
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 64))
    scale, bias = jnp.linspace(0.5, 1.5, 64), jnp.linspace(-0.2, 0.2, 64)
    w = jax.random.normal(jax.random.PRNGKey(1), (64, 32))
    _close(jax.vmap(kernels.layer_norm, in_axes=(0, None, None))(x, scale, bias),
           jnp.stack([kernels.layer_norm(xi, scale, bias) for xi in x]))
    grad = jax.vmap(jax.grad(lambda x, w: jnp.sum(kernels.matmul(x, w) ** 2), argnums=1), in_axes=(0, None))
    _close(grad(x, w), jnp.stack([jax.grad(lambda w: jnp.sum((xi @ w) ** 2))(w) for xi in x]))


def test_they_turn_themselves_off_on_another_backend(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert kernels.status.__wrapped__() == "the C++ kernels run on the CPU backend only, not gpu"
