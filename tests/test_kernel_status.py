"""What the C++ kernels say when they cannot run, and what a run records then."""
from __future__ import annotations

import dataclasses
import warnings

import pytest

from adapt_jax import kernels
from adapt_jax.model.adapt import ModelConfig, resolve_cpu_kernels

GXX_OUTPUT = """In file included from layer_norm.cc:3:
layer_norm.cc:3:10: fatal error: dense.h: No such file or directory
    3 | #include "dense.h"
      |          ^~~~~~~~~
compilation terminated.
"""


def test_the_compiler_message_is_its_first_error_line():
    assert kernels.compiler_error(GXX_OUTPUT) == "layer_norm.cc:3:10: fatal error: dense.h: No such file or directory"
    assert kernels.compiler_error("ld: something odd\n") == "ld: something odd"
    assert kernels.compiler_error("") == "(no output)"


def test_a_failing_build_names_the_compiler_error(tmp_path, monkeypatch):
    fake = tmp_path / "fake-g++"
    fake.write_text("#!/bin/sh\necho 'x.cc:1:1: error: expected a declaration' >&2\necho 'one more' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("ADAPT_KERNEL_CACHE", str(tmp_path / "cache"))
    msg = kernels._build(str(fake), "layer_norm.cc", ())
    assert isinstance(msg, str) and msg.endswith("failed: x.cc:1:1: error: expected a declaration"), msg


def test_auto_turns_the_kernels_off_with_one_line_where_they_cannot_run(monkeypatch):
    monkeypatch.setattr(kernels, "status", lambda: "the C++ kernels need a CPU with AVX-512 (no avx512f)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg, reason = resolve_cpu_kernels(ModelConfig(cpu_kernels=None))
    assert cfg.cpu_kernels is False and "AVX-512" in reason
    assert [str(w.message) for w in caught] == [f"model.cpu_kernels=auto: off, {reason}"]
    # a model whose heads are not 16 wide: off without a warning (nothing about the machine)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg, reason = resolve_cpu_kernels(ModelConfig(hidden=32, num_heads=4, cpu_kernels=None))
    assert cfg.cpu_kernels is False and "16 features" in reason and not caught
    assert resolve_cpu_kernels(ModelConfig(cpu_kernels=False))[0].cpu_kernels is False


def test_an_explicit_request_on_heads_of_another_width_is_refused():
    with pytest.raises(ValueError, match="heads of 16 features"):
        resolve_cpu_kernels(dataclasses.replace(ModelConfig(), num_heads=4, cpu_kernels=True))


def test_auto_is_on_where_the_kernels_build():
    if kernels.status() is not None:
        pytest.skip(f"the kernels cannot run here: {kernels.status()}")
    cfg, reason = resolve_cpu_kernels(ModelConfig(cpu_kernels=None))
    assert cfg.cpu_kernels is True and reason is None


def test_the_setting_reads_auto_true_and_false():
    from adapt_jax.config import load_config

    assert load_config("interaction", []).model.cpu_kernels is None  # the shipped configs: auto
    for text, value in (("auto", None), ("true", True), ("false", False)):
        assert load_config("interaction", [f"model.cpu_kernels={text}"]).model.cpu_kernels is value
