"""The benchmark's quick variant end to end: the JSON report is written with every section
and key, every timing is a finite positive number, and the scaling plot is a PNG.
No assertion on any time (the machine is shared). The official model is measured too when
ADAPT_OFFICIAL_REPO names a checkout of the authors' code."""
from __future__ import annotations

import collections
import json
import math
import os
import subprocess
import sys
import types
import unittest.mock
from pathlib import Path

import numpy as np
import pytest

import speed as bm  # benchmark/speed.py (pytest puts this folder on sys.path)

OFFICIAL = os.environ.get("ADAPT_OFFICIAL_REPO")
REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(os.environ.get("ADAPT_DATA_DIR", REPO.parent / "shared" / "data"))  # as the benchmark
TIMING_KEYS = ("median_s", "min_s", "max_s")


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _check_timing(entry: dict, where: str) -> None:
    for k in TIMING_KEYS:
        assert _positive(entry[k]), f"{where}.{k} = {entry.get(k)!r}"
    assert entry["times_s"] and all(map(_positive, entry["times_s"])), where
    assert entry["min_s"] <= entry["median_s"] <= entry["max_s"], where
    for k in ("rss_start_mb", "rss_peak_mb"):
        assert _positive(entry[k]), f"{where}.{k}"
    assert entry["rss_growth_mb"] >= 0, where


def test_argoverse_like_scene_follows_the_distributions():
    rng = np.random.default_rng(3)
    scenes = bm.argoverse_like_scenes(rng, 20)
    for s in scenes:
        assert 8 <= len(s["agent_data"]) <= 40 and 80 <= len(s["lane_data"]) <= 200
        n = [len(v) for v in s["agent_data"]]
        assert n[0] == n[1] == 19 and all(2 <= k <= 19 for k in n[2:])
        assert all(1 <= len(v) <= 9 for v in s["lane_data"])
        assert 0 in s["consider"]
        assert s["meta_info"].shape == (len(n), 5) and s["labels"].shape == (len(n), 30, 2)
        # the official layout: agents use columns 0..9, lanes 110..111 and 118..127
        cols_a = np.flatnonzero(np.any(np.concatenate(s["agent_data"]) != 0, 0))
        cols_l = np.flatnonzero(np.any(np.concatenate(s["lane_data"]) != 0, 0))
        assert set(cols_a) <= set(range(10)) and set(cols_l) <= {110, 111, *range(118, 128)}
    b = bm.make_batch(scenes[:3], dict(A=40, Va=19, L=200, Vl=9))
    assert b.shape == dict(B=3, A=40, Va=19, L=200, Vl=9, T=30)
    assert np.asarray(b.agent_vector_mask).sum() == sum(len(v) for s in scenes[:3] for v in s["agent_data"])


def test_classify_op_reads_module_pass_and_kind():
    f = bm.classify_op
    assert f("jit(step)/transpose(jvp(ADAPT))/lane_subgraph/layers_0/norm/mul", "x") == \
        ("lane_subgraph", "backward", "layer norm")
    assert f("jit(step)/jvp(ADAPT)/interaction_module/LL_2/multiheadattention/Dropout_0/"
             "jit(_bernoulli)/jit(_uniform)/while", "while.3") == \
        ("interaction_module/LL", "forward", "dropout RNG")
    assert f("jit(step)/jvp(ADAPT)/agent_subgraph/layers_1/layer1/dot_general", "ynn_fusion.2") == \
        ("agent_subgraph", "forward", "matmul")
    assert f("jit(step)/add", "multiply_add_fusion.1") == \
        ("optimizer/other (outside the model)", "update", "other elementwise/reduce")
    # a gradient all-reduce carries the names of the tensors it sums: charged to no module
    assert f("jit(train_step)/transpose(jvp(ADAPT))/interaction_module/AA_0/norm1/reduce_sum:"
             "interaction_module/AA_0/multiheadattention/value/dot_general", "all-reduce.292") == \
        ("collectives (all devices)", "update", "collective (all-reduce etc.)")
    # a fusion that contains a matmul counts as matmul, whatever its root
    assert f("jit(step)/jvp(ADAPT)/lane_subgraph/layers_0/norm/reduce_sum", "ynn_fusion.3", True)[2] == "matmul"


def _ratio_values(ratios: dict) -> list:
    """Every number of a ratios entry (the paired ranges are [min, max] pairs)."""
    return [x for v in ratios.values() for x in (v if isinstance(v, list) else [v])]


@pytest.mark.slow
def test_quick_benchmark_writes_a_complete_report(tmp_path: Path):
    pytest.importorskip("torch")
    out, plot = tmp_path / "report.json", tmp_path / "scaling.png"
    argv = ["--quick", "--out", str(out), "--plot", str(plot)]
    if OFFICIAL:
        argv += ["--official-repo", OFFICIAL]
    # a fresh process, so that the benchmark starts JAX with its 2 CPU devices
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, str(REPO / "benchmark" / "speed.py"), *argv], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| measurement" in proc.stdout
    r = json.loads(out.read_text())
    assert len(r["meta"]["jax_devices"]) == 2
    assert r["meta"]["jax_cpu_async_dispatch"] is False  # one-device calls run inline by default
    e = r["train"][0]["jax"]  # batch 4: 2 scenes per device, 2 microbatches of 1 per device
    assert (e["devices"], e["microbatches"]) == (2, 2)
    systems = ["jax", "torch"] + (["official"] if OFFICIAL else [])
    assert r["systems"] == systems
    assert r["meta"]["commit"] and len(r["meta"]["commit"].split("+")[0]) == 40  # what was measured
    assert "jax_speedup_vs_torch_paired_median" in r["train"][0]["ratios"]
    for key in ("meta", "workload", "consistency", "matmul", "train", "host", "predict", "scaling",
                "interaction", "memory", "total_wall_s", "section_wall_s"):
        assert key in r, key
    walls = r["section_wall_s"]  # every section ran and was timed; together they are the run
    assert [k.split(" ")[0] for k in walls] == ["setup", "consistency", "train", "predict", "scaling",
                                                "interaction"]
    assert all(map(_positive, walls.values())) and sum(walls.values()) <= r["total_wall_s"]
    assert "wall time per section: setup" in proc.stdout
    # the same weights and inputs: every system's eval loss agrees
    assert r["consistency"]["max_rel_loss_diff"] < 1e-5
    assert _positive(r["matmul"]["gflops"])
    assert _positive(r["memory"]["process_maxrss_mb"])

    for e in r["train"]:
        for name in systems:
            _check_timing(e[name], f"train.b{e['batch_size']}.{name}")
            assert _positive(e[name]["steps_per_s"]) and _positive(e[name]["gflops_effective"])
            assert _positive(e[name]["matmul_fraction"])
        for k in ("trace_lower_s", "compile_s", "flops", "xla_temp_mb"):
            assert _positive(e["jax"][k]), k
        assert set(e["ratios"]) >= {"jax_speedup_vs_torch"}
        assert all(map(_positive, _ratio_values(e["ratios"])))
    for k in ("collate_s", "batch_mb", "jax_device_put_s", "batch_to_torch_s"):
        assert _positive(r["host"][k]), k

    for kind in ("latency", "throughput"):
        e = r["predict"][kind]
        for name in systems:
            _check_timing(e[name], f"predict.{kind}.{name}")
            assert _positive(e[name]["scenes_per_s"])
        assert all(map(_positive, _ratio_values(e["ratios"])))
    assert r["predict"]["latency"]["batch_size"] == 1

    sc = r["scaling"]
    for name in systems:
        for k in ("scene_centric_s", "agent_centric_loop_s", "loop_over_one_pass"):
            assert len(sc[name][k]) == len(sc["agents"]) and all(map(_positive, sc[name][k])), (name, k)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    it = r["interaction"]
    if "skipped" in it:
        assert it["skipped"]
        assert not (DATA_DIR / "interaction" / "recorded_trackfiles").is_dir(), it["skipped"]
    else:
        for part in ("train", "predict"):
            for name in systems:
                _check_timing(it[part][name], f"interaction.{part}.{name}")
    assert "|" in bm.table(r)


def test_trace_breakdown_attributes_op_time():
    import jax
    import jax.numpy as jnp

    x = jnp.ones((256, 256), jnp.float32)
    compiled = jax.jit(lambda x: jnp.tanh(x @ x).sum()).lower(x).compile()
    r = bm.trace_breakdown(lambda: compiled(x).block_until_ready(), compiled, runs=2)
    assert _positive(r["op_cpu_s_per_call"]) and _positive(r["wall_per_call_s"])
    assert r["top_ops"] and all(_positive(o["cpu_s"]) for o in r["top_ops"])
    assert abs(sum(v["share"] for v in r["by_kind"].values()) - 1) < 1e-6
    assert "matmul" in r["by_kind"]


def test_interleaved_rounds_rotate_and_ratios_pair_the_rounds():
    order = []
    calls = {n: (lambda n=n: order.append(n)) for n in ("jax", "torch", "official")}
    res = bm.measure_interleaved(calls, 3)
    assert order == ["jax", "torch", "official", "torch", "official", "jax", "official", "jax", "torch"]
    assert all(len(r["times_s"]) == 3 for r in res.values())
    order.clear()
    bm.measure_interleaved(calls, 2, warm=1)  # each timed call right after an untimed one of its own
    assert order == ["jax", "jax", "torch", "torch", "official", "official", "torch", "torch", "official",
                     "official", "jax", "jax"]
    # warm_s: untimed calls until they have run that long (a fake clock: jax calls take 2 s, official 7 s)
    clock = [0.0]
    fake = types.SimpleNamespace(perf_counter=lambda: clock[0])
    counts = collections.Counter()

    def step(n):
        counts[n] += 1
        clock[0] += {"jax": 2.0, "official": 7.0}[n]

    with unittest.mock.patch.object(bm, "time", fake):
        res = bm.measure_interleaved({n: (lambda n=n: step(n)) for n in ("jax", "official")}, 2, warm=1, warm_s=5.0)
    assert counts == {"jax": 2 * (3 + 1), "official": 2 * (1 + 1)}  # 3 x 2 s >= 5 s; 1 x 7 s
    assert res["jax"]["times_s"] == [2.0, 2.0] and res["official"]["times_s"] == [7.0, 7.0]
    entry = {"jax": dict(median_s=1.0, times_s=[1.0, 2.0, 1.0]),
             "official": dict(median_s=4.0, times_s=[3.0, 4.0, 5.0])}
    r = bm._ratios(entry)
    assert r["jax_speedup_vs_official"] == 4.0  # ratio of the medians
    assert r["jax_speedup_vs_official_paired_median"] == 3.0  # rounds: 3, 2, 5
    assert r["jax_speedup_vs_official_paired_range"] == [2.0, 5.0]
