"""The command line explains itself: every option has help, --version, usage errors exit 2."""
from __future__ import annotations

import argparse

import pytest

from adapt_jax.cli import build_parser, main


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def test_every_option_of_every_command_has_help():
    parser = build_parser()
    missing = []
    for name, sub in [("adapt-jax", parser), *_subparsers(parser).items()]:
        for action in sub._actions:
            if action.option_strings and not isinstance(action, argparse._HelpAction) and not action.help:
                missing.append(f"{name} {'/'.join(action.option_strings)}")
    assert not missing, missing


def test_version_names_the_packages_devices_and_kernels(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("adapt-jax ") and "jax " in out and "flax " in out and "devices:" in out
    assert "C++ kernels:" in out


def test_predict_without_data_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "ckpt").mkdir()
    code = main(["predict", "--checkpoint", str(tmp_path / "ckpt"), "--out", str(tmp_path / "p.npz")])
    assert code == 2
    assert "--data FORMAT:PATH" in capsys.readouterr().err


def test_unknown_format_is_a_usage_error_listing_the_formats(tmp_path, capsys):
    code = main(["eval", "--checkpoint", str(tmp_path), "--data", "nuscenes:x"])
    assert code == 2
    assert "interaction" in capsys.readouterr().err


def test_print_config_prints_the_resolved_config(capsys):
    import json

    assert main(["train", "--print-config", "--set", "train.num_steps=7"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["train"]["num_steps"] == 7 and set(cfg) == {"model", "data", "train"}


def test_benchmark_outside_a_checkout_is_a_usage_error(tmp_path, monkeypatch, capsys):
    from adapt_jax import cli

    monkeypatch.setattr(cli, "__file__", str(tmp_path / "site-packages" / "adapt_jax" / "cli.py"))
    assert main(["benchmark", "--quick"]) == 2
    err = capsys.readouterr().err
    assert "the benchmark runs from a checkout of adapt-jax (benchmark/speed.py)" in err
    assert err.count("\n") == 1 and "Traceback" not in err
