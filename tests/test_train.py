"""Training: the official schedule, the jitted step (guard, 1 vs 4 devices), exact
stop-and-resume, the non-finite stop, and the evaluation helpers (constant velocity,
metric accumulation)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adapt_jax.checkpoint import Checkpointer, restore_for_inference
from adapt_jax.config import Config, ConfigError, DataConfig, TrainConfig
from adapt_jax.data import Lane, Scene, collate, vectorize
from adapt_jax.evaluate import (
    EvalResult,
    constant_velocity_batch,
    eval_keys,
    evaluate,
    past_positions,
)
from adapt_jax.model.adapt import ModelConfig
from adapt_jax import train as T

REPO = Path(__file__).resolve().parents[1]


def tiny_config(**train) -> Config:
    """A model and data small enough to compile and run in seconds."""
    base = dict(batch_size=4, num_steps=8, learning_rate=1e-3, log_every=2, eval_every=4,
                checkpoint_every=3, keep_last=2, num_plots=0)
    return Config(
        model=ModelConfig(hidden=16, num_heads=2, depth=1, subgraph_depth=1),
        data=DataConfig(num_train=12, num_val=4, load_options={"max_agents": 6},
                        max_lane_distance=15.0, agent_buckets=(8,), lane_buckets=(64,), prefetch=2),
        train=TrainConfig(**{**base, **train}),
    )


# --------------------------------------------------------------------------- schedule


def test_schedule_drops_by_gamma_at_70_and_90_percent():
    tc = TrainConfig(learning_rate=1e-3, num_steps=100)
    lr = T.lr_schedule(tc)
    expect = {0: 1e-3, 69: 1e-3, 70: 1.5e-4, 89: 1.5e-4, 90: 2.25e-5, 99: 2.25e-5, 1000: 2.25e-5}
    for step, want in expect.items():
        assert float(lr(step)) == pytest.approx(want, rel=1e-6), step


def test_adam_uses_the_schedule_step_by_step():
    # With a constant gradient every Adam update has magnitude lr(step) (m̂/√v̂ = 1).
    tc = TrainConfig(learning_rate=0.5, num_steps=10, milestones=(0.3, 0.6), gamma=0.1)
    tx, schedule = T.make_optimizer(tc)
    params = {"w": jnp.zeros(3)}
    opt = tx.init(params)
    for step in range(10):
        updates, opt = tx.update({"w": jnp.ones(3)}, opt, params)
        want = 0.5 * (0.1 ** ((step >= 3) + (step >= 6)))
        np.testing.assert_allclose(np.asarray(updates["w"]), -want, rtol=1e-4)  # float32 bias correction
        assert float(schedule(step)) == pytest.approx(want, rel=1e-6)


def test_resume_with_more_steps_warns_that_the_drops_move(tmp_path):
    from adapt_jax.config import save_config

    cfg = Config(train=TrainConfig(num_steps=100))
    save_config(cfg, tmp_path / "config.json")
    longer = Config(train=TrainConfig(num_steps=200))
    with pytest.warns(UserWarning, match=r"from steps \[70, 90\] to \[140, 180\]"):
        T._check_resume_config(tmp_path, longer)
    other = Config(train=TrainConfig(num_steps=200, learning_rate=1.0))
    with pytest.raises(ConfigError, match="train.learning_rate"), pytest.warns(UserWarning):
        T._check_resume_config(tmp_path, other)


def test_coinciding_milestones_compound():
    lr = T.lr_schedule(TrainConfig(learning_rate=1.0, num_steps=1, milestones=(0.7, 0.9), gamma=0.5))
    assert float(lr(0)) == pytest.approx(0.25)


# --------------------------------------------------------------------------- step


def _batches(cfg: Config, n: int):
    train_ds, _ = T.build_datasets(cfg.data)
    spec = T.bucket_spec(cfg.data)
    B = cfg.train.batch_size
    return [collate([train_ds[j] for j in range(i * B, (i + 1) * B)], spec, B) for i in range(n)]


def test_train_step_metrics_and_the_non_finite_guard():
    cfg = tiny_config()
    mesh = T.make_mesh()
    steps = T.compiled_steps(cfg.model, T._step_key(cfg.train), mesh)
    state, step_fn = T.init_state(steps.model, steps.tx, 0, mesh, steps.init), steps.train_step
    put = T.batch_putter(mesh)
    good, = _batches(cfg, 1)
    state, m = step_fn(state, put(good))
    m = jax.device_get(m)
    assert set(m) == {"loss", "loss_reg", "loss_cls", "loss_end", "grad_norm", "lr", "finite"}
    assert bool(m["finite"]) and int(state.step) == 1
    assert m["loss"] == pytest.approx(m["loss_reg"] + m["loss_cls"] + m["loss_end"], rel=1e-5)
    assert m["grad_norm"] > 0 and m["lr"] == pytest.approx(1e-3)

    before = jax.tree.map(np.array, jax.device_get(state))
    bad = good.replace(targets=np.full_like(good.targets, np.nan))
    state, m = step_fn(state, put(bad))  # the input state is donated; the output must equal it
    assert not bool(m["finite"]) and not np.isfinite(float(m["loss"]))
    after = jax.device_get(state)
    assert int(after.step) == 1
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
        assert np.array_equal(x, np.asarray(y))


_DEVICES_SCRIPT = textwrap.dedent("""
    import dataclasses, json, os, sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np, optax
    from adapt_jax import train as T
    from adapt_jax.model.adapt import ADAPT
    from adapt_jax.config import ConfigError
    from test_train import tiny_config, _batches

    assert jax.device_count() == 4, jax.devices()
    cfg = tiny_config(batch_size=8, learning_rate=0.05)
    # dropout off: its RNG doubles the compile time of the two meshes' steps (dropout with
    # resume is covered in-process by test_stop_and_resume_is_bitwise_equal...)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dropout=0.0),
                              data=dataclasses.replace(cfg.data, num_train=16))
    batches = _batches(cfg, 2)
    out = {{}}
    # SGD, not Adam: a parameter whose true gradient is 0 (the mode-score output bias:
    # softmax cross-entropy gradients sum to 0 over the modes) gets float32 reduction-order
    # noise that Adam's m/sqrt(v) scales up to +-lr, in any two programs. SGD keeps the
    # parameters a faithful record of the gradients. The sharding is the same either way.
    # One head of 16 features, so that the C++ kernels (model.cpu_kernels) apply too.
    model_cfg = dataclasses.replace(cfg.model, num_heads=1)
    model, schedule = ADAPT(model_cfg), T.lr_schedule(cfg.train)
    tx = optax.sgd(schedule)
    from adapt_jax import kernels
    out["kernels"] = kernels.status()
    # "4flat": each device its own rows in 2 microbatches, one flat gradient all-reduce;
    # "4kern": the C++ kernels, which run per device (the flat step by default)
    variants = [("1", 1, model, {{}}), ("4", 4, model, {{}}),
                ("4flat", 4, model, dict(flat_all_reduce=True, microbatches=2))]
    if out["kernels"] is None:
        variants.append(("4kern", 4, ADAPT(dataclasses.replace(model_cfg, cpu_kernels=True)), {{}}))
    for name, n, m_, kw in variants:
        mesh = T.make_mesh(jax.devices()[:n])
        step_fn = T.make_train_step(m_, tx, schedule, True, mesh, **kw)
        state = T.init_state(m_, tx, 0, mesh)
        put = T.batch_putter(mesh)
        losses, norms = [], []
        for b in batches:
            sharded = put(b)
            assert len(sharded.agent_vectors.sharding.device_set) == n
            assert sharded.agent_vectors.addressable_shards[0].data.shape[0] == 8 // n
            state, m = step_fn(state, sharded)
            losses.append(float(m["loss"])); norms.append(float(m["grad_norm"]))
        leaf = jax.tree.leaves(state.params)[0]
        assert leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == n
        hlo = step_fn.fn.lower(state, sharded, step_fn.pack_for(b)).compile().as_text()
        shapes = [l.split(" = ", 1)[1].split(" all-reduce")[0] for l in hlo.splitlines()
                  if " all-reduce(" in l or " all-reduce-start(" in l]
        np.savez(os.path.join({out!r}, f"params{{name}}.npz"),
                 *[np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))])
        out[name] = dict(losses=losses, norms=norms, step=int(state.step), all_reduces=shapes)
        if name == "1":
            trained = jax.device_get(state.params)
    # prediction (`adapt-jax predict`'s step) sharded over the 4 devices vs on one, and with
    # the C++ kernels on 4 devices (under shard_map), all with the parameters the one-device
    # step trained (the same on every machine, with or without the kernels)
    from adapt_jax.evaluate import make_predict_step
    variables = {{"params": trained}}
    preds = {{}}
    runs = [(1, model), (4, model)] + ([("4kern", variants[-1][2])] if out["kernels"] is None else [])
    for n, m_ in runs:
        mesh = T.make_mesh(jax.devices()[:4 if n == "4kern" else n])
        step = make_predict_step(m_, mesh)
        traj, probs = step(T.replicate(variables, mesh), T.batch_putter(mesh)(batches[0]),
                           pack=step.pack_for(batches[0]))
        assert len(traj.sharding.device_set) == mesh.devices.size
        preds[n] = (np.asarray(traj), np.asarray(probs))
    real = np.asarray(batches[0].agent_mask)  # padded slots' outputs are not defined
    for n in preds:
        if n != 1:
            out[f"predict_traj_diff_{{n}}"] = float(np.abs(preds[n][0] - preds[1][0])[real].max())
            out[f"predict_prob_diff_{{n}}"] = float(np.abs(preds[n][1] - preds[1][1])[real].max())
    out["predict_traj_scale"] = float(np.abs(preds[1][0])[real].max())
    out["predict_prob_scale"] = float(np.abs(preds[1][1])[real].max())
    try:
        T.check_batch_size(6, T.make_mesh())
        out["error"] = None
    except ConfigError as e:
        out["error"] = str(e)
    print("RESULT", json.dumps(out))
""")


@pytest.mark.slow
def test_one_device_and_four_host_devices_agree(tmp_path):
    script = _DEVICES_SCRIPT.format(tests=str(REPO / "tests"), out=str(tmp_path))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    one = out["1"]
    p1 = np.load(tmp_path / "params1.npz")
    for name in ("4", "4flat") + (("4kern",) if out["kernels"] is None else ()):
        four = out[name]
        assert one["step"] == four["step"] == 2
        np.testing.assert_allclose(four["losses"], one["losses"], rtol=1e-5, err_msg=name)
        np.testing.assert_allclose(four["norms"], one["norms"], rtol=1e-4, err_msg=name)
        p4 = np.load(tmp_path / f"params{name}.npz")
        assert len(p1.files) == len(p4.files) > 10
        for k in p1.files:
            np.testing.assert_allclose(p4[k], p1[k], rtol=1e-5, atol=1e-6, err_msg=f"{name} {k}")
    # XLA's partitioning all-reduces the gradient arrays as a tuple; the flat step all of
    # them (and the loss terms and weights) as one f32[n] buffer
    assert any(s.startswith("(") for s in out["4"]["all_reduces"]), out["4"]["all_reduces"]
    (flat,) = out["4flat"]["all_reduces"]
    assert flat.startswith("f32[") and flat.count(",") == 0, flat
    assert out["error"] is not None and "train.batch_size=6 is not divisible by the 4 devices" in out["error"]
    assert out["predict_traj_scale"] > 1.0 and out["predict_prob_scale"] > 0.2
    # Both to 1e-5 of their scale, as the losses and parameters above. The programs differ in
    # float32 reduction order only; the mode probabilities differed by 3.6e-7 to 1.13e-6
    # (plain and kernel models, two kernel builds, two parameter sets), which an absolute 1e-6
    # did not hold. One device's own noise is as large: the same 8 scenes predicted as two
    # batches of 4 differed from one batch of 8 by 1.3e-6 (probabilities of scale 1.0, this
    # test's model and steps; trajectories 1.5e-5 of scale 170).
    for n in ("4",) + (("4kern",) if out["kernels"] is None else ()):  # else: test_kernels.py skips, saying why
        assert out[f"predict_traj_diff_{n}"] <= 1e-5 * out["predict_traj_scale"], out
        assert out[f"predict_prob_diff_{n}"] <= 1e-5 * out["predict_prob_scale"], out
    if out["kernels"] is None:
        (flat,) = out["4kern"]["all_reduces"]  # the kernels' sharded step: one flat buffer
        assert flat.startswith("f32[") and flat.count(",") == 0, flat


def test_batch_size_must_divide_the_device_count():
    T.check_batch_size(3, T.make_mesh())  # one device: anything goes
    fake = type("M", (), {"devices": np.empty(4)})()
    with pytest.raises(ConfigError, match="not divisible by the 4 devices"):
        T.check_batch_size(6, fake)


# --------------------------------------------------------------------------- loop


def _log_records(workdir: Path):
    recs = [json.loads(l) for l in (workdir / "log.jsonl").read_text().splitlines()]
    for r in recs:  # wall-clock fields differ between runs
        r.pop("time_s", None)
        r.pop("steps_per_s", None)
        r.pop("data_wait_fraction", None)
    return recs


@pytest.mark.slow
def test_stop_and_resume_is_bitwise_equal_to_an_uninterrupted_run(tmp_path):
    cfg = tiny_config()  # dropout 0.1, scaling and static-agent-drop augmentation on
    full = T.train(cfg, tmp_path / "full", progress=False)
    # killed after step 5: the checkpoint of step 3 survives, steps 4-5 (and the best
    # checkpoint of the step-4 validation) are redone on resume
    stopped = T.train(cfg, tmp_path / "resumed", progress=False, stop_after=5)
    assert stopped == {"stopped_at": 5}
    assert Checkpointer(tmp_path / "resumed").latest_step() == 3
    resumed = T.train(cfg, tmp_path / "resumed", progress=False)

    a, _ = restore_for_inference(tmp_path / "full", which="latest")
    b, _ = restore_for_inference(tmp_path / "resumed", which="latest")
    la, lb = jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])
    assert len(la) == len(lb) > 10
    for x, y in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert resumed["runtime"]["resumed"] and not full["runtime"]["resumed"]
    drop = lambda d: {k: v for k, v in d.items() if k != "runtime"}  # noqa: E731 (wall times differ)
    assert drop(resumed) == drop(full)
    assert _log_records(tmp_path / "resumed") == _log_records(tmp_path / "full")
    best = lambda w: sorted(p.name for p in (w / "best").iterdir() if p.name.isdigit())
    assert best(tmp_path / "resumed") == best(tmp_path / "full")
    assert set(full) == set(eval_keys(True)) | {"constant_velocity", "runtime"}
    assert set(full["constant_velocity"]) == set(eval_keys(True))


def test_resume_refuses_a_different_config(tmp_path):
    cfg = tiny_config()
    T.train(cfg, tmp_path, progress=False, stop_after=3)
    other = Config(cfg.model, cfg.data, TrainConfig(**{**cfg.train.__dict__, "seed": 1}))
    with pytest.raises(ConfigError, match=r"different config \(train.seed: 0 in the run, 1 now\)"):
        T.train(other, tmp_path, progress=False)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_config(checkpoint_every=2, eval_every=0)  # every `put` is a training batch
    real_putter = T.batch_putter

    def poisoning_putter(mesh):
        put, count = real_putter(mesh), [0]

        def poisoned(batch):
            count[0] += 1
            if count[0] == 5:  # the batch of step 5
                batch = batch.replace(targets=np.full_like(batch.targets, np.nan))
            return put(batch)

        return poisoned

    monkeypatch.setattr(T, "batch_putter", poisoning_putter)
    with pytest.raises(T.NonFiniteError) as e:
        T.train(cfg, tmp_path, progress=False)
    last = tmp_path / "checkpoints" / "4"
    assert str(e.value) == f"non-finite loss at step 5; last good checkpoint: {last.absolute()}"
    ck = Checkpointer(tmp_path)
    assert ck.latest_step() == 4  # nothing was saved for the bad step
    ck.close()
    variables, cfg2 = restore_for_inference(tmp_path, which="latest")
    assert cfg2 == cfg
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(variables))
    assert not (tmp_path / "eval.json").exists()


# --------------------------------------------------------------------------- data


def test_synthetic_train_and_val_are_disjoint():
    cfg = tiny_config()
    train_ds, val_ds = T.build_datasets(cfg.data)
    assert (len(train_ds), len(val_ds)) == (12, 4)
    tr = {vs.scenario_id for vs in train_ds}
    va = {vs.scenario_id for vs in val_ds}
    assert len(tr) == 12 and len(va) == 4 and not tr & va


def test_hash_split_keeps_all_samples_of_a_scene_together():
    class VS:
        def __init__(self, sid):
            self.scenario_id = sid

    ds = [VS(f"s{i // 2}") for i in range(400)]  # two samples per scene (extra focals)
    train, val = T._split(ds, 0.25)
    assert len(train) + len(val) == 400 and 0.15 < len(val) / 400 < 0.35
    assert not {v.scenario_id for v in train} & {v.scenario_id for v in val}


# --------------------------------------------------------------------------- evaluation


def _line_scene(gap: bool = True) -> Scene:
    """Three agents moving at constant velocities; agent 1 misses observed step 3."""
    T_obs, T_fut = 6, 4
    t = np.arange(T_obs + T_fut)
    start = np.array([[0.0, 0.0], [10.0, -5.0], [-8.0, 3.0]])
    vel = np.array([[1.0, 0.5], [-0.5, 1.5], [0.0, -2.0]])
    pos = start[:, None] + vel[:, None] * t[None, :, None]
    valid = np.ones(pos.shape[:2], bool)
    if gap:
        valid[1, 3] = False
    valid[2, 0] = False  # agent 2 starts at step 1
    pos = np.where(valid[..., None], pos, np.nan)
    lane = Lane(centerline=np.array([[0.0, -20.0], [0.0, 20.0]]))
    return Scene(scenario_id="lines", agent_ids=np.array(["a", "b", "c"]), agent_types=np.array(["car"] * 3),
                 positions=pos, valid=valid, num_observed=T_obs, timestamps=0.1 * t, lanes=[lane],
                 scored=np.array([True, True, True]), focal=0).validate()


def test_past_positions_rebuild_the_observed_tracks_on_the_time_grid():
    scene = _line_scene()
    vs = vectorize(scene, frame="scene")
    batch = collate([vs], None, batch_size=2)
    past, valid = past_positions(batch)
    T_obs = scene.num_observed
    assert past.shape == (2, vs.num_agents, T_obs, 2)
    local = vs.agent_index  # kept agents in vectorized order
    frame = scene.positions[local, :T_obs] - vs.origin  # scene frame: a translation
    np.testing.assert_array_equal(valid[0], scene.valid[local, :T_obs])
    np.testing.assert_allclose(past[0][valid[0]], frame[valid[0]], atol=1e-4)
    assert not valid[1].any()  # the padded scene


def test_constant_velocity_is_exact_on_straight_lines():
    vs = vectorize(_line_scene(), frame="agent")  # a rotated frame: still a rigid map
    batch = collate([vs], None, batch_size=1)
    cv = constant_velocity_batch(batch)
    assert cv.shape == (1, 3, 1, 4, 2)
    np.testing.assert_allclose(cv[0, :, 0], batch.targets[0], atol=1e-4)


def test_evaluate_accumulates_model_and_baseline_metrics():
    vs = vectorize(_line_scene(), frame="scene")
    batch = collate([vs, vs], None, batch_size=3)  # two real scenes and one padding scene

    def perfect_step(variables, b):
        # mode 0 is the ground truth (p = 0.5), the others are 10 m off
        K = 6
        traj = np.repeat(np.asarray(b.targets)[:, :, None], K, axis=2).astype(np.float32)
        traj[:, :, 1:] += 10.0
        probs = np.full(traj.shape[:3], 0.1, np.float32)
        probs[:, :, 0] = 0.5
        return dict(loss=np.float32(1.0), n=np.float32(6), trajectories=traj, probs=probs)

    res = evaluate(perfect_step, {}, [batch], multi_agent=True, num_examples=5)
    assert isinstance(res, EvalResult)
    m, cv = res.metrics, res.constant_velocity
    assert list(m) == list(eval_keys(True)) and list(cv) == list(eval_keys(True))
    assert m["num_scenes"] == 2 and m["num_scored_agents"] == 6
    for k in ("minADE_1", "minFDE_1", "minADE_6", "minFDE_6", "MR_6", "joint_minADE_6", "joint_minFDE_6"):
        assert m[k] == pytest.approx(0.0, abs=1e-6), k
    assert m["brier_minFDE_6"] == pytest.approx(0.25, abs=1e-6)
    for k in ("minADE_1", "minFDE_6", "joint_minFDE_6"):  # straight lines: CV is exact too
        assert cv[k] == pytest.approx(0.0, abs=1e-4), k
    assert res.loss == pytest.approx(1.0)
    assert len(res.examples) == 2  # only the real scenes
    single = evaluate(perfect_step, {}, [batch], multi_agent=False)
    assert single.metrics["num_scored_agents"] == 2 and "joint_minADE_6" not in single.metrics
