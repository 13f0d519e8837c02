"""Experiments tooling: the smoke budget end to end on synthetic scenes (the adaptive
variant, two seeds, a noise sweep; one variant only, as compilation dominates the time and
every variant runs the same code), the tables and JSON, rerun skipping, parameter counts,
the input-noise model, the validation-scene mirror on real INTERACTION data, the CLI."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from adapt_jax import experiments as ex
from adapt_jax.cli import main
from adapt_jax.data import synthetic, vectorize

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
INTERACTION = DATA / "interaction" / "recorded_trackfiles"

SEEDS = (0, 1)
SIGMAS = (0.0, 1.6)
VARIANTS = ("adaptive",)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "out"
    t0 = time.perf_counter()
    res = ex.run_experiments(out, experiments=("head", "noise"), variants=VARIANTS, seeds=SEEDS, budget="smoke",
                             data="synthetic", sigmas=SIGMAS, progress=False, log=lambda s: None)
    return out, res, time.perf_counter() - t0


def test_smoke_budget_writes_tables_and_json(smoke):
    out, res, _ = smoke
    assert set(res["variants"]) == set(VARIANTS)
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(res))
    for v in VARIANTS:
        r = res["variants"][v]
        assert [run["seed"] for run in r["runs"]] == list(SEEDS)
        for run in r["runs"]:
            assert run["steps"] == 6  # the smoke budget's num_steps, each run trained to the end
            wd = Path(run["workdir"])
            assert (wd / "eval.json").exists() and (wd / "experiment.json").exists()
            assert json.loads((wd / "config.json").read_text())["train"]["seed"] == run["seed"]
            for k in ex.TABLE_METRICS:
                assert np.isfinite(run["metrics"][k]), (v, k)
        # aggregation: mean and sample std over the seeds
        for k in ex.TABLE_METRICS:
            xs = [run["metrics"][k] for run in r["runs"]]
            assert r["mean"][k] == pytest.approx(np.mean(xs), rel=1e-12)
            assert r["std"][k] == pytest.approx(np.std(xs, ddof=1), rel=1e-9, abs=1e-15)
        assert r["latency"]["median_ms"] > 0 and r["latency"]["agents"] >= 1
    # different seeds train different models
    a = res["variants"]["adaptive"]["runs"]
    assert a[0]["metrics"]["minFDE_6"] != a[1]["metrics"]["minFDE_6"]
    md = (out / "results.md").read_text()
    assert "## Multi-agent prediction in the scene frame: adaptive vs static head" in md
    assert "## Component ablations" not in md  # not selected
    for v in VARIANTS:
        r = res["variants"][v]
        row = next(l for l in md.splitlines() if l.startswith(f"| {r['label']} |"))
        assert ex.format_cell(r["mean"]["minFDE_6"], r["std"]["minFDE_6"]) in row
        assert f"{r['parameters']:,}" in row
    assert "| constant velocity |" in md and "σ = 1.6" in md


def _param_count(variant: str) -> int:
    from adapt_jax.model.adapt import ADAPT
    from adapt_jax.train import init_params

    cfg = ex.variant_config(ex.base_config("synthetic"), ex.VARIANTS[variant], ex.BUDGETS["smoke"], 0)
    shapes = jax.eval_shape(lambda: init_params(ADAPT(cfg.model), jax.random.PRNGKey(0)))
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes)))


def test_parameter_counts_match_the_models(smoke):
    _, res, _ = smoke
    assert res["variants"]["adaptive"]["parameters"] == _param_count("adaptive")
    # the static head has no hypernetwork; a shared subgraph drops the agent encoder
    assert _param_count("static") < _param_count("adaptive")
    assert _param_count("shared_subgraphs") < _param_count("adaptive")
    assert _param_count("sequential") == _param_count("adaptive")


def test_noise_sweep_zero_reproduces_the_final_eval_and_is_deterministic(smoke):
    _, res, _ = smoke
    for v in VARIANTS:
        for run in res["variants"][v]["runs"]:
            clean, noisy = run["noise"]["0"], run["noise"]["1.6"]
            for k in ex.TABLE_METRICS:
                assert clean[k] == pytest.approx(run["metrics"][k], rel=1e-6), (v, k)
            assert clean["num_scored_agents"] == noisy["num_scored_agents"] == run["metrics"]["num_scored_agents"]
            assert noisy["minADE_6"] != clean["minADE_6"]
    assert set(res["variants"]["adaptive"]["noise_mean"]) == {"0", "1.6"}
    # the same noisy inputs again give the stored metrics
    from adapt_jax.checkpoint import restore_for_inference
    from adapt_jax.train import vectorize_options

    run = res["variants"]["adaptive"]["runs"][1]
    variables, cfg = restore_for_inference(run["workdir"], which="latest")
    val = ex.validation_scenes(cfg.data)
    assert len(val) == res["num_val_scenes"] == cfg.data.num_val
    again = ex.evaluate_dataset(cfg, variables, ex.NoisyScenes(val, 1.6, vectorize_options(cfg.data))).metrics
    for k in ex.TABLE_METRICS:
        assert again[k] == pytest.approx(run["noise"]["1.6"][k], rel=1e-9)


def test_rerun_skips_finished_runs(smoke):
    out, res, first = smoke
    ckpt = Path(res["variants"]["adaptive"]["runs"][0]["workdir"]) / "checkpoints"
    before = {p.name: p.stat().st_mtime_ns for p in ckpt.iterdir()}
    t0 = time.perf_counter()
    again = ex.run_experiments(out, experiments=("head", "noise"), variants=VARIANTS, seeds=SEEDS, budget="smoke",
                               data="synthetic", sigmas=SIGMAS, progress=False, log=lambda s: None)
    assert time.perf_counter() - t0 < first / 2
    assert {p.name: p.stat().st_mtime_ns for p in ckpt.iterdir()} == before
    for v in VARIANTS:
        assert again["variants"][v]["mean"] == res["variants"][v]["mean"]
        assert again["variants"][v]["noise_mean"] == res["variants"][v]["noise_mean"]


def test_input_noise_touches_only_observed_positions():
    scene = synthetic.generate(1, seed=3, max_agents=8)[0]
    sigma = 0.8
    noisy = ex.add_input_noise(scene, sigma, np.random.default_rng(0))
    T_obs = scene.num_observed
    obs = scene.valid[:, :T_obs]
    d = noisy.positions[:, :T_obs][obs] - scene.positions[:, :T_obs][obs]  # (n, 2)
    assert np.all(d != 0)
    np.testing.assert_array_equal(noisy.positions[:, T_obs:], scene.positions[:, T_obs:])
    np.testing.assert_array_equal(noisy.valid, scene.valid)
    assert noisy.lanes is scene.lanes
    assert ex.add_input_noise(scene, 0.0, np.random.default_rng(0)) is scene
    # the noise is N(0, sigma^2) per coordinate (many draws)
    big = np.concatenate([ex.add_input_noise(scene, sigma, np.random.default_rng(i)).positions[:, :T_obs][obs]
                          - scene.positions[:, :T_obs][obs] for i in range(200)])
    assert abs(big.mean()) < 0.02 and big.std() == pytest.approx(sigma, rel=0.03)
    assert abs(np.corrcoef(big[:, 0], big[:, 1])[0, 1]) < 0.03
    # NoisyScenes: deterministic per (sigma, index), the clean level equals plain vectorization
    vopts = dict(frame="scene", max_lane_distance=50.0, lane_metric="l1")
    a = ex.NoisyScenes([scene], 1.6, vopts)[0]
    b = ex.NoisyScenes([scene], 1.6, vopts)[0]
    np.testing.assert_array_equal(a.agent_vectors, b.agent_vectors)
    clean = ex.NoisyScenes([scene], 0.0, vopts)[0]
    np.testing.assert_array_equal(clean.agent_vectors, vectorize(scene, **vopts).agent_vectors)
    assert not np.array_equal(a.agent_vectors, clean.agent_vectors)
    # the targets are the exact future in the (noisy) frame: world = frame + origin
    valid = a.target_valid
    world = a.to_world(a.targets.astype(np.float64))[valid]
    exact = scene.positions[a.agent_index][:, T_obs:][valid]
    np.testing.assert_allclose(world, exact, atol=1e-3)


def test_variants_and_budgets_are_valid_configs():
    base = ex.base_config("synthetic")
    for b in ex.BUDGETS.values():
        for v in ex.VARIANTS.values():
            cfg = ex.variant_config(base, v, b, 5)
            assert cfg.train.seed == 5
    full = ex.variant_config(base, ex.VARIANTS["sequential"], ex.BUDGETS["full"], 0)
    assert full.model.interaction_order == "sequential" and full.model.depth >= 2  # else no difference
    assert ex.select_variants(["all"]) == list(ex.VARIANTS)
    assert ex.select_variants(["head"]) == ["adaptive", "static"]
    with pytest.raises(ex.ExperimentError, match="unknown variant 'nope'"):
        ex.select_variants(["head"], ["nope"])
    with pytest.raises(ex.ExperimentError, match="unknown experiment"):
        ex.select_variants(["tables"])
    assert ex.mean_std([1.0, 3.0]) == (2.0, pytest.approx(np.sqrt(2)))
    assert ex.mean_std([1.0]) == (1.0, None)
    assert ex.format_cell(1.23456, 0.0123) == "1.235 ± 0.012" and ex.format_cell(None, None) == "–"
    assert ex.median_agents_index([5, 2, 9, 2, 7]) == 0  # sorted 2 2 5 7 9: the median 5


def test_tables_say_how_many_seeds_a_noise_cell_averages_and_which_agents_are_scored():
    metrics = lambda x: {"minADE_6": x, "minFDE_6": 2 * x, "MR_6": 0.1, "num_scored_agents": 7}  # noqa: E731
    runs = [dict(seed=0, metrics=metrics(1.0), noise={}),  # seed 0 without a sweep
            dict(seed=1, metrics=metrics(3.0), noise={"0.4": metrics(5.0)}),
            dict(seed=2, metrics=metrics(2.0), noise={"0.4": metrics(7.0)})]
    agg = ex.aggregate(runs)
    assert agg["noise_runs"] == {"0.4": 2} and agg["noise_mean"]["0.4"]["minADE_6"] == 6.0
    assert agg["mean"]["minADE_6"] == 2.0
    results = dict(seeds=[0, 1, 2], experiments=["head", "noise"], data=dict(format="synthetic"),
                   variants={"adaptive": dict(label="ADAPT", parameters=10, latency=None, runs=runs, **agg)})
    md = ex.format_tables(results)
    assert "6.000 ± 1.414 (2 of 3 seeds)" in md and "multi-agent (every scored agent)" in md
    assert "single-agent (the focal agent of each scene)" in ex.format_tables(dict(results, multi_agent=False))
    full = [dict(r, noise={"0.4": metrics(5.0)}) for r in runs]
    assert "of 3 seeds" not in ex.format_tables(dict(results, variants={"adaptive": dict(
        label="ADAPT", parameters=10, latency=None, runs=full, **ex.aggregate(full))}))


@pytest.mark.realdata
def test_validation_scenes_mirror_build_datasets_on_interaction():
    if not INTERACTION.is_dir():
        pytest.skip(f"INTERACTION recordings not found under {DATA} (set ADAPT_DATA_DIR)")
    from adapt_jax.train import build_datasets, vectorize_options

    assert ex.resolve_data(str(DATA)) == ("interaction", str(INTERACTION.resolve()))
    cfg = ex.variant_config(ex.base_config(str(DATA)), ex.VARIANTS["adaptive"], ex.BUDGETS["smoke"], 0)
    assert cfg.data.format == "interaction" and cfg.data.max_scenes == 16 and cfg.data.cache_dir is None
    _, val = build_datasets(cfg.data, train=False)
    raw = ex.validation_scenes(cfg.data)
    assert len(raw) == len(val) > 0
    for scene, vs in zip(raw, val):
        mine = vectorize(scene, **vectorize_options(cfg.data))
        assert mine.scenario_id == vs.scenario_id
        np.testing.assert_array_equal(mine.agent_vectors, vs.agent_vectors)


def test_cli_tables_only_and_errors(smoke, tmp_path, capsys):
    out, _, _ = smoke
    (out / "results.md").unlink()
    assert main(["experiments", "--tables-only", "--out", str(out)]) == 0
    assert (out / "results.md").read_text() == ex.format_tables(json.loads((out / "results.json").read_text()))
    assert "adaptive vs static head" in capsys.readouterr().out
    assert main(["experiments", "--variants", "nope", "--data", "synthetic", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "unknown variant 'nope'" in err and len(err.strip().splitlines()) == 1
    assert main(["experiments", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "no INTERACTION track files" in capsys.readouterr().err
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "experiments.py"), "--help"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--budget {smoke,full}" in r.stdout
