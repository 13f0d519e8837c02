"""A training-sized stream of real INTERACTION cases compiles only a handful of shapes."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from adapt_jax.data import BucketSpec, DataError, batching, load, vectorize

DATA = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
TRACKS = DATA / "interaction" / "recorded_trackfiles"
pytestmark = pytest.mark.realdata


@pytest.mark.skipif(not TRACKS.is_dir(), reason=f"no INTERACTION recordings under {TRACKS}")
def test_real_interaction_stream_compiles_at_most_8_shapes():
    spec = BucketSpec(agents=(16, 32, 64), lanes=(128, 256))  # 6 shapes at most
    files = sorted(TRACKS.glob("*/vehicle_tracks_00[0-1].csv"))  # two recordings per scenario
    scenes = []
    for f in files:
        for s in load("interaction", f, stride=10):
            try:
                scenes.append(vectorize(s, frame="scene"))
            except DataError:  # e.g. a case whose agents all have a single vector
                continue
    assert len(scenes) >= 1000  # a training-sized stream
    shapes = set()
    for batch in batching.batches(iter(scenes), 32, spec, by_bucket=True):
        shapes.add(tuple(batch.agent_vectors.shape) + tuple(batch.lane_vectors.shape))
    print(f"{len(scenes)} INTERACTION cases -> {len(shapes)} batch shapes: {sorted(shapes)}")
    assert 1 <= len(shapes) <= 8
