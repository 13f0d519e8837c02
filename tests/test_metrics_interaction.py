"""Tests for the INTERACTION miss (MR_interaction) in adapt_jax.metrics.

Every expected value is worked out by hand here: trajectories are built in a known heading
frame (heading, speed), the final error is placed at a chosen (longitudinal, lateral)
offset, and the expected miss is read off the thresholds written as literals:
lateral 1 m; longitudinal 1 m at <= 1.4 m/s, 2 m at >= 11 m/s, 1.5 m at 6.2 m/s
(1 + (6.2 - 1.4) / 9.6 = 1.5).
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax import evaluate as E
from adapt_jax import metrics as M

T = 30
DT = 0.1


def _unit(deg):
    a = math.radians(deg)
    return np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])


def _straight(deg, speed):
    """(T, 2) ground truth moving at `speed` m/s along heading `deg`, one step = 0.1 s."""
    u, _ = _unit(deg)
    return (np.arange(1, T + 1) * speed * DT)[:, None] * u[None]


def _pred_at(gt, step, deg, lon, lat):
    """(T, 2) prediction equal to gt except at `step`, where it is offset by lon along
    heading `deg` and lat to its left."""
    u, n = _unit(deg)
    pred = np.nan_to_num(gt, nan=0.0).copy()
    pred[step] = gt[step] + lon * u + lat * n
    return pred


def _run(backend, pred, prob, gt, k, valid=None, mask=None):
    if backend == "np":
        out = M.agent_metrics_np(pred, prob, gt, k, valid=valid, mask=mask)
    else:
        args = [jnp.asarray(np.asarray(a, np.float32)) for a in (pred, prob, gt)]
        out = M.agent_metrics_jax(*args, k, valid=None if valid is None else jnp.asarray(valid),
                                  mask=None if mask is None else jnp.asarray(mask))
    return {name: np.asarray(v) for name, v in out.items()}


# (heading deg, speed m/s, lon m, lat m, missed) -- thresholds by hand, see the docstring.
SINGLE_MODE_CASES = [
    # lateral: 1 m whatever the speed
    (0, 12.0, 0.0, 0.9, False), (0, 12.0, 0.0, 1.1, True),
    (0, 12.0, 0.0, -0.9, False), (0, 12.0, 0.0, -1.1, True),
    (30, 12.0, 0.0, 0.9, False), (30, 12.0, 0.0, 1.1, True),
    (30, 1.0, 0.0, 0.9, False), (30, 1.0, 0.0, -1.1, True),
    # low speed (1 m/s <= 1.4): longitudinal 1 m
    (0, 1.0, 0.9, 0.0, False), (0, 1.0, 1.1, 0.0, True),
    (30, 1.0, -0.9, 0.0, False), (30, 1.0, -1.1, 0.0, True),
    # high speed (12 m/s >= 11): longitudinal 2 m
    (0, 12.0, 1.9, 0.0, False), (0, 12.0, 2.1, 0.0, True),
    (30, 12.0, 1.9, 0.0, False), (30, 12.0, -2.1, 0.0, True),
    # 6.2 m/s: longitudinal 1.5 m
    (0, 6.2, 1.45, 0.0, False), (0, 6.2, 1.55, 0.0, True),
    (30, 6.2, 1.45, 0.0, False), (30, 6.2, -1.55, 0.0, True),
    # both components inside, in the rotated frame (an axis-aligned box would differ:
    # at 30 deg, (1.9, 0.9) is world (1.195, 1.729); at 90 deg, lon 1.9 is world y = 1.9)
    (30, 12.0, 1.9, 0.9, False), (30, 12.0, 1.9, 1.1, True), (30, 12.0, 2.1, 0.9, True),
    (90, 12.0, 1.9, 0.0, False), (90, 12.0, 0.0, 1.1, True),
    (-150, 6.2, 1.45, -0.9, False), (-150, 6.2, 1.55, -0.9, True),
]


@pytest.mark.parametrize("backend", ["np", "jax"])
def test_single_mode_thresholds(backend):
    gt = np.stack([_straight(d, v) for d, v, *_ in SINGLE_MODE_CASES])
    pred = np.stack([_pred_at(g, T - 1, d, lon, lat)
                     for g, (d, _, lon, lat, _) in zip(gt, SINGLE_MODE_CASES)])[:, None]
    prob = np.ones((len(gt), 1))
    want = [c[-1] for c in SINGLE_MODE_CASES]
    for k in (1, 6):  # K = 1: every budget keeps the one mode
        out = _run(backend, pred, prob, gt, k)
        assert out["MR_interaction"].tolist() == want, k
        assert out["MR_interaction"].dtype == bool
        # The 2 m miss keeps its meaning beside it: FDE = |(lon, lat)| > 2.
        fde = [math.hypot(c[2], c[3]) for c in SINGLE_MODE_CASES]
        assert out["MR"].tolist() == [f > 2.0 for f in fde]


def test_final_heading_speed_estimates():
    gt = np.stack([_straight(30, 6.2), _straight(0, 12.0), _straight(-150, 1.0)])
    valid = np.ones(gt.shape[:2], bool)
    heading, speed = M.final_heading_speed(np, gt, valid)
    np.testing.assert_allclose(heading, np.radians([30, 0, -150]), atol=1e-9)
    np.testing.assert_allclose(speed, [6.2, 12.0, 1.0], rtol=1e-9)
    # A gap before the last valid step divides the displacement by its step count.
    gt_gap, v_gap = gt.copy(), valid.copy()
    v_gap[:, -2] = False
    gt_gap[:, -2] = np.nan
    heading, speed = M.final_heading_speed(np, gt_gap, v_gap)
    np.testing.assert_allclose(speed, [6.2, 12.0, 1.0], rtol=1e-9)
    np.testing.assert_allclose(heading, np.radians([30, 0, -150]), atol=1e-9)
    # Stopped at the end (last displacement 0): first valid step -> last, over 28 steps
    # of 12 m/s * 0.1 s in 29 steps: speed 12 * 28 / 29, heading 30 deg.
    stop = _straight(30, 12.0)
    stop[-1] = stop[-2]
    # One valid step, and a stationary agent: heading 0, speed 0.
    one_valid = np.zeros(T, bool)
    one_valid[5] = True
    still = np.full((T, 2), 3.0)
    h, s = M.final_heading_speed(np, np.stack([stop, _straight(30, 12.0), still]),
                                 np.stack([np.ones(T, bool), one_valid, np.ones(T, bool)]))
    np.testing.assert_allclose(h, [math.radians(30), 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s, [12.0 * 28 / 29, 0.0, 0.0], rtol=1e-9, atol=1e-12)
    # The jax version gives the same.
    hj, sj = M.final_heading_speed(jnp, jnp.asarray(gt_gap), jnp.asarray(v_gap))
    np.testing.assert_allclose(np.asarray(hj), np.radians([30, 0, -150]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(sj), [6.2, 12.0, 1.0], rtol=1e-5)


@pytest.mark.parametrize("backend", ["np", "jax"])
def test_fallback_headings(backend):
    # (gt, valid, lon/lat frame deg, lon, lat, missed)
    stop = _straight(30, 12.0)
    stop[-1] = stop[-2]  # speed 12 * 28 / 29 = 11.59 >= 11: lon 2 m, heading 30 deg
    one_valid = np.zeros(T, bool)
    one_valid[7] = True  # heading 0, speed 0: the axis-aligned 1 m box
    still = np.full((T, 2), -4.0)  # never moves: the same
    all_valid = np.ones(T, bool)
    cases = [
        (stop, all_valid, 30, 1.9, 0.9, False, T - 1),
        (stop, all_valid, 30, 2.1, 0.0, True, T - 1),
        (stop, all_valid, 30, 0.0, 1.1, True, T - 1),
        (_straight(30, 12.0), one_valid, 0, 0.9, -0.9, False, 7),
        (_straight(30, 12.0), one_valid, 0, 1.1, 0.0, True, 7),
        (_straight(30, 12.0), one_valid, 0, 0.0, 1.1, True, 7),
        (still, all_valid, 0, -0.9, 0.9, False, T - 1),
        (still, all_valid, 0, -1.1, 0.0, True, T - 1),
        (still, all_valid, 0, 0.0, -1.1, True, T - 1),
    ]
    gt = np.stack([c[0] for c in cases])
    valid = np.stack([c[1] for c in cases])
    gt = np.where(valid[..., None], gt, np.nan)
    pred = np.stack([_pred_at(g, c[6], c[2], c[3], c[4]) for g, c in zip(gt, cases)])[:, None]
    out = _run(backend, pred, np.ones((len(cases), 1)), gt, 6, valid=valid)
    assert out["MR_interaction"].tolist() == [c[5] for c in cases]


@pytest.mark.parametrize("backend", ["np", "jax"])
def test_agent_missed_only_when_every_kept_mode_misses(backend):
    gt = _straight(30, 12.0)  # lon 2 m, lat 1 m
    miss = _pred_at(gt, T - 1, 30, 0.0, 1.5)
    hit = _pred_at(gt, T - 1, 30, 1.9, 0.5)
    preds = {
        "one_hit_least_probable": [miss] * 5 + [hit],
        "hit_most_probable": [hit] + [miss] * 5,
        "all_miss": [miss] * 6,
        "hit_second": [miss, hit] + [miss] * 4,
    }
    prob = np.array([0.3, 0.25, 0.15, 0.12, 0.1, 0.08])
    pred = np.stack([np.stack(v) for v in preds.values()])
    probs = np.repeat(prob[None], len(preds), axis=0)
    gts = np.repeat(gt[None], len(preds), axis=0)
    want = {  # by hand: mode 0 is the most probable, then 1, ...
        1: [True, False, True, True],
        2: [True, False, True, False],
        6: [False, False, True, False],
    }
    for k, w in want.items():
        assert _run(backend, pred, probs, gts, k)["MR_interaction"].tolist() == w, k
    # The ranking follows the probabilities, not the mode index.
    permuted = probs[:, ::-1].copy()  # mode 5 most probable now
    assert _run(backend, pred, permuted, gts, 1)["MR_interaction"].tolist() == [False, True, True, True]
    # Agents not scored are never missed.
    mask = np.array([True, True, False, True])
    out = _run(backend, pred, probs, gts, 1, mask=mask)
    assert out["MR_interaction"].tolist() == [True, False, False, True]


@pytest.mark.parametrize("backend", ["np", "jax"])
def test_last_valid_step_is_used(backend):
    gt = _straight(0, 6.2)  # lon 1.5 m
    valid = np.ones(T, bool)
    valid[20:] = False  # last valid step 19
    valid[18] = False  # previous valid step 17: 6.2 m/s still (2 steps of 0.62 m)
    gt = np.where(valid[:, None], gt, np.nan)
    cases = [(1.45, 0.0, False), (1.55, 0.0, True), (0.0, 0.9, False), (0.0, 1.1, True)]
    pred = []
    for lon, lat, _ in cases:
        p = _pred_at(gt, 19, 0, lon, lat)
        p[20:] += 100.0  # predictions past the last valid step are ignored
        pred.append(p)
    pred = np.stack(pred)[:, None]
    n = len(cases)
    out = _run(backend, pred, np.ones((n, 1)), np.repeat(gt[None], n, 0), 6,
               valid=np.repeat(valid[None], n, 0))
    assert out["MR_interaction"].tolist() == [c[2] for c in cases]
    assert out["scored"].all()
    # No valid step: not scored, not missed.
    out = _run(backend, pred[:1], np.ones((1, 1)), np.full((1, T, 2), np.nan), 6,
               valid=np.zeros((1, T), bool))
    assert out["MR_interaction"].tolist() == [False] and not out["scored"].any()


def test_numpy_and_jax_agree_on_random_inputs():
    rng = np.random.default_rng(0)
    lead, K = (4, 25), 6
    heading = rng.uniform(-np.pi, np.pi, lead)
    speed = rng.uniform(0.0, 15.0, lead)
    u = np.stack([np.cos(heading), np.sin(heading)], -1)
    gt = (np.arange(1, T + 1)[:, None, None, None] * DT * speed[..., None] * u).transpose(1, 2, 0, 3)
    gt = gt + rng.normal(scale=0.05, size=gt.shape)
    pred = gt[..., None, :, :] + rng.normal(scale=1.2, size=lead + (K, T, 2))
    prob = rng.dirichlet(np.ones(K), size=lead)
    valid = rng.random(lead + (T,)) > 0.3
    valid[0, :2] = False
    valid[1, :3] = False
    valid[1, :3, 4] = True  # one valid step
    mask = rng.random(lead) > 0.2
    gt = np.where(valid[..., None], gt, np.nan)
    args = [a.astype(np.float32) for a in (pred, prob, gt)]
    for k in (1, 2, 6):
        want = M.agent_metrics_np(*args, k, valid=valid, mask=mask)
        got = M.agent_metrics_jax(*map(jnp.asarray, args), k, valid=valid, mask=mask)
        np.testing.assert_array_equal(np.asarray(got["MR_interaction"]), want["MR_interaction"])
        assert 0 < want["MR_interaction"].sum() < want["scored"].sum(), k  # both outcomes occur
    h_np, s_np = M.final_heading_speed(np, gt.astype(np.float64), valid)
    h_j, s_j = M.final_heading_speed(jnp, jnp.asarray(args[2]), jnp.asarray(valid))
    np.testing.assert_allclose(np.asarray(s_j), s_np, rtol=1e-4, atol=1e-4)
    dh = np.angle(np.exp(1j * (np.asarray(h_j) - h_np)))
    np.testing.assert_allclose(dh, 0.0, atol=1e-3)


def test_summary_and_eval_keys():
    gt = np.stack([_straight(0, 12.0)] * 4)
    # agent 0: both modes hit; 1: only the less probable mode hits; 2, 3: both miss.
    offsets = [((0.5, 0.0), (0.0, 0.5)), ((0.0, 1.5), (1.9, 0.0)),
               ((2.1, 0.0), (0.0, 1.1)), ((0.0, -1.1), (-2.1, 0.0))]
    pred = np.stack([[_pred_at(g, T - 1, 0, *o) for o in pair] for g, pair in zip(gt, offsets)])
    prob = np.array([[0.6, 0.4]] * 4)
    s = M.summarize(pred, prob, gt)
    assert s["MR_interaction_1"] == pytest.approx(3 / 4)
    assert s["MR_interaction_6"] == pytest.approx(2 / 4)
    # MR_k keeps its 2 m meaning: min FDE over kept modes > 2 m -> agent 2 (2.1 at k=1;
    # min(2.1, 1.1) = 1.1 at k=6) and agent 3 (1.1 / 1.1): 1/4 at k=1, 0 at k=6.
    assert s["MR_1"] == pytest.approx(1 / 4) and s["MR_6"] == pytest.approx(0.0)
    i = E.AGENT_KEYS.index("MR_6")
    assert E.AGENT_KEYS[i + 1 : i + 3] == ("MR_interaction_1", "MR_interaction_6")
    assert set(E.eval_keys(True)) >= {"MR_1", "MR_6", "MR_interaction_1", "MR_interaction_6"}
