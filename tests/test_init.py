"""Initialization: the official model's (torch nn.Linear) U(±1/sqrt(fan_in)) by default."""
import jax
import numpy as np
import pytest
from flax import traverse_util

from adapt_jax.model import ADAPT, ModelConfig
from adapt_jax.model.init import torch_like
from adapt_jax.train import init_params


def _flat(cfg):
    return traverse_util.flatten_dict(init_params(ADAPT(cfg), jax.random.PRNGKey(0)))


def test_every_linear_layer_is_uniform_within_one_over_sqrt_fan_in():
    flat = _flat(ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2))
    layers = {p[:-1] for p in flat if p[-1] == "kernel"}
    assert len(layers) > 20
    for layer in layers:
        kernel = np.asarray(flat[layer + ("kernel",)])
        bound = 1 / np.sqrt(kernel.shape[0])
        assert np.abs(kernel).max() <= bound and np.abs(kernel).max() > 0.9 * bound, layer
        # uniform: std bound/sqrt(3), not the normal's bound
        assert abs(kernel.std() - bound / np.sqrt(3)) < 0.1 * bound, layer
        if layer + ("bias",) in flat:
            bias = np.asarray(flat[layer + ("bias",)])
            assert np.abs(bias).max() <= bound and np.any(bias != 0), layer
    norms = [p for p in flat if "norm" in p[-2]]
    assert norms and all(np.all(flat[p] == (1.0 if p[-1] == "scale" else 0.0)) for p in norms)
    key = ("interaction_module", "AA_0", "multiheadattention", "key")
    assert key + ("kernel",) in flat and key + ("bias",) not in flat  # no bias is added where there is none


def test_layers_draw_independently_and_flax_init_is_kept_on_request():
    flat = _flat(ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2))
    a = np.asarray(flat[("agent_subgraph", "layers_0", "layer1", "kernel")])
    b = np.asarray(flat[("lane_subgraph", "layers_0", "layer1", "kernel")])
    assert a.shape == b.shape and not np.allclose(a, b)
    again = _flat(ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2))
    assert all(np.array_equal(again[k], v) for k, v in flat.items())
    plain = _flat(ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2, init="flax"))
    assert np.all(np.asarray(plain[("agent_subgraph", "layers_0", "layer1", "bias")]) == 0)
    with pytest.raises(ValueError, match="model.init"):
        ModelConfig(init="xavier").validate()


def test_torch_like_keeps_shapes_and_dtypes():
    params = {"dense": {"kernel": np.zeros((7, 3), np.float32), "bias": np.zeros((3,), np.float32)},
              "norm": {"scale": np.ones((3,), np.float32), "bias": np.zeros((3,), np.float32)}}
    out = torch_like(params, jax.random.PRNGKey(1))
    assert out["dense"]["kernel"].shape == (7, 3) and out["dense"]["kernel"].dtype == np.float32
    assert np.all(np.asarray(out["norm"]["bias"]) == 0) and np.all(np.asarray(out["norm"]["scale"]) == 1)
