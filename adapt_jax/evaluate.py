"""Validation: the model and the constant-velocity baseline over batches, with the benchmark metrics.

Metrics are computed in the batch's normalized frame. Both frames are rigid transforms of
the world (scene frame: a translation; agent frame: a translation and a rotation), so
distances and therefore every metric equal their world values; evaluation never scales.

Scored agents: multi-agent runs score `Batch.scored` (per agent and jointly per scene);
single-agent runs score the focal agent in slot 0. Probabilities are softmax(logits / 0.3).

Shapes: B scenes, A agent slots, Va vectors per agent, K modes, T future steps.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from adapt_jax import inference
from adapt_jax.batch import Batch
from adapt_jax.data.vectorize import A_PRE_X, A_TIME, A_X
from adapt_jax.loss import adapt_loss, loss_mask, scored_mask
from adapt_jax.metrics import Accumulator, constant_velocity, joint_metrics_np
from adapt_jax.model.adapt import ADAPT, PackBudget, PackedStep

PROB_TEMPERATURE = 0.3  # evaluation probabilities: softmax(logits / 0.3)
DT = 0.1  # s between steps in every supported benchmark (10 Hz)
# MR_k: the 2 m (Argoverse) miss rate; MR_interaction_k: the INTERACTION benchmark's
# heading-frame miss rate (adapt_jax.metrics).
AGENT_KEYS = ("minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6",
              "MR_interaction_1", "MR_interaction_6", "brier_minFDE_6",
              "num_scored_agents", "num_scenes")
JOINT_KEYS = ("joint_minADE_6", "joint_minFDE_6")


def eval_keys(multi_agent: bool) -> tuple[str, ...]:
    """The keys of one metric set in eval.json (model and constant_velocity alike)."""
    return AGENT_KEYS + (JOINT_KEYS if multi_agent else ())


# --------------------------------------------------------------------------- baseline


def past_positions(batch: Batch, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """Observed positions of every agent slot on the observed time grid, rebuilt from the
    agent vectors: vector k holds its start point in columns 0, 1, its end point in 2, 3 and
    the end point's timestamp in column 4. The grid's last step is the scene's latest
    observed timestamp; an end point lands `round((t_last - t) / dt)` steps before it, the
    first vector's start point one step before its end point.

    -> past (B, A, Va + 1, 2) float64, valid (B, A, Va + 1) bool."""
    vec = np.asarray(batch.agent_vectors, np.float64)  # (B, A, Va, F)
    vmask = np.asarray(batch.agent_vector_mask, bool)  # (B, A, Va)
    B, A, Va, _ = vec.shape
    T_obs = Va + 1
    t = np.where(vmask, vec[..., A_TIME], -np.inf)
    t_last = t.max(axis=(1, 2), keepdims=True)  # (B, 1, 1) latest observed timestamp
    t_last = np.where(np.isfinite(t_last), t_last, 0.0)
    grid = (T_obs - 1) - np.rint((t_last - np.where(vmask, vec[..., A_TIME], 0.0)) / dt).astype(np.int64)
    grid = np.clip(grid, 1, T_obs - 1)  # (B, A, Va) grid step of each end point
    past = np.zeros((B, A, T_obs, 2))
    valid = np.zeros((B, A, T_obs), bool)
    b, a, k = np.nonzero(vmask)
    past[b, a, grid[b, a, k]] = vec[b, a, k, A_X : A_X + 2]
    valid[b, a, grid[b, a, k]] = True
    has = vmask[..., 0]  # the first vector's start point
    b, a = np.nonzero(has)
    g0 = grid[b, a, 0] - 1
    past[b, a, g0] = vec[b, a, 0, A_PRE_X : A_PRE_X + 2]
    valid[b, a, g0] = True
    return past, valid


def constant_velocity_batch(batch: Batch, dt: float = DT) -> np.ndarray:
    """(B, A, 1, T, 2) constant-velocity forecasts of every agent slot (0 for empty slots)."""
    past, valid = past_positions(batch, dt)
    B, A, T_obs, _ = past.shape
    T = np.asarray(batch.targets).shape[-2]
    cv = constant_velocity(past.reshape(B * A, T_obs, 2), valid.reshape(B * A, T_obs), num_future=T)
    return np.nan_to_num(cv.reshape(B, A, 1, T, 2))


# --------------------------------------------------------------------------- accumulation


class MetricSet:
    """Accumulates one predictor's metrics over batches."""

    def __init__(self, multi_agent: bool):
        self.multi_agent = multi_agent
        self.acc = Accumulator(ks=(1, 6))
        self.num_scenes = 0

    def add(self, trajectories: np.ndarray, probs: np.ndarray, batch: Batch, scored: np.ndarray) -> None:
        """trajectories (B, A, K, T, 2), probs (B, A, K), scored (B, A) bool."""
        gt = np.asarray(batch.targets)
        valid = np.asarray(batch.target_valid, bool)
        self.acc.add(trajectories, probs, gt, scored, valid)
        if self.multi_agent:
            joint = joint_metrics_np(trajectories, gt, valid, scored)
            K = trajectories.shape[-3]
            # K = 1 (the baseline): its one mode is the minimum over any budget, so it is
            # reported under the K = 6 names like the per-agent metrics are.
            joint = {(k.replace(f"_{K}", "_6") if k.startswith("joint_") else k): v
                     for k, v in joint.items()}
            self.acc.add_joint_values(joint)
        self.num_scenes += int(np.asarray(batch.agent_mask, bool).any(axis=1).sum())

    def summary(self) -> dict[str, float]:
        s = self.acc.summary()
        s["num_scenes"] = self.num_scenes
        out = {k: s.get(k, float("nan")) for k in eval_keys(self.multi_agent)}
        out["num_scored_agents"] = int(out["num_scored_agents"])
        return out


# --------------------------------------------------------------------------- model


def make_eval_step(model: ADAPT, multi_agent: bool, mesh: Optional[Mesh] = None,
                   pack_vectors: bool = True) -> PackedStep:
    """Jitted (variables, batch) -> dict(loss, n, trajectories (B, A, K, T, 2), probs (B, A, K)).
    With a mesh the batch is sharded on its leading axis, the variables are replicated and so
    are the outputs (every process of a multi-host run can read the whole batch's).
    `pack_vectors`: see `adapt_jax.train.make_train_step` (the fused inference passes of
    `adapt_jax.inference` need no pack)."""
    pack_vectors = pack_vectors and inference.uses_pack(model.config)

    def step(variables, batch: Batch, pack: Optional[PackBudget]):
        out = inference.forward(model, variables, batch, pack)
        loss, terms = adapt_loss(out, batch, multi_agent)
        n = loss_mask(batch, multi_agent).sum()  # the loss's weight in the mean over batches
        probs = jax.nn.softmax(out.logits / PROB_TEMPERATURE, axis=-1)
        return dict(loss=loss, n=n, trajectories=out.trajectories, probs=probs, **terms)

    if mesh is None:
        return PackedStep(jax.jit(step, static_argnums=2), 1, pack_vectors, rows=model.config.cpu_kernels)
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    return PackedStep(jax.jit(step, static_argnums=2, in_shardings=(repl, data), out_shardings=repl),
                      mesh.devices.size, pack_vectors, rows=model.config.cpu_kernels)


def make_predict_step(model: ADAPT, mesh: Optional[Mesh] = None, pack_vectors: bool = True) -> PackedStep:
    """Jitted (variables, batch) -> (trajectories (B, A, K, T, 2), probs (B, A, K)); needs
    no ground truth (batches of scenes without a future work). `mesh`: as in
    `make_eval_step`."""
    pack_vectors = pack_vectors and inference.uses_pack(model.config)

    def step(variables, batch: Batch, pack: Optional[PackBudget]):
        out = inference.forward(model, variables, batch, pack)
        return out.trajectories, jax.nn.softmax(out.logits / PROB_TEMPERATURE, axis=-1)

    if mesh is None:
        return PackedStep(jax.jit(step, static_argnums=2), 1, pack_vectors, rows=model.config.cpu_kernels)
    if model.config.cpu_kernels and mesh.devices.size > 1:  # each device its own rows (adapt_jax.kernels)
        whole = step

        def step(variables, batch: Batch, pack: Optional[PackBudget]):
            return jax.shard_map(lambda v, b: whole(v, b, pack and pack.per_device()), mesh=mesh,
                                 in_specs=(P(), P("data")), out_specs=P("data"), check_vma=False)(variables, batch)
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    return PackedStep(jax.jit(step, static_argnums=2, in_shardings=(repl, data), out_shardings=repl),
                      mesh.devices.size, pack_vectors, rows=model.config.cpu_kernels)


@dataclasses.dataclass
class Example:
    """One evaluated scene kept for plotting (numpy, normalized frame)."""

    batch: Batch  # this scene alone, leading axis 1
    trajectories: np.ndarray  # (A, K, T, 2)
    probs: np.ndarray  # (A, K)
    scored: np.ndarray  # (A,) bool
    name: str = ""  # the scene's name, when the batches came with their scenes


@dataclasses.dataclass
class EvalResult:
    metrics: dict[str, float]  # eval_keys(multi_agent)
    constant_velocity: dict[str, float]
    loss: float  # mean validation loss, weighted by scored agents like the training loss
    examples: list[Example]

    def to_json(self) -> dict[str, Any]:
        """The eval.json layout: the model's metrics (`eval_keys`) and the same keys under
        "constant_velocity"."""
        return dict(self.metrics, constant_velocity=dict(self.constant_velocity))


def _take(batch: Batch, i: int) -> Batch:
    return jax.tree.map(lambda x: np.asarray(x)[i : i + 1], batch)


def evaluate(
    eval_step,
    variables: dict,
    batches: Iterable,
    *,
    multi_agent: bool,
    put=None,
    max_batches: Optional[int] = None,
    num_examples: int = 0,
    plan=None,
) -> EvalResult:
    """Runs `eval_step` (from `make_eval_step`) over `batches`: numpy `Batch`es, or
    (batch, scenes) pairs (then examples carry the scene names). `put(batch)` places a
    batch on the devices (e.g. sharded); `num_examples` real scenes are kept for plots;
    `plan` (`input_pipeline.PackPlan`): the packing budgets of the batches."""
    model_set, cv_set = MetricSet(multi_agent), MetricSet(multi_agent)
    loss_sum, n_sum = 0.0, 0.0
    examples: list[Example] = []
    for i, item in enumerate(batches):
        if max_batches is not None and i >= max_batches:
            break
        batch, scenes = item if isinstance(item, tuple) else (item, None)
        on_device = put(batch) if put else batch
        if plan is not None:
            out = jax.device_get(eval_step(variables, on_device, pack=plan.budget(batch)))
        elif isinstance(eval_step, PackedStep):  # the budget from the host copy
            out = jax.device_get(eval_step(variables, on_device, pack=eval_step.pack_for(batch)))
        else:
            out = jax.device_get(eval_step(variables, on_device))
        scored = np.asarray(scored_mask(batch, multi_agent))  # (B, A)
        traj = np.asarray(out["trajectories"], np.float64)
        probs = np.asarray(out["probs"], np.float64)
        model_set.add(traj, probs, batch, scored)
        cv = constant_velocity_batch(batch)
        cv_set.add(cv, np.ones(cv.shape[:3]), batch, scored)
        n = float(out["n"])
        if n > 0 and math.isfinite(float(out["loss"])):
            loss_sum += float(out["loss"]) * n
            n_sum += n
        real = np.flatnonzero(np.asarray(batch.agent_mask, bool).any(axis=1))
        for j in real[: max(0, num_examples - len(examples))]:
            name = scenes[j].name if scenes is not None and j < len(scenes) else ""
            examples.append(Example(_take(batch, int(j)), traj[j], probs[j], scored[j], name))
    return EvalResult(
        metrics=model_set.summary(),
        constant_velocity=cv_set.summary(),
        loss=loss_sum / n_sum if n_sum else float("nan"),
        examples=examples,
    )


def format_table(result: dict[str, Any]) -> str:
    """A two-column text table of an eval.json-style dict (model vs constant velocity)."""
    cv = result.get("constant_velocity", {})
    keys = [k for k in result if k not in ("constant_velocity",) and not isinstance(result[k], dict)]
    width = max(len(k) for k in keys) if keys else 10

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            return f"{v:d}"
        return f"{float(v):.4f}"

    lines = [f"{'metric':<{width}}  {'model':>10}  {'const. vel.':>11}"]
    lines.append("-" * len(lines[0]))
    for k in keys:
        lines.append(f"{k:<{width}}  {fmt(result[k]):>10}  {fmt(cv.get(k)):>11}")
    return "\n".join(lines)
