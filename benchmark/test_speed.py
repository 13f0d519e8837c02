"""The benchmark's quick variant end to end, run as a command (`benchmark/speed.py --quick`):
the JSON report is written with every section and key, every timing is a finite positive
number, and the scaling plot is a PNG. No assertion on any time (the machine is shared).
The official model is measured too when ADAPT_OFFICIAL_REPO names a checkout of the
authors' code."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    assert r["meta"]["jax_cpu_async_dispatch"] is True  # JAX's default, as adapt-jax runs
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
