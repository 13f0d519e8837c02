"""Data: readers (`load`), vectorization, augmentation, batching and the preprocessing cache.

    scenes = adapt_jax.data.load("argoverse1", "path/to/csvs")      # Iterator[Scene]
    vs = vectorize(next(scenes))                                      # VectorizedScene
    batch = collate([vs], BucketSpec(), batch_size=64)                # padded Batch
"""
from __future__ import annotations

import importlib
import inspect
from typing import Any, Iterator, Optional

from adapt_jax.data.batching import (
    BucketSpec,
    Bucketer,
    PrefetchIterator,
    batch_shape,
    batches,
    bucket_size,
    collate,
    scene_shape,
)
from adapt_jax.data.augment import augment, drop_static_agents, extra_focal_indices, random_scale, scale
from adapt_jax.data.cache import SceneCache, cached, write_cache
from adapt_jax.data.scene import DataError, Lane, Scene, split_polyline
from adapt_jax.data.vectorize import VectorizedScene, to_frame, to_world, vectorize

# format name -> module under adapt_jax.data that exposes `load(path, **options)`
FORMATS = {
    "interaction": "interaction",
    "av2": "av2",
    "argoverse1": "argoverse1",
    "synthetic": "synthetic",
}


def load(format: str, path: Optional[Any] = None, **options: Any) -> Iterator[Scene]:
    """Scenes of `path` read by the reader of `format` (one of `FORMATS`); the reader
    module is imported only when asked for."""
    if format not in FORMATS:
        raise ValueError(f"unknown data format {format!r}; valid formats: {', '.join(sorted(FORMATS))}")
    module = importlib.import_module(f"{__name__}.{FORMATS[format]}")
    params = inspect.signature(module.load).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        valid = [n for n, p in list(params.items())[1:] if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise ValueError(f"data format {format!r} has no load option(s) {', '.join(unknown)}; "
                             f"its options: {', '.join(valid)}")
    return module.load(path, **options)


__all__ = [
    "FORMATS",
    "BucketSpec",
    "Bucketer",
    "DataError",
    "Lane",
    "PrefetchIterator",
    "Scene",
    "SceneCache",
    "VectorizedScene",
    "augment",
    "batch_shape",
    "batches",
    "bucket_size",
    "cached",
    "collate",
    "drop_static_agents",
    "extra_focal_indices",
    "load",
    "random_scale",
    "scale",
    "scene_shape",
    "split_polyline",
    "to_frame",
    "to_world",
    "vectorize",
    "write_cache",
]
