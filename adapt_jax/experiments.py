"""Experiments behind the paper's claims: ablations, noise robustness, size and latency.

    python scripts/experiments.py --budget smoke --data synthetic --out /tmp/exp   # ~5 min
    python scripts/experiments.py --budget full                                    # real INTERACTION, hours
    adapt-jax experiments --budget full --experiment head                          # one table

Every variant is trained from scratch on the same data with the same budget (steps, batch,
learning rate) for each seed, then evaluated on the same validation scenes. Tables report
mean ± std (sample std, ddof 1) over the seeds.

Experiments (`EXPERIMENTS`; `--experiment all` runs their union, each variant once):
- head: multi-agent prediction in the shared scene frame, adaptive head vs static head
  (paper, INTERACTION val: mADE_6 / mFDE_6 / MR_6 = 0.161 / 0.344 / 0.010 adaptive,
  0.244 / 0.425 / 0.017 static; our minADE_6 / minFDE_6 / MR_6 are those metrics).
- components: ADAPT with one component removed: gradient stopping, endpoint refinement,
  dual subgraphs (one shared polyline encoder) and the iterative interaction order
  (sequential, LaneGCN-style). The paper runs this ablation on Argoverse; here it runs on
  the experiment's data (INTERACTION by default, multi-agent).
- noise: the trained head variants evaluated with Gaussian noise of std sigma in
  {0, 0.4, 0.8, 1.6, 3.2} m on the input coordinates (evaluation only, no retraining).
  Noise level: the raw `Scene`, before vectorization. Every coordinate of every agent's
  valid *observed* positions gets independent N(0, sigma^2) noise (world frame, metres),
  so the agent vectors, the current state (meta: position and heading), the scene-frame
  origin and the lane selection all see the noisy input, as a noisy tracker would feed
  them. The future (ground truth) and the map are exact. The noise of scene i at level
  sigma is drawn from `default_rng([NOISE_SEED, round(1000 sigma), i])`: every variant and
  seed sees the same noisy scenes.
Each variant also gets its trainable parameter count and its batch-1 prediction latency
(median of `LATENCY_REPEATS` jitted calls after warm-up, on the validation scene with the
median number of agents, unpadded).

Budgets (`BUDGETS`):
- smoke: a tiny model (hidden 16, one interaction round, one subgraph layer) for 6 steps
  on 16 scenes; runs on the synthetic scenes or on the first INTERACTION cases. It checks
  the pipeline, not the claims (with one round the sequential order equals the iterative
  one). Compilation dominates: on the shared 2-core machine (load ~4) `--experiment
  head,noise` took 1.2 min on the INTERACTION recordings, `--data synthetic` (all 6
  variants x 2 seeds) 4.8 min.
- full: a reduced ADAPT sized for a 2-core CPU: hidden 32, 4 heads, depth 2 (so that the
  interaction order matters), 2 subgraph layers, no dropout, batch 16, Adam at 1e-3 with
  the official x0.15 drops at 70 % and 90 %, 2000 steps (about 3 epochs of the 10,466
  training cases of the INTERACTION recordings here), final evaluation on all 2,132
  validation cases. Measured on the shared 2-core machine (load ~4): 0.51 s per step
  with 192-256 lane slots per scene, ~2 min of compilation for a variant's first seed,
  ~0.2 s per validation batch (~0.5 min per evaluation pass). Estimated from those (the
  full budget was not run here): one run ~18 min; the default `--experiment all` with
  seeds 0,1,2 (6 variants x 3 seeds = 18 runs, plus the noise sweep of 2 variants x
  3 seeds x 5 levels, ~3.5 min per run) about 6 h, plus ~2 min to build the
  preprocessing cache (runs/cache) once; `--experiment head` (2 x 3 runs) about 2 h.
  The paper-sized model is `--set model.hidden=128 --set model.depth=3 --set
  model.subgraph_depth=3 --set model.num_heads=8` (a GPU job).

Layout of `--out DIR`:
  runs/<variant>/seed<k>/   a training workdir (config.json, checkpoints, eval.json, plots)
                            and experiment.json (this run's metrics, noise sweep, size, timing)
  results.json, results.md  all variants of DIR with the same budget, data and seeds
Rerunning a command skips finished runs (and resumes interrupted ones), so the tables can
be rebuilt or extended cheaply; `--tables-only` rewrites results.md from results.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

from adapt_jax.jsonio import write_json

if TYPE_CHECKING:  # heavy imports (jax) happen inside the functions that need them
    from adapt_jax.config import Config, DataConfig
    from adapt_jax.data import Scene, VectorizedScene
    from adapt_jax.evaluate import EvalResult

REPO_ROOT = Path(__file__).resolve().parents[1]
NOISE_SIGMAS = (0.0, 0.4, 0.8, 1.6, 3.2)  # m, std of the input noise
TABLE_METRICS = ("minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6", "joint_minFDE_6")
NOISE_METRICS = ("minADE_6", "minFDE_6", "MR_6")
METRIC_LABELS = {"minADE_6": "minADE_6 (m)", "minFDE_6": "minFDE_6 (m)", "MR_6": "MR_6",
                 "brier_minFDE_6": "brier-minFDE_6 (m)", "joint_minFDE_6": "joint minFDE_6 (m)"}
LATENCY_REPEATS = 30
NOISE_SEED = 0
# The paper's INTERACTION validation results (full-size model and schedule), for reference.
PAPER_INTERACTION = {"adaptive": {"minADE_6": 0.161, "minFDE_6": 0.344, "MR_6": 0.010},
                     "static": {"minADE_6": 0.244, "minFDE_6": 0.425, "MR_6": 0.017}}


# --------------------------------------------------------------------------- variants


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    label: str  # the row name in the tables
    overrides: tuple[str, ...]  # "section.key=value" applied on top of the budget


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("adaptive", "ADAPT (adaptive head)", ()),
    Variant("static", "static head", ("model.head=static",)),
    Variant("no_stop_gradient", "w/o gradient stopping", ("model.stop_gradient=false",)),
    Variant("no_refinement", "w/o endpoint refinement", ("model.refinement=false",)),
    Variant("shared_subgraphs", "shared subgraph (not dual)", ("model.subgraphs=shared",)),
    Variant("sequential", "sequential interaction (not iterative)", ("model.interaction_order=sequential",)),
)}

EXPERIMENTS: dict[str, tuple[str, ...]] = {
    "head": ("adaptive", "static"),
    "components": ("adaptive", "no_stop_gradient", "no_refinement", "shared_subgraphs", "sequential"),
    "noise": ("adaptive", "static"),
}
TABLE_TITLES = {
    "head": "Multi-agent prediction in the scene frame: adaptive vs static head",
    "components": "Component ablations (each row removes one component from ADAPT)",
}


@dataclasses.dataclass(frozen=True)
class Budget:
    name: str
    common: tuple[str, ...]  # overrides for every data source
    synthetic: tuple[str, ...]  # ... added for the synthetic scenes
    real: tuple[str, ...]  # ... added for recorded data (INTERACTION)
    seeds: tuple[int, ...]  # default seeds
    optional: tuple[str, ...] = ()  # ... applied only where this version's config has the key


BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        "smoke",
        common=("model.hidden=16", "model.num_heads=2", "model.depth=1", "model.subgraph_depth=1",
                "model.dropout=0.0", "train.batch_size=4", "train.microbatch_size=none", "train.num_epochs=none",
                "train.num_steps=6", "train.learning_rate=1e-3",
                "train.log_every=2", "train.eval_every=0", "train.checkpoint_every=1000",
                "train.keep_last=1", "train.num_plots=0", "data.prefetch=2"),
        synthetic=("data.num_train=16", "data.num_val=8", "data.load_options.max_agents=6",
                   "data.max_lane_distance=15", "data.agent_buckets=8", "data.lane_buckets=64"),
        real=("data.max_scenes=16", "data.cache_dir=none", "data.agent_buckets=16,32",
              "data.lane_buckets=192,256"),
        seeds=(0, 1),
        # packing compiles once per new packed size: in 6 steps of tiny batches nearly
        # every batch would compile again
        optional=("train.pack_vectors=false",),
    ),
    "full": Budget(
        "full",
        common=("model.hidden=32", "model.num_heads=4", "model.depth=2", "model.subgraph_depth=2",
                "model.dropout=0.0", "train.batch_size=16", "train.microbatch_size=none", "train.num_epochs=none",
                "train.num_steps=2000", "train.learning_rate=1e-3",
                "train.log_every=50", "train.eval_every=0", "train.checkpoint_every=500",
                "train.keep_last=1", "train.num_plots=4"),
        synthetic=(),  # configs/synthetic.py's data: 4000 training and 200 validation scenes
        real=("data.agent_buckets=16,32", "data.lane_buckets=192,256"),
        seeds=(0, 1, 2),
        # measured on the 2-core CPU at this size (real data, 60 steps): 0.51 s per dense
        # step with 4 compilations (the bucket shapes) against 0.57 s packed with 6 and more
        # to come (one per new packed size)
        optional=("train.pack_vectors=false",),
    ),
}


class ExperimentError(ValueError):
    """Unusable experiment arguments (unknown variant, missing data); one line."""


def default_data_dir() -> Path:
    """$ADAPT_DATA_DIR, else ../shared/data next to the repository."""
    return Path(os.environ.get("ADAPT_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))


def resolve_data(data: Optional[str]) -> tuple[str, Optional[str]]:
    """(format, path): "synthetic" -> the embedded scenes; None -> the INTERACTION track files
    under `default_data_dir()`; a folder -> its interaction/recorded_trackfiles when it has
    one (a data root), else the folder itself (track files, searched recursively)."""
    if data == "synthetic":
        return "synthetic", None
    root = default_data_dir() if data is None else Path(data)
    for candidate in (root / "interaction" / "recorded_trackfiles", root):
        if candidate.is_dir() and any(candidate.rglob("vehicle_tracks_*.csv")):
            return "interaction", str(candidate.resolve())
    raise ExperimentError(f"{root}: no INTERACTION track files (vehicle_tracks_*.csv) there; "
                          f"set $ADAPT_DATA_DIR, pass --data DIR, or use --data synthetic")


def base_config(data: Optional[str]) -> "Config":
    """configs/synthetic.py or configs/interaction.py (data.path set) for `data`."""
    from adapt_jax.config import load_config

    fmt, path = resolve_data(data)
    if fmt == "synthetic":
        return load_config("synthetic", [])
    return load_config("interaction", [f"data.path={path}"])


def variant_config(base: "Config", variant: Variant, budget: Budget, seed: int,
                   extra: Sequence[str] = ()) -> "Config":
    """`base` with the budget's overrides, the variant's, `extra` and train.seed=seed."""
    from adapt_jax.config import apply_overrides

    return apply_overrides(base, [*budget_overrides(base, budget), *variant.overrides, *extra,
                                  f"train.seed={int(seed)}"])


def budget_overrides(base: "Config", budget: Budget) -> list[str]:
    """The budget's overrides for `base`'s data source (its optional ones where valid)."""
    from adapt_jax.config import valid_keys

    keys = set(valid_keys())
    data_part = budget.synthetic if base.data.format == "synthetic" else budget.real
    return [*budget.common, *data_part, *(o for o in budget.optional if o.split("=", 1)[0] in keys)]


def select_variants(experiments: Sequence[str], variants: Optional[Sequence[str]] = None) -> list[str]:
    """The variants to train: `variants` when given, else the union of the experiments'
    (in their order). Unknown names raise ExperimentError."""
    exps = list(EXPERIMENTS) if "all" in experiments else list(experiments)
    for e in exps:
        if e not in EXPERIMENTS:
            raise ExperimentError(f"unknown experiment {e!r}; choose from {', '.join(EXPERIMENTS)} or all")
    if variants:
        for v in variants:
            if v not in VARIANTS:
                raise ExperimentError(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
        return list(dict.fromkeys(variants))
    return list(dict.fromkeys(v for e in exps for v in EXPERIMENTS[e]))


# --------------------------------------------------------------------------- data and noise


def validation_scenes(dc: "DataConfig") -> list["Scene"]:
    """The raw validation `Scene`s of `dc`, in the order `adapt_jax.train.build_datasets`
    vectorizes them, keeping only those it keeps (vectorization succeeds): vectorizing
    them with `dc`'s options gives the same validation set."""
    return [scene for scene, _ in _validation_scenes(dc)]


def _validation_scenes(dc: "DataConfig") -> Iterator[tuple["Scene", int]]:
    """(scene, number of agents it vectorizes to) for each scene of `validation_scenes`."""
    from adapt_jax import data as data_lib
    from adapt_jax.config import ConfigError
    from adapt_jax.data import DataError
    from adapt_jax.config import expand_data_path
    from adapt_jax.train import _is_val, vectorize_options

    dc = dataclasses.replace(dc, path=expand_data_path(dc.path), val_path=expand_data_path(dc.val_path))
    opts = dict(dc.load_options)
    keep: Optional[float] = None  # a val_fraction to split by scenario id, as build_datasets does
    if dc.format == "synthetic":
        raw: Iterable = data_lib.load("synthetic", None, **dict(opts, seed=dc.synthetic_seed,
                                                                num_scenes=dc.num_val, start=dc.num_train))
    elif dc.path is None:
        raise ConfigError(f"data.path is required for format {dc.format!r}")
    elif dc.val_path is not None:
        raw = data_lib.load(dc.format, dc.val_path, **opts)
    elif dc.format == "interaction":
        raw = data_lib.load(dc.format, dc.path, **dict(opts, val_fraction=dc.val_fraction, split="val"))
    else:
        raw, keep = data_lib.load(dc.format, dc.path, **opts), dc.val_fraction
    vopts = vectorize_options(dc)
    n = 0  # vectorized scenes so far: max_scenes counts those, as train.build_datasets does
    for scene in raw:
        if dc.max_scenes is not None and n >= dc.max_scenes:
            break
        try:
            vs = data_lib.vectorize(scene, **vopts)
        except DataError:
            continue
        n += 1
        if keep is None or _is_val(vs.scenario_id, keep):
            yield scene, vs.num_agents


def add_input_noise(scene: "Scene", sigma: float, rng: np.random.Generator) -> "Scene":
    """`scene` with N(0, sigma^2) added to each coordinate of every valid observed position
    (world frame); future positions, validity and lanes unchanged. sigma 0: `scene` itself."""
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    if sigma == 0:
        return scene
    observed = np.zeros(scene.valid.shape, bool)
    observed[:, : scene.num_observed] = np.asarray(scene.valid, bool)[:, : scene.num_observed]
    positions = np.array(scene.positions, dtype=np.float64, copy=True)  # (A, T, 2)
    positions[observed] += rng.normal(0.0, sigma, (int(observed.sum()), 2))
    return dataclasses.replace(scene, positions=positions)


def noise_rng(sigma: float, index: int, seed: int = NOISE_SEED) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(round(1000 * sigma)), int(index)])


class NoisyScenes(Sequence["VectorizedScene"]):
    """Scenes `scenes` with input noise `sigma` (`add_input_noise`, rng `noise_rng(sigma, i)`),
    vectorized on access with `vectorize_options`: a random-access dataset for
    `adapt_jax.train.eval_batches` that never holds more than a batch of vectors."""

    def __init__(self, scenes: Sequence["Scene"], sigma: float, vectorize_options: Mapping[str, Any],
                 seed: int = NOISE_SEED):
        self.scenes, self.sigma, self.seed = scenes, float(sigma), int(seed)
        self.vectorize_options = dict(vectorize_options)

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, i: int) -> "VectorizedScene":  # type: ignore[override]
        from adapt_jax.data import vectorize

        scene = add_input_noise(self.scenes[i], self.sigma, noise_rng(self.sigma, i, self.seed))
        return vectorize(scene, **self.vectorize_options)


# --------------------------------------------------------------------------- measurements


def evaluate_dataset(cfg: "Config", variables: dict, dataset: Sequence["VectorizedScene"]) -> "EvalResult":
    """The run's validation metrics of `variables` on `dataset` (the same compiled step,
    batch size and buckets as its training-time evaluation)."""
    from adapt_jax.evaluate import evaluate
    from adapt_jax.train import (_step_key, batch_putter, bucket_spec, compiled_steps, eval_batches,
                                 make_mesh, replicate)

    mesh = make_mesh()
    step = compiled_steps(cfg.model, _step_key(cfg.train), mesh).eval_step
    with eval_batches(dataset, cfg.train.batch_size, bucket_spec(cfg.data)) as batches:
        return evaluate(step, replicate(variables, mesh), batches, multi_agent=cfg.train.multi_agent,
                        put=batch_putter(mesh))


def count_parameters(variables: Mapping[str, Any]) -> int:
    """Trainable parameters (the "params" collection)."""
    from adapt_jax.interop.convert import count_trainable

    return count_trainable({"params": variables["params"]})


def prediction_latency(model_cfg, variables: Mapping[str, Any], scene: "VectorizedScene", *,
                       repeats: int = LATENCY_REPEATS, warmup: int = 3) -> dict[str, float]:
    """Batch-1 prediction time of one scene (unpadded): median and min over `repeats`
    jitted calls after `warmup` (the first compiles), in ms."""
    import jax

    from adapt_jax.data import collate
    from adapt_jax.evaluate import make_predict_step
    from adapt_jax.model.adapt import ADAPT

    step = make_predict_step(ADAPT(model_cfg))
    host = collate([scene], None, batch_size=1)
    batch = jax.device_put(host)
    kwargs = {"pack": step.pack_for(host)} if hasattr(step, "pack_for") else {}
    variables = {"params": variables["params"]}
    for _ in range(max(1, warmup)):
        jax.block_until_ready(step(variables, batch, **kwargs))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(step(variables, batch, **kwargs))
        times.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(times)
    return dict(median_ms=float(np.median(ms)), min_ms=float(ms.min()), repeats=int(repeats),
                agents=scene.num_agents, lanes=scene.num_lanes)


def median_agents_index(agent_counts: Sequence[int]) -> int:
    """Index of the (first) scene with the median number of agents (the lower median)."""
    counts = np.asarray(agent_counts)
    target = np.sort(counts)[(len(counts) - 1) // 2]
    return int(np.flatnonzero(counts == target)[0])


# --------------------------------------------------------------------------- running


def _sigma_key(sigma: float) -> str:
    return f"{float(sigma):g}"


def _read_json(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _finite_or_none(d: Mapping[str, Any]) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _environment() -> dict:
    import jax

    dev = jax.devices()[0]
    return dict(jax=jax.__version__, platform=dev.platform, device=getattr(dev, "device_kind", str(dev)),
                devices=jax.device_count(), cpu_count=os.cpu_count(), machine=platform.machine(),
                python=platform.python_version())


def run_one(cfg: "Config", workdir: Path, *, sigmas: Sequence[float], val: Optional[Sequence["Scene"]],
            latency_of: Optional["VectorizedScene"], progress: bool = False,
            log: Optional[Callable[[str], None]] = None) -> dict:
    """Trains `cfg` in `workdir` (skipped when finished there with the same config), then
    evaluates the noise levels `sigmas` on the raw validation scenes `val` and, given
    `latency_of`, times prediction. Returns (and stores as workdir/experiment.json) the
    record: metrics, constant_velocity, noise {sigma: metrics}, parameters, latency,
    train_s, steps. A stored record with the same config and everything asked is reused."""
    from adapt_jax.checkpoint import restore_for_inference
    from adapt_jax.config import config_to_dict, read_config_file
    from adapt_jax.train import train, vectorize_options

    log = log or _print
    workdir = Path(workdir)
    want = config_to_dict(cfg)
    rec_path = workdir / "experiment.json"
    rec = _read_json(rec_path)
    if rec is None or rec.get("config") != want:
        rec = {"config": want}
    done_sigmas = set(rec.get("noise", {}))
    missing = [s for s in sigmas if _sigma_key(s) not in done_sigmas]
    if "metrics" in rec and not missing and (latency_of is None or "latency" in rec):
        return rec

    if "metrics" not in rec:
        saved = workdir / "config.json"
        summary = _read_json(workdir / "eval.json")
        finished = (summary is not None and saved.exists()
                    and config_to_dict(read_config_file(saved)) == want)
        t0 = time.perf_counter()
        if not finished:
            summary = train(cfg, workdir, progress=progress)
        rec["train_s"] = time.perf_counter() - t0 if not finished else _logged_train_time(workdir)
        rec["constant_velocity"] = summary.get("constant_velocity", {})
        rec["metrics"] = {k: v for k, v in summary.items() if k != "constant_velocity"}
    variables, _ = restore_for_inference(workdir, which="latest")
    rec["steps"] = _final_step(workdir)
    rec["parameters"] = count_parameters(variables)
    if latency_of is not None and "latency" not in rec:
        rec["latency"] = prediction_latency(cfg.model, variables, latency_of)
    if missing:
        if val is None:
            raise ValueError("a noise sweep needs the validation scenes")
        noise = dict(rec.get("noise", {}))
        t0 = time.perf_counter()
        for sigma in missing:
            res = evaluate_dataset(cfg, variables, NoisyScenes(val, sigma, vectorize_options(cfg.data)))
            noise[_sigma_key(sigma)] = _finite_or_none(res.metrics)
            log(f"  sigma {sigma:g}: {_brief(res.metrics)}")
        rec["noise"] = dict(sorted(noise.items(), key=lambda kv: float(kv[0])))
        rec["noise_s"] = float(rec.get("noise_s") or 0.0) + time.perf_counter() - t0
    write_json(rec_path, rec)
    return rec


def _print(message: str) -> None:
    print(message, flush=True)  # progress lines show at once when stdout is a file


def _brief(metrics: Mapping[str, Any]) -> str:
    return "  ".join(f"{k} {format_cell(metrics.get(k), None)}" for k in NOISE_METRICS)


def _logged_train_time(workdir: Path) -> Optional[float]:
    """Training time of a finished run, from the last training record of its log.jsonl."""
    try:
        lines = (workdir / "log.jsonl").read_text().splitlines()
    except OSError:
        return None
    times = [r.get("time_s") for r in map(_loads, lines) if r and r.get("kind") == "train"]
    return times[-1] if times else None


def _loads(line: str) -> Optional[dict]:
    try:
        return json.loads(line)
    except ValueError:
        return None


def _final_step(workdir: Path) -> Optional[int]:
    steps = [int(p.name) for p in (workdir / "checkpoints").glob("*") if p.name.isdigit()]
    return max(steps) if steps else None


def run_experiments(
    out_dir,
    *,
    experiments: Sequence[str] = ("all",),
    variants: Optional[Sequence[str]] = None,
    seeds: Optional[Sequence[int]] = None,
    budget: str = "smoke",
    data: Optional[str] = None,
    sigmas: Sequence[float] = NOISE_SIGMAS,
    overrides: Sequence[str] = (),
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
) -> dict:
    """Trains and evaluates `variants` (default: those of `experiments`) for every seed
    (default: the budget's) on `data` ("synthetic", a folder, or None for the INTERACTION
    recordings under $ADAPT_DATA_DIR), with the noise sweep `sigmas` for the noise
    experiment's variants when it is selected (all of `variants` when they are given).
    `overrides` ("section.key=value") apply to every run after the budget. Writes
    out_dir/results.json and results.md (merging the variants already there when budget,
    data, seeds, sigmas and overrides match) and returns the results dict."""
    if budget not in BUDGETS:
        raise ExperimentError(f"unknown budget {budget!r}; choose from {', '.join(BUDGETS)}")
    log = log or _print
    b = BUDGETS[budget]
    names = select_variants(experiments, variants)
    selected = list(EXPERIMENTS) if "all" in experiments else list(experiments)
    if "noise" in selected:
        noise_for = set(names) if variants else set(EXPERIMENTS["noise"]) & set(names)
    else:
        noise_for = set()
    seeds = tuple(int(s) for s in (b.seeds if seeds is None else seeds))
    if not seeds:
        raise ExperimentError("no seeds given")
    sigmas = tuple(float(s) for s in sigmas)
    if any(s < 0 or not math.isfinite(s) for s in sigmas):
        raise ExperimentError(f"noise levels must be finite and >= 0, got {sigmas}")
    out_dir = Path(out_dir)
    base = base_config(data)
    cfgs = {(v, s): variant_config(base, VARIANTS[v], b, s, overrides) for v in names for s in seeds}
    t_start = time.perf_counter()
    from adapt_jax.data import vectorize
    from adapt_jax.train import vectorize_options

    any_cfg = next(iter(cfgs.values()))
    log(f"experiments: {len(names)} variant(s) x {len(seeds)} seed(s), budget {budget}, "
        f"data {any_cfg.data.format}{':' + any_cfg.data.path if any_cfg.data.path else ''}")
    pairs = list(_validation_scenes(any_cfg.data))  # the same for every variant (same data config)
    if not pairs:
        raise ExperimentError("no validation scenes")
    val = [scene for scene, _ in pairs]
    lat_scene = vectorize(val[median_agents_index([n for _, n in pairs])], **vectorize_options(any_cfg.data))

    meta = dict(budget=budget, budget_overrides=budget_overrides(base, b),
                overrides=list(overrides), data=dict(format=base.data.format, path=base.data.path),
                seeds=list(seeds), sigmas=[_sigma_key(s) for s in sigmas],
                multi_agent=any_cfg.train.multi_agent)
    results = _merge_base(out_dir / "results.json", meta)
    results["experiments"] = sorted(set(results.get("experiments", [])) | set(selected),
                                    key=lambda e: list(EXPERIMENTS).index(e))
    results["environment"] = _environment()
    results["num_val_scenes"] = len(val)
    for v in names:
        runs = []
        for i, s in enumerate(seeds):
            wd = out_dir / "runs" / v / f"seed{s}"
            log(f"[{v} seed {s}] {wd}")
            rec = run_one(cfgs[(v, s)], wd, sigmas=sigmas if v in noise_for else (), val=val,
                          latency_of=lat_scene if i == 0 else None, progress=progress, log=log)
            log(f"  {_brief(rec['metrics'])}  ({rec.get('train_s') or 0:.0f} s training)")
            # the sweep of a run made earlier (e.g. by --experiment noise) is kept as well
            done = rec.get("noise", {})
            noise = {_sigma_key(x): done[_sigma_key(x)] for x in sigmas} if all(
                _sigma_key(x) in done for x in sigmas) else {}
            runs.append(dict(seed=s, workdir=str(wd), steps=rec.get("steps"), train_s=rec.get("train_s"),
                             metrics=rec["metrics"], noise=noise))
            if i == 0:
                first = rec
                results["constant_velocity"] = rec.get("constant_velocity", {})
        results["variants"][v] = dict(label=VARIANTS[v].label, overrides=list(VARIANTS[v].overrides),
                                      parameters=first["parameters"], latency=first.get("latency"),
                                      runs=runs, **aggregate(runs))
        results["elapsed_s"] = time.perf_counter() - t_start
        write_results(results, out_dir)
    results["variants"] = {k: results["variants"][k] for k in VARIANTS if k in results["variants"]}
    write_results(results, out_dir)
    return results


def _merge_base(path: Path, meta: dict) -> dict:
    """The results at `path` when they were made with `meta`, else a fresh results dict."""
    old = _read_json(path)
    if old is not None and all(old.get(k) == v for k, v in meta.items()):
        old.setdefault("variants", {})
        return old
    return dict(meta, variants={})


# --------------------------------------------------------------------------- tables


def mean_std(values: Sequence[Optional[float]]) -> tuple[Optional[float], Optional[float]]:
    """Mean and sample std (ddof 1; None for one value) of the finite values."""
    xs = np.array([v for v in values if v is not None and math.isfinite(v)], np.float64)
    if len(xs) == 0:
        return None, None
    return float(xs.mean()), (float(xs.std(ddof=1)) if len(xs) > 1 else None)


def aggregate(runs: Sequence[Mapping[str, Any]]) -> dict:
    """mean/std over the runs of every metric, and of every noise level's metrics."""
    keys = list(runs[0]["metrics"])
    mean, std = {}, {}
    for k in keys:
        if isinstance(runs[0]["metrics"][k], (int, float)) and not isinstance(runs[0]["metrics"][k], bool):
            mean[k], std[k] = mean_std([r["metrics"].get(k) for r in runs])
    noise_mean: dict = {}
    noise_std: dict = {}
    noise_runs: dict = {}  # sigma -> how many of the runs have that level (a seed may lack a sweep)
    sigmas = sorted({sig for r in runs for sig in r.get("noise", {})}, key=float)
    for sigma in sigmas:
        swept = [r["noise"][sigma] for r in runs if sigma in r.get("noise", {})]
        noise_mean[sigma], noise_std[sigma], noise_runs[sigma] = {}, {}, len(swept)
        for k in swept[0]:
            noise_mean[sigma][k], noise_std[sigma][k] = mean_std([m.get(k) for m in swept])
    return dict(mean=mean, std=std, noise_mean=noise_mean, noise_std=noise_std, noise_runs=noise_runs)


def format_cell(mean: Optional[float], std: Optional[float], digits: int = 3) -> str:
    """"1.234 ± 0.056", "1.234" without a std, "–" without a value."""
    if mean is None:
        return "–"
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _metric_table(results: dict, names: Sequence[str]) -> list[str]:
    cols = [METRIC_LABELS[m] for m in TABLE_METRICS] + ["parameters", "latency (ms, batch 1)"]
    lines = [_row(["variant", *cols]), _row(["---"] + ["---:"] * len(cols))]
    for v in names:
        r = results["variants"][v]
        lat = r.get("latency") or {}
        cells = [format_cell(r["mean"].get(m), r["std"].get(m)) for m in TABLE_METRICS]
        cells += [f"{r['parameters']:,}", f"{lat['median_ms']:.2f}" if lat else "–"]
        lines.append(_row([r["label"], *cells]))
    cv = results.get("constant_velocity") or {}
    if cv:
        cells = [format_cell(cv.get(m), None) for m in TABLE_METRICS] + ["0", "–"]
        lines.append(_row(["constant velocity", *cells]))
    return lines


def format_tables(results: dict) -> str:
    """The markdown of `results` (from `run_experiments` or results.json): one table per
    experiment whose variants were run, metric columns mean ± std over the seeds."""
    seeds = results.get("seeds", [])
    data = results.get("data", {})
    src = data.get("format", "?") + (f" ({data['path']})" if data.get("path") else "")
    have = results.get("variants", {})
    out = [f"# Experiments: budget `{results.get('budget')}`, data {src}", ""]
    n_scored = next((r["runs"][0]["metrics"].get("num_scored_agents") for r in have.values()), None)
    scored = ("multi-agent (every scored agent)" if results.get("multi_agent", True)
              else "single-agent (the focal agent of each scene)")
    out.append(f"Validation: {results.get('num_val_scenes', '?')} scenes, {n_scored if n_scored is not None else '?'} "
               f"scored agents; mean ± std over {len(seeds)} seed(s) ({', '.join(map(str, seeds))}); "
               f"metrics of the final step, {scored}, in metres except MR_6.")
    env = results.get("environment", {})
    if env:
        out.append(f"Latency: median of {LATENCY_REPEATS} jitted batch-1 predictions of one validation scene "
                   f"on {env.get('platform', '?')} ({env.get('device', '?')}, {env.get('cpu_count', '?')} CPUs).")
    if results.get("overrides"):
        out.append(f"Extra overrides: `{' '.join(results['overrides'])}`.")
    out.append("")
    for exp in ("head", "components"):
        names = [v for v in EXPERIMENTS[exp] if v in have]
        if exp not in results.get("experiments", []) or not names:
            continue
        out += [f"## {TABLE_TITLES[exp]}", ""] + _metric_table(results, names) + [""]
        if exp == "head" and data.get("format") == "interaction":
            ref = {h: " / ".join(f"{PAPER_INTERACTION[h][m]:.3f}" for m in NOISE_METRICS) for h in PAPER_INTERACTION}
            out += [f"Paper (INTERACTION val, full-size model and schedule): adaptive {ref['adaptive']}, "
                    f"static {ref['static']} (minADE_6 / minFDE_6 / MR_6).", ""]
    extra = [v for v in have if not any(v in EXPERIMENTS[e] for e in ("head", "components")
                                        if e in results.get("experiments", []))]
    if extra:
        out += ["## Other variants", ""] + _metric_table(results, extra) + [""]
    noisy = [v for v in have if have[v].get("noise_mean")]
    if noisy:
        sigmas = sorted({s for v in noisy for s in have[v]["noise_mean"]}, key=float)
        for m in NOISE_METRICS:
            out += [f"## Robustness to input noise: {METRIC_LABELS[m]} with Gaussian noise of std σ (m) "
                    f"on the observed coordinates", ""]
            out.append(_row(["variant", *[f"σ = {s}" for s in sigmas]]))
            out.append(_row(["---"] + ["---:"] * len(sigmas)))
            partial = False
            for v in noisy:
                nm, ns = have[v]["noise_mean"], have[v]["noise_std"]
                runs, counts = len(have[v].get("runs", [])), have[v].get("noise_runs", {})
                cells = []
                for s in sigmas:
                    cell = format_cell(nm.get(s, {}).get(m), ns.get(s, {}).get(m))
                    if s in nm and counts.get(s, runs) < runs:
                        cell, partial = f"{cell} ({counts[s]} of {runs} seeds)", True
                    cells.append(cell)
                out.append(_row([have[v]["label"], *cells]))
            if partial:
                out.append("")
                out.append("A cell marked (k of n seeds) averages the seeds whose run has that noise level.")
            out.append("")
    if results.get("elapsed_s") is not None:
        out.append(f"Wall time of the last command: {results['elapsed_s'] / 60:.1f} min.")
    return "\n".join(out).rstrip() + "\n"


def write_results(results: dict, out_dir) -> tuple[Path, Path]:
    """out_dir/results.json and out_dir/results.md."""
    out_dir = Path(out_dir)
    write_json(out_dir / "results.json", results)
    md = out_dir / "results.md"
    tmp = md.with_name(f".{md.name}.{os.getpid()}.tmp")
    tmp.write_text(format_tables(results))
    os.replace(tmp, md)  # never a half-written table beside a complete results.json
    return out_dir / "results.json", md


# --------------------------------------------------------------------------- command line


def _list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def register(sub) -> None:
    """Adds the `experiments` subcommand to an argparse subparsers object."""
    p = sub.add_parser("experiments", help="train and evaluate ablation variants over seeds; "
                                           "markdown and JSON tables",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--experiment", default="all",
                   help=f"comma-separated: {', '.join(EXPERIMENTS)} or all (default all)")
    p.add_argument("--variants", help=f"comma-separated variants to run instead ({', '.join(VARIANTS)})")
    p.add_argument("--seeds", help="comma-separated seeds (default: smoke 0,1; full 0,1,2)")
    p.add_argument("--budget", choices=tuple(BUDGETS), default="smoke",
                   help="smoke: tiny model, seconds per run; full: the 2-core CPU budget, hours")
    p.add_argument("--data", help="INTERACTION track files (a folder, or a data root holding "
                                  "interaction/recorded_trackfiles) or 'synthetic' "
                                  "(default: $ADAPT_DATA_DIR or ../shared/data)")
    p.add_argument("--out", help="output folder (default runs/experiments/<budget>)")
    p.add_argument("--sigmas", default=",".join(f"{s:g}" for s in NOISE_SIGMAS),
                   help="noise levels (m), comma-separated")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value in every run (repeatable)")
    p.add_argument("--tables-only", action="store_true", help="rewrite results.md from --out's results.json")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks instead of one-line errors")
    p.set_defaults(func=cmd_experiments)


def cmd_experiments(args) -> int:
    out = Path(args.out) if args.out else Path("runs") / "experiments" / args.budget
    if args.tables_only:
        results = _read_json(out / "results.json")
        if results is None:
            raise ExperimentError(f"{out / 'results.json'}: no results to tabulate")
        _, md = write_results(results, out)
        print(md.read_text(), end="")
        return 0
    try:
        seeds = [int(s) for s in _list(args.seeds)] if args.seeds else None
        sigmas = [float(s) for s in _list(args.sigmas)]
    except ValueError as e:
        raise ExperimentError(f"--seeds and --sigmas take comma-separated numbers: {e}") from None
    results = run_experiments(out, experiments=_list(args.experiment), seeds=seeds, budget=args.budget,
                              variants=_list(args.variants) if args.variants else None, data=args.data,
                              sigmas=sigmas, overrides=args.overrides, progress=not args.no_progress)
    print(format_tables(results), end="")
    print(f"wrote {out / 'results.md'} and {out / 'results.json'}")
    return 0
