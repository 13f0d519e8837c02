"""Padding `VectorizedScene`s into fixed-shape `Batch`es, and feeding them in the background.

Shapes are drawn from a small set of buckets (`BucketSpec`) so that a jitted step
compiles once per bucket, not once per scene size:
  B scenes, A agent slots, Va vectors per agent, L lane slots, Vl vectors per lane,
  T future steps, F = 128.
"""
from __future__ import annotations

import dataclasses
import queue
import threading
import weakref
from typing import Callable, Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from adapt_jax.batch import (META_WIDTH, NARROW_WIDTHS, OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS,
                             VECTOR_WIDTH, Batch)
from adapt_jax.data.scene import DataError
from adapt_jax.data.vectorize import VectorizedScene

DIMS = ("A", "Va", "L", "Vl", "T")  # the padded sizes of a batch, besides B
_DIM_FIELD = dict(A="agents", Va="agent_vectors", L="lanes", Vl="lane_vectors", T="future")
_DIM_WORD = dict(A="agents", Va="vectors per agent", L="lane segments", Vl="vectors per lane", T="future steps")


def next_power_of_two(n: int) -> int:
    return 1 if n <= 1 else 1 << (int(n) - 1).bit_length()


def bucket_size(n: int, sizes: Sequence[int], grow: bool = False) -> Optional[int]:
    """The smallest of `sizes` that holds `n` (n itself when `sizes` is empty). Above the
    largest size: the next power of two >= n when `grow`, else None."""
    if not sizes:
        return int(n)
    for s in sizes:
        if s >= n:
            return int(s)
    return next_power_of_two(n) if grow else None


@dataclasses.dataclass(frozen=True)
class BucketSpec:
    """Allowed padded sizes per dimension, ascending. An empty tuple means "the batch
    maximum" (for Va and T that is one fixed number per dataset: num_observed - 1 and the
    future length). A scene above the largest size raises DataError, unless `grow`: then
    that dimension is padded to the next power of two >= its size (one more shape for
    the jit cache, but no scene is ever truncated)."""

    agents: tuple[int, ...] = (8, 16, 32, 64, 128)
    lanes: tuple[int, ...] = (32, 64, 128, 256, 512)
    agent_vectors: tuple[int, ...] = ()
    lane_vectors: tuple[int, ...] = (9,)
    future: tuple[int, ...] = ()
    grow: bool = False

    def __post_init__(self) -> None:
        for name in ("agents", "lanes", "agent_vectors", "lane_vectors", "future"):
            sizes = tuple(int(s) for s in getattr(self, name))
            if any(s <= 0 for s in sizes) or list(sizes) != sorted(set(sizes)):
                raise ValueError(f"BucketSpec.{name} must be strictly ascending positive sizes, got {sizes}")
            object.__setattr__(self, name, sizes)

    def sizes(self, dim: str) -> tuple[int, ...]:
        return getattr(self, _DIM_FIELD[dim])

    def num_shapes(self) -> int:
        """How many (A, Va, L, Vl, T) shapes the buckets allow (dims left free count 1)."""
        return int(np.prod([max(1, len(self.sizes(d))) for d in DIMS]))


def scene_sizes(vs: VectorizedScene) -> dict[str, int]:
    """The unpadded sizes of one scene."""
    return dict(
        A=vs.agent_vectors.shape[0],
        Va=vs.agent_vectors.shape[1],
        L=vs.lane_vectors.shape[0],
        Vl=vs.lane_vectors.shape[1],
        T=vs.targets.shape[1],
    )


def scene_shape(vs: VectorizedScene, spec: Optional[BucketSpec]) -> dict[str, int]:
    """The bucket shape of one scene alone; DataError when it exceeds `spec`."""
    return batch_shape([vs], spec)


def batch_shape(scenes: Sequence[VectorizedScene], spec: Optional[BucketSpec]) -> dict[str, int]:
    """Padded sizes that hold every scene: the smallest bucket per dimension (or the
    batch maximum, at least 1 except T, when `spec` is None or the dimension is free)."""
    sizes = [scene_sizes(vs) for vs in scenes]
    shape = {}
    for d in DIMS:
        need = max(s[d] for s in sizes)
        if spec is None or not spec.sizes(d):
            shape[d] = need if d == "T" else max(1, need)
            continue
        got = bucket_size(need, spec.sizes(d), spec.grow)
        if got is None:
            big = next(vs for vs, s in zip(scenes, sizes) if s[d] == need)
            raise DataError(
                big.source or big.scenario_id,
                f"scene {big.scenario_id} has {need} {_DIM_WORD[d]}, more than the largest bucket "
                f"{spec.sizes(d)[-1]}; add a larger bucket or use BucketSpec(grow=True)",
            )
        shape[d] = got
    return shape


def collate(
    scenes: Sequence[VectorizedScene], spec: Optional[BucketSpec] = None, batch_size: Optional[int] = None,
    narrow: bool = False,
) -> Batch:
    """Pads `scenes` into one numpy `Batch` of the smallest bucket holding all of them
    (`spec=None`: the batch maximum). `batch_size` pads the batch axis with empty scenes
    (all masks False) so that B is fixed. Padding is 0 with the mask False. `narrow`: a
    narrow batch (the official columns only, `Batch.narrow`); scenes may be narrow or wide
    either way (a wide scene's other columns must then be 0)."""
    if not scenes:
        raise ValueError("collate needs at least one scene")
    B = len(scenes) if batch_size is None else int(batch_size)
    if len(scenes) > B:
        raise ValueError(f"{len(scenes)} scenes do not fit batch_size={B}")
    s = batch_shape(scenes, spec)
    A, Va, L, Vl, T = (s[d] for d in DIMS)
    f32, b = np.float32, np.bool_
    (a0, a1), (l0, l1) = OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
    Fa, Fl = NARROW_WIDTHS if narrow else (VECTOR_WIDTH, VECTOR_WIDTH)
    out = dict(
        agent_vectors=np.zeros((B, A, Va, Fa), f32),
        agent_vector_mask=np.zeros((B, A, Va), b),
        lane_vectors=np.zeros((B, L, Vl, Fl), f32),
        lane_vector_mask=np.zeros((B, L, Vl), b),
        agent_mask=np.zeros((B, A), b),
        lane_mask=np.zeros((B, L), b),
        meta=np.zeros((B, A, META_WIDTH), f32),
        targets=np.zeros((B, A, T, 2), f32),
        target_valid=np.zeros((B, A, T), b),
        scored=np.zeros((B, A), b),
    )
    for i, vs in enumerate(scenes):
        z = scene_sizes(vs)
        a, va, l, vl, t = (z[d] for d in DIMS)
        if vs.narrow == narrow:
            out["agent_vectors"][i, :a, :va] = vs.agent_vectors
            out["lane_vectors"][i, :l, :vl] = vs.lane_vectors
        elif narrow:  # a wide scene into a narrow batch: its official columns
            out["agent_vectors"][i, :a, :va] = vs.agent_vectors[..., a0:a1]
            out["lane_vectors"][i, :l, :vl] = vs.lane_vectors[..., l0:l1]
        else:  # a narrow scene into a wide batch
            out["agent_vectors"][i, :a, :va, a0:a1] = vs.agent_vectors
            out["lane_vectors"][i, :l, :vl, l0:l1] = vs.lane_vectors
        out["agent_vector_mask"][i, :a, :va] = vs.agent_vector_mask
        out["lane_vector_mask"][i, :l, :vl] = vs.lane_vector_mask
        out["agent_mask"][i, :a] = vs.agent_vector_mask.any(axis=1)
        out["lane_mask"][i, :l] = vs.lane_vector_mask.any(axis=1)
        out["meta"][i, :a] = vs.meta
        out["targets"][i, :a, :t] = vs.targets
        out["target_valid"][i, :a, :t] = vs.target_valid
        out["scored"][i, :a] = vs.scored
    return Batch(**out)


def scene_counts(vs: VectorizedScene) -> np.ndarray:
    """(4,) what one scene adds to a group's pack budgets: real agent vectors, lane
    vectors, agents and lanes."""
    a, l = np.asarray(vs.agent_vector_mask), np.asarray(vs.lane_vector_mask)
    return np.array([a.sum(), l.sum(), a.any(axis=1).sum(), l.any(axis=1).sum()], np.float64)


def batch_counts(batch: Batch) -> np.ndarray:
    """(B, 4) `scene_counts` of each scene of a host batch."""
    B = np.asarray(batch.agent_mask).shape[0]
    return np.stack([np.asarray(batch.agent_vector_mask).reshape(B, -1).sum(1),
                     np.asarray(batch.lane_vector_mask).reshape(B, -1).sum(1),
                     np.asarray(batch.agent_mask).sum(1), np.asarray(batch.lane_mask).sum(1)], 1).astype(np.float64)


def balance_order(counts: np.ndarray, slot_group: np.ndarray) -> np.ndarray:
    """A placement of B scenes into the B slots of a batch whose slots are split into
    groups (`slot_group`, (B,) ids; every group the same size) that evens out the groups'
    totals of each count (`counts`, (B, k)), so that the largest group, which sets the
    step's pack budgets and the devices' wait for each other, is as small as it can be made
    greedily: scenes from the largest, each into the open group whose largest
    relative total grows least. -> (B,) perm: slot i gets scene perm[i]. Deterministic."""
    counts = np.asarray(counts, np.float64)
    slot_group = np.asarray(slot_group)
    B = len(slot_group)
    if counts.shape[0] != B:
        raise ValueError(f"{counts.shape[0]} scenes for {B} slots")
    ids, size = np.unique(slot_group, return_counts=True)
    if len(set(size.tolist())) != 1:
        raise ValueError("balance_order needs groups of equal size")
    rel = counts / np.maximum(counts.mean(axis=0), 1e-9)
    load = np.zeros((len(ids), rel.shape[1]))
    members: list[list[int]] = [[] for _ in ids]
    for i in np.argsort(-rel.sum(axis=1), kind="stable"):
        open_ = np.flatnonzero([len(m) < size[0] for m in members])
        grown = load[open_] + rel[i]
        g = open_[np.lexsort((grown.sum(axis=1), grown.max(axis=1)))[0]]
        load[g] += rel[i]
        members[g].append(int(i))
    perm = np.empty(B, np.int64)
    for gi, g in enumerate(ids):
        perm[slot_group == g] = sorted(members[gi])
    return perm


def balance_batch(batch: Batch, slot_group: np.ndarray) -> Batch:
    """The host batch's scenes placed by `balance_order` (a copy; for a batch built
    elsewhere: `PrefetchIterator(balance=...)` orders scenes before padding them, for free)."""
    perm = balance_order(batch_counts(batch), slot_group)
    return Batch(**{f.name: np.take(np.asarray(getattr(batch, f.name)), perm, axis=0)
                    for f in dataclasses.fields(batch)})


class Bucketer:
    """Groups scenes by their own bucket shape and hands out full groups, so every batch
    is as small as its scenes allow and the number of shapes stays within `spec`.
    Deterministic: groups come out in the order they fill; `flush` returns the rest in
    the order each group was started."""

    def __init__(self, batch_size: int, spec: Optional[BucketSpec] = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.spec = BucketSpec() if spec is None else spec
        self._groups: dict[tuple[int, ...], list[VectorizedScene]] = {}

    def key(self, vs: VectorizedScene) -> tuple[int, ...]:
        s = scene_shape(vs, self.spec)
        return tuple(s[d] for d in DIMS)

    def add(self, vs: VectorizedScene) -> Optional[list[VectorizedScene]]:
        """Adds a scene; returns its group when that group is full."""
        key = self.key(vs)
        group = self._groups.setdefault(key, [])
        group.append(vs)
        return self._groups.pop(key) if len(group) == self.batch_size else None

    def flush(self) -> list[list[VectorizedScene]]:
        """The partial groups left, emptied out."""
        rest, self._groups = list(self._groups.values()), {}
        return rest

    def __len__(self) -> int:
        return sum(len(g) for g in self._groups.values())


BatchItem = Union[Batch, tuple[Batch, list[VectorizedScene]]]


def batches(
    scene_iter: Iterable[VectorizedScene],
    batch_size: int,
    spec: Optional[BucketSpec] = None,
    *,
    by_bucket: bool = False,
    drop_last: bool = False,
    with_scenes: bool = False,
    narrow: bool = False,
) -> Iterator[BatchItem]:
    """Batches of `batch_size` scenes (the last one padded with empty scenes unless
    `drop_last`). `by_bucket`: group scenes of the same bucket shape (`Bucketer`) instead
    of taking them in order. `with_scenes`: yield (batch, scenes), e.g. to map
    predictions back with each scene's origin/rotation. `narrow`: narrow batches
    (`collate(..., narrow=True)`)."""
    if by_bucket and spec is None:
        spec = BucketSpec()  # the grouping's buckets are also the padding

    def emit(group: list[VectorizedScene]) -> BatchItem:
        batch = collate(group, spec, batch_size, narrow)
        return (batch, group) if with_scenes else batch

    if by_bucket:
        bucketer = Bucketer(batch_size, spec)
        for vs in scene_iter:
            full = bucketer.add(vs)
            if full is not None:
                yield emit(full)
        if not drop_last:
            for group in bucketer.flush():
                yield emit(group)
        return
    group: list[VectorizedScene] = []
    for vs in scene_iter:
        group.append(vs)
        if len(group) == batch_size:
            yield emit(group)
            group = []
    if group and not drop_last:
        yield emit(group)


class _End:
    pass


@dataclasses.dataclass
class _Failed:
    error: BaseException


class PrefetchIterator:
    """Batches over a random-access dataset in a deterministic, seeded order per epoch,
    built by a background thread into a bounded queue.

    Epoch e visits `np.random.default_rng([seed, e]).permutation(len(dataset))` (or the
    plain order when not `shuffle`) in consecutive groups of `batch_size`. `augment(vs,
    rng)` gets a generator seeded by (seed, epoch, position in the epoch), so a batch
    depends only on its position. `state()` names the next batch to come; after
    `restore(state)` the next batch equals the one that would have come next.
    `epochs=None` runs forever. `balance` ((batch_size,) slot groups, e.g.
    `PackedStep.slot_groups`): each full batch's scenes are placed by `balance_order`.
    `narrow`: narrow batches (`collate(..., narrow=True)`).
    Use as a context manager or call `close()`.
    """

    def __init__(
        self,
        dataset: Sequence[VectorizedScene],
        batch_size: int,
        spec: Optional[BucketSpec] = None,
        *,
        seed: int = 0,
        shuffle: bool = True,
        drop_last: bool = False,
        augment: Optional[Callable[[VectorizedScene, np.random.Generator], VectorizedScene]] = None,
        prefetch: int = 2,
        epochs: Optional[int] = None,
        with_scenes: bool = False,
        balance: Optional[np.ndarray] = None,
        narrow: bool = False,
    ):
        self.dataset = dataset
        self.narrow = narrow
        self.batch_size = int(batch_size)
        self.spec = spec
        self.seed = int(seed)
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.augment = augment
        self.prefetch = max(1, int(prefetch))
        self.epochs = epochs
        self.with_scenes = with_scenes
        self.balance = None if balance is None else np.asarray(balance)
        if self.balance is not None and len(self.balance) != self.batch_size:
            raise ValueError(f"balance has {len(self.balance)} slots for batch_size={self.batch_size}")
        n = len(dataset)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batches_per_epoch = n // self.batch_size if drop_last else -(-n // self.batch_size)
        if self.batches_per_epoch == 0:
            raise ValueError(f"{n} scenes give no batch of {self.batch_size} (drop_last={drop_last})")
        self._epoch, self._index = 0, 0  # the next batch the consumer gets
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue(self.prefetch)
        self._order_cache: tuple[int, np.ndarray] = (-1, np.empty(0, np.int64))

    # -- order and batch construction (worker side) --------------------------------
    def epoch_order(self, epoch: int) -> np.ndarray:
        """(N,) dataset indices in the order epoch `epoch` visits them."""
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, int(epoch)]).permutation(n)

    def make_batch(self, epoch: int, index: int) -> BatchItem:
        """Batch `index` of epoch `epoch`, built from scratch (what the worker computes)."""
        if self._order_cache[0] != epoch:
            self._order_cache = (epoch, self.epoch_order(epoch))
        order = self._order_cache[1]
        start = index * self.batch_size
        scenes = []
        for pos in range(start, min(start + self.batch_size, len(order))):
            vs = self.dataset[int(order[pos])]
            if self.augment is not None:
                vs = self.augment(vs, np.random.default_rng([self.seed, int(epoch), pos]))
            scenes.append(vs)
        if self.balance is not None and len(scenes) == self.batch_size:
            perm = balance_order(np.stack([scene_counts(vs) for vs in scenes]), self.balance)
            scenes = [scenes[i] for i in perm]
        batch = collate(scenes, self.spec, self.batch_size, narrow=self.narrow)
        return (batch, scenes) if self.with_scenes else batch

    @staticmethod
    def _put(item, stop: threading.Event, q: queue.Queue, ref: "weakref.ref") -> bool:
        """Puts `item` unless stopped (or the iterator was garbage-collected) first."""
        while not stop.is_set() and ref() is not None:
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    @staticmethod
    def _work(ref: "weakref.ref", epoch: int, index: int, stop: threading.Event, q: queue.Queue) -> None:
        # Holds the iterator only weakly between batches, so an iterator dropped without
        # close() is collected and its thread ends.
        put = PrefetchIterator._put
        try:
            while not stop.is_set():
                it = ref()
                if it is None:
                    return
                if it.epochs is not None and epoch >= it.epochs:
                    put(_End(), stop, q, ref)
                    return
                if index >= it.batches_per_epoch:
                    epoch, index = epoch + 1, 0
                    continue
                item = (epoch, index, it.make_batch(epoch, index))
                del it
                if not put(item, stop, q, ref):
                    return
                index += 1
        except BaseException as e:  # handed to the consumer, raised there
            put(_Failed(e), stop, q, ref)

    def _start(self) -> None:
        self._stop = threading.Event()
        self._queue = queue.Queue(self.prefetch)
        self._order_cache = (-1, np.empty(0, np.int64))
        self._thread = threading.Thread(
            target=PrefetchIterator._work,
            args=(weakref.ref(self), self._epoch, self._index, self._stop, self._queue),
            daemon=True,
        )
        self._thread.start()

    # -- consumer side -------------------------------------------------------------
    def __iter__(self) -> "PrefetchIterator":
        return self

    def __next__(self) -> BatchItem:
        if self.epochs is not None and self._epoch >= self.epochs:
            raise StopIteration
        if self._thread is None:
            self._start()
        item = self._queue.get()
        if isinstance(item, _End):
            self._shutdown()
            raise StopIteration
        if isinstance(item, _Failed):
            self._shutdown()
            raise item.error
        epoch, index, batch = item
        index += 1
        self._epoch, self._index = (epoch + 1, 0) if index == self.batches_per_epoch else (epoch, index)
        return batch

    def state(self) -> dict[str, int]:
        """Position of the next batch: {"epoch", "index" (batch within the epoch), "seed"}."""
        return dict(epoch=self._epoch, index=self._index, seed=self.seed)

    def restore(self, state: dict) -> None:
        """Continue from `state` (as `state()` returned it); the prefetched batches are dropped."""
        epoch, index = int(state["epoch"]), int(state["index"])
        if not 0 <= index < self.batches_per_epoch or epoch < 0:
            raise ValueError(f"state {state} outside this iterator ({self.batches_per_epoch} batches per epoch)")
        self._shutdown()
        self.seed = int(state.get("seed", self.seed))
        self._epoch, self._index = epoch, index

    def _shutdown(self) -> None:
        if self._thread is not None:
            self._stop.set()
            while True:  # unblock a worker waiting on a full queue
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break
            if self._thread is not threading.current_thread():
                self._thread.join()
            self._thread = None

    def close(self) -> None:
        self._shutdown()

    def __enter__(self) -> "PrefetchIterator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self._shutdown()
        except Exception:
            pass
