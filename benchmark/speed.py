"""Side-by-side speed benchmark: the JAX model, the project's torch reference and (with
`--official-repo`) the authors' PyTorch code, on the same inputs and the same weights.

    python benchmark/speed.py --official-repo /tmp/official_adapt --out benchmark/report.json
    python benchmark/speed.py --quick --out /tmp/report.json      # CI smoke run (< 60 s)
    python benchmark/speed.py --only profile                       # where the JAX time goes

Measured in one process (so every ratio compares numbers taken under the same load):
  train     forward + backward + Adam steps at batch 64 and 16 (JAX: the project's jitted
            step, donated state, sharded over --cpu-devices CPU devices, the gradient
            accumulated over microbatches of --microbatch scenes; compile time reported
            separately), medians after warm-up;
  predict   latency of one scene (batch 1, 20 agents, 150 lanes) and throughput at batch 64;
  scaling   one scene with 1..128 agents and 150 lanes: one scene-centric pass (ADAPT) vs an
            agent-centric loop that re-runs the model once per agent on the same scene;
  interaction  the train/predict pair on real INTERACTION cases, when $ADAPT_DATA_DIR has them;
  profile   (opt-in, batch 16) a profiler trace of the JAX train step broken down by module,
            pass and kind of work, and measured alternatives for the known waste (dropout
            PRNG, LayerNorm VJP, narrow / split / packed polyline subgraphs).
Timed repetitions of the systems are interleaved (a, b, c, a, b, c, ...) so that load
changes during the run affect them alike.
Also: FLOPs of a JAX train step (XLA cost analysis), the rate of a jitted 2048x2048 float32
matmul in the same run (for the achieved fraction), peak RSS per phase (a sampling thread)
and the process maxrss. Timings on a shared machine are perturbed by concurrent load; the
report records the load average before and after.

Shapes: B scenes, A agent slots, Va vectors per agent, L lane slots, Vl vectors per lane,
F = 128 vector width, K = 6 modes, T = 30 future steps.
"""
from __future__ import annotations

import argparse
import copy
import ctypes
import dataclasses
import functools
import importlib
import itertools
import json
import math
import os
import platform
import resource
import statistics
import sys
import threading
import time
import types
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from adapt_jax.batch import NUM_FUTURE, VECTOR_WIDTH, Batch
from adapt_jax.interop import official

SceneDict = dict  # official.preprocess layout: agent_data, lane_data, meta_info, labels, ...
REPO_ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = ("jax", "torch", "official")


# ----------------------------------------------------------------------------- workload
def argoverse_like_scene(rng: np.random.Generator, num_agents: int, num_lanes: int, *,
                         agent_vectors: int = 19, lane_vectors: int = 9) -> SceneDict:
    """One scene in the official vector layout (normalized frame, focal agent at the origin).

    Agents 0 (focal) and 1 (AV) have all `agent_vectors` observed vectors, the others 2..Va
    (they appear late); futures are valid throughout for 0 and 1 and for most fully observed
    agents, cut at a random step for the rest. Lane segments have 1..Vl vectors.
    Returns agent_data [(n_i, F)], lane_data [(m_j, F)], meta_info (A, 5), labels (A, T, 2),
    label_is_valid (A, T) and consider (scored agent indices), float32 / bool / int64."""
    Va, Vl, A, L = agent_vectors, lane_vectors, num_agents, num_lanes
    T_obs = Va + 1
    agent_data: list[np.ndarray] = []
    meta = np.zeros((A, 5), np.float32)
    labels = np.zeros((A, NUM_FUTURE, 2), np.float32)
    valid = np.zeros((A, NUM_FUTURE), bool)
    scored = np.zeros(A, bool)
    for i in range(A):
        n = Va if i < 2 else int(rng.integers(2, Va + 1))
        heading = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(0.0, 1.5)  # metres per 0.1 s step
        step = speed * np.array([math.cos(heading), math.sin(heading)])
        track = np.cumsum(step + rng.normal(0, 0.05, (T_obs + NUM_FUTURE, 2)), axis=0)  # (T_obs+T, 2)
        track += (-track[T_obs - 1]) if i == 0 else rng.uniform(-40, 40, 2)
        obs = track[T_obs - n - 1:T_obs]  # (n+1, 2): the agent's observed points
        v = np.zeros((n, VECTOR_WIDTH), np.float32)
        v[:, 0:2], v[:, 2:4] = obs[:-1], obs[1:]
        v[:, 4] = np.arange(T_obs - n, T_obs) * 0.1  # time of each vector's end point
        v[:, 5 + (1 if i == 0 else 0 if i == 1 else 2)] = 1.0  # is AV / is focal / is other
        v[:, 8], v[:, 9] = i, np.arange(1, n + 1)
        agent_data.append(v)
        (px, py), (x, y) = obs[-2], obs[-1]
        meta[i] = [math.atan2(y - py, x - px), x, y, px, py]
        labels[i] = track[T_obs:]
        if i < 2 or (n == Va and rng.random() < 0.7):
            valid[i] = True
        else:
            valid[i, :int(rng.integers(0, NUM_FUTURE + 1))] = True
        moved = float(np.linalg.norm(obs[-1] - obs[0]))
        scored[i] = i == 0 or (n == Va and valid[i].all() and moved > 6.0)
    labels *= valid[..., None]

    lane_data: list[np.ndarray] = []
    counts = rng.integers(1, Vl + 1, L)
    for j in range(L):
        n = int(counts[j])
        heading = rng.uniform(-math.pi, math.pi) + np.cumsum(rng.normal(0, 0.05, n + 1))
        pts = np.cumsum(rng.uniform(1.0, 3.0, (n + 1, 1)) * np.stack([np.cos(heading), np.sin(heading)], -1), 0)
        pts += rng.uniform(-60, 60, 2)  # (n+1, 2)
        prepre = np.concatenate([2 * pts[:1] - pts[1:2], pts[:-2]], 0)  # (n, 2)
        v = np.zeros((n, VECTOR_WIDTH), np.float32)
        v[:, -1], v[:, -2] = pts[:-1, 0], pts[:-1, 1]
        v[:, -3], v[:, -4] = pts[1:, 0], pts[1:, 1]
        v[:, -5], v[:, -6], v[:, -7] = 1.0, np.arange(1, n + 1), A + j
        v[:, -8] = rng.choice([-1.0, 1.0])
        v[:, -9] = rng.choice([-1.0, 0.0, 1.0])
        v[:, -10] = rng.choice([-1.0, 1.0])
        v[:, -17], v[:, -18] = prepre[:, 0], prepre[:, 1]
        lane_data.append(v)
    return dict(agent_data=agent_data, lane_data=lane_data, meta_info=meta, labels=labels,
                label_is_valid=valid, consider=np.flatnonzero(scored))


def argoverse_like_scenes(rng: np.random.Generator, n: int, agents: tuple[int, int] = (8, 40),
                          lanes: tuple[int, int] = (80, 200)) -> list[SceneDict]:
    """`n` scenes with uniform agent and lane counts in the inclusive ranges."""
    return [argoverse_like_scene(rng, int(rng.integers(agents[0], agents[1] + 1)),
                                 int(rng.integers(lanes[0], lanes[1] + 1))) for _ in range(n)]


def interaction_cases(root: Path, n: int) -> list[Any]:
    """Up to `n` vectorized INTERACTION cases (scene frame), taken round-robin over the
    scenario folders so that every recorded scenario contributes; cases without a lane or
    without a scored agent are left out (the official code cannot take them)."""
    from adapt_jax import data

    folders = sorted(p for p in (root / "recorded_trackfiles").iterdir() if p.is_dir())
    per = max(1, math.ceil(n / max(1, len(folders))))
    picked: list[list[Any]] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for folder in folders:
            got = []
            for scene in data.load("interaction", folder):
                vs = data.vectorize(scene, frame="scene")
                if vs.num_lanes and vs.scored.any():
                    got.append(vs)
                if len(got) == per:
                    break
            picked.append(got)
            if sum(map(len, picked)) >= n:
                break
    flat = [vs for group in itertools.zip_longest(*picked) for vs in group if vs is not None]
    return flat[:n]


def pad_budget(scenes: Sequence[SceneDict]) -> dict[str, int]:
    """The padded sizes A, Va, L, Vl that hold every scene."""
    return dict(A=max(len(s["agent_data"]) for s in scenes),
                Va=max(len(v) for s in scenes for v in s["agent_data"]),
                L=max(len(s["lane_data"]) for s in scenes),
                Vl=max(len(v) for s in scenes for v in s["lane_data"]))


def make_batch(scenes: Sequence[SceneDict], pad_to: Optional[dict[str, int]] = None) -> Batch:
    return official.collate(scenes, pad_to=pad_to)


def workload_stats(scenes: Sequence[SceneDict], pad: dict[str, int]) -> dict[str, Any]:
    """Mean sizes and the fraction of padded slots / vector entries that are real."""
    na = np.array([len(s["agent_data"]) for s in scenes])
    nl = np.array([len(s["lane_data"]) for s in scenes])
    va = np.array([len(v) for s in scenes for v in s["agent_data"]])
    vl = np.array([len(v) for s in scenes for v in s["lane_data"]])
    av = np.concatenate([v for s in scenes for v in s["agent_data"]])
    lv = np.concatenate([v for s in scenes for v in s["lane_data"]])
    return dict(
        scenes=len(scenes), padded_shape=pad,
        agents_mean=float(na.mean()), agents_min=int(na.min()), agents_max=int(na.max()),
        lanes_mean=float(nl.mean()), lanes_min=int(nl.min()), lanes_max=int(nl.max()),
        agent_vectors_mean=float(va.mean()), lane_vectors_mean=float(vl.mean()),
        agent_columns_used=np.flatnonzero(np.any(av != 0, 0)).tolist(),
        lane_columns_used=(np.flatnonzero(np.any(lv != 0, 0)) - VECTOR_WIDTH).tolist(),
        real_fraction=dict(
            agent_slots=float(na.mean() / pad["A"]), lane_slots=float(nl.mean() / pad["L"]),
            agent_vectors=float(va.sum() / (len(scenes) * pad["A"] * pad["Va"])),
            lane_vectors=float(vl.sum() / (len(scenes) * pad["L"] * pad["Vl"])),
            agent_vectors_in_real_agents=float(va.mean() / pad["Va"]),
            lane_vectors_in_real_lanes=float(vl.mean() / pad["Vl"]),
        ))


# ------------------------------------------------------------------------------ helpers
def _stats(times: Sequence[float]) -> dict[str, Any]:
    return dict(median_s=statistics.median(times), min_s=min(times), max_s=max(times),
                times_s=list(times))


def measure(call: Callable[[], Any], repeats: int, warmup: int) -> dict[str, Any]:
    """Wall time of `call()` (which must wait for its result): `warmup` untimed calls, then
    `repeats` timed ones. -> median_s, min_s, max_s, times_s."""
    for _ in range(warmup):
        call()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return _stats(times)


def measure_interleaved(calls: dict[str, Callable[[], Any]], repeats: int, warm: int = 0,
                        warm_s: float = 0.0) -> dict[str, dict[str, Any]]:
    """Like `measure` for several calls (already warm), timed in rounds (a, b, c, then b, c,
    a, ...: the order rotates, so that no call always runs right after the same other one)
    so that a change of the machine's load during the run hits all of them alike; round i of
    every call is `times_s[i]`, which pairs them for per-round ratios.

    Before each timed call, untimed calls of the same one: `warm` of them, and more until
    they have run for `warm_s` seconds, so that each system is timed in its steady state,
    as in a training loop, not in the wake of the one before it. A CPU can run the first
    work after a pause, or after a stretch with one core idle (another system's
    single-threaded phases), up to 50 % slower for a few hundred ms (a numpy matmul loop
    too), and torch's OpenMP threads keep spinning after its call: one-scene JAX predictions
    after an official one took 5.97 ms after one untimed call of their own, 4.96 ms after
    three and 4.63 ms after five, against 4.57 ms right after one another (medians of 40;
    docs/performance.md)."""
    times: dict[str, list[float]] = {n: [] for n in calls}
    names = list(calls)
    for r in range(max(1, repeats)):
        for name in names[r % len(names):] + names[:r % len(names)]:
            call = calls[name]
            n, t_warm = 0, time.perf_counter()
            while n < warm or time.perf_counter() - t_warm < warm_s:
                call()
                n += 1
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    return {n: _stats(t) for n, t in times.items()}


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: fall back to the process maximum
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _maxrss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024


class PeakRSS:
    """Resident-set peak during a `with` block, sampled every 5 ms by a thread. Before the
    block, freed heap is handed back to the OS (malloc_trim) so that the start is fair."""

    def __enter__(self) -> "PeakRSS":
        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):
            pass
        self.start = self.peak = _rss_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, _rss_bytes())

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def result(self) -> dict[str, float]:
        mb = 1024 * 1024
        return dict(rss_start_mb=self.start / mb, rss_peak_mb=self.peak / mb,
                    rss_growth_mb=(self.peak - self.start) / mb)


def _flops(compiled: Any) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan")))


def _memory(compiled: Any) -> dict[str, float]:
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend implements it
        return {}
    if m is None:
        return {}
    mb = 1024 * 1024
    return dict(xla_temp_mb=m.temp_size_in_bytes / mb, xla_argument_mb=m.argument_size_in_bytes / mb,
                xla_output_mb=m.output_size_in_bytes / mb)


def matmul_rate(n: int = 2048, repeats: int = 5) -> dict[str, float]:
    """GFLOP/s of a jitted float32 (n, n) @ (n, n) matmul on the default JAX device."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((n, n), np.float32))
    b = jnp.asarray(rng.standard_normal((n, n), np.float32))
    f = jax.jit(jnp.matmul)
    t = measure(lambda: f(a, b).block_until_ready(), repeats, warmup=2)
    return dict(n=n, median_s=t["median_s"], gflops=2 * n ** 3 / t["median_s"] / 1e9)


def load_official_class(repo: Path) -> type:
    """The official `ADAPT` class from a checkout; its utils import argoverse.evaluation at
    module load, which is stubbed when the argoverse package is absent."""
    repo = Path(repo).resolve()
    if not (repo / "model" / "adapt.py").is_file():
        raise FileNotFoundError(f"{repo}: not an official ADAPT checkout (no model/adapt.py)")
    try:
        importlib.import_module("argoverse.evaluation")
    except ImportError:
        argo, ev = types.ModuleType("argoverse"), types.ModuleType("argoverse.evaluation")
        ev.eval_forecasting = None
        argo.evaluation = ev
        sys.modules.setdefault("argoverse", argo)
        sys.modules.setdefault("argoverse.evaluation", ev)
    sys.path.insert(0, str(repo))
    try:
        return importlib.import_module("model.adapt").ADAPT
    finally:
        sys.path.remove(str(repo))


def official_mapping(scene: SceneDict) -> dict[str, Any]:
    """A SceneDict in the official model's per-scene input format (torch tensors)."""
    import torch

    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    return dict(agent_data=[t(v) for v in scene["agent_data"]],
                lane_data=[t(v) for v in scene["lane_data"]],
                meta_info=t(scene["meta_info"].astype(np.float32)),
                labels=t(np.transpose(scene["labels"], (1, 0, 2)).astype(np.float32)),  # (T, A, 2)
                label_is_valid=t(scene["label_is_valid"].T.astype(np.float32)),  # (T, A)
                consider=t(np.asarray(scene["consider"], np.int64)))


# ------------------------------------------------------------------------------ systems
class JaxSystem:
    """The flax model through the project's own steps: `train.make_train_step` (jitted,
    state donated, data-parallel over every local device, the gradient accumulated over
    microbatches of `microbatch` scenes) and the predictor of `adapt-jax predict`
    (`evaluate.make_predict_step`), sharded over the devices when the batch divides."""

    name = "jax"

    def __init__(self, variables: dict, multi_agent: bool, lr: float, compiler_options: Optional[dict],
                 microbatch: Optional[int] = 16, cpu_kernels: bool = False):
        import jax
        import optax

        from adapt_jax.interop.convert import official_config
        from adapt_jax.loss import adapt_loss
        from adapt_jax.model import ADAPT
        from adapt_jax.train import make_mesh

        self.jax = jax
        # the workload is in the official vector layout (argoverse_like_scene, INTERACTION cases)
        self.config = dataclasses.replace(official_config(multi_agent), cpu_kernels=cpu_kernels,
                                          input_columns="official")
        self.model = ADAPT(self.config)
        self.params = variables["params"]
        self.multi_agent = multi_agent
        self.lr = lr
        self.tx = optax.adam(lr)
        self.compiler_options = compiler_options or None
        self.microbatch = microbatch
        self.mesh = make_mesh(jax.local_devices())
        self.devices = self.mesh.devices.size
        self._loss = adapt_loss
        self._steps: dict[tuple, Any] = {}
        self._predictors: dict[int, Any] = {}
        self._compiled: dict[tuple, Any] = {}
        self._step_compiled: dict[tuple, Any] = {}

    def layout(self, batch_size: int) -> tuple[int, int]:
        """(devices, microbatches) a batch of `batch_size` scenes runs with: sharded when the
        devices divide it, in microbatches of `self.microbatch` scenes when that divides it."""
        devices = self.devices if batch_size % self.devices == 0 else 1
        m = self.microbatch
        micro = batch_size // m if m and batch_size > m and batch_size % m == 0 and m % devices == 0 else 1
        return devices, micro

    def _sharding(self, devices: int):
        from jax.sharding import NamedSharding, PartitionSpec as P

        if devices == 1:
            return None, None
        return NamedSharding(self.mesh, P()), NamedSharding(self.mesh, P("data"))

    def pack_for(self, batches: Sequence[Batch], pack_vectors: bool = True):
        """The vector-packing budget that holds every batch of `batches` (None: dense)."""
        if not pack_vectors:
            return None
        from adapt_jax.model import PackBudget

        devices, micro = self.layout(batches[0].shape["B"])
        packs = [PackBudget.of(b, devices, micro, rows=self.model.config.cpu_kernels) for b in batches]
        return functools.reduce(PackBudget.merge, packs)

    def train_batch(self, batch: Batch) -> Batch:
        """The host batch as the project's training feeds it: its scenes evened out over the
        step's devices and microbatches (`data.batching.balance_order`, which the training
        loop's `PrefetchIterator(balance=)` applies before padding)."""
        from adapt_jax.data.batching import balance_batch
        from adapt_jax.model.subgraph import slot_groups

        devices, micro = self.layout(batch.shape["B"])
        if devices * micro == 1:
            return batch
        return balance_batch(batch, slot_groups(batch.shape["B"], devices, micro))

    def make_step(self, batch_size: int, dropout: bool = True):
        """The project's jitted train step `(state, batch, pack) -> (state, metrics)` for this
        batch size's layout; `dropout=False` is a profiling variant only."""
        devices, micro = self.layout(batch_size)
        key = (dropout, devices, micro)
        if key not in self._steps:
            from adapt_jax.model import ADAPT
            from adapt_jax.train import make_train_step

            model = self.model if dropout else ADAPT(dataclasses.replace(self.config, dropout=0.0))
            mesh = self.mesh if devices > 1 else None
            self._steps[key] = make_train_step(model, self.tx, lambda _: self.lr, self.multi_agent, mesh,
                                               microbatches=micro).fn
        return self._steps[key]

    def put(self, batch: Batch) -> Batch:
        data = self._sharding(self.layout(batch.shape["B"])[0])[1]
        return self.jax.device_put(batch, data) if data is not None else self.jax.device_put(batch)

    def collate(self, scenes: Sequence[SceneDict], pad: dict[str, int]) -> Batch:
        """Scene dicts as a timed prediction collates them: a narrow batch (only the official
        columns, the ones the model reads; `Batch.narrowed`), an eighth of the 128-wide
        vectors' bytes to write and hand over: one scene 151 -> 89 us to collate, 69 -> 35 us
        to take in."""
        from adapt_jax.interop import official

        return official.collate(scenes, pad_to=pad, narrow=True)

    def feed(self, batch: Batch) -> Batch:
        """`batch` as a timed prediction hands it over: the host batch (the predictor puts
        it on the devices, as `adapt-jax predict` does)."""
        return batch

    def compile(self, fn, *args) -> tuple[Any, dict[str, float]]:
        """AOT-compiles `fn` for `args` (static ones included; the compiled call takes only
        the others); -> (compiled, trace/lower and compile seconds, XLA's FLOP count and
        memory sizes)."""
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile(compiler_options=self.compiler_options) if self.compiler_options \
            else lowered.compile()
        t2 = time.perf_counter()
        return compiled, dict(trace_lower_s=t1 - t0, compile_s=t2 - t1, flops=_flops(compiled), **_memory(compiled))

    def fresh_state(self, batch_size: int):
        import jax.numpy as jnp

        from adapt_jax.train import TrainState

        params = self.jax.tree_util.tree_map(jnp.array, self.params)  # copies: the state is donated
        state = TrainState(step=jnp.int32(0), params=params, opt_state=self.tx.init(params),
                           rng=self.jax.random.PRNGKey(0))
        repl = self._sharding(self.layout(batch_size)[0])[0]
        return state if repl is None else self.jax.device_put(state, repl)

    def stepper(self, batches: Sequence[Batch], *, dropout: bool = True, pack_vectors: bool = True
                ) -> tuple[Callable[[], Any], dict[str, float]]:
        """A no-argument call running one train step (cycling over `batches`), compiled now
        for one vector-packing budget that holds all of them."""
        B = batches[0].shape["B"]
        state = self.fresh_state(B)
        pack = self.pack_for(batches, pack_vectors)
        key = (dropout, pack, tuple((x.shape, x.dtype.name) for x in self.jax.tree_util.tree_leaves(batches[0])))
        if key not in self._step_compiled:  # `precompile_steps` may have done it
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # donation notes on backends that ignore it
                self._step_compiled[key] = self.compile(self.make_step(B, dropout), state, batches[0], pack)
        compiled, info = self._step_compiled[key]
        info = dict(info)
        devices, micro = self.layout(B)
        # XLA's cost analysis is per device and counts a loop body once: the step's work is
        # devices x M times it (the Adam update outside the loop, < 0.1 % of a step, is then
        # counted that many times too).
        info.update(devices=devices, microbatches=micro, flops=info["flops"] * micro * devices)
        box = [state, 0]

        def one():
            box[0], metrics = compiled(box[0], batches[box[1] % len(batches)])
            box[1] += 1
            return metrics["loss"].block_until_ready()

        one.compiled = compiled  # type: ignore[attr-defined]
        return one, info

    def train_call(self, batches: Sequence[Batch]) -> tuple[Callable[[], Any], dict[str, float]]:
        return self.stepper(batches)

    def precompile_steps(self, batch_sets: Sequence[Sequence[Batch]]) -> None:
        """Compiles the train steps for several sets of host batches two at a time (XLA's
        compiler runs on one core; the benchmark's wall time), for `stepper` to reuse on
        the same batches as `Runner.train` places them; their `compile_s` is then each
        compile's time beside the other."""
        import concurrent.futures

        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            list(pool.map(lambda bs: self.stepper([self.put(self.train_batch(b)) for b in bs]), batch_sets))

    def _params_for(self, batch_size: int):
        repl = self._sharding(self.layout(batch_size)[0])[0]
        return self.params if repl is None else self.jax.device_put(self.params, repl)

    def _predictor(self, devices: int):
        """The predictor of `adapt-jax predict` (`evaluate.make_predict_step`): sharded over the
        devices when the batch divides them, on one device otherwise (as the Python API)."""
        if devices not in self._predictors:
            from adapt_jax.evaluate import make_predict_step

            self._predictors[devices] = make_predict_step(self.model, self.mesh if devices > 1 else None)
        return self._predictors[devices]

    def _predict_call(self, batch: Batch) -> tuple[Callable[[Batch], Any], dict[str, float]]:
        """-> (a call `call(host batch) -> (trajectories, probabilities)` for batches shaped
        like `batch`, as `adapt-jax predict` runs one: the batch's pack budget (none for the
        fused C++ passes), the batch put on the devices, the predict step; the compile info
        of its program). Compiled now."""
        from adapt_jax.train import batch_putter

        host = self.jax.device_get(batch)
        B = host.shape["B"]
        devices = self.layout(B)[0]
        step = self._predictor(devices)
        pack = step.pack_for(host)
        key = (tuple((x.shape, x.dtype.name) for x in self.jax.tree_util.tree_leaves(host)), pack, devices)
        if key not in self._compiled:  # once per shape and packing budget
            variables = {"params": self._params_for(B)}
            # sharded: put as `adapt-jax predict` puts it; one device: the numpy batch itself, which
            # the jitted step takes in faster than a `jax.device_put` of the pytree
            put = batch_putter(self.mesh) if devices > 1 else (lambda b: b)
            _, info = self.compile(step.fn, variables, put(host), pack)  # for its cost and memory figures
            self.jax.block_until_ready(step(variables, put(host), pack=pack))  # the call's own compilation

            def call(b: Batch):
                return step(variables, put(b), pack=step.pack_for(b))

            # XLA's cost analysis is per device
            self._compiled[key] = (call, dict(info, devices=devices, microbatches=1, flops=info["flops"] * devices))
        return self._compiled[key]

    def predict_fn(self, batch: Batch) -> tuple[Callable[[Batch], Any], dict[str, float]]:
        """A call running one prediction on a host batch shaped like `batch` (compiled now)."""
        call, info = self._predict_call(batch)
        return (lambda b: call(b)[0].block_until_ready()), info

    def losses(self, batch: Batch) -> tuple[float, np.ndarray]:
        """Eval-mode loss and trajectories of `batch` (`adapt_jax.inference.forward`)."""
        from adapt_jax import inference
        from adapt_jax.model import PackBudget

        host = self.jax.device_get(batch)
        pack = PackBudget.of(host, 1, 1, rows=self.config.cpu_kernels) if inference.uses_pack(self.config) else None
        out = self.jax.jit(lambda p, b: inference.forward(self.model, {"params": p}, b, pack))(self.params, host)
        return float(self._loss(out, host, self.multi_agent)[0]), np.asarray(out.trajectories)


class TorchSystem:
    """The project's padded-batch torch reference (adapt_jax.interop.torch_reference)."""

    name = "torch"

    def __init__(self, state_dict: dict, multi_agent: bool, lr: float):
        import torch

        from adapt_jax.interop.torch_reference import TorchADAPT, batch_to_torch

        self.torch, self.lr, self.to_torch = torch, lr, batch_to_torch
        self.model = TorchADAPT(multi_agent)
        self.sd = {k: torch.from_numpy(np.array(v)) for k, v in state_dict.items()}
        self.model.load_state_dict(self.sd, strict=True)

    def put(self, batch: Batch) -> dict:
        return self.to_torch(batch)

    def train_call(self, batches: Sequence[Any]) -> tuple[Callable[[], Any], dict]:
        """One train step (cycling over `batches`) on a copy of the model, so that the
        weights every measurement starts from stay those of the other systems."""
        model = copy.deepcopy(self.model).train()
        opt = self.torch.optim.Adam(model.parameters(), lr=self.lr)
        box = [0]

        def one():
            opt.zero_grad(set_to_none=True)
            loss = model.loss(batches[box[0] % len(batches)])
            loss.backward()
            opt.step()
            box[0] += 1

        return one, {}

    def predict_fn(self, batch: dict) -> tuple[Callable[[dict], Any], dict]:
        self.model.eval()

        def fn(b):
            with self.torch.inference_mode():
                return self.model(b)[0]

        return fn, {}

    def losses(self, batch: dict) -> tuple[float, np.ndarray]:
        self.model.eval()
        with self.torch.no_grad():
            traj, logits, _ = self.model(batch)
            from adapt_jax.interop.torch_reference import torch_loss

            return float(torch_loss(traj, logits, batch, self.model.multi_agent)), traj.numpy()


class OfficialSystem:
    """The authors' model, fed through its own per-scene list format."""

    name = "official"

    def __init__(self, repo: Path, state_dict: dict, multi_agent: bool, lr: float):
        import torch

        cls = load_official_class(repo)
        args = types.SimpleNamespace(hidden_size=128, device=torch.device("cpu"), layer_num=3,
                                     multi_agent=multi_agent)
        self.torch, self.lr = torch, lr
        self.model = cls(args)
        self.sd = {k: torch.from_numpy(np.array(v)) for k, v in state_dict.items()}
        self.model.load_state_dict(self.sd, strict=True)

    def put(self, scenes: Sequence[SceneDict]) -> list[dict]:
        return [official_mapping(s) for s in scenes]

    def train_call(self, batches: Sequence[Any]) -> tuple[Callable[[], Any], dict]:
        """One train step (cycling over `batches`) on a copy of the model, so that the
        weights every measurement starts from stay those of the other systems."""
        model = copy.deepcopy(self.model).train()
        opt = self.torch.optim.Adam(model.parameters(), lr=self.lr)
        box = [0]

        def one():
            opt.zero_grad(set_to_none=True)
            loss = model(batches[box[0] % len(batches)])
            loss.backward()
            opt.step()
            box[0] += 1

        return one, {}

    def _predict(self, mapping: list[dict]):
        agents, _ = self.model.encode_polylines([m["agent_data"] for m in mapping],
                                                [m["lane_data"] for m in mapping])
        return self.model.trajectory_decoder(agents, [m["meta_info"] for m in mapping])

    def predict_fn(self, mapping: list[dict]) -> tuple[Callable[[list], Any], dict]:
        self.model.eval()

        def fn(m):
            with self.torch.inference_mode():
                return self._predict(m)[0]

        return fn, {}

    def losses(self, mapping: list[dict]) -> tuple[float, np.ndarray]:
        self.model.eval()
        with self.torch.no_grad():
            loss = float(self.model(mapping))  # training-mode call signature, eval-mode modules
            traj = self._predict(mapping)[0].numpy()
        return loss, traj


# ------------------------------------------------------------------------------ weights
def initial_weights(multi_agent: bool, seed: int, use_torch: bool) -> tuple[dict, dict]:
    """(flax variables, official state_dict of numpy arrays), the same weights.

    With torch: the torch reference's own initialization, converted with
    params_from_state_dict. Without: a numpy fill of the official shapes (torch's default
    Linear init ranges, LayerNorm 1/0), converted the same way."""
    from adapt_jax.interop.convert import official_shapes, params_from_state_dict

    if use_torch:
        import torch

        from adapt_jax.interop.torch_reference import TorchADAPT

        torch.manual_seed(seed)
        sd = {k: v.detach().numpy().copy() for k, v in TorchADAPT(multi_agent).state_dict().items()}
    else:
        rng = np.random.default_rng(seed)
        shapes = official_shapes(multi_agent)
        sd = {}
        for key, shape in shapes.items():
            if "norm" in key:
                sd[key] = (np.ones if key.endswith("weight") else np.zeros)(shape, np.float32)
            else:
                fan_in = shapes[key.rsplit(".", 1)[0] + ".weight"][1]
                bound = 1.0 / math.sqrt(fan_in)
                sd[key] = rng.uniform(-bound, bound, shape).astype(np.float32)
    return params_from_state_dict(sd, multi_agent=multi_agent), sd


# ------------------------------------------------------------------------------- config
@dataclasses.dataclass
class Plan:
    """What one run measures; `quick` shrinks everything for CI."""

    train_batches: tuple[int, ...] = (64, 16)
    predict_batch: int = 64
    latency_scene: tuple[int, int] = (20, 150)  # agents, lanes
    scaling_agents: tuple[int, ...] = (1, 8, 32, 64, 128)
    scaling_lanes: int = 150
    agents: tuple[int, int] = (8, 40)
    lanes: tuple[int, int] = (80, 200)
    distinct_batches: int = 2  # train steps cycle over this many different batches
    train_repeats: int = 4  # with 5 a full run took 302-337 s when the official step was slow
    small_train_repeats: int = 5  # for batches of 16 or fewer
    train_warmup: int = 1
    round_warmup: int = 1  # untimed calls before each timed one in a round (measure_interleaved)
    round_warmup_s: float = 0.025  # and more of them until they have run this long
    predict_repeats: int = 3
    latency_repeats: int = 31  # one-scene rounds are short: many of them (medians of 15 moved 10-20 %)
    scaling_repeats: int = 7
    interaction_cases: int = 16
    interaction_batch: int = 16
    profile_batch: int = 16
    common_pad: bool = False  # pad every multi-scene batch to one shape (one compile each)
    compiler_options: dict = dataclasses.field(default_factory=dict)
    jax_microbatch: Optional[int] = 16  # JAX steps: scenes per microbatch (None: whole batches)

    @classmethod
    def make(cls, quick: bool, repeats: Optional[int]) -> "Plan":
        if quick:
            # Tiny batches (train 4 in 2 microbatches, so that the accumulation and, with 2
            # devices, the sharding run too; batch 1 elsewhere), every batch padded to one
            # shape, so that XLA compiles few programs; quick runs time nothing that matters,
            # so XLA's backend optimizations are also off (half the compile time).
            p = cls(train_batches=(4,), predict_batch=1, latency_scene=(8, 30),
                    scaling_agents=(8,), scaling_lanes=30, agents=(4, 8), lanes=(10, 30),
                    distinct_batches=1, train_repeats=2, small_train_repeats=2, train_warmup=1, predict_repeats=2,
                    latency_repeats=3, scaling_repeats=2, interaction_cases=6, interaction_batch=1,
                    profile_batch=1, common_pad=True, round_warmup=0, round_warmup_s=0.0,
                    compiler_options={"xla_backend_optimization_level": 0}, jax_microbatch=2)
        else:
            p = cls()
        if repeats is not None:
            r = max(1, int(repeats))
            p.train_repeats = p.small_train_repeats = p.predict_repeats = r
            p.latency_repeats, p.scaling_repeats = max(r, 5 * r), max(r, 2 * r - 1)
        return p


# --------------------------------------------------------------------------------- runs
def _ratios(res: dict[str, Any], key: str = "median_s") -> dict[str, float]:
    """Speed-ups of the first-named system (>1: it is faster): the ratio of the medians, and
    (`..._paired_median`, `..._paired_range`) the median and range of the per-round ratios."""
    out: dict[str, Any] = {}
    for a, b in (("jax", "torch"), ("jax", "official"), ("torch", "official")):
        if a in res and b in res and key in res[a] and key in res[b]:
            out[f"{a}_speedup_vs_{b}"] = res[b][key] / res[a][key]
            ta, tb = res[a].get("times_s"), res[b].get("times_s")
            if ta and tb and len(ta) == len(tb):
                per_round = [y / x for x, y in zip(ta, tb)]
                out[f"{a}_speedup_vs_{b}_paired_median"] = statistics.median(per_round)
                out[f"{a}_speedup_vs_{b}_paired_range"] = [min(per_round), max(per_round)]
    return out


def _log(msg: str) -> None:
    print(f"[benchmark {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class Runner:
    def __init__(self, plan: Plan, systems: dict[str, Any], seed: int, matmul_gflops: float):
        self.plan, self.systems, self.seed, self.matmul_gflops = plan, systems, seed, matmul_gflops

    def _inputs(self, name: str, scenes: Sequence[SceneDict], batch: Batch):
        return self.systems[name].put(scenes if name == "official" else batch)

    def _scenes_to_predictions(self, name: str, system: Any, scenes: Sequence[SceneDict], batch: Batch):
        """A call predicting `scenes` from the scene dicts, each system's own conversion timed
        with its forward (JAX: `JaxSystem.collate` to `batch`'s shape, then `JaxSystem.feed`;
        the torch reference: the 128-wide collate and torch tensors; official: its per-scene
        tensors, padded inside its forward), so that no system's padding is left out of the
        time."""
        if name == "official":
            fn, info = system.predict_fn(self._inputs(name, scenes, batch))
            return (lambda: fn(system.put(scenes))), info
        pad = {k: batch.shape[k] for k in ("A", "Va", "L", "Vl")}
        collate = getattr(system, "collate", make_batch)
        fn, info = system.predict_fn(system.put(collate(scenes, pad)))
        feed = getattr(system, "feed", system.put)
        return (lambda: fn(feed(collate(scenes, pad)))), info

    def _warm(self, label: str, make: Callable[[str, Any], tuple[Callable[[], Any], dict]],
              warmup: int) -> tuple[dict[str, Callable[[], Any]], dict[str, dict]]:
        """Per system: build its call (JAX: compile), then run the warm-up calls, one system at
        a time, inside a PeakRSS window (the memory numbers: the run's own, not compilation's),
        -> calls, infos."""
        calls, infos = {}, {}
        for name, system in self.systems.items():
            _log(f"{label}: {name} build + warm-up")
            call, info = make(name, system)
            with PeakRSS() as mem:
                for _ in range(max(1, warmup)):
                    call()
            calls[name], infos[name] = call, dict(info, **mem.result)
        return calls, infos

    def train(self, scene_sets: Sequence[Sequence[SceneDict]], pad: dict[str, int],
              batches: Optional[Sequence[Batch]] = None) -> dict[str, Any]:
        """One entry: every system trained on the same batches (`batches`, or the scene sets
        padded to `pad`); the official model gets the scene sets in its own format."""
        batches = batches or [make_batch(s, pad) for s in scene_sets]
        entry: dict[str, Any] = dict(batch_size=len(scene_sets[0]), padded_shape=pad)

        def make(name, system):
            own = getattr(system, "train_batch", lambda b: b)  # JAX: scenes balanced over devices
            return system.train_call([system.put(s if name == "official" else own(b))
                                      for s, b in zip(scene_sets, batches)])

        label = f"train b{entry['batch_size']}"
        calls, infos = self._warm(label, make, self.plan.train_warmup)
        _log(f"{label}: timed steps, interleaved")
        repeats = self.plan.small_train_repeats if entry["batch_size"] <= 16 else self.plan.train_repeats
        times = measure_interleaved(calls, repeats, self.plan.round_warmup, self.plan.round_warmup_s)
        flops = infos["jax"]["flops"] if "jax" in infos else float("nan")
        for name in self.systems:
            r = dict(times[name], **infos[name])
            gf = flops / r["median_s"] / 1e9
            r.update(steps_per_s=1.0 / r["median_s"], gflops_effective=gf,
                     matmul_fraction=gf / self.matmul_gflops)
            entry[name] = r
        entry["ratios"] = _ratios(entry)
        return entry

    def predict(self, scenes: Sequence[SceneDict], pad: Optional[dict[str, int]], repeats: int,
                warmup: int, label: str, batch: Optional[Batch] = None) -> dict[str, Any]:
        batch = make_batch(scenes, pad) if batch is None else batch
        entry: dict[str, Any] = dict(batch_size=len(scenes), padded_shape=batch.shape)
        calls, infos = self._warm(f"predict {label}",
                                  lambda n, s: self._scenes_to_predictions(n, s, scenes, batch), warmup)
        times = measure_interleaved(calls, repeats, self.plan.round_warmup, self.plan.round_warmup_s)
        for name in self.systems:
            entry[name] = dict(times[name], **infos[name], scenes_per_s=len(scenes) / times[name]["median_s"])
        entry["ratios"] = _ratios(entry)
        return entry

    def scaling(self, pad: Optional[dict[str, int]] = None) -> dict[str, Any]:
        """Per agent count: the median of one scene-centric pass and one agent-centric loop
        (the model re-run once per agent on the same scene, each run waited for). Each scene
        is padded to its own size (or to `pad`)."""
        p = self.plan
        rng = np.random.default_rng(self.seed + 7)
        out: dict[str, Any] = dict(agents=list(p.scaling_agents), lanes=p.scaling_lanes, padded_to=pad)
        for name in self.systems:
            out[name] = dict(scene_centric_s=[], agent_centric_loop_s=[], loop_over_one_pass=[])
        scenes = [argoverse_like_scene(rng, n, p.scaling_lanes) for n in p.scaling_agents]
        batches = [make_batch([scene], pad) for scene in scenes]
        if "jax" in self.systems and len(batches) > 1:
            # the JAX forwards of every scene size, compiled two at a time before any timing
            import concurrent.futures

            _log("scaling: jax compiles")
            jax_system = self.systems["jax"]
            with concurrent.futures.ThreadPoolExecutor(2) as pool:
                list(pool.map(jax_system._predict_call, batches))
        for n, scene, batch in zip(p.scaling_agents, scenes, batches):
            calls, _ = self._warm(f"scaling {n} agents",
                                  lambda name, s: self._scenes_to_predictions(name, s, [scene], batch), 2)
            one = measure_interleaved(calls, p.scaling_repeats, p.round_warmup, p.round_warmup_s)
            for name, call in calls.items():
                t0 = time.perf_counter()
                for _ in range(n):  # agent i as the focal agent: the same scene, the same cost
                    call()
                loop = time.perf_counter() - t0
                res = out[name]
                res["scene_centric_s"].append(one[name]["median_s"])
                res["agent_centric_loop_s"].append(loop)
                res["loop_over_one_pass"].append(loop / one[name]["median_s"])
        return out


def consistency(systems: dict[str, Any], scenes: Sequence[SceneDict],
                pad: Optional[dict[str, int]] = None) -> dict[str, Any]:
    """Eval-mode loss and trajectories of every system on one batch: evidence that they
    were given the same weights and inputs (not a parity test)."""
    batch = make_batch(scenes, pad)
    real = np.asarray(batch.agent_mask)  # (B, A)
    n_real = max(len(s["agent_data"]) for s in scenes)  # the official output has this many slots
    out: dict[str, Any] = {}
    ref_name, ref_traj = None, None
    for name, system in systems.items():
        loss, traj = system.losses(system.put(scenes if name == "official" else batch))
        traj = traj[:, :n_real]  # (B, A', K, T, 2)
        out[f"loss_{name}"] = loss
        if ref_traj is None:
            ref_name, ref_traj = name, traj
        else:
            out[f"max_abs_traj_diff_{name}_vs_{ref_name}"] = float(
                np.abs(traj - ref_traj)[real[:, :n_real]].max())
    losses = [v for k, v in out.items() if k.startswith("loss_")]
    out["max_rel_loss_diff"] = float((max(losses) - min(losses)) / abs(losses[0]))
    return out


def host_costs(system: Optional[Any], scenes: Sequence[SceneDict], pad: dict[str, int],
               torch_system: Optional[Any], official_system: Optional[Any]) -> dict[str, Any]:
    """Host-side batching: padding one batch, moving it to the device, converting it."""
    t = measure(lambda: make_batch(scenes, pad), 2, warmup=0)
    batch = make_batch(scenes, pad)
    nbytes = sum(np.asarray(v).nbytes for v in batch.values())
    vec_bytes = np.asarray(batch.agent_vectors).nbytes + np.asarray(batch.lane_vectors).nbytes
    out = dict(batch_size=len(scenes), collate_s=t["median_s"], batch_mb=nbytes / 2 ** 20,
               vector_tensors_mb=vec_bytes / 2 ** 20)
    if system is not None:  # the JAX predictions' own (narrow) collate
        narrow = system.collate(scenes, pad)
        out["jax_collate_s"] = measure(lambda: system.collate(scenes, pad), 2, warmup=0)["median_s"]
        out["jax_vector_tensors_mb"] = (narrow.agent_vectors.nbytes + narrow.lane_vectors.nbytes) / 2 ** 20
        out["jax_device_put_s"] = measure(
            lambda: system.jax.block_until_ready(system.put(batch)), 2, warmup=1)["median_s"]
    if torch_system is not None:
        out["batch_to_torch_s"] = measure(lambda: torch_system.put(batch), 2, warmup=0)["median_s"]
    if official_system is not None:
        out["official_mapping_s"] = measure(lambda: official_system.put(scenes), 2, warmup=0)["median_s"]
    return out


# ------------------------------------------------------------------------------ profile
_MODULES = ("agent_subgraph", "lane_subgraph", "interaction_module", "trajectory_decoder")


def _hlo_ops(hlo_text: str) -> dict[str, tuple[str, bool]]:
    """HLO instruction name -> (the JAX op_name in its metadata, e.g.
    "jit(step)/transpose(jvp(ADAPT))/lane_subgraph/layers_0/norm/mul"; whether it is a dot
    or a fusion whose computation contains one)."""
    import re

    head = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{$")
    inst = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*? ([\w\-]+)\(")  # name = type opcode(
    has_dot: dict[str, bool] = {}
    rows: list[tuple[str, str, Optional[str], str]] = []
    comp = ""
    for line in hlo_text.splitlines():
        h = head.match(line)
        if h:
            comp = h.group(1)
            continue
        m = inst.match(line)
        if not m:
            continue
        name, opcode = m.group(1), m.group(2)
        op = re.search(r'op_name="([^"]*)"', line)
        calls = re.search(r"calls=%([\w.\-]+)", line)
        rows.append((name, opcode, calls.group(1) if calls else None, op.group(1) if op else ""))
        if opcode in ("dot", "convolution"):
            has_dot[comp] = True
    return {name: (op, opcode in ("dot", "convolution") or bool(calls and has_dot.get(calls)))
            for name, opcode, calls, op in rows}


def classify_op(op_name: str, instr: str, is_dot: bool = False) -> tuple[str, str, str]:
    """-> (module, pass, kind) of one XLA op from its JAX op_name, HLO instruction name and
    whether it is (or fuses) a matmul. A fusion is one op: its kind is that of its matmul,
    else of its root."""
    import re

    if instr.startswith(("all-reduce", "all-gather", "reduce-scatter", "collective-permute", "all-to-all")):
        # one op for many tensors: its op_name lists theirs ("a/norm1/...:b/dot_general"),
        # so it is charged to no module (most of its time is waiting for the other devices)
        return "collectives (all devices)", "update", "collective (all-reduce etc.)"
    op = op_name
    module = next((m for m in _MODULES if f"/{m}/" in op or op.endswith(f"/{m}")), None)
    if module == "interaction_module":
        m = re.search(r"interaction_module/(LA|LL|AL|AA)_\d", op)
        module = f"interaction_module/{m.group(1)}" if m else module
    if module is None:
        module = ("loss" if "jvp(" in op else "model (other)" if "ADAPT" in op
                  else "optimizer/other (outside the model)" if op else "unattributed")
    direction = "backward" if "transpose(" in op else "forward" if ("jvp(" in op or "ADAPT" in op) else "update"
    leaf = op.rsplit("/", 1)[-1]
    if any(k in op for k in ("Dropout", "/dropout/", "_bernoulli", "_uniform", "threefry", "random_bits", "rng_bit")):
        kind = "dropout RNG"
    elif is_dot or leaf == "dot_general" or instr.startswith("dot"):
        kind = "matmul"
    elif re.search(r"/norm\d?/", op):
        kind = "layer norm"
    elif instr.startswith(("copy", "transpose")) or leaf in ("transpose", "copy"):
        kind = "layout copy/transpose"
    elif instr.startswith(("concatenate", "wrapped_concatenate")) or leaf in ("concatenate", "broadcast_in_dim"):
        kind = "concatenate/broadcast"
    elif "multiheadattention" in op:
        kind = "attention softmax/mask"
    elif module.endswith("subgraph") and leaf in ("reduce_max", "select_n", "max", "eq", "reduce_or"):
        kind = "subgraph masked max"
    else:
        kind = "other elementwise/reduce"
    return module, direction, kind


def trace_breakdown(call: Callable[[], Any], compiled: Any, runs: int = 2, top: int = 15) -> dict[str, Any]:
    """Per-op CPU time of `runs` calls of `call` (a jax.profiler trace of the XLA thunks),
    grouped by model module x pass and by kind of work via each op's HLO metadata.
    Times are summed over threads (CPU seconds per call), so they can exceed wall time."""
    import collections
    import glob
    import tempfile

    import jax

    ops = _hlo_ops(compiled.as_text())
    call()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        with jax.profiler.trace(d):
            for _ in range(runs):
                call()
        wall = (time.perf_counter() - t0) / runs
        files = sorted(glob.glob(f"{d}/**/*.xplane.pb", recursive=True))
        if not files:
            return dict(error="the profiler wrote no trace")
        pd = jax.profiler.ProfileData.from_file(files[-1])
    per_op: collections.Counter = collections.Counter()
    for plane in pd.planes:
        for line in plane.lines:
            if line.name == "python":
                continue
            evs = sorted((e for e in line.events if "::" not in e.name), key=lambda e: e.start_ns)
            end = -1
            for e in evs:  # top-level events only: nested ones are inside their parent's time
                if e.start_ns >= end:
                    per_op[e.name] += e.duration_ns / runs
                    end = e.start_ns + e.duration_ns
    by_module: dict[str, dict[str, float]] = collections.defaultdict(lambda: collections.defaultdict(float))
    by_kind: collections.Counter = collections.Counter()
    by_module_kind: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name, ns in per_op.items():
        op, is_dot = ops.get(name, ("", False))
        module, direction, kind = classify_op(op, name, is_dot)
        by_module[module][direction] += ns / 1e9
        by_kind[kind] += ns / 1e9
        by_module_kind[module.split("/")[0]][kind] += ns / 1e9
    total = sum(per_op.values()) / 1e9
    return dict(
        wall_per_call_s=wall, op_cpu_s_per_call=total,
        by_module={m: dict(d, total=sum(d.values()), share=sum(d.values()) / total) for m, d in
                   sorted(by_module.items(), key=lambda kv: -sum(kv[1].values()))},
        by_kind={k: dict(cpu_s=v, share=v / total) for k, v in by_kind.most_common()},
        by_module_kind={m: dict(c.most_common()) for m, c in by_module_kind.items()},
        top_ops=[dict(op=n, cpu_s=ns / 1e9, jax_op=ops.get(n, ("",))[0]) for n, ns in per_op.most_common(top)],
    )


def profile_jax(system: JaxSystem, batch: Batch, repeats: int) -> dict[str, Any]:
    """Where the JAX train-step time goes at this batch: a profiler trace of the step broken
    down by module, pass and kind of work; and the step with dense subgraphs (no vector
    packing) and without dropout, timed interleaved with the default step."""
    batch = system.put(batch)
    res: dict[str, Any] = {}
    _log("profile: train step trace")
    one, info = system.stepper([batch])
    res["trace"] = trace_breakdown(one, one.compiled)  # type: ignore[attr-defined]
    variants = {"default": one}
    for label, kwargs in (("dense subgraphs (no packing)", dict(pack_vectors=False)),
                          ("no dropout", dict(dropout=False))):
        _log(f"profile: train step, {label}")
        variants[label] = system.stepper([batch], **kwargs)[0]
        variants[label]()
    times = measure_interleaved(variants, repeats)
    base = times.pop("default")
    res["train_step"] = dict(base, **info)
    res["variants"] = {k: dict(t, speedup_of_default=t["median_s"] / base["median_s"])
                       for k, t in times.items()}
    return res


def _fmt(x: Any, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if unit == "ms":
        return f"{1e3 * x:.1f}"
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"
    return str(x)


def table(report: dict[str, Any]) -> str:
    """The human-readable summary printed at the end of a run (times are medians; the ratio
    columns are speed-ups, >1 when the first-named system is faster)."""
    names = [n for n in SYSTEMS if n in report["systems"]]
    pairs = [(a, b) for a, b in (("jax", "torch"), ("jax", "official"), ("torch", "official"))
             if a in names and b in names]
    head = ["measurement", *names, *[f"{a} vs {b}" for a, b in pairs]]
    rows: list[list[str]] = []

    def add(label, entry, key, unit="", ratios=False):
        if not entry:
            return
        vals = [_fmt(entry.get(n, {}).get(key), unit) for n in names]
        rat = entry.get("ratios", {}) if ratios else {}
        speed = [f"{rat[k]:.2f}x" if k in rat else "" for k in (f"{a}_speedup_vs_{b}" for a, b in pairs)]
        rows.append([label, *vals, *speed])

    for e in report.get("train", []):
        b = e["batch_size"]
        add(f"train step b{b} (ms)", e, "median_s", "ms", ratios=True)
        add(f"train steps/s b{b}", e, "steps_per_s")
        add(f"train GFLOP/s b{b} (XLA's count, all ops)", e, "gflops_effective")
        add(f"train that / matmul rate b{b}", e, "matmul_fraction")
        add(f"train peak RSS growth b{b} (MB)", e, "rss_growth_mb")
        if "jax" in e:
            rows.append([f"  JAX compile b{b} (s)", _fmt(e["jax"]["trace_lower_s"] + e["jax"]["compile_s"]),
                         *[""] * (len(head) - 2)])
            if "devices" in e["jax"]:
                rows.append([f"  JAX devices x microbatches b{b}",
                             f"{e['jax']['devices']} x {e['jax']['microbatches']}", *[""] * (len(head) - 2)])
    pr = report.get("predict", {})
    if "latency" in pr:
        add("predict latency b1 (ms)", pr["latency"], "median_s", "ms", ratios=True)
    if "throughput" in pr:
        b = pr["throughput"]["batch_size"]
        add(f"predict b{b} (ms)", pr["throughput"], "median_s", "ms", ratios=True)
        add(f"predict scenes/s b{b}", pr["throughput"], "scenes_per_s")
    it = report.get("interaction", {})
    if "train" in it:
        add(f"INTERACTION train step b{it['train']['batch_size']} (ms)", it["train"], "median_s", "ms", True)
        add(f"INTERACTION predict b{it['predict']['batch_size']} (ms)", it["predict"], "median_s", "ms", True)
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    out = [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)]
    sc = report.get("scaling")
    if sc:
        out += ["", f"scaling, one scene with {sc['lanes']} lanes, ms: one scene-centric pass / "
                    "agent-centric loop (one run per agent)",
                "| agents | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
        for i, a in enumerate(sc["agents"]):
            cells = [f"{1e3 * sc[n]['scene_centric_s'][i]:.1f} / {1e3 * sc[n]['agent_centric_loop_s'][i]:.0f}"
                     for n in names]
            out.append(f"| {a} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def plot_scaling(scaling: dict[str, Any], path: Path) -> None:
    """Log-log: prediction time vs agents in the scene, one pass (solid) vs per-agent loop (dashed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colors = dict(jax="tab:blue", torch="tab:orange", official="tab:green")
    labels = dict(jax="JAX", torch="torch reference", official="official PyTorch")
    agents = scaling["agents"]
    for name in SYSTEMS:
        if name not in scaling:
            continue
        r = scaling[name]
        ax.plot(agents, 1e3 * np.asarray(r["scene_centric_s"]), "o-", color=colors[name],
                label=f"{labels[name]}: one scene-centric pass")
        ax.plot(agents, 1e3 * np.asarray(r["agent_centric_loop_s"]), "s--", color=colors[name],
                label=f"{labels[name]}: agent-centric loop (N runs)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(agents)
    ax.set_xticklabels([str(a) for a in agents])
    ax.set_xlabel("agents in the scene (all predicted)")
    ax.set_ylabel("prediction time per scene (ms)")
    ax.set_title(f"Prediction time vs agents ({scaling['lanes']} lane segments, batch 1, CPU)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def _commit() -> Optional[str]:
    """The checkout's commit, with "+changes" when the tree differs from it (None outside git)."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+changes" if dirty else "")


def _versions() -> dict[str, str]:
    out = dict(python=platform.python_version(), numpy=np.__version__)
    for mod in ("jax", "jaxlib", "flax", "optax", "torch"):
        try:
            out[mod] = importlib.import_module(mod).__version__
        except Exception:
            pass
    return out


# ---------------------------------------------------------------------------------- main
SECTIONS = ("train", "predict", "scaling", "interaction", "profile")


def _kernels_status() -> Optional[str]:
    from adapt_jax import kernels

    return kernels.status()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="adapt-jax benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny workload for CI (< 60 s)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repetitions per measurement")
    ap.add_argument("--skip-torch", action="store_true", help="measure the JAX model only")
    ap.add_argument("--official-repo", type=Path, default=None,
                    help="checkout of the authors' ADAPT code: also measure it")
    ap.add_argument("--out", type=Path, default=REPO_ROOT / "benchmark" / "report.json")
    ap.add_argument("--plot", type=Path, default=None, help="scaling plot (default: beside --out)")
    ap.add_argument("--only", default=None,
                    help=f"comma-separated sections of {SECTIONS} (default: all but profile)")
    ap.add_argument("--profile", action="store_true",
                    help="add the JAX profile (trace breakdown, dropout and subgraph variants)")
    ap.add_argument("--torch-threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    ap.add_argument("--omp-wait-policy", choices=("PASSIVE", "ACTIVE"), default=None,
                    help="OMP_WAIT_POLICY for torch (default: as in the environment, else torch's "
                         "own; PASSIVE helps torch only on a machine loaded by other jobs)")
    ap.add_argument("--cpu-devices", type=int, default=2,
                    help="JAX CPU devices the JAX steps are sharded over (XLA's "
                         "--xla_force_host_platform_device_count; default 2: measured fastest on "
                         "2 cores; set before JAX starts, else the devices it has)")
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="JAX: run one-device computations inline in the calling thread, as torch "
                         "does (jax_cpu_enable_async_dispatch=False; a one-scene prediction 0.2-0.7 ms "
                         "faster). Default: JAX's asynchronous dispatch, as adapt-jax runs")
    ap.add_argument("--microbatch", type=int, default=None,
                    help="JAX: scenes per microbatch for train steps (gradient accumulation; "
                         "default 16, --quick 2; 0: whole batches)")
    ap.add_argument("--cpu-kernels", action="store_true",
                    help="JAX with model.cpu_kernels: C++ LayerNorms and attention cores (adapt_jax.kernels)")
    ap.add_argument("--head", choices=("adaptive", "static"), default="adaptive",
                    help="adaptive = multi-agent (default), static = single-agent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--data-dir", type=Path, default=None,
                    help="data root with interaction/ (default $ADAPT_DATA_DIR or ../shared/data)")
    return ap


def _sections(args: argparse.Namespace) -> tuple[str, ...]:
    if args.only:
        sections = tuple(s.strip() for s in args.only.split(",") if s.strip())
        bad = [s for s in sections if s not in SECTIONS]
        if bad:
            raise SystemExit(f"--only: unknown section(s) {bad}; choose from {SECTIONS}")
    else:
        sections = tuple(s for s in SECTIONS if s != "profile")
    if args.profile and "profile" not in sections:
        sections += ("profile",)
    return sections


def _max_pad(*pads: dict[str, int]) -> dict[str, int]:
    return {k: max(p[k] for p in pads) for k in ("A", "Va", "L", "Vl")}


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    sections = _sections(args)
    plan = Plan.make(args.quick, args.repeats)
    if args.microbatch is not None:
        plan.jax_microbatch = args.microbatch or None
    multi = args.head == "adaptive"
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    use_torch = not args.skip_torch
    if args.official_repo is not None and not use_torch:
        raise SystemExit("--official-repo needs torch (drop --skip-torch)")
    torch_preloaded = "torch" in sys.modules
    if use_torch and not torch_preloaded and args.omp_wait_policy:
        # Read once, when torch's OpenMP starts. Torch's default (spin, then sleep) is its
        # fastest on an idle CPU; PASSIVE only on cores shared with other jobs (docs/performance.md).
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy
    xla_flags = os.environ.get("XLA_FLAGS")
    if args.cpu_devices > 1 and "xla_force_host_platform_device_count" not in (xla_flags or ""):
        # Read when JAX starts its CPU backend (the first device query below), so a no-op if
        # the calling process already has: the report records the devices.
        os.environ["XLA_FLAGS"] = (f"{xla_flags or ''} "
                                   f"--xla_force_host_platform_device_count={args.cpu_devices}").strip()

    import jax

    if args.sync_dispatch:  # read when the CPU backend starts (as XLA_FLAGS)
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    jax_devices, used_xla_flags = [str(d) for d in jax.devices()], os.environ.get("XLA_FLAGS")
    if xla_flags is None:  # the caller's environment as it was (for its later subprocesses)
        os.environ.pop("XLA_FLAGS", None)
    else:
        os.environ["XLA_FLAGS"] = xla_flags

    if use_torch:
        try:
            import torch
        except ImportError:
            raise SystemExit("torch is not installed: pass --skip-torch") from None
        torch.set_num_threads(args.torch_threads)

    _log(f"sections {sections}, quick={args.quick}")
    variables, sd = initial_weights(multi, args.seed, use_torch)
    systems: dict[str, Any] = {"jax": JaxSystem(variables, multi, args.lr, plan.compiler_options,
                                                microbatch=plan.jax_microbatch, cpu_kernels=args.cpu_kernels)}
    if use_torch:
        systems["torch"] = TorchSystem(sd, multi, args.lr)
    if args.official_repo is not None:
        systems["official"] = OfficialSystem(args.official_repo, sd, multi, args.lr)

    rng = np.random.default_rng(args.seed)
    train_sets = {b: [argoverse_like_scenes(rng, b, plan.agents, plan.lanes)
                      for _ in range(plan.distinct_batches)] for b in plan.train_batches}
    # One padded shape per batch size: the maximum over that size's timed batches (the
    # official code pads each batch to its own maximum), so that each batch size compiles once.
    pad = dict(A=plan.agents[1], Va=19, L=plan.lanes[1], Vl=9)  # the workload's bound
    inter_cases = _interaction_cases(plan, args.data_dir) if "interaction" in sections else None
    if plan.common_pad and isinstance(inter_cases, list):
        pad = _max_pad(pad, pad_budget([official.scene_dict(vs) for vs in inter_cases]))
    all_scenes = [s for sets in train_sets.values() for group in sets for s in group]
    predict_scenes = train_sets[plan.train_batches[0]][0][:plan.predict_batch]

    def pad_for(scenes: Sequence[SceneDict]) -> dict[str, int]:
        return pad if plan.common_pad else pad_budget(scenes)

    report: dict[str, Any] = dict(
        meta=dict(argv=list(sys.argv[1:] if argv is None else argv), date=time.strftime("%Y-%m-%d %H:%M:%S"),
                  versions=_versions(), commit=_commit(), platform=platform.platform(), cpu_count=os.cpu_count(),
                  jax_devices=jax_devices, xla_flags=used_xla_flags, glibc_tunables=os.environ.get("GLIBC_TUNABLES"),
                  jax_cpu_async_dispatch=jax.config.read("jax_cpu_enable_async_dispatch"),
                  torch_threads=args.torch_threads if use_torch else None,
                  omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"), torch_preloaded=torch_preloaded,
                  quick=args.quick, head=args.head, seed=args.seed, plan=dataclasses.asdict(plan),
                  cpu_kernels=args.cpu_kernels and _kernels_status() is None,
                  sections=list(sections),
                  note="wall-clock medians on a machine shared with other jobs: concurrent load "
                       "perturbs absolute numbers; ratios are taken in the same process"),
        systems=list(systems),
        workload=workload_stats(all_scenes, pad),
    )
    runner = Runner(plan, systems, args.seed, float("nan"))
    walls: dict[str, float] = {}  # seconds per section, to see where the run's time goes
    report["section_wall_s"] = walls
    t_sec = t_start

    def lap(name: str) -> None:
        nonlocal t_sec
        now = time.perf_counter()
        walls[name] = now - t_sec
        t_sec = now

    lap("setup (imports, weights, scenes)")
    # On the throughput batch, whose forward the predict section compiles anyway.
    report["consistency"] = consistency(systems, predict_scenes, pad_for(predict_scenes))
    _log(f"consistency {report['consistency']}")
    report["matmul"] = matmul_rate()
    runner.matmul_gflops = report["matmul"]["gflops"]
    lap("consistency + matmul rate")

    if "train" in sections:
        pads = {b: pad_for([s for g in train_sets[b] for s in g]) for b in plan.train_batches}
        sets = [[make_batch(s, pads[b]) for s in train_sets[b]] for b in plan.train_batches]
        compile_sets = list(sets)
        if "interaction" in sections and isinstance(inter_cases, list):
            compile_sets.append([_interaction_batch(inter_cases, pad if plan.common_pad else None)[1]])
        _log("train: jax compiles")
        systems["jax"].precompile_steps(compile_sets)
        report["train"] = [runner.train(train_sets[b], pads[b], batches=batches)
                           for b, batches in zip(plan.train_batches, sets)]
        b0 = plan.train_batches[0]
        report["host"] = host_costs(systems["jax"], train_sets[b0][0], pads[b0], systems.get("torch"),
                                    systems.get("official"))
        lap("train")
    if "predict" in sections:
        lat_scene = argoverse_like_scene(np.random.default_rng(args.seed + 1), *plan.latency_scene)
        report["predict"] = dict(
            latency=runner.predict([lat_scene], pad if plan.common_pad else None, plan.latency_repeats, 3,
                                   f"b1 {plan.latency_scene[0]} agents {plan.latency_scene[1]} lanes"),
            throughput=runner.predict(predict_scenes, pad_for(predict_scenes), plan.predict_repeats, 1,
                                      f"b{plan.predict_batch}"))
        lap("predict")
    if "scaling" in sections:
        report["scaling"] = runner.scaling(pad if plan.common_pad else None)
        plot_path = args.plot or args.out.with_name("scaling.png")
        plot_scaling(report["scaling"], plot_path)
        report["scaling"]["plot"] = str(plot_path)
        lap("scaling")
    if "interaction" in sections:
        report["interaction"] = _interaction(runner, plan, inter_cases, pad if plan.common_pad else None)
        lap("interaction")
    if "profile" in sections:
        pb = plan.profile_batch
        scenes = argoverse_like_scenes(np.random.default_rng(args.seed + 2), pb, plan.agents, plan.lanes)
        report["profile"] = profile_jax(systems["jax"], make_batch(scenes, pad), max(2, plan.train_repeats))
        report["profile"]["batch_size"] = pb
        lap("profile")

    report["memory"] = dict(process_maxrss_mb=_maxrss_mb())
    report["meta"]["loadavg_before"] = list(load_before)
    report["meta"]["loadavg_after"] = list(os.getloadavg())
    report["total_wall_s"] = time.perf_counter() - t_start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=float) + "\n")
    print(table(report))
    print("\nwall time per section: " + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items()))
    print(f"wrote {args.out} ({report['total_wall_s']:.0f} s)")
    return 0


def _data_dir(given: Optional[Path]) -> Path:
    if given is not None:
        return given
    return Path(os.environ.get("ADAPT_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))


def _interaction_cases(plan: Plan, data_dir: Optional[Path]) -> list[Any] | str:
    """The INTERACTION cases of the run, or why there are none."""
    root = _data_dir(data_dir) / "interaction"
    if not (root / "recorded_trackfiles").is_dir():
        return f"no INTERACTION recordings under {root}"
    cases = interaction_cases(root, plan.interaction_cases)
    if len(cases) < plan.interaction_batch:
        return f"only {len(cases)} usable INTERACTION cases under {root}"
    if plan.common_pad:  # quick: the smallest cases, so that the common padding stays small
        cases = sorted(cases, key=lambda vs: (vs.num_lanes, vs.num_agents))
    return cases[:plan.interaction_batch]


def _interaction_batch(cases: list[Any], pad: Optional[dict[str, int]]) -> tuple[list[SceneDict], Batch]:
    """The INTERACTION cases as scene dicts and one batch of the project's collate (to the
    batch maximum, or to `pad`)."""
    from adapt_jax import data

    scenes = [official.scene_dict(vs) for vs in cases]
    if pad is None:
        return scenes, data.collate(cases)
    spec = data.BucketSpec(agents=(pad["A"],), lanes=(pad["L"],), agent_vectors=(pad["Va"],),
                           lane_vectors=(pad["Vl"],))
    return scenes, data.collate(cases, spec)


def _interaction(runner: Runner, plan: Plan, cases: list[Any] | str,
                 pad: Optional[dict[str, int]]) -> dict[str, Any]:
    """Train and predict on real INTERACTION cases, batched by the project's collate (to the
    batch maximum, or to `pad`)."""
    if isinstance(cases, str):
        return dict(skipped=cases)
    scenes, batch = _interaction_batch(cases, pad)
    pad = {k: batch.shape[k] for k in ("A", "Va", "L", "Vl")}
    same = all(np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(batch.values(), make_batch(scenes, pad).values()))
    if not same:  # the two collates must agree, or the systems would not see the same input
        raise AssertionError("adapt_jax.data.collate and the official-format collate disagree")
    out = dict(source=str(_data_dir(None) / "interaction"), workload=workload_stats(scenes, pad))
    out["train"] = runner.train([scenes], pad, batches=[batch])
    out["predict"] = runner.predict(scenes, pad, plan.predict_repeats, 1, f"INTERACTION b{len(scenes)}",
                                    batch=batch)
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(REPO_ROOT))  # a checkout without an install
    from adapt_jax.runtime import reexec_with_malloc_tuning

    reexec_with_malloc_tuning()
    raise SystemExit(main())
