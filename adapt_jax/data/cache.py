"""Preprocessing cache: vectorized scenes written once as compressed numpy shards.

Layout of one cache (a folder `<cache_dir>/<key>/`):
  shard-00000.npz ...  `np.savez_compressed`, up to `shard_size` scenes each; scene j of a
                       shard is stored as members "<j>.<field>" so one scene can be read
                       without decompressing the others; vectors whose columns outside
                       the official ones are all 0 are stored narrow (`VectorizedScene.narrowed`)
  manifest.json        written last; a folder without it is an unfinished build
Every file is written to a temporary name and moved into place with `os.replace`, so a
killed build never leaves a truncated shard under a final name.
The key hashes the format, the sources and the map files (absolute path, size and mtime of
every file, folders walked recursively), the reader and vectorizer options and
`CACHE_VERSION`: a file edited, replaced or added under a source folder gives a new key.
"""
from __future__ import annotations

import collections
import dataclasses
import hashlib
import importlib
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Optional, Sequence, Union

import numpy as np
from tqdm.auto import tqdm

from adapt_jax.data.scene import DataError
from adapt_jax.data.vectorize import VectorizedScene

CACHE_VERSION = 2  # 2: vectors stored narrow (official columns) where the others are 0
MANIFEST = "manifest.json"
PathLike = Union[str, os.PathLike]

_FIELDS = [f.name for f in dataclasses.fields(VectorizedScene)]


def _scene_arrays(vs: VectorizedScene, j: int) -> dict[str, np.ndarray]:
    if vs.can_narrow():  # the zero columns are not stored (a scene reads back narrow)
        vs = vs.narrowed()
    return {f"{j}.{name}": np.asarray(getattr(vs, name)) for name in _FIELDS}


def _scene_from(npz: Any, j: int) -> VectorizedScene:
    values = {name: npz[f"{j}.{name}"] for name in _FIELDS}
    for name in ("scenario_id", "source"):
        values[name] = str(values[name])
    values["rotation"] = float(values["rotation"])
    values["has_focal"] = bool(values["has_focal"])
    return VectorizedScene(**values)


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _describe(path: Path, skip: Optional[Path] = None) -> list:
    """[path, size, mtime] of a file, or [path, [[relative path, size, mtime], ...]] of every
    file under a folder (recursively, sorted; files under `skip`, the cache itself, left
    out): editing, replacing or adding a file anywhere below changes it, which a folder's
    own stat does not show."""
    if not path.exists():
        return [str(path), None, None]
    if not path.is_dir():
        st = path.stat()
        return [str(path), st.st_size, st.st_mtime_ns]
    files = []
    for f in sorted(path.rglob("*")):
        if f.is_file() and not (skip is not None and f.is_relative_to(skip)):
            st = f.stat()
            files.append([str(f.relative_to(path)), st.st_size, st.st_mtime_ns])
    return [str(path), files]


def map_paths(format: str, sources: Sequence[PathLike], load_options: Mapping[str, Any]) -> list[Path]:
    """The map files or folders a reader may open besides `sources`: the `map_dir` /
    `map_path` option, and for INTERACTION without one the release layout's maps folder."""
    found = [Path(load_options[k]) for k in ("map_dir", "map_path") if load_options.get(k) is not None]
    if format == "interaction" and not found:
        for src in sources:
            src = Path(src).resolve()
            if src.is_dir():  # the release root, a scenario folder, or recorded_trackfiles/
                found += [src / "maps", src.parent / "maps", src.parent.parent / "maps"]
            else:  # <root>/recorded_trackfiles/<scenario>/<file>.csv
                found.append(src.parent.parent.parent / "maps")
    return [p for p in dict.fromkeys(found) if p.exists()]


def cache_key(sources: Sequence[PathLike], options: Mapping[str, Any],
              extra: Sequence[PathLike] = (), skip: Optional[PathLike] = None) -> str:
    """16 hex digits identifying the sources and `extra` paths (each file's path, size and
    mtime; folders file by file, recursively, without the files under `skip`) and the
    options."""
    skip = None if skip is None else Path(skip).resolve()
    described = [_describe(Path(p).resolve(), skip) for p in sources]
    maps = [_describe(Path(p).resolve(), skip) for p in extra]
    blob = json.dumps(dict(version=CACHE_VERSION, sources=described, maps=maps, options=options),
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class SceneCache(Sequence[VectorizedScene]):
    """A finished cache folder: random access (`cache[i]`) and sequential iteration.
    Keeps up to `max_open` shards open; safe to read from several threads."""

    def __init__(self, root: PathLike, max_open: int = 4):
        self.root = Path(root)
        manifest = self.root / MANIFEST
        if not manifest.exists():
            raise DataError(self.root, "not a finished scene cache (no manifest.json)")
        try:
            self.manifest = json.loads(manifest.read_text())
        except (OSError, ValueError) as e:
            raise DataError(manifest, f"unreadable cache manifest: {e}") from None
        if self.manifest.get("version") != CACHE_VERSION:
            raise DataError(manifest, f"cache version {self.manifest.get('version')}, expected {CACHE_VERSION}")
        self.shards: list[dict] = self.manifest["shards"]
        self._starts = np.cumsum([0] + [s["count"] for s in self.shards])  # (S+1,)
        self._open: collections.OrderedDict[int, Any] = collections.OrderedDict()
        self._max_open = max(1, max_open)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _shard(self, s: int):
        npz = self._open.get(s)
        if npz is None:
            path = self.root / self.shards[s]["file"]
            try:
                npz = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DataError(path, f"unreadable cache shard: {e}") from None
            self._open[s] = npz
            while len(self._open) > self._max_open:
                self._open.popitem(last=False)[1].close()
        self._open.move_to_end(s)
        return npz

    def __getitem__(self, i: int) -> VectorizedScene:  # type: ignore[override]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"scene {i} outside a cache of {n}")
        i %= n
        s = int(np.searchsorted(self._starts, i, side="right") - 1)
        with self._lock:
            return _scene_from(self._shard(s), int(i - self._starts[s]))

    def __iter__(self) -> Iterator[VectorizedScene]:
        for s, shard in enumerate(self.shards):
            for j in range(shard["count"]):
                with self._lock:
                    vs = _scene_from(self._shard(s), j)
                yield vs

    def close(self) -> None:
        with self._lock:
            while self._open:
                self._open.popitem()[1].close()


def write_cache(
    scenes: Iterable[VectorizedScene],
    root: PathLike,
    shard_size: int = 512,
    progress: bool = True,
    total: Optional[int] = None,
    info: Optional[Mapping[str, Any]] = None,
) -> SceneCache:
    """Writes `scenes` into cache folder `root` (shards, then the manifest) and opens it.
    `info` is stored in the manifest (e.g. sources, options, failure counts)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / MANIFEST).unlink(missing_ok=True)  # the folder is unfinished until the end
    shards: list[dict] = []
    pending: list[VectorizedScene] = []

    def flush() -> None:
        arrays: dict[str, np.ndarray] = {}
        for j, vs in enumerate(pending):
            arrays.update(_scene_arrays(vs, j))
        name = f"shard-{len(shards):05d}.npz"
        _write_atomic(root / name, lambda f: np.savez_compressed(f, **arrays))
        shards.append(dict(file=name, count=len(pending)))
        pending.clear()

    with tqdm(scenes, total=total, unit="scene", desc=f"caching {root.name}", disable=not progress) as bar:
        for vs in bar:
            pending.append(vs)
            if len(pending) == shard_size:
                flush()
    if pending:
        flush()
    manifest = dict(info or {}, version=CACHE_VERSION, shard_size=shard_size, shards=shards,
                    num_scenes=sum(s["count"] for s in shards))
    _write_atomic(root / MANIFEST, lambda f: f.write(json.dumps(manifest, indent=1, default=str).encode()))
    return SceneCache(root)


def cached(
    format: str,
    path: Union[PathLike, Sequence[PathLike], None],
    cache_dir: PathLike,
    *,
    load_options: Optional[Mapping[str, Any]] = None,
    vectorize_options: Optional[Mapping[str, Any]] = None,
    extra_focals: bool = False,
    shard_size: int = 512,
    progress: bool = True,
    rebuild: bool = False,
) -> SceneCache:
    """The cache of `adapt_jax.data.load(format, path, **load_options)` vectorized with
    `vectorize(scene, **vectorize_options)`, built on first use and reused afterwards (a
    later call or epoch reads the shards; no XML/CSV/parquet is parsed again).
    `extra_focals`: also store each scene re-normalized on every `extra_focal_indices`
    agent (the extended-data recipe). Scenes that cannot be vectorized are warned about,
    skipped and counted in the manifest ("failures")."""
    from adapt_jax.data.augment import extra_focal_indices
    from adapt_jax.data.vectorize import vectorize

    data = importlib.import_module("adapt_jax.data")
    paths: list = [] if path is None else [path] if isinstance(path, (str, os.PathLike)) else list(path)
    load_options, vectorize_options = dict(load_options or {}), dict(vectorize_options or {})
    options = dict(format=format, load=load_options, vectorize=vectorize_options, extra_focals=extra_focals)
    if format == "interaction" and load_options.get("centerlines", "auto") == "auto":
        from adapt_jax.data.lanelet2_osm import centerline_source  # what "auto" reads here

        options["centerlines"] = centerline_source()
    key = cache_key(paths, options, map_paths(format, paths, load_options), skip=cache_dir)
    root = Path(cache_dir) / f"{format}-{key}"
    if not rebuild and (root / MANIFEST).exists():
        cache = SceneCache(root)
        if progress:
            tqdm.write(f"data cache: reusing {root} ({len(cache)} scenes)", file=sys.stderr)
        return cache
    if progress:
        files = sum(1 for p in paths for f in (Path(p).rglob("*") if Path(p).is_dir() else [Path(p)]) if f.is_file())
        tqdm.write(f"data cache: building {root} from {files} source file(s)", file=sys.stderr)

    info: dict[str, Any] = dict(sources=[str(p) for p in paths], options=options, failures=0)

    def scenes() -> Iterator[VectorizedScene]:
        for src in paths or [None]:
            for scene in data.load(format, src, **load_options):
                focals = [None] + (extra_focal_indices(scene) if extra_focals else [])
                for j in focals:
                    try:
                        yield vectorize(scene, focal=j, **vectorize_options)
                    except DataError as e:
                        info["failures"] += 1
                        warnings.warn(f"skipped in cache: {e}", stacklevel=2)

    # `info` is read after the scenes are consumed, so the manifest counts the failures.
    t0 = time.perf_counter()
    cache = write_cache(scenes(), root, shard_size=shard_size, progress=progress, info=info)
    if progress:
        tqdm.write(f"data cache: {len(cache)} scenes in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if info["failures"]:
        warnings.warn(f"{info['failures']} scene(s) could not be vectorized for cache {root}", stacklevel=2)
    return cache
