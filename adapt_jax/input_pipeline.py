"""Input pipeline: datasets from a `DataConfig`, the train/validation split, augmentation,
and the batch iterators the loop and the evaluation read.

Scenes are vectorized once (`adapt_jax.data.cached`), held in memory narrow (the official
columns only) and padded per batch into the buckets of `bucket_spec`; a background thread
builds the next batches (`PrefetchIterator`) in a seeded order, so resume is exact.
"""
from __future__ import annotations

import dataclasses
import warnings
import zlib
from typing import Callable, Optional, Sequence

import numpy as np
from tqdm.auto import tqdm

from adapt_jax import data as data_lib
from adapt_jax.config import ConfigError, DataConfig, expand_data_path
from adapt_jax.data import BucketSpec, DataError, PrefetchIterator, VectorizedScene
from adapt_jax.data.augment import drop_static_agents, extra_focal_indices, random_scale


def bucket_spec(dc: DataConfig) -> BucketSpec:
    return BucketSpec(agents=dc.agent_buckets, lanes=dc.lane_buckets, grow=dc.grow_buckets)


def vectorize_options(dc: DataConfig) -> dict:
    return dict(frame=dc.frame, max_lane_distance=dc.max_lane_distance, lane_metric=dc.lane_metric)


class Subset(Sequence[VectorizedScene]):
    """Scenes `indices` of a random-access dataset."""

    def __init__(self, base: Sequence[VectorizedScene], indices: Sequence[int]):
        self.base, self.indices = base, np.asarray(indices, np.int64)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> VectorizedScene:  # type: ignore[override]
        return self.base[int(self.indices[i])]


def _vectorized(format: str, path, load_options: dict, dc: DataConfig, *, extra_focals: bool,
                max_scenes: Optional[int], progress: bool, what: str) -> Sequence[VectorizedScene]:
    """Vectorized scenes of one source, from the cache (built on first use) or in memory;
    `max_scenes`: the first that many vectorized samples (extra-focal copies count, scenes
    that fail to vectorize do not), the same with and without the cache."""
    vopts = vectorize_options(dc)
    if dc.cache_dir is not None:
        ds: Sequence[VectorizedScene] = data_lib.cached(
            format, path, dc.cache_dir, load_options=load_options, vectorize_options=vopts,
            extra_focals=extra_focals, progress=progress)
        if max_scenes is not None:
            ds = Subset(ds, range(min(len(ds), max_scenes)))
        if dc.in_memory:  # read once, in shard order: batches then never wait on a shard
            bar = tqdm(ds, total=len(ds), desc=f"reading {what}", unit="scene", disable=not progress, leave=False)
            ds = list(bar)
            bar.close()
        return ds
    out: list[VectorizedScene] = []
    failures = 0
    scenes = data_lib.load(format, path, **load_options)
    bar = tqdm(scenes, desc=f"loading {what}", unit="scene", disable=not progress, leave=False)
    for scene in bar:
        if max_scenes is not None and len(out) >= max_scenes:
            break
        for j in [None] + (extra_focal_indices(scene) if extra_focals else []):
            try:
                out.append(data_lib.vectorize(scene, focal=j, **vopts))
            except DataError as e:
                failures += 1
                warnings.warn(f"skipped: {e}", stacklevel=2)
    bar.close()
    if failures:
        warnings.warn(f"{failures} scene(s) of {path or format} could not be vectorized", stacklevel=2)
    return out if max_scenes is None else out[:max_scenes]


def _is_val(scenario_id: str, fraction: float) -> bool:
    """Deterministic hold-out by scenario id (all samples of a scene land on one side)."""
    return zlib.crc32(scenario_id.encode()) % 10_000 < fraction * 10_000


def _split(ds: Sequence[VectorizedScene], fraction: float) -> tuple[Subset, Subset]:
    flags = np.array([_is_val(ds[i].scenario_id, fraction) for i in range(len(ds))], bool)
    return Subset(ds, np.flatnonzero(~flags)), Subset(ds, np.flatnonzero(flags))


def build_datasets(dc: DataConfig, *, progress: bool = False, train: bool = True
                   ) -> tuple[Sequence[VectorizedScene], Sequence[VectorizedScene]]:
    """(train, val) vectorized scenes of `dc` (`train=False`: the training part is left
    empty where it can be skipped, e.g. to evaluate).

    synthetic: scenes 0..num_train-1 of `synthetic_seed` for training, the next num_val for
    validation. Otherwise `path` for training and `val_path` for validation; without
    `val_path` the INTERACTION reader's file split is used ("train"/"val"), and for the
    other formats a deterministic `val_fraction` of the scenes (by scenario id)."""
    common = dict(max_scenes=dc.max_scenes, progress=progress)
    dc = dataclasses.replace(dc, path=expand_data_path(dc.path), val_path=expand_data_path(dc.val_path))
    if dc.format != "synthetic" and dc.path is None:
        raise ConfigError(f"data.path is required for format {dc.format!r} (e.g. --set data.path=DIR)")
    none: Sequence[VectorizedScene] = []
    if dc.format == "synthetic":
        base = dict(dc.load_options, seed=dc.synthetic_seed)
        train_ds = _vectorized("synthetic", None, dict(base, num_scenes=dc.num_train, start=0), dc,
                               extra_focals=dc.extra_focals, what="train", **common) if train else none
        val_ds = _vectorized("synthetic", None, dict(base, num_scenes=dc.num_val, start=dc.num_train), dc,
                             extra_focals=False, what="val", **common)
    elif dc.val_path is not None:
        train_ds = _vectorized(dc.format, dc.path, dict(dc.load_options), dc, extra_focals=dc.extra_focals,
                               what="train", **common) if train else none
        val_ds = _vectorized(dc.format, dc.val_path, dict(dc.load_options), dc, extra_focals=False,
                             what="val", **common)
    elif dc.format == "interaction":
        opts = dict(dc.load_options, val_fraction=dc.val_fraction)
        train_ds = _vectorized(dc.format, dc.path, dict(opts, split="train"), dc,
                               extra_focals=dc.extra_focals, what="train", **common) if train else none
        val_ds = _vectorized(dc.format, dc.path, dict(opts, split="val"), dc, extra_focals=False,
                             what="val", **common)
    else:
        plain = _vectorized(dc.format, dc.path, dict(dc.load_options), dc, extra_focals=False,
                            what="scenes", **common)
        _, val_ds = _split(plain, dc.val_fraction)
        train_ds = none
        if train:
            every = plain if not dc.extra_focals else _vectorized(
                dc.format, dc.path, dict(dc.load_options), dc, extra_focals=True, what="train", **common)
            train_ds, _ = _split(every, dc.val_fraction)
    if train and len(train_ds) == 0:
        raise DataError(dc.path or dc.format, "no training scenes")
    if len(val_ds) == 0:
        raise DataError(dc.val_path or dc.path or dc.format,
                        "no validation scenes (set data.val_path or a larger data.val_fraction)")
    return train_ds, val_ds


def make_augment(dc: DataConfig) -> Optional[Callable]:
    """The training augmentation of `dc` as `augment(vs, rng) -> vs`, or None."""
    if not (dc.augment_scale or dc.augment_drop_static):
        return None

    def augment(vs: VectorizedScene, rng: np.random.Generator) -> VectorizedScene:
        if dc.augment_drop_static:
            vs = drop_static_agents(vs, rng)
        if dc.augment_scale:
            vs = random_scale(vs, rng)
        return vs

    return augment


def eval_batches(dataset: Sequence[VectorizedScene], batch_size: int, spec: BucketSpec,
                 narrow: bool = False) -> PrefetchIterator:
    """One pass over `dataset` in order (the last batch padded), no augmentation; yields
    (batch, scenes). `narrow`: narrow batches (a model with input_columns="official")."""
    return PrefetchIterator(dataset, batch_size, spec, shuffle=False, epochs=1, prefetch=2,
                            with_scenes=True, narrow=narrow)


def reads_narrow(model_cfg) -> bool:
    """Whether batches for this model can be narrow (it reads only the official columns)."""
    return model_cfg.input_columns == "official"


# --------------------------------------------------------------------------- pack budgets

PACK_MARGIN = 4.0  # standard deviations of a group's count above its mean


@dataclasses.dataclass(frozen=True, eq=False)
class PackPlan:
    """The packing budgets of a run, one per padded batch shape, fixed from its dataset.

    Per scene, `scene_counts` (real agent vectors, lane vectors, agents, lanes). A group of
    a batch (one device's share of one microbatch) holds k = B / (G·M) scenes; for the scenes
    that fit the batch shape, with per-scene mean μ and deviation σ, each budget is

        k·μ + PACK_MARGIN·σ·spread,   spread = √B / (G·M)   (balanced batches)
                                      spread = √k           (otherwise)

    rounded up with `round_up_budget` and capped at the group's padded size and at the total
    of the k largest scenes (no group holds more). Balanced batches
    (`data.batching.balance_order`) even their groups out, so that a group holds about the
    batch's total over G·M, whose deviation is √B·σ / (G·M). A batch that holds more than
    its shape's budget runs with its own (one more compilation) and a warning says so.
    Nothing here changes during a run: a resumed run packs every batch as the uninterrupted
    one did.
    """

    counts: np.ndarray  # (N, 4) float64
    shapes: np.ndarray  # (N, 4) int64: each scene's own bucket (A, Va, L, Vl)
    batch_size: int
    groups: int = 1
    microbatches: int = 1
    rows: bool = False
    balanced: bool = False
    margin: float = PACK_MARGIN
    _planned: dict = dataclasses.field(default_factory=dict, init=False, repr=False)  # memo of `planned`
    _warned: set = dataclasses.field(default_factory=set, init=False, repr=False)

    @classmethod
    def of(cls, dataset: Sequence[VectorizedScene], spec: Optional[BucketSpec], step, batch_size: int,
           balanced: bool = False) -> Optional["PackPlan"]:
        """The plan of `step` (a `PackedStep`) over `dataset`; None when the step does not pack."""
        if not getattr(step, "enabled", False) or len(dataset) == 0:
            return None
        from adapt_jax.data.batching import scene_counts, scene_shape

        counts = np.stack([scene_counts(dataset[i]) for i in range(len(dataset))])
        shapes = []
        for i in range(len(dataset)):
            s = scene_shape(dataset[i], spec)
            shapes.append((s["A"], s["Va"], s["L"], s["Vl"]))
        return cls(counts, np.asarray(shapes, np.int64), int(batch_size), step.groups, step.microbatches,
                   step.rows, balanced)

    def planned(self, shape: tuple[int, int, int, int]):
        """The budget (`PackBudget`) of batches of padded shape (A, Va, L, Vl)."""
        from adapt_jax.model.adapt import PackBudget
        from adapt_jax.model.subgraph import round_up_budget

        shape = tuple(int(x) for x in shape)
        if shape in self._planned:
            return self._planned[shape]
        A, Va, L, Vl = shape
        fits = np.all(self.shapes <= np.asarray(shape), axis=1)
        c = self.counts[fits] if fits.any() else self.counts
        mu, sd = c.mean(axis=0), c.std(axis=0)
        G, M, B = self.groups, self.microbatches, self.batch_size
        k = B / (G * M)
        spread = np.sqrt(B) / (G * M) if self.balanced else np.sqrt(k)
        dense = np.array([A * Va, L * Vl, A, L]) * (B // (G * M))
        worst = -np.sort(-c, axis=0)[: B // (G * M)].sum(axis=0)  # the k largest scenes together
        n = [int(min(round_up_budget(int(np.ceil(x))), d, max(w, 1)))
             for x, d, w in zip(k * mu + self.margin * sd * spread, dense, worst)]
        packs = [(G, v) for v in n]
        self._planned[shape] = PackBudget(*packs) if self.rows else PackBudget(*packs[:2])
        return self._planned[shape]

    def budget(self, batch):
        """The budget for `batch` (host numpy): its shape's, or, when the batch holds more
        than that, the larger of it and the batch's own (`PackBudget.of`)."""
        from adapt_jax.model.adapt import PackBudget

        shape = (*np.shape(batch.agent_vector_mask)[-2:], *np.shape(batch.lane_vector_mask)[-2:])
        plan = self.planned(shape)
        exact = PackBudget.of(batch, self.groups, self.microbatches, self.rows, rounded=False)
        if all(p is None or q[1] <= p[1] for p, q in zip(plan, exact) if q is not None):
            return plan
        merged = PackBudget.of(batch, self.groups, self.microbatches, self.rows).merge(plan)
        if (shape, merged) not in self._warned:
            self._warned.add((shape, merged))
            ns = lambda b: tuple(p[1] for p in b if p is not None)  # noqa: E731
            warnings.warn(f"a batch of shape (A, Va, L, Vl) = {shape} holds {ns(exact)} agent vectors, lane "
                          f"vectors(, agents, lanes) in a group, above the pack budgets {ns(plan)} planned from "
                          f"the dataset: it runs with {ns(merged)} (one more compilation)", stacklevel=3)
        return merged
