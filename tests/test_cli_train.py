"""The `adapt-jax` command line: train end to end on a tiny synthetic config, eval and
predict (world coordinates) on its checkpoint, and one-line errors."""
from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from adapt_jax import data
from adapt_jax.batch import empty_batch
from adapt_jax.checkpoint import save_params_checkpoint
from adapt_jax.cli import CLIError, main
from adapt_jax.config import Config, DataConfig, TrainConfig, load_config
from adapt_jax.evaluate import eval_keys
from adapt_jax.model.adapt import ADAPT, ModelConfig

pytestmark = pytest.mark.slow  # end-to-end CLI

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"

# the same model and step-shaping values as tests/test_train.py's tiny config, so that a
# shared pytest process compiles the training step once
TINY = [
    "model.hidden=16", "model.num_heads=2", "model.depth=1", "model.subgraph_depth=1", "model.dropout=0.1",
    "data.num_train=12", "data.num_val=4", "data.load_options.max_agents=6",
    "data.max_lane_distance=15", "data.agent_buckets=8", "data.lane_buckets=64", "data.prefetch=2",
    "train.batch_size=4", "train.num_steps=8", "train.learning_rate=1e-3", "train.log_every=2",
    "train.eval_every=4", "train.checkpoint_every=3", "train.keep_last=2", "train.num_plots=2",
]


def _set(*items):
    out = []
    for item in items:
        out += ["--set", item]
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("cli") / "run"
    code = main(["train", "--config", str(REPO / "configs" / "synthetic.py"), *_set(*TINY),
                 "--workdir", str(workdir), "--no-progress"])
    assert code == 0
    return workdir


def test_train_writes_checkpoints_eval_and_plots(trained, capsys):
    wd = trained
    assert load_config(wd / "config.json", []) == load_config(None, TINY)
    steps = sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [6, 8]  # keep_last=2 of 3, 6, 8 (the final step)
    assert [p.name for p in (wd / "best").iterdir() if p.name.isdigit()]
    ev = json.loads((wd / "eval.json").read_text())
    keys = set(eval_keys(multi_agent=True))
    assert keys == {"minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6",
                    "MR_interaction_1", "MR_interaction_6",
                    "num_scored_agents", "num_scenes", "joint_minADE_6", "joint_minFDE_6"}
    assert set(ev) == keys | {"constant_velocity", "runtime"} and set(ev["constant_velocity"]) == keys
    assert ev["num_scenes"] == 4 and ev["num_scored_agents"] > 0
    assert ev["constant_velocity"]["num_scored_agents"] == ev["num_scored_agents"]
    for k in keys - {"num_scenes", "num_scored_agents"}:
        assert np.isfinite(ev[k]) and np.isfinite(ev["constant_velocity"][k]), k
    plots = sorted(p.name for p in (wd / "plots").glob("*.png"))
    assert plots == ["learning_curve.png", "loss.png", "scene_00.png", "scene_01.png"]  # validations at 4 and 8
    for p in (wd / "plots").glob("*.png"):
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 10_000
    log = [json.loads(l) for l in (wd / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [2, 4, 6, 8]
    assert [r["step"] for r in log if r["kind"] == "val"] == [4, 8]
    assert all(np.isfinite(r["loss"]) for r in log if r["kind"] == "train")


def test_eval_reproduces_the_final_metrics(trained, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    code = main(["eval", "--checkpoint", str(trained), "--which", "latest", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "minFDE_6" in printed and "const. vel." in printed
    got, want = json.loads(out.read_text()), json.loads((trained / "eval.json").read_text())
    assert set(got) == set(want)
    for k in eval_keys(True):
        assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-6), k
        assert got["constant_velocity"][k] == pytest.approx(want["constant_velocity"][k], rel=1e-9), k


def test_predict_maps_back_to_world_coordinates(tmp_path, capsys):
    # An agent-frame model (rotated frames) with random weights: the world-frame FDE of the
    # saved predictions against the scenes read independently must equal `eval`'s.
    cfg = Config(
        model=ModelConfig(hidden=16, num_heads=2, depth=1, subgraph_depth=1, head="static"),
        data=DataConfig(format="synthetic", frame="agent", load_options={"max_agents": 6},
                        max_lane_distance=15.0, agent_buckets=(8,), lane_buckets=(64,)),
        train=TrainConfig(batch_size=4, multi_agent=False),
    )
    shapes = jax.eval_shape(ADAPT(cfg.model).init, jax.random.PRNGKey(0), empty_batch(1, 1, 1, 1, 1))
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: (0.3 * rng.normal(size=s.shape)).astype(s.dtype), dict(shapes))
    ckpt = tmp_path / "conv"
    save_params_checkpoint(ckpt, variables, cfg)

    preds, plots = tmp_path / "preds.npz", tmp_path / "plots"
    code = main(["predict", "--checkpoint", str(ckpt), "--format", "synthetic", "--out", str(preds),
                 "--max-scenes", "5", "--batch-size", "4", "--plot", str(plots), "--max-plots", "2"])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    z = np.load(preds)
    scenes = list(itertools.islice(data.load("synthetic", None, **cfg.data.load_options), 5))
    assert list(z["scenario_id"]) == [s.scenario_id for s in scenes]
    N = len(z["scene_index"])
    assert z["trajectories"].shape == (N, 6, 30, 2) and z["probabilities"].shape == (N, 6)
    np.testing.assert_allclose(z["probabilities"].sum(-1), 1.0, rtol=1e-5)
    fdes = []
    for s, scene in enumerate(scenes):
        rows = np.flatnonzero(z["scene_index"] == s)
        assert set(z["agent_id"][rows]) <= set(scene.agent_ids)
        focal = rows[z["is_focal"][rows]]
        assert len(focal) == 1 and z["agent_id"][focal[0]] == scene.agent_ids[scene.focal]
        truth = scene.positions[scene.focal, -1]  # world frame, last future step
        fdes.append(np.linalg.norm(z["trajectories"][focal[0], :, -1] - truth, axis=-1).min())
        # predictions start near the agent's world position, not near the origin
        assert np.linalg.norm(z["origin"][s] - scene.positions[scene.focal, scene.num_observed - 1]) < 1e-6
    assert sorted(p.suffix for p in plots.iterdir()) == [".png", ".png"]

    metrics = tmp_path / "m.json"
    code = main(["eval", "--checkpoint", str(ckpt), "--data", "synthetic", "--max-scenes", "5",
                 "--batch-size", "4", "--out", str(metrics)])
    assert code == 0
    ev = json.loads(metrics.read_text())
    assert ev["num_scored_agents"] == 5 and "joint_minFDE_6" not in ev
    assert ev["minFDE_6"] == pytest.approx(float(np.mean(fdes)), rel=1e-4)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train", "--config", "does/not/exist.py"], "does/not/exist.py: no such config file"),
        (["train", "--set", "train.batchsize=3"], "did you mean 'train.batch_size'"),
        (["train", "--set", "train.batch_size=many"], "train.batch_size: expected an int"),
        (["train", "--set", "data.format=kitti"], "unknown data format 'kitti'"),
        (["eval", "--checkpoint", "/no/such/run"], "/no/such/run: no such checkpoint folder"),
        (["predict", "--checkpoint", "/no/such/run", "--format", "av2", "--input", ".", "--out", "p.npz"],
         "no such checkpoint folder"),
    ],
)
def test_errors_are_one_line(argv, needle, capsys):
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("adapt-jax: error: ") and needle in err


def test_errors_on_a_real_checkpoint(trained, tmp_path, capsys):
    cases = [  # usage errors exit 2, the others 1
        (["eval", "--checkpoint", str(trained), "--data", "kitti:/x"], "unknown data format 'kitti'", 2),
        (["predict", "--checkpoint", str(trained), "--format", "kitti", "--input", ".", "--out", "p.npz"],
         "unknown data format 'kitti'; valid formats: argoverse1, av2, interaction, synthetic", 2),
        (["predict", "--checkpoint", str(trained), "--format", "argoverse1", "--input",
          str(tmp_path / "missing"), "--out", "p.npz"], f"{tmp_path / 'missing'}: no such file or folder", 1),
        (["eval", "--checkpoint", str(trained), "--data", "interaction:"],
         "the PATH of --data FORMAT:PATH is required", 2),
        (["eval", "--checkpoint", str(trained), "--data", ":/x"], "the FORMAT of --data FORMAT:PATH is required", 2),
        (["eval", "--checkpoint", str(tmp_path)], "no config.json", 1),
        (["train", "--workdir", str(trained), *_set(*TINY, "train.seed=3")], "different config", 1),
    ]
    for argv, needle, code in cases:
        assert main(argv) == code, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and needle in err, (argv, err)


def test_usage_errors_and_debug(capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--checkpoint" in err
    with pytest.raises(CLIError, match="no such checkpoint folder"):
        main(["--debug", "eval", "--checkpoint", "/no/such/run"])
    with pytest.raises(CLIError):
        main(["eval", "--checkpoint", "/no/such/run", "--debug"])


def test_python_dash_m_entry_point():
    proc = subprocess.run([sys.executable, "-m", "adapt_jax", "--help"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0
    for cmd in ("train", "eval", "predict"):
        assert cmd in proc.stdout


def test_eval_json_says_what_ran_and_tensorboard_has_the_scalars(trained):
    ev = json.loads((trained / "eval.json").read_text())
    rt = ev["runtime"]
    assert rt["cpu_kernels"] is False and "16 features" in rt["cpu_kernels_off_reason"]  # 8-wide heads
    assert rt["devices"] == jax.device_count() and rt["microbatches"] == 1 and rt["num_steps"] == 8
    assert rt["steps_per_s"] > 0 and 0 <= rt["data_wait_fraction"] < 1 and rt["wall_s"] > 0
    assert rt["jax"] == jax.__version__ and "commit" in rt
    events = list((trained / "tensorboard").glob("events.out.tfevents.*"))
    assert events
    from tensorboardX.proto import event_pb2  # read back what was written
    from tensorboard_records import read_records

    tags = set()
    for path in events:
        for record in read_records(path):
            e = event_pb2.Event.FromString(record)
            tags |= {v.tag for v in e.summary.value}
    assert {"train/loss", "train/lr", "train/grad_norm", "train/steps_per_s", "val/minFDE_6",
            "val_final/minADE_6"} <= tags


def test_a_finished_run_started_again_does_nothing_and_fresh_starts_over(trained, tmp_path, capsys):
    import shutil

    wd = tmp_path / "again"
    shutil.copytree(trained, wd)
    log_before, eval_before = (wd / "log.jsonl").read_text(), (wd / "eval.json").read_text()
    args = ["train", "--config", str(REPO / "configs" / "synthetic.py"), *_set(*TINY), "--workdir", str(wd)]
    capsys.readouterr()
    assert main(args) == 0
    assert "holds a finished run (8 steps): nothing to do" in capsys.readouterr().err
    assert (wd / "log.jsonl").read_text() == log_before and (wd / "eval.json").read_text() == eval_before
    assert main(args + ["--fresh", "--no-progress"]) == 0
    rows = [json.loads(l) for l in (wd / "log.jsonl").read_text().splitlines()]
    assert len(rows) == len(log_before.splitlines())  # retrained from step 0, no duplicate rows
    assert sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()) == [6, 8]
