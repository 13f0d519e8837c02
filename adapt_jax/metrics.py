"""Benchmark metrics (Argoverse per-agent, INTERACTION joint) and the constant-velocity baseline.

Shapes: N agents (any leading axes `...` may stand in for N, e.g. (B, A)), K modes, T future
steps; predictions (..., K, T, 2), probabilities (..., K), ground truth (..., T, 2),
validity (..., T) bool. Joint metrics: M agents of one scene sharing the K modes,
predictions (..., M, K, T, 2).

Per-agent metrics for a top-k budget (Argoverse definitions):
  * keep the k most probable modes (ties: lower mode index first) and renormalize their
    probabilities over the kept modes;
  * minFDE_k: smallest final-point error among the kept modes (ties: lower mode index);
  * minADE_k: ADE of the mode that attains minFDE_k (not the smallest ADE);
  * MR_k: minFDE_k > 2.0 m (the Argoverse miss: final-point distance of the best kept mode);
  * brier-minFDE_k: minFDE_k + (1 - p)^2, p the renormalized probability of that mode.
With k >= K every mode is kept (so K=1 predictions work for any k).

MR_interaction_k, the INTERACTION prediction challenge's miss, beside MR_k (which keeps its
2 m meaning): a mode's final-point error (prediction minus ground truth at the last valid
step, as for FDE) is split in the ground truth's final heading frame into a longitudinal
part (along the heading) and a lateral part (perpendicular). The mode misses when
|lateral| > 1.0 m or |longitudinal| > lon(v), lon(v) = 1 m for final ground-truth speed
v <= 1.4 m/s, 2 m for v >= 11 m/s and 1 + (v - 1.4) / (11 - 1.4) m in between. The agent
is missed when every kept mode (the same top-k set as above) misses. The final heading and
speed are not in the data, so `final_heading_speed` estimates them from the ground-truth
positions (steps DT_S = 0.1 s apart); an agent with no usable motion gets heading 0 and
speed 0, i.e. an axis-aligned 1 m x 1 m box (see there).

Validity: ADE averages the valid steps only and FDE is taken at the last valid step; an
agent with no valid step is not scored. With all steps valid these are the Argoverse
definitions (FDE at step T-1). Ground truth at invalid steps may hold anything, NaN included.

The numpy and JAX versions share one implementation written against an array module, so
they have the same semantics; numpy computes in float64, JAX in the input dtype.
"""
from __future__ import annotations

import functools
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

MISS_THRESHOLD_M = 2.0
AGENT_KEYS = ("minADE", "minFDE", "MR", "MR_interaction", "brier_minFDE")

# INTERACTION miss (see the module docstring)
DT_S = 0.1  # s between ground-truth steps (10 Hz)
INTERACTION_LAT_M = 1.0  # lateral threshold
INTERACTION_LON_M = (1.0, 2.0)  # longitudinal threshold at low / high speed
INTERACTION_SPEED_MPS = (1.4, 11.0)  # speeds (m/s) of the low / high longitudinal threshold
MIN_DISPLACEMENT_M = 1e-3  # below this a displacement gives no heading


# --------------------------------------------------------------------------- shared core


def _check_agent_shapes(pred_shape, prob_shape, gt_shape, valid_shape, mask_shape) -> None:
    """Raises ValueError unless the shapes fit pred (..., K, T, 2), prob (..., K),
    gt (..., T, 2), valid (..., T), mask (...)."""
    if len(pred_shape) < 3 or pred_shape[-1] != 2:
        raise ValueError(f"predictions must be (..., K, T, 2), got {tuple(pred_shape)}")
    *lead, K, T, _ = pred_shape
    lead = tuple(lead)
    expected = {
        "probabilities": (prob_shape, lead + (K,)),
        "ground truth": (gt_shape, lead + (T, 2)),
        "validity": (valid_shape, lead + (T,)),
        "mask": (mask_shape, lead),
    }
    for name, (got, want) in expected.items():
        if got is not None and tuple(got) != want:
            raise ValueError(
                f"{name} must be {want} for predictions {tuple(pred_shape)}, got {tuple(got)}"
            )
    if K < 1 or T < 1:
        raise ValueError(f"predictions need K >= 1 modes and T >= 1 steps, got {tuple(pred_shape)}")


def _shape(x) -> Optional[tuple]:
    return None if x is None else tuple(np.shape(x))


def _mode_errors(xp, pred, gt, valid):
    """Per-mode ADE and FDE over valid steps.

    pred (..., K, T, 2), gt (..., T, 2), valid (..., T) bool
    -> ade (..., K), fde (..., K), has_valid (...) bool.
    """
    T = pred.shape[-2]
    dist = xp.sqrt(xp.sum((pred - gt[..., None, :, :]) ** 2, axis=-1))  # (..., K, T)
    v = valid[..., None, :]
    count = xp.sum(valid, axis=-1)  # (...)
    ade = xp.sum(xp.where(v, dist, 0.0), axis=-1) / xp.maximum(count, 1)[..., None]
    last = (T - 1) - xp.argmax(valid[..., ::-1], axis=-1)  # (...) index of the last valid step
    is_last = xp.arange(T) == last[..., None]  # (..., T)
    fde = xp.sum(xp.where(is_last[..., None, :], dist, 0.0), axis=-1)
    return ade, fde, count > 0


def _topk_keep(xp, prob, k: int):
    """(..., K) probabilities -> (..., K) bool, True for the k most probable modes.

    A mode's rank counts the modes that beat it: higher probability, or equal probability
    and a lower index. Modes with rank < k are kept."""
    K = prob.shape[-1]
    lower_index = xp.arange(K)[:, None] < xp.arange(K)[None, :]  # [i, j]: i < j
    p_i, p_j = prob[..., :, None], prob[..., None, :]
    beats = (p_i > p_j) | ((p_i == p_j) & lower_index)  # (..., K_i, K_j)
    rank = xp.sum(beats, axis=-2)
    return rank < k


def _at_step(xp, x, idx):
    """x (..., T, C), idx (...) int -> (..., C): x at step idx (by masking, so NaN elsewhere
    in x does not leak)."""
    T = x.shape[-2]
    sel = (xp.arange(T) == idx[..., None])[..., None]  # (..., T, 1)
    return xp.sum(xp.where(sel, x, 0.0), axis=-2)


def final_heading_speed(xp, gt, valid, dt: float = DT_S):
    """Estimated heading (rad) and speed (m/s) of the ground truth at its last valid step.

    gt (..., T, 2), valid (..., T) bool -> heading (...), speed (...); `xp` is numpy or
    jax.numpy. Steps are `dt` s apart.
      * Velocity = (p[last] - p[prev]) / (dt * (last - prev)), `last` the last valid step and
        `prev` the previous valid step before it; heading = atan2(v_y, v_x), speed = |v|.
      * If there is no `prev` (one valid step) or |p[last] - p[prev]| < 1e-3 m, the same
        from the first valid step to the last: (p[last] - p[first]) / (dt * (last - first)).
      * If that is also < 1e-3 m (or there is only one valid step): heading 0, speed 0; the
        INTERACTION miss box is then the axis-aligned 1 m x 1 m one (lateral = y, longitudinal
        = x, both thresholds 1 m).
    Agents with no valid step get heading 0, speed 0 (they are not scored anyway).
    """
    T = gt.shape[-2]
    steps = xp.arange(T)
    last = (T - 1) - xp.argmax(valid[..., ::-1], axis=-1)
    first = xp.argmax(valid, axis=-1)
    before = valid & (steps < last[..., None])
    has_prev = xp.any(before, axis=-1)
    prev = (T - 1) - xp.argmax(before[..., ::-1], axis=-1)
    p_last, p_prev, p_first = (_at_step(xp, gt, i) for i in (last, prev, first))

    d_step, d_span = p_last - p_prev, p_last - p_first  # (..., 2)
    n_step = xp.sqrt(xp.sum(d_step**2, axis=-1))
    n_span = xp.sqrt(xp.sum(d_span**2, axis=-1))
    use_step = has_prev & (n_step >= MIN_DISPLACEMENT_M)
    use_span = ~use_step & (last > first) & (n_span >= MIN_DISPLACEMENT_M)
    d = xp.where(use_step[..., None], d_step, xp.where(use_span[..., None], d_span, 0.0))
    gap = xp.where(use_step, last - prev, xp.where(use_span, last - first, 1))
    moving = use_step | use_span
    heading = xp.where(moving, xp.arctan2(d[..., 1], d[..., 0]), 0.0)
    speed = xp.where(moving, xp.sqrt(xp.sum(d**2, axis=-1)) / (dt * gap), 0.0)
    return heading, speed


def interaction_lon_threshold(xp, speed):
    """Longitudinal miss threshold (m) of the INTERACTION benchmark for final speed (m/s):
    1 m up to 1.4 m/s, 2 m from 11 m/s, linear in between."""
    (v0, v1), (t0, t1) = INTERACTION_SPEED_MPS, INTERACTION_LON_M
    return xp.clip(t0 + (t1 - t0) * (speed - v0) / (v1 - v0), t0, t1)


def _interaction_mode_miss(xp, pred, gt, valid):
    """pred (..., K, T, 2), gt (..., T, 2), valid (..., T) -> (..., K) bool, True where the
    mode misses the INTERACTION box at the last valid step (NaN predictions miss)."""
    T = pred.shape[-2]
    last = (T - 1) - xp.argmax(valid[..., ::-1], axis=-1)
    heading, speed = final_heading_speed(xp, gt, valid)
    err = _at_step(xp, pred, last[..., None]) - _at_step(xp, gt, last)[..., None, :]  # (..., K, 2)
    c, s = xp.cos(heading)[..., None], xp.sin(heading)[..., None]
    lon = err[..., 0] * c + err[..., 1] * s
    lat = -err[..., 0] * s + err[..., 1] * c
    lon_max = interaction_lon_threshold(xp, speed)[..., None]
    hit = (xp.abs(lat) <= INTERACTION_LAT_M) & (xp.abs(lon) <= lon_max)
    return ~hit


def _agent_metrics(xp, pred, prob, gt, k, valid, mask, miss_threshold):
    K = pred.shape[-3]
    ade, fde, has_valid = _mode_errors(xp, pred, gt, valid)
    keep = _topk_keep(xp, prob, k)
    best = xp.argmin(xp.where(keep, fde, xp.inf), axis=-1)  # (...)
    is_best = xp.arange(K) == best[..., None]  # (..., K)

    def pick(x):
        return xp.sum(xp.where(is_best, x, 0.0), axis=-1)

    min_fde, min_ade = pick(fde), pick(ade)
    kept_total = xp.sum(xp.where(keep, prob, 0.0), axis=-1)
    p_best = xp.where(
        kept_total > 0, pick(prob) / xp.where(kept_total > 0, kept_total, 1.0), 1.0 / min(k, K)
    )
    brier = min_fde + (1.0 - p_best) ** 2

    # INTERACTION miss: every kept mode misses its box.
    all_miss = xp.all(xp.where(keep, _interaction_mode_miss(xp, pred, gt, valid), True), axis=-1)

    scored = has_valid & mask
    return {
        "minADE": xp.where(scored, min_ade, 0.0),
        "minFDE": xp.where(scored, min_fde, 0.0),
        "MR": scored & (min_fde > miss_threshold),
        "MR_interaction": scored & all_miss,
        "brier_minFDE": xp.where(scored, brier, 0.0),
        "best_mode": xp.where(scored, best, -1),
        "scored": scored,
    }


def _joint_metrics(xp, pred, gt, valid, agent_mask):
    K = pred.shape[-3]
    ade, fde, has_valid = _mode_errors(xp, pred, gt, valid)  # (..., M, K), (..., M)
    used = has_valid & agent_mask  # (..., M)
    n = xp.sum(used, axis=-1)  # (...)

    def scene_mean(x):  # (..., M, K) -> (..., K), mean over used agents
        return xp.sum(xp.where(used[..., None], x, 0.0), axis=-2) / xp.maximum(n, 1)[..., None]

    scored = n > 0
    return {
        f"joint_minADE_{K}": xp.where(scored, xp.min(scene_mean(ade), axis=-1), 0.0),
        f"joint_minFDE_{K}": xp.where(scored, xp.min(scene_mean(fde), axis=-1), 0.0),
        "scored": scored,
    }


def _check_k(k: int) -> int:
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    return int(k)


# --------------------------------------------------------------------------- per-agent


def agent_metrics_np(
    pred: np.ndarray,
    prob: np.ndarray,
    gt: np.ndarray,
    k: int,
    valid: Optional[np.ndarray] = None,
    mask: Optional[np.ndarray] = None,
    miss_threshold: float = MISS_THRESHOLD_M,
) -> dict[str, np.ndarray]:
    """Per-agent top-k metrics in numpy (float64).

    pred (..., K, T, 2), prob (..., K) normalized, gt (..., T, 2), valid (..., T) bool
    (default all valid), mask (...) bool (default all True).
    Returns (...) arrays: minADE, minFDE, brier_minFDE (float64), MR (bool, 2 m),
    MR_interaction (bool, the INTERACTION miss, see the module docstring), best_mode
    (int, -1 where not scored) and scored (bool: mask and at least one valid step).
    Entries of agents that are not scored are 0 / False.
    """
    k = _check_k(k)
    _check_agent_shapes(np.shape(pred), np.shape(prob), np.shape(gt), _shape(valid), _shape(mask))
    pred = np.asarray(pred, dtype=np.float64)
    prob = np.asarray(prob, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    lead, T = pred.shape[:-3], pred.shape[-2]
    valid = np.ones(lead + (T,), bool) if valid is None else np.asarray(valid, dtype=bool)
    mask = np.ones(lead, bool) if mask is None else np.asarray(mask, dtype=bool)
    with np.errstate(invalid="ignore"):  # NaN ground truth at invalid steps is masked out
        return _agent_metrics(np, pred, prob, gt, k, valid, mask, miss_threshold)


@functools.partial(jax.jit, static_argnames=("k",))
def agent_metrics_jax(
    pred: jax.Array,
    prob: jax.Array,
    gt: jax.Array,
    k: int,
    valid: Optional[jax.Array] = None,
    mask: Optional[jax.Array] = None,
    miss_threshold: float = MISS_THRESHOLD_M,
) -> dict[str, jax.Array]:
    """Jitted per-agent top-k metrics, same semantics and outputs as `agent_metrics_np`.

    pred (..., K, T, 2), prob (..., K), gt (..., T, 2), valid (..., T), mask (...) for
    padded agents (e.g. Batch.scored). `k` is static. Computes in pred's dtype.
    """
    k = _check_k(k)
    _check_agent_shapes(pred.shape, prob.shape, gt.shape, _shape(valid), _shape(mask))
    lead, T = pred.shape[:-3], pred.shape[-2]
    valid = jnp.ones(lead + (T,), bool) if valid is None else jnp.asarray(valid).astype(bool)
    mask = jnp.ones(lead, bool) if mask is None else jnp.asarray(mask).astype(bool)
    prob = prob.astype(pred.dtype)
    gt = gt.astype(pred.dtype)
    return _agent_metrics(jnp, pred, prob, gt, k, valid, mask, miss_threshold)


# --------------------------------------------------------------------------- joint


def _check_joint_shapes(pred_shape, gt_shape, valid_shape, mask_shape) -> None:
    if len(pred_shape) < 4 or pred_shape[-1] != 2:
        raise ValueError(f"joint predictions must be (..., M, K, T, 2), got {tuple(pred_shape)}")
    *lead, M, K, T, _ = pred_shape
    lead = tuple(lead)
    for name, got, want in (
        ("ground truth", gt_shape, lead + (M, T, 2)),
        ("validity", valid_shape, lead + (M, T)),
        ("agent mask", mask_shape, lead + (M,)),
    ):
        if got is not None and tuple(got) != want:
            raise ValueError(
                f"{name} must be {want} for joint predictions {tuple(pred_shape)}, got {tuple(got)}"
            )


def joint_metrics_np(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: Optional[np.ndarray] = None,
    agent_mask: Optional[np.ndarray] = None,
) -> dict[str, np.ndarray]:
    """Scene-level (INTERACTION) metrics: mode k of every agent is one joint prediction.

    pred (..., M, K, T, 2), gt (..., M, T, 2), valid (..., M, T), agent_mask (..., M).
    joint_minADE_K = min_k mean_agents ADE_k and joint_minFDE_K = min_k mean_agents FDE_k,
    each minimized on its own; the mean runs over agents in the mask with a valid step.
    Returns (...) arrays keyed f"joint_minADE_{K}", f"joint_minFDE_{K}" and "scored"
    (scene has such an agent; 0 where not scored). A single scene gives 0-d arrays.
    """
    _check_joint_shapes(np.shape(pred), np.shape(gt), _shape(valid), _shape(agent_mask))
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    lead_m, T = pred.shape[:-3], pred.shape[-2]
    valid = np.ones(lead_m + (T,), bool) if valid is None else np.asarray(valid, dtype=bool)
    agent_mask = np.ones(lead_m, bool) if agent_mask is None else np.asarray(agent_mask, bool)
    with np.errstate(invalid="ignore"):
        return _joint_metrics(np, pred, gt, valid, agent_mask)


@jax.jit
def joint_metrics_jax(
    pred: jax.Array,
    gt: jax.Array,
    agent_mask: Optional[jax.Array] = None,
    valid: Optional[jax.Array] = None,
) -> dict[str, jax.Array]:
    """Jitted joint metrics over padded scenes, same semantics as `joint_metrics_np`.

    pred (B, A, K, T, 2), gt (B, A, T, 2), agent_mask (B, A) (e.g. Batch.scored),
    valid (B, A, T) (e.g. Batch.target_valid). Returns (B,) arrays.
    """
    _check_joint_shapes(pred.shape, gt.shape, _shape(valid), _shape(agent_mask))
    lead_m, T = pred.shape[:-3], pred.shape[-2]
    valid = jnp.ones(lead_m + (T,), bool) if valid is None else jnp.asarray(valid).astype(bool)
    agent_mask = (
        jnp.ones(lead_m, bool) if agent_mask is None else jnp.asarray(agent_mask).astype(bool)
    )
    return _joint_metrics(jnp, pred, gt.astype(pred.dtype), valid, agent_mask)


# --------------------------------------------------------------------------- accumulation


class Accumulator:
    """Gathers per-agent and per-scene metric values across batches (numpy, host side).

    Per agent: `add` computes them from predictions with numpy; `add_values` takes what
    `agent_metrics_np`/`agent_metrics_jax` returned, one dict per k. Per scene:
    `add_joint` / `add_joint_values` likewise. `summary()` averages over scored entries.
    """

    def __init__(self, ks: Sequence[int] = (1, 6), miss_threshold: float = MISS_THRESHOLD_M):
        self.ks = tuple(_check_k(k) for k in ks)
        if not self.ks or len(set(self.ks)) != len(self.ks):
            raise ValueError(f"ks must be distinct positive integers, got {ks!r}")
        self.miss_threshold = float(miss_threshold)
        self._agent: dict[int, dict[str, list[np.ndarray]]] = {
            k: {name: [] for name in AGENT_KEYS} for k in self.ks
        }
        self._joint: dict[str, list[np.ndarray]] = {}

    @property
    def num_scored_agents(self) -> int:
        return int(sum(len(v) for v in self._agent[self.ks[0]]["minFDE"]))

    def add(
        self,
        pred: np.ndarray,
        prob: np.ndarray,
        gt: np.ndarray,
        scored: Optional[np.ndarray] = None,
        valid: Optional[np.ndarray] = None,
    ) -> None:
        """pred (..., K, T, 2), prob (..., K), gt (..., T, 2), scored (...), valid (..., T)."""
        self.add_values(
            {
                k: agent_metrics_np(pred, prob, gt, k, valid, scored, self.miss_threshold)
                for k in self.ks
            }
        )

    def add_values(self, values_by_k: Mapping[int, Mapping[str, Any]]) -> None:
        """values_by_k[k]: the dict agent_metrics_np/jax gave for k, for every k in ks."""
        if set(values_by_k) != set(self.ks):
            raise ValueError(f"need values for ks {self.ks}, got {sorted(values_by_k)}")
        scored = [np.asarray(values_by_k[k]["scored"], bool) for k in self.ks]
        if any(s.shape != scored[0].shape or np.any(s != scored[0]) for s in scored):
            raise ValueError("the per-k values disagree on which agents are scored")
        for k, s in zip(self.ks, scored):
            for name in AGENT_KEYS:
                self._agent[k][name].append(np.asarray(values_by_k[k][name])[s].astype(np.float64))

    def add_joint(
        self,
        pred: np.ndarray,
        gt: np.ndarray,
        agent_mask: Optional[np.ndarray] = None,
        valid: Optional[np.ndarray] = None,
    ) -> None:
        """pred (..., M, K, T, 2), gt (..., M, T, 2), agent_mask (..., M), valid (..., M, T)."""
        self.add_joint_values(joint_metrics_np(pred, gt, valid, agent_mask))

    def add_joint_values(self, values: Mapping[str, Any]) -> None:
        """values: the dict joint_metrics_np/jax returned."""
        scored = np.asarray(values["scored"], bool)
        for name, v in values.items():
            if name != "scored":
                self._joint.setdefault(name, []).append(np.asarray(v)[scored].astype(np.float64))
        self._joint.setdefault("_count", []).append(np.ones(int(scored.sum())))

    def summary(self) -> dict[str, float]:
        """Means over scored agents, keys f"{metric}_{k}" (metric in minADE, minFDE, MR,
        MR_interaction, brier_minFDE) and num_scored_agents; with joint values also
        f"joint_minADE_{K}", f"joint_minFDE_{K}" and num_scored_scenes. Means over nothing
        are NaN."""
        out: dict[str, float] = {}
        for k in self.ks:
            for name in AGENT_KEYS:
                vals = np.concatenate(self._agent[k][name]) if self._agent[k][name] else np.zeros(0)
                out[f"{name}_{k}"] = float(vals.mean()) if vals.size else float("nan")
        out["num_scored_agents"] = self.num_scored_agents
        if self._joint:
            for name, chunks in self._joint.items():
                if name != "_count":
                    vals = np.concatenate(chunks)
                    out[name] = float(vals.mean()) if vals.size else float("nan")
            out["num_scored_scenes"] = int(sum(len(c) for c in self._joint["_count"]))
        return out


def summarize(
    pred: np.ndarray,
    prob: np.ndarray,
    gt: np.ndarray,
    scored_mask: Optional[np.ndarray] = None,
    ks: Sequence[int] = (1, 6),
    valid: Optional[np.ndarray] = None,
    miss_threshold: float = MISS_THRESHOLD_M,
) -> dict[str, float]:
    """Averaged per-agent metrics: minADE_k, minFDE_k, MR_k, MR_interaction_k,
    brier_minFDE_k for k in ks, and num_scored_agents. pred (..., K, T, 2), prob (..., K),
    gt (..., T, 2), scored_mask (...), valid (..., T)."""
    acc = Accumulator(ks, miss_threshold)
    acc.add(pred, prob, gt, scored_mask, valid)
    return acc.summary()


def summarize_joint(
    pred: np.ndarray,
    gt: np.ndarray,
    agent_mask: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
) -> dict[str, float]:
    """Joint metrics averaged over scored scenes: f"joint_minADE_{K}", f"joint_minFDE_{K}"
    and num_scored_scenes. pred (..., M, K, T, 2) (a single scene or padded scenes),
    gt (..., M, T, 2), agent_mask (..., M), valid (..., M, T)."""
    acc = Accumulator()
    acc.add_joint(pred, gt, agent_mask, valid)
    summary = acc.summary()
    return {k: v for k, v in summary.items() if k.startswith("joint_") or k == "num_scored_scenes"}


# --------------------------------------------------------------------------- baseline


def constant_velocity(
    past: np.ndarray, past_valid: Optional[np.ndarray] = None, num_future: int = 30
) -> np.ndarray:
    """Constant-velocity forecast, (N, T_obs, 2) observed positions -> (N, 1, T_f, 2).

    The per-step velocity comes from the last two valid observed points (their step gap
    divides the displacement); with one valid point the velocity is zero. Future step t
    (1..T_f) lies t steps after the last observed step T_obs-1, extrapolated from the last
    valid point. Agents with no valid point get NaN. Use it as a K=1 prediction with
    probability 1 (`np.ones((N, 1))`).
    """
    past = np.asarray(past, dtype=np.float64)
    if past.ndim != 3 or past.shape[-1] != 2 or past.shape[1] < 1:
        raise ValueError(f"past must be (N, T_obs, 2) with T_obs >= 1, got {past.shape}")
    N, T_obs, _ = past.shape
    valid = np.ones((N, T_obs), bool) if past_valid is None else np.asarray(past_valid, bool)
    if valid.shape != (N, T_obs):
        raise ValueError(f"past_valid must be {(N, T_obs)}, got {valid.shape}")
    if num_future < 1:
        raise ValueError(f"num_future must be >= 1, got {num_future}")

    steps = np.arange(T_obs)
    rows = np.arange(N)
    last = (T_obs - 1) - np.argmax(valid[:, ::-1], axis=1)  # (N,)
    before = valid & (steps[None] < last[:, None])
    has_prev = before.any(axis=1)
    prev = (T_obs - 1) - np.argmax(before[:, ::-1], axis=1)
    p_last, p_prev = past[rows, last], past[rows, prev]  # (N, 2)
    gap = np.where(has_prev, last - prev, 1)[:, None]
    vel = np.where(has_prev[:, None], (p_last - p_prev) / gap, 0.0)  # (N, 2) per step
    ahead = (T_obs - 1 - last)[:, None] + np.arange(1, num_future + 1)[None]  # (N, T_f)
    out = p_last[:, None, :] + vel[:, None, :] * ahead[..., None]
    out[~valid.any(axis=1)] = np.nan
    return out[:, None]
