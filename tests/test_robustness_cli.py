"""CLI errors: every subcommand (train, eval, predict, convert, compare-torch) given a
missing path, a wrong format, a checkpoint of the other head or a config typo exits
non-zero with one clear line on stderr (no traceback unless --debug)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from adapt_jax.checkpoint import save_params_checkpoint
from adapt_jax.cli import main
from adapt_jax.config import config_to_dict, save_config
from test_checkpoint import tiny_cfg, variables_of

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC = str(REPO / "configs" / "synthetic.py")


def assert_one_line_error(capsys, code: int, *needles: str, status: int = 1) -> str:
    out = capsys.readouterr()
    assert code == status, (code, out.err[-2000:])
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.err, out.err[-2000:]
    assert lines[0].startswith("adapt-jax: error: "), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """Converted checkpoints of a tiny model: `static` (static head, agent frame), `other_head`
    (its params, but a config.json that says adaptive head), `typo` (config.json with a
    misspelt key), and an empty Argoverse 1 folder."""
    root = tmp_path_factory.mktemp("ckpts")
    cfg = tiny_cfg(head="static")
    import dataclasses

    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, frame="agent"),
                              train=dataclasses.replace(cfg.train, multi_agent=False))
    static = root / "static"
    save_params_checkpoint(static, variables_of(cfg), cfg)
    other = root / "other_head"
    shutil.copytree(static, other)
    save_config(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, head="adaptive")), other / "config.json")
    typo = root / "typo"
    shutil.copytree(static, typo)
    d = config_to_dict(cfg)
    d["train"]["batchsize"] = d["train"].pop("batch_size")
    (typo / "config.json").write_text(json.dumps(d))
    empty = root / "no_csvs"
    empty.mkdir()
    return dict(static=static, other_head=other, typo=typo, empty=empty)


# --------------------------------------------------------------------------- train


@pytest.mark.parametrize("argv, needles", [
    (["train", "--config", "/no/such/config.py"], ["/no/such/config.py: no such config file"]),
    (["train", "--config", SYNTHETIC, "--set", "data.format=interaction", "--set", "data.load_options={}",
      "--set", "data.path=/no/such/tracks"], ["/no/such/tracks: no such file or folder"]),
    (["train", "--config", SYNTHETIC, "--set", "data.format=kitti"],
     ["unknown data format 'kitti'", "valid formats: argoverse1, av2, interaction, synthetic"]),
    (["train", "--config", SYNTHETIC, "--set", "train.batchsize=4"], ["unknown key 'train.batchsize'",
                                                                      "did you mean 'train.batch_size'"]),
    (["train", "--config", SYNTHETIC, "--set", "model.hiden=16"], ["did you mean 'model.hidden'"]),
], ids=["missing-config", "missing-data", "wrong-format", "typo", "typo-model"])
def test_train_errors(argv, needles, capsys, tmp_path):
    assert_one_line_error(capsys, main(argv + ["--workdir", str(tmp_path / "run"), "--no-progress"]), *needles)


def test_train_on_a_workdir_of_the_other_head(capsys, tmp_path):
    """A workdir holding the static-head model of configs/synthetic.py, trained with the
    config itself (adaptive head): refused, naming the key; with the same head it is an
    inference checkpoint, which cannot be resumed either."""
    from adapt_jax.config import load_config

    small = ["model.hidden=16", "model.num_heads=2", "data.num_train=8", "data.num_val=4"]
    static = load_config(SYNTHETIC, small + ["model.head=static"])
    wd = tmp_path / "run"
    save_params_checkpoint(wd, variables_of(static), static)
    sets = [x for item in small for x in ("--set", item)]
    code = main(["train", "--config", SYNTHETIC, *sets, "--workdir", str(wd), "--no-progress"])
    assert_one_line_error(capsys, code, f"{wd} holds a run with a different config",
                          "model.head: 'static' in the run, 'adaptive' now")
    code = main(["train", "--config", SYNTHETIC, *sets, "--set", "model.head=static", "--workdir", str(wd),
                 "--no-progress"])
    assert_one_line_error(capsys, code, f"{wd.absolute() / 'checkpoints' / '0'}: an inference checkpoint "
                                        "(no optimizer state) cannot be resumed")


def test_train_config_file_with_a_typo(capsys, tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from adapt_jax.config import Config\n\ndef config():\n    return Config(modle=None)\n")
    code = main(["train", "--config", str(bad), "--workdir", str(tmp_path / "run")])
    assert_one_line_error(capsys, code, f"{bad}: config() failed: TypeError", "'modle'")


# --------------------------------------------------------------------------- eval and predict


def _eval(ck, *data):
    return ["eval", "--checkpoint", str(ck), *data]


def _predict(ck, *data, out="p.npz"):
    return ["predict", "--checkpoint", str(ck), *data, "--out", out]


CASES = {  # name: checkpoints -> (argv, what the line must say)
    "missing-checkpoint": lambda c: (_eval("/no/such/run"), ["/no/such/run: no such checkpoint folder"]),
    "missing-data": lambda c: (_eval(c["static"], "--data", "interaction:/no/such/tracks"),
                               ["/no/such/tracks: no such file or folder"]),
    "wrong-format": lambda c: (_eval(c["static"], "--data", "kitti:/x"), ["unknown data format 'kitti'"]),
    "wrong-format-input": lambda c: (_eval(c["static"], "--format", "argoverse1", "--input", str(c["empty"])),
                                     [f"{c['empty']}: folder holds no .csv files"]),
    "other-head": lambda c: (_eval(c["other_head"], "--data", "synthetic"),
                             [str(c["other_head"] / "checkpoints" / "0"), "parameters do not match the config's model",
                              "params/trajectory_decoder/"]),
    "config-typo": lambda c: (_eval(c["typo"], "--data", "synthetic"),
                              [str(c["typo"] / "config.json"), "unknown key 'train.batchsize'",
                               "did you mean 'train.batch_size'"]),
    "predict-missing-checkpoint": lambda c: (_predict("/no/such/run", "--format", "synthetic"),
                                             ["/no/such/run: no such checkpoint folder"]),
    "predict-missing-data": lambda c: (_predict(c["static"], "--format", "av2", "--input", "/no/such/av2"),
                                       ["/no/such/av2: no such file or folder"]),
    "predict-wrong-format": lambda c: (_predict(c["static"], "--format", "kitti", "--input", "."),
                                       ["unknown data format 'kitti'"]),
    "predict-other-head": lambda c: (_predict(c["other_head"], "--format", "synthetic"),
                                     ["parameters do not match the config's model", "params/trajectory_decoder/"]),
    "predict-config-typo": lambda c: (_predict(c["typo"], "--format", "synthetic"), ["unknown key 'train.batchsize'"]),
    "predict-missing-ex-list": lambda c: (_predict(c["static"], "--official-ex-list", "/no/such.ex_list"),
                                          ["/no/such.ex_list: no such file"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_eval_and_predict_errors(case, ckpts, capsys, tmp_path):
    argv, needles = CASES[case](ckpts)
    if argv[0] == "predict":
        argv[-1] = str(tmp_path / "p.npz")
    usage = case in ("wrong-format", "predict-wrong-format")  # a command line that cannot run: status 2
    assert_one_line_error(capsys, main(argv), *needles, status=2 if usage else 1)
    assert not (tmp_path / "p.npz").exists()


# --------------------------------------------------------------------------- convert and compare-torch


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """Official-layout torch checkpoints of both heads, an ex_list and garbage files."""
    pytest.importorskip("torch")
    from test_cli_interop import _official_checkpoint

    root = tmp_path_factory.mktemp("official")
    _official_checkpoint(root / "static.pt", multi_agent=False)
    _official_checkpoint(root / "adaptive.pt", multi_agent=True)
    (root / "notes.txt").write_text("this is not a checkpoint\n")
    (root / "empty.pt").write_bytes(b"")
    (root / "garbage.ex_list").write_bytes(b"\x80\x04not a pickle")
    return root


def test_convert_errors(official, capsys, tmp_path):
    out = str(tmp_path / "conv")
    cases = [
        (["convert", "--from-official", "/no/such.pt", "--out", out], ["/no/such.pt: no such checkpoint file"]),
        (["convert", "--from-official", str(official / "garbage.ex_list"), "--out", out],
         [str(official / "garbage.ex_list"), "refused by torch.load(weights_only=True)"]),
        (["convert", "--from-official", str(official / "adaptive.pt"), "--out", out],
         ["state_dict does not match the official static (single-agent) ADAPT model: missing keys"]),
        (["convert", "--from-official", str(official / "static.pt"), "--multi-agent", "--out", out],
         ["state_dict does not match the official adaptive (multi-agent) ADAPT model: missing keys"]),
    ]
    for argv, needles in cases:
        assert_one_line_error(capsys, main(argv), *needles)
        assert not (tmp_path / "conv").exists(), argv


@pytest.mark.parametrize("name", ["notes.txt", "empty.pt"])
def test_convert_a_file_that_is_no_checkpoint(name, official, capsys, tmp_path):
    code = main(["convert", "--from-official", str(official / name), "--out", str(tmp_path / "conv")])
    assert_one_line_error(capsys, code, str(official / name))


def test_compare_torch_errors(official, ckpts, capsys):
    cases = [
        (["compare-torch", "--official", "/no/such.pt"], ["/no/such.pt: no such checkpoint file"]),
        (["compare-torch", "--checkpoint", "/no/such/run"], ["/no/such/run: no such checkpoint folder"]),
        (["compare-torch", "--ex-list", "/no/such.ex_list"], ["/no/such.ex_list"]),
        (["compare-torch", "--ex-list", str(official / "garbage.ex_list")],
         [f"{official / 'garbage.ex_list'}: not a readable ex_list file"]),
        (["compare-torch", "--official", str(official / "adaptive.pt")],
         ["Error(s) in loading state_dict for TorchADAPT: Missing key(s) in state_dict"]),
        (["compare-torch", "--checkpoint", str(ckpts["typo"])], ["unknown key 'train.batchsize'"]),
        (["compare-torch", "--checkpoint", str(ckpts["other_head"])], ["parameters do not match the config's model"]),
    ]
    for argv, needles in cases:
        line = assert_one_line_error(capsys, main(argv), *needles)
        assert len(line) < 700, line


@pytest.mark.parametrize("argv", [
    ["convert", "--from-official", "x.pt"],  # no --out
    ["convert", "--from-official", "x.pt", "--out", "d", "--multiagent"],
    ["compare-torch", "--official", "a.pt", "--checkpoint", "b"],
    ["eval", "--checkpoint", "x", "--which", "newest"],
    ["predict", "--checkpoint", "x", "--out", "p.npz", "--batch-size", "many"],
    ["train", "--confg", SYNTHETIC],
    ["trian"],
])
def test_usage_errors_are_one_line_with_status_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ": error: " in err[0] and err[0].endswith("(see --help)"), err


# --------------------------------------------------------------------------- --debug


@pytest.mark.parametrize("argv", [
    ["train", "--config", "/no/such/config.py"],
    ["eval", "--checkpoint", "/no/such/run"],
    ["predict", "--checkpoint", "/no/such/run", "--format", "synthetic", "--out", "p.npz"],
    ["convert", "--from-official", "/no/such.pt", "--out", "conv"],
    ["compare-torch", "--checkpoint", "/no/such/run"],
])
def test_debug_shows_the_exception(argv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv[0] in ("convert", "compare-torch"):
        pytest.importorskip("torch")
    for debug_argv in (argv + ["--debug"], ["--debug"] + argv):
        with pytest.raises(Exception) as e:
            main(debug_argv)
        assert "no such" in str(e.value)


def test_the_installed_command_exits_1_with_one_line_and_a_traceback_with_debug(tmp_path):
    argv = [sys.executable, "-m", "adapt_jax", "eval", "--checkpoint", str(tmp_path / "missing")]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f"adapt-jax: error: {tmp_path / 'missing'}: no such checkpoint folder"]
    proc = subprocess.run(argv + ["--debug"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback (most recent call last)" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("adapt_jax.cli.CLIError: ")


AV1_CSV = (Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
           / "argoverse1" / "forecasting" / "1.csv")


@pytest.mark.skipif(not AV1_CSV.exists(), reason=f"{AV1_CSV} not found")
def test_the_installed_command_reports_a_skipped_file_as_one_warning_line(ckpts, tmp_path):
    """A bad file in an input folder: predictions for the rest, one `adapt-jax: warning:`
    line naming it and one with the count, no Python warning source lines."""
    folder = tmp_path / "av1"
    folder.mkdir()
    shutil.copy(AV1_CSV, folder / "1.csv")
    (folder / "2.csv").write_text("TIMESTAMP,TRACK_ID\nnot,a forecasting file\n")
    argv = [sys.executable, "-m", "adapt_jax", "predict", "--checkpoint", str(ckpts["static"]),
            "--format", "argoverse1", "--input", str(folder), "--out", str(tmp_path / "p.npz")]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    warnings_ = [l for l in proc.stderr.splitlines() if "warning" in l.lower()]
    assert any(l.startswith("adapt-jax: warning: skipping") and "2.csv" in l for l in warnings_), proc.stderr
    assert any(l.startswith("adapt-jax: warning: ") and "1 of 2" in l for l in warnings_), proc.stderr
    assert all(l.startswith("adapt-jax: warning: ") for l in warnings_), proc.stderr
    assert (tmp_path / "p.npz").exists()
