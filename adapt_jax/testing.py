"""Functional tests for dynamic-weight (hypernetwork) heads, usable on any flax head.

A head maps per-agent features to per-agent outputs, `head.apply(variables, f) -> out`
with f (B, A, D) and out (B, A, O), and generates its own weights per agent from that
agent's features. `check_dynamic_head` runs the properties such a head must have and
reports each one:

  per_agent_weights      the weights it sows (`self.sow("intermediates", "W1", W)`) have one
                         set per agent, (B, A, ...), and two agents' sets differ
  weights_recompute      the output recomputed from the sown weights (`recompute`) equals it
  agent_independence     changing one agent's features changes only that agent's output
  permutation            permuting the agents permutes the outputs
  padding                extra agent slots (any values) leave the real agents' outputs alone
  batch_independence     a scene's outputs do not depend on the other scenes of the batch
  jit                    jax.jit(apply) equals apply
  vmap                   jax.vmap over scenes equals the batched call
  jacobian_per_agent     d out_i / d f_j = 0 for agents i != j (gradients stay per agent)
  parameters_used        every parameter gets a gradient from the output

    from adapt_jax.model.heads import AdaptiveHead
    from adapt_jax.testing import check_dynamic_head, adaptive_head_recompute

    report = check_dynamic_head(AdaptiveHead(12), recompute=adaptive_head_recompute)
    print(report)            # one line per property: ok / FAILED and why
    report.raise_if_failed()
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# recompute(params, f (B, A, D), intermediates {name: array}) -> out (B, A, O)
Recompute = Callable[[dict, jax.Array, dict], jax.Array]


@dataclasses.dataclass(frozen=True)
class Check:
    name: str
    passed: Optional[bool]  # None: skipped
    detail: str = ""


@dataclasses.dataclass(frozen=True)
class Report:
    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        return all(c.passed is not False for c in self.checks)

    @property
    def failed(self) -> list[str]:
        return [c.name for c in self.checks if c.passed is False]

    def __getitem__(self, name: str) -> Check:
        return next(c for c in self.checks if c.name == name)

    def __str__(self) -> str:
        width = max(len(c.name) for c in self.checks)
        status = {True: "ok", False: "FAILED", None: "skipped"}
        return "\n".join(f"{c.name:<{width}}  {status[c.passed]:<7}  {c.detail}".rstrip() for c in self.checks)

    def raise_if_failed(self) -> None:
        if not self.ok:
            raise AssertionError(f"dynamic-weight head fails {', '.join(self.failed)}:\n{self}")


def adaptive_head_recompute(params: dict, f: jax.Array, inter: dict) -> jax.Array:
    """`recompute` for heads laid out like `adapt_jax.model.heads.AdaptiveHead`: sown W1, W2,
    parameters bias1, bias2 (Dense on the hypernetwork's `mlp` output) and norm1:
    out = W2 · ReLU(LN(W1 · f + b1)) + b2."""
    p = params
    w = _residual_mlp(p["mlp"], f)
    b1 = w @ p["bias1"]["kernel"] + p["bias1"]["bias"]
    b2 = w @ p["bias2"]["kernel"] + p["bias2"]["bias"]
    h = jnp.einsum("...oi,...i->...o", inter["W1"], f) + b1
    mu = h.mean(-1, keepdims=True)
    var = ((h - mu) ** 2).mean(-1, keepdims=True)
    h = jnp.maximum((h - mu) / jnp.sqrt(var + 1e-5) * p["norm1"]["scale"] + p["norm1"]["bias"], 0.0)
    return jnp.einsum("...oi,...i->...o", inter["W2"], h) + b2


def _residual_mlp(p: dict, x: jax.Array) -> jax.Array:
    h = x @ p["layer1"]["kernel"] + p["layer1"]["bias"]
    mu = h.mean(-1, keepdims=True)
    var = ((h - mu) ** 2).mean(-1, keepdims=True)
    h = jnp.maximum((h - mu) / jnp.sqrt(var + 1e-5) * p["norm"]["scale"] + p["norm"]["bias"], 0.0)
    return jnp.concatenate([h, x], -1) @ p["layer2"]["kernel"] + p["layer2"]["bias"]


def _intermediates(state: dict, names: Sequence[str]) -> dict:
    """{name: the last sown value} found anywhere in the `intermediates` collection."""
    found: dict = {}

    def walk(tree):
        if isinstance(tree, dict) or hasattr(tree, "items"):
            for k, v in tree.items():
                if k in names and isinstance(v, (tuple, list)) and v:
                    found[k] = v[-1]
                else:
                    walk(v)

    walk(state.get("intermediates", {}))
    return found


def _close(a, b, atol: float, rtol: float) -> tuple[bool, float]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return False, float("inf")
    err = float(np.max(np.abs(a - b) / (atol + rtol * np.abs(b)))) if a.size else 0.0
    return err <= 1.0, float(np.max(np.abs(a - b))) if a.size else 0.0


def check_dynamic_head(
    head: nn.Module,
    *,
    input_dim: int = 133,
    batch: int = 3,
    agents: int = 5,
    seed: int = 0,
    weights: Sequence[str] = ("W1", "W2"),
    recompute: Optional[Recompute] = None,
    variables: Optional[dict] = None,
    atol: float = 1e-5,
    rtol: float = 1e-4,
    min_weight_difference: float = 1e-6,
) -> Report:
    """Runs the properties of the module docstring on `head` with random features
    f (batch, agents, input_dim) and returns a `Report`. `variables`: the head's (else
    initialized from `seed`); `weights`: the sown names of its generated weights (none:
    skip `per_agent_weights`); `recompute`: how the output follows from them (none: skip
    `weights_recompute`). Tolerances are float32's."""
    rng = np.random.default_rng(seed)
    f = jnp.asarray(rng.normal(size=(batch, agents, input_dim)), jnp.float32)
    if variables is None:
        variables = head.init(jax.random.PRNGKey(seed), f)
    apply = lambda x: head.apply(variables, x)  # noqa: E731
    out = apply(f)
    checks: list[Check] = []

    def add(name: str, passed: Optional[bool], detail: str = "") -> None:
        checks.append(Check(name, None if passed is None else bool(passed), detail))

    # per-agent weights, and the output they give
    out_sown, state = head.apply(variables, f, mutable=["intermediates"])
    inter = _intermediates(state, weights)
    if not weights:
        add("per_agent_weights", None, "no weight names given")
    elif set(inter) != set(weights):
        add("per_agent_weights", False, f"the head sows {sorted(inter) or 'nothing'}, expected {list(weights)} "
                                        f"(self.sow('intermediates', NAME, W))")
    else:
        bad = [n for n in weights if tuple(inter[n].shape[:2]) != (batch, agents)]
        if bad:
            add("per_agent_weights", False, f"{bad} not one per agent: shapes "
                                            f"{[tuple(inter[n].shape) for n in bad]}, expected ({batch}, {agents}, ...)")
        else:
            diffs = []
            for n in weights:
                w = np.asarray(inter[n], np.float64).reshape(batch * agents, -1)
                d = np.abs(w[:, None] - w[None]).max(-1)
                diffs.append(d[~np.eye(len(w), dtype=bool)].min())
            worst = float(min(diffs))
            add("per_agent_weights", worst > min_weight_difference,
                f"smallest difference between two agents' weights {worst:.3g}")
    if recompute is None or set(inter) != set(weights):
        add("weights_recompute", None, "no recompute function" if recompute is None else "no sown weights")
    else:
        try:
            ok, err = _close(recompute(variables["params"], f, inter), out_sown, atol, rtol)
            add("weights_recompute", ok, f"max |recomputed - output| {err:.3g}")
        except Exception as e:  # the head's parameters are not laid out as recompute expects
            add("weights_recompute", False, f"recompute failed: {type(e).__name__}: {e}")

    # agent independence: agent j's features change, the others' outputs stay
    j = agents // 2
    g = f.at[:, j].set(jnp.asarray(rng.normal(size=(batch, input_dim)), jnp.float32))
    out_g = apply(g)
    others = [a for a in range(agents) if a != j]
    ok, err = _close(out_g[:, others], out[:, others], atol, rtol)
    moved = float(np.abs(np.asarray(out_g[:, j]) - np.asarray(out[:, j])).max())
    add("agent_independence", ok and moved > 0, f"others moved by {err:.3g}; agent {j} by {moved:.3g}")

    perm = rng.permutation(agents)
    ok, err = _close(apply(f[:, perm]), out[:, perm], atol, rtol)
    add("permutation", ok, f"max |out(P f) - P out(f)| {err:.3g}")

    pad = jnp.concatenate([f, jnp.asarray(rng.normal(size=(batch, 3, input_dim)), jnp.float32)], axis=1)
    ok, err = _close(apply(pad)[:, :agents], out, atol, rtol)
    add("padding", ok, f"3 extra slots moved the real agents' outputs by {err:.3g}")

    alone = jnp.stack([apply(f[b : b + 1])[0] for b in range(batch)])
    ok, err = _close(alone, out, atol, rtol)
    add("batch_independence", ok, f"max |one scene alone - in the batch| {err:.3g}")

    ok, err = _close(jax.jit(apply)(f), out, atol, rtol)
    add("jit", ok, f"max |jit - eager| {err:.3g}")

    ok, err = _close(jax.vmap(lambda x: head.apply(variables, x[None])[0])(f), out, atol, rtol)
    add("vmap", ok, f"max |vmap - batched| {err:.3g}")

    # gradients: d out[:, i] / d f[:, k] over agents i != k, and every parameter reached
    i = 0
    jac = jax.jacrev(lambda x: apply(x)[0, i])(f)  # (O, B, A, D)
    cross = float(jnp.abs(jac[:, :, 1:]).max()) if agents > 1 else 0.0
    own = float(jnp.abs(jac[:, 0, 0]).max())
    other_scenes = float(jnp.abs(jac[:, 1:]).max()) if batch > 1 else 0.0
    add("jacobian_per_agent", cross == 0.0 and other_scenes == 0.0 and own > 0.0,
        f"agent {i}'s output: d/d(other agents) {cross:.3g}, d/d(other scenes) {other_scenes:.3g}, "
        f"d/d(itself) {own:.3g}")

    grads = jax.grad(lambda p: jnp.sum(head.apply({**variables, "params": p}, f) ** 2))(variables["params"])
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = ["/".join(str(getattr(k, "key", k)) for k in path) for path, g_ in flat if float(jnp.abs(g_).max()) == 0.0]
    add("parameters_used", not dead, f"no gradient: {dead}" if dead else f"{len(flat)} arrays all reached")
    return Report(tuple(checks))
