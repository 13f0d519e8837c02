"""adapt_jax.testing: the adaptive head passes every property; broken heads fail the right one."""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import pytest

from adapt_jax.model.heads import AdaptiveHead, StaticHead
from adapt_jax.model.mlp import MLP
from adapt_jax.testing import adaptive_head_recompute, check_dynamic_head


def test_the_adaptive_head_passes_every_property():
    report = check_dynamic_head(AdaptiveHead(12), recompute=adaptive_head_recompute)
    report.raise_if_failed()
    assert all(c.passed for c in report.checks), str(report)


class SceneWeights(nn.Module):
    """Broken: one weight set per scene, generated from the mean over its agents."""

    @nn.compact
    def __call__(self, f):
        w = MLP(f.shape[-1], residual=True, name="mlp")(f.mean(axis=-2, keepdims=True))
        W = nn.Dense(12 * f.shape[-1], name="weight_layer1")(w).reshape(*w.shape[:-1], 12, f.shape[-1])
        W = jnp.broadcast_to(W, (*f.shape[:-1], 12, f.shape[-1]))
        self.sow("intermediates", "W1", W)
        self.sow("intermediates", "W2", W[..., :12])
        return jnp.einsum("...oi,...i->...o", W, f)


class UnusedBias(AdaptiveHead):
    """Broken: generates b2 but never adds it."""

    @nn.compact
    def __call__(self, f):
        d_in, d_out = f.shape[-1], self.out_dim
        w = MLP(d_in, residual=True, name="mlp")(f)
        W1 = nn.Dense(d_in * d_out, name="weight_layer1")(w).reshape(*w.shape[:-1], d_out, d_in)
        W2 = nn.Dense(d_out * d_out, name="weight_layer2")(w).reshape(*w.shape[:-1], d_out, d_out)
        nn.Dense(d_out, name="bias2")(w)  # computed, not used
        self.sow("intermediates", "W1", W1)
        self.sow("intermediates", "W2", W2)
        return jnp.einsum("...oi,...i->...o", W2, jnp.maximum(jnp.einsum("...oi,...i->...o", W1, f), 0))


def test_a_head_with_one_weight_set_per_scene_is_caught():
    report = check_dynamic_head(SceneWeights())
    assert {"per_agent_weights", "agent_independence", "padding", "jacobian_per_agent"} <= set(report.failed)
    assert report["permutation"].passed and report["jit"].passed
    with pytest.raises(AssertionError, match="per_agent_weights"):
        report.raise_if_failed()


def test_a_dead_parameter_and_a_wrong_recompute_are_caught():
    report = check_dynamic_head(UnusedBias(12), recompute=adaptive_head_recompute)
    assert set(report.failed) == {"weights_recompute", "parameters_used"}, str(report)
    assert "bias2" in report["parameters_used"].detail


def test_a_static_head_has_no_generated_weights():
    report = check_dynamic_head(StaticHead(12))
    assert report.failed == ["per_agent_weights"] and "sows nothing" in report["per_agent_weights"].detail
