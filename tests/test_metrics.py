"""Tests for adapt_jax.metrics: hand examples, numpy vs JAX, av2 as a second opinion."""
from __future__ import annotations

import csv
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax import metrics as M

DATA_DIR = Path(
    os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data")
)


# ----------------------------------------------------------------------------- hand example


def _hand_case():
    """2 agents, 3 modes, 4 steps, errors chosen to be computed on paper.

    Agent 0: gt moves along x; per-step errors
      m0: 1, 1, 1, 1      ADE 1      FDE 1    p 0.5
      m1: 0, 0, 0, 3      ADE 0.75   FDE 3    p 0.3
      m2: 4, 4, 4, 0.5    ADE 3.125  FDE 0.5  p 0.2
    Agent 1: gt stays at the origin; per-step errors
      m0: 5, 5, 5, 5      ADE 5      FDE 5    p 0.4
      m1: 0, 0, 0, 3      ADE 0.75   FDE 3    p 0.2
      m2: 0, 0, 0, 2.5    ADE 0.625  FDE 2.5  p 0.4  (ties m0: m0 ranks first)
    """
    gt = np.zeros((2, 4, 2))
    gt[0, :, 0] = [0, 1, 2, 3]
    pred = np.repeat(gt[:, None], 3, axis=1).copy()
    pred[0, 0, :, 1] += 1.0  # (0, 1) offset everywhere
    pred[0, 1, 3] += [0.0, 3.0]
    pred[0, 2, :3, 1] += 4.0
    pred[0, 2, 3, 1] += 0.5
    pred[1, 0] += [3.0, 4.0]  # |(3, 4)| = 5
    pred[1, 1, 3] = [0.0, 3.0]
    pred[1, 2, 3] = [1.5, 2.0]  # |(1.5, 2)| = 2.5
    prob = np.array([[0.5, 0.3, 0.2], [0.4, 0.2, 0.4]])
    return pred, prob, gt


@pytest.mark.parametrize("backend", ["np", "jax"])
def test_hand_example_per_agent(backend):
    pred, prob, gt = _hand_case()
    fn = M.agent_metrics_np if backend == "np" else M.agent_metrics_jax
    expected = {
        # k=1: agent 0 keeps m0; agent 1 keeps m0 (tie with m2 broken by lower index).
        1: dict(minADE=[1.0, 5.0], minFDE=[1.0, 5.0], MR=[False, True],
                brier_minFDE=[1.0, 5.0], best_mode=[0, 0]),
        # k=2: agent 0 keeps m0, m1 -> m0, p = 0.5/0.8; agent 1 keeps m0, m2 -> m2, p = 0.5.
        2: dict(minADE=[1.0, 0.625], minFDE=[1.0, 2.5], MR=[False, True],
                brier_minFDE=[1.0 + 0.375**2, 2.5 + 0.25], best_mode=[0, 2]),
        # k=6 (all 3 kept): minADE is the ADE of the minFDE mode (3.125, not 0.75).
        6: dict(minADE=[3.125, 0.625], minFDE=[0.5, 2.5], MR=[False, True],
                brier_minFDE=[0.5 + 0.8**2, 2.5 + 0.6**2], best_mode=[2, 2]),
    }
    for k, exp in expected.items():
        got = fn(pred.astype(np.float32), prob.astype(np.float32), gt.astype(np.float32), k)
        for name, want in exp.items():
            np.testing.assert_allclose(
                np.asarray(got[name]), want, rtol=1e-6, err_msg=f"{name} k={k}"
            )
        assert np.asarray(got["scored"]).all()


def test_hand_example_summary():
    pred, prob, gt = _hand_case()
    s = M.summarize(pred, prob, gt)
    expected = {
        "minADE_1": 3.0, "minFDE_1": 3.0, "MR_1": 0.5, "brier_minFDE_1": 3.0,
        "minADE_6": 1.875, "minFDE_6": 1.5, "MR_6": 0.5, "brier_minFDE_6": 2.0,
        # INTERACTION miss: agent 0 (10 m/s along x) has m0 at lateral 1.0 (not > 1 m, a
        # hit) for k=1 and k=6; agent 1 (static: 1 m box) misses with every mode.
        "MR_interaction_1": 0.5, "MR_interaction_6": 0.5,
    }
    assert set(s) == set(expected) | {"num_scored_agents"}
    for key, want in expected.items():
        assert s[key] == pytest.approx(want, rel=1e-12), key
    assert s["num_scored_agents"] == 2
    # Scoring only agent 1 gives its own values.
    s1 = M.summarize(pred, prob, gt, scored_mask=np.array([False, True]))
    assert s1["num_scored_agents"] == 1
    assert s1["minADE_6"] == pytest.approx(0.625) and s1["brier_minFDE_6"] == pytest.approx(2.86)
    assert s1["MR_1"] == 1.0


def test_validity_uses_last_valid_step_and_skips_empty_agents():
    pred, prob, gt = _hand_case()
    valid = np.array([[True, True, True, False], [False, False, False, False]])
    gt = gt.copy()
    gt[0, 3] = np.nan  # invalid steps may hold NaN
    gt[1] = np.nan
    for fn in (M.agent_metrics_np, M.agent_metrics_jax):
        out = fn(pred, prob, gt, 6, valid=valid)
        # Agent 0 over steps 0..2: m0 errors 1,1,1; m1 errors 0,0,0; m2 errors 4,4,4.
        np.testing.assert_allclose(np.asarray(out["minFDE"]), [0.0, 0.0], atol=1e-7)
        np.testing.assert_allclose(np.asarray(out["minADE"]), [0.0, 0.0], atol=1e-7)
        np.testing.assert_allclose(np.asarray(out["brier_minFDE"]), [0.49, 0.0], rtol=1e-6)
        assert np.asarray(out["scored"]).tolist() == [True, False]
        assert np.asarray(out["best_mode"]).tolist() == [1, -1]
    s = M.summarize(pred, prob, gt, valid=valid)
    assert s["num_scored_agents"] == 1
    assert s["brier_minFDE_6"] == pytest.approx(0.49)
    assert np.isfinite([v for v in s.values()]).all()
    # Nothing scored: NaN means, zero count.
    s0 = M.summarize(pred, prob, gt, scored_mask=np.zeros(2, bool), valid=valid)
    assert s0["num_scored_agents"] == 0 and np.isnan(s0["minFDE_6"])


# ----------------------------------------------------------------------------- random inputs


def _random_case(rng, lead=(40,), K=6, T=30, ties=True):
    pred = rng.normal(scale=3.0, size=lead + (K, T, 2)).cumsum(axis=-2)
    gt = rng.normal(scale=3.0, size=lead + (T, 2)).cumsum(axis=-2)
    logits = rng.normal(size=lead + (K,))
    prob = np.exp(logits / 0.3)
    prob /= prob.sum(-1, keepdims=True)
    if ties:  # some agents with exactly tied probabilities
        flat = prob.reshape(-1, K)
        for i in range(0, len(flat), 5):
            tied = np.array([0.25, 0.25] + [0.125] * 4) if K == 6 else np.full(K, 1 / K)
            flat[i] = rng.permutation(tied)
    return pred, prob, gt


@pytest.mark.parametrize("use_jit", [True, False])
def test_numpy_and_jax_agree(use_jit):
    rng = np.random.default_rng(0)
    pred, prob, gt = _random_case(rng, lead=(4, 16))
    valid = rng.random((4, 16, 30)) > 0.2
    valid[0, :3] = False  # agents with no valid step
    mask = rng.random((4, 16)) > 0.25
    args = [a.astype(np.float32) for a in (pred, prob, gt)]
    for k in (1, 3, 6):
        want = M.agent_metrics_np(*args, k, valid=valid, mask=mask)
        if use_jit:
            got = M.agent_metrics_jax(*map(jnp.asarray, args), k, valid=valid, mask=mask)
        else:
            with jax.disable_jit():
                got = M.agent_metrics_jax(*map(jnp.asarray, args), k, valid=valid, mask=mask)
        assert set(got) == set(want)
        for name in ("scored", "MR", "best_mode"):
            np.testing.assert_array_equal(np.asarray(got[name]), want[name], err_msg=name)
        for name in ("minADE", "minFDE", "brier_minFDE"):
            np.testing.assert_allclose(np.asarray(got[name]), want[name], rtol=1e-5, atol=1e-5)
        assert got["minFDE"].dtype == jnp.float32
        assert not want["scored"][0, :3].any() and (want["scored"] == (mask & valid.any(-1))).all()


def test_jax_values_feed_the_accumulator():
    rng = np.random.default_rng(1)
    pred, prob, gt = _random_case(rng, lead=(3, 10))
    scored = rng.random((3, 10)) > 0.3
    acc = M.Accumulator()
    for b in range(3):  # one "batch" at a time, values computed on device
        acc.add_values(
            {k: M.agent_metrics_jax(jnp.asarray(pred[b]), jnp.asarray(prob[b]), jnp.asarray(gt[b]),
                                    k, mask=jnp.asarray(scored[b])) for k in (1, 6)}
        )
    want = M.summarize(pred, prob, gt, scored_mask=scored)
    got = acc.summary()
    assert got["num_scored_agents"] == want["num_scored_agents"] == int(scored.sum())
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-5), key
    with pytest.raises(ValueError, match="ks"):
        acc.add_values({6: M.agent_metrics_np(pred[0], prob[0], gt[0], 6)})


def test_matches_av2_per_mode_functions():
    av2m = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    rng = np.random.default_rng(2)
    pred, prob, gt = _random_case(rng, lead=(60,))
    for k in (1, 2, 6):
        ours = M.agent_metrics_np(pred, prob, gt, k)
        for i in range(len(pred)):
            order = np.argsort(-prob[i], kind="stable")[:k]
            kept, p = pred[i, order], prob[i, order]
            fde = av2m.compute_fde(kept, gt[i])
            j = int(np.argmin(fde))
            assert ours["best_mode"][i] == order[j]
            assert ours["minFDE"][i] == pytest.approx(fde[j], rel=1e-12)
            assert ours["minADE"][i] == pytest.approx(av2m.compute_ade(kept, gt[i])[j], rel=1e-12)
            assert ours["MR"][i] == av2m.compute_is_missed_prediction(kept, gt[i])[j]
            brier = av2m.compute_brier_fde(kept, gt[i], p, normalize=True)[j]
            assert ours["brier_minFDE"][i] == pytest.approx(brier, rel=1e-12)
    # Both miss outcomes occur, so the MR comparison above means something.
    assert 0 < M.agent_metrics_np(pred, prob, gt, 6)["MR"].sum() < len(pred)


# ----------------------------------------------------------------------------- K=1 / baseline


def test_single_mode_predictions():
    rng = np.random.default_rng(3)
    pred, _, gt = _random_case(rng, lead=(20,), K=1, ties=False)
    prob = np.ones((20, 1))
    s = M.summarize(pred, prob, gt)
    for name in ("minADE", "minFDE", "MR", "brier_minFDE"):
        assert s[f"{name}_1"] == s[f"{name}_6"], name
    assert s["brier_minFDE_6"] == s["minFDE_6"]  # probability 1: no Brier penalty
    err = np.linalg.norm(pred[:, 0] - gt, axis=-1)
    assert s["minADE_6"] == pytest.approx(err.mean(1).mean())
    assert s["minFDE_6"] == pytest.approx(err[:, -1].mean())
    jax_out = M.agent_metrics_jax(jnp.asarray(pred), jnp.asarray(prob), jnp.asarray(gt), 6)
    np.testing.assert_allclose(np.asarray(jax_out["minFDE"]), err[:, -1], rtol=1e-5)
    # K=3 under a top-6 budget is the same as top-3.
    pred3, prob3, gt3 = _random_case(rng, lead=(20,), K=3, ties=False)
    a, b = M.agent_metrics_np(pred3, prob3, gt3, 6), M.agent_metrics_np(pred3, prob3, gt3, 3)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_constant_velocity_straight_line_is_exact():
    t = np.arange(50, dtype=np.float64)
    line = np.stack([2.0 + 1.5 * t, -1.0 + 0.5 * t], -1)  # (50, 2)
    other = np.stack([-3.0 * t, 0.25 * t], -1)
    past = np.stack([line[:20], other[:20], line[:20], line[:20], line[:20]])  # (5, 20, 2)
    valid = np.ones((5, 20), bool)
    valid[2, [4, 11, 18, 19]] = False  # last two valid points are steps 16 and 17
    valid[2, 12:16] = False
    valid[3] = False
    valid[3, 9] = True  # a single valid point: stays there
    valid[4] = False  # none: NaN
    past[~valid] = np.nan
    out = M.constant_velocity(past, valid, num_future=30)
    assert out.shape == (5, 1, 30, 2)
    np.testing.assert_allclose(out[0, 0], line[20:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[1, 0], other[20:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[2, 0], line[20:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[3, 0], np.broadcast_to(line[9], (30, 2)))
    assert np.isnan(out[4]).all()
    # Used as a K=1 prediction it scores zero error on the line.
    s = M.summarize(out[:3], np.ones((3, 1)), np.stack([line[20:], other[20:], line[20:]]))
    assert s["minFDE_6"] == pytest.approx(0.0, abs=1e-12)
    assert s["brier_minFDE_6"] == pytest.approx(0.0, abs=1e-12)
    # Default validity and a shorter horizon.
    np.testing.assert_allclose(M.constant_velocity(line[None, :2], num_future=3)[0, 0], line[2:5])


# ----------------------------------------------------------------------------- joint


def _joint_hand_scene():
    """2 agents, 2 modes, 2 steps, gt at the origin.

    mode 0: agent A errors 0, 2 (ADE 1, FDE 2); agent B errors 0, 0   -> mean ADE 0.5, FDE 1.0
    mode 1: agent A errors 1, 1 (ADE 1, FDE 1); agent B errors 1, 0.6 -> mean ADE 0.9, FDE 0.8
    joint_minADE_2 = 0.5 (mode 0), joint_minFDE_2 = 0.8 (mode 1); the marginal per-agent
    minFDE mean would be (1 + 0) / 2 = 0.5.
    """
    pred = np.zeros((2, 2, 2, 2))
    pred[0, 0, 1] = [0.0, 2.0]
    pred[0, 1] = [[1.0, 0.0], [0.0, 1.0]]
    pred[1, 1] = [[0.0, 1.0], [0.6, 0.0]]
    return pred, np.zeros((2, 2, 2))


def test_joint_hand_example():
    pred, gt = _joint_hand_scene()
    out = M.joint_metrics_np(pred, gt)
    assert float(out["joint_minADE_2"]) == pytest.approx(0.5)
    assert float(out["joint_minFDE_2"]) == pytest.approx(0.8)
    assert bool(out["scored"])
    marginal = M.summarize(pred, np.full((2, 2), 0.5), gt, ks=(2,))
    assert marginal["minFDE_2"] == pytest.approx(0.5)
    s = M.summarize_joint(pred, gt)
    assert s == pytest.approx(
        {"joint_minADE_2": 0.5, "joint_minFDE_2": 0.8, "num_scored_scenes": 1}
    )
    # Masking agent B leaves agent A alone: min ADE 1 (both modes), min FDE 1 (mode 1).
    s_a = M.summarize_joint(pred, gt, agent_mask=np.array([True, False]))
    assert s_a["joint_minADE_2"] == pytest.approx(1.0)
    assert s_a["joint_minFDE_2"] == pytest.approx(1.0)


def test_joint_batched_jax_matches_numpy_and_av2():
    av2m = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    rng = np.random.default_rng(4)
    B, A, K, T = 5, 7, 6, 30
    pred = rng.normal(size=(B, A, K, T, 2)).cumsum(-2)
    gt = rng.normal(size=(B, A, T, 2)).cumsum(-2)
    n_agents = [7, 3, 1, 0, 5]
    mask = np.arange(A)[None] < np.array(n_agents)[:, None]
    valid = np.ones((B, A, T), bool)
    valid[0, 2, 20:] = False  # a partly observed future
    valid[0, 4] = False  # an agent with no valid step is left out
    got = M.joint_metrics_jax(jnp.asarray(pred, jnp.float32), jnp.asarray(gt, jnp.float32),
                              jnp.asarray(mask), jnp.asarray(valid))
    want = M.joint_metrics_np(pred, gt, valid, mask)
    np.testing.assert_array_equal(np.asarray(got["scored"]), [True, True, True, False, True])
    np.testing.assert_array_equal(want["scored"], np.asarray(got["scored"]))
    for key in ("joint_minADE_6", "joint_minFDE_6"):
        np.testing.assert_allclose(np.asarray(got[key]), want[key], rtol=1e-5, atol=1e-5)
    # av2's world metrics on the fully valid scenes, real agents only.
    for b in (1, 2, 4):
        m = mask[b]
        world_ade = av2m.compute_world_ade(pred[b][m], gt[b][m])
        world_fde = av2m.compute_world_fde(pred[b][m], gt[b][m])
        assert want["joint_minADE_6"][b] == pytest.approx(world_ade.min())
        assert want["joint_minFDE_6"][b] == pytest.approx(world_fde.min())
    # Scene 0 with agents 0..6 minus agent 4; agent 2 only over its first 20 steps.
    keep = [0, 1, 3, 5, 6]
    ade = np.concatenate([av2m.compute_ade(pred[0, i], gt[0, i])[None] for i in keep])
    ade2 = av2m.compute_ade(pred[0, 2, :, :20], gt[0, 2, :20])[None]
    fde = np.concatenate([av2m.compute_fde(pred[0, i], gt[0, i])[None] for i in keep])
    fde2 = av2m.compute_fde(pred[0, 2, :, :20], gt[0, 2, :20])[None]
    assert want["joint_minADE_6"][0] == pytest.approx(np.concatenate([ade, ade2]).mean(0).min())
    assert want["joint_minFDE_6"][0] == pytest.approx(np.concatenate([fde, fde2]).mean(0).min())
    s = M.summarize_joint(pred, gt, mask, valid)
    assert s["num_scored_scenes"] == 4
    assert s["joint_minFDE_6"] == pytest.approx(want["joint_minFDE_6"][want["scored"]].mean())


def test_shape_errors_are_clear():
    pred, prob, gt = _hand_case()
    with pytest.raises(ValueError, match="probabilities"):
        M.agent_metrics_np(pred, prob[:, :2], gt, 6)
    with pytest.raises(ValueError, match="ground truth"):
        M.agent_metrics_jax(pred, prob, gt[:, :3], 6)
    with pytest.raises(ValueError, match="k must be"):
        M.agent_metrics_np(pred, prob, gt, 0)
    with pytest.raises(ValueError, match="past"):
        M.constant_velocity(np.zeros((3, 2)))


# ----------------------------------------------------------------------------- real data


@pytest.mark.realdata
def test_constant_velocity_on_argoverse1_focal_agents():
    folder = DATA_DIR / "argoverse1" / "forecasting"
    if not folder.is_dir():
        pytest.skip(f"Argoverse 1 sequences not found under {folder} (set ADAPT_DATA_DIR)")
    tracks = []
    for path in sorted(folder.glob("*.csv")):
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["OBJECT_TYPE"] == "AGENT"]
        rows.sort(key=lambda r: float(r["TIMESTAMP"]))
        tracks.append([[float(r["X"]), float(r["Y"])] for r in rows])
    xy = np.asarray(tracks)  # (S, 50, 2); the focal agent is present at all 50 steps
    assert xy.shape == (len(tracks), 50, 2) and len(tracks) > 100
    pred = M.constant_velocity(xy[:, :20], num_future=30)
    s = M.summarize(pred, np.ones((len(xy), 1)), xy[:, 20:])
    # The Argoverse paper reports roughly ADE 3.5 m / FDE 7.9 m for constant velocity.
    assert 1.5 < s["minADE_6"] < 6.0 and 4.0 < s["minFDE_6"] < 14.0, s
    assert s["minADE_6"] < s["minFDE_6"] and 0.5 < s["MR_6"] < 1.0
    assert s["minFDE_1"] == s["minFDE_6"] == s["brier_minFDE_6"]
