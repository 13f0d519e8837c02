"""Argoverse 1 agent vectors, value for value, against the official layout.

The expected rows are written here from the documented preprocessing (official_adapt.md,
"Input vectors"), reading the CSV with the csv module, independently of the readers.
"""
from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np
import pytest

from adapt_jax.data import load, vectorize

DATA = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
AV1 = DATA / "argoverse1" / "forecasting"
FILES = sorted(AV1.glob("*.csv"))[:6] if AV1.is_dir() else []
pytestmark = pytest.mark.realdata


def expected_vectors(path: Path) -> list[np.ndarray]:
    rows = list(csv.DictReader(path.open()))
    t0 = float(rows[0]["TIMESTAMP"])
    tracks: dict[str, list] = {}
    for r in rows:  # AGENT and AV keyed by type, others by id, in order of first appearance
        key = r["OBJECT_TYPE"] if r["OBJECT_TYPE"] in ("AGENT", "AV") else r["TRACK_ID"]
        tracks.setdefault(key, []).append((float(r["TIMESTAMP"]) - t0, float(r["X"]), float(r["Y"]),
                                           r["OBJECT_TYPE"]))
    agent = tracks["AGENT"]
    two_seconds = agent[19][0]
    cx, cy = agent[19][1], agent[19][2]
    span = agent[14:20]
    d = np.mean([[span[j + 2][1] - span[j][1], span[j + 2][2] - span[j][2]] for j in range(4)], axis=0)
    a = -math.atan2(d[1], d[0]) + math.radians(90)

    def norm(x, y):
        x, y = x - cx, y - cy
        return x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a)

    order = ["AGENT", "AV"] + [k for k in tracks if k not in ("AGENT", "AV")]
    out = []
    for key in order:
        track = tracks[key]
        if track[0][0] > two_seconds + 1e-5:  # first seen after the observed window: dropped
            continue
        vecs = []
        for i in range(1, len(track)):
            if track[i][0] > two_seconds + 1e-5:
                break
            v = np.zeros(128)
            v[0:2], v[2:4] = norm(*track[i - 1][1:3]), norm(*track[i][1:3])
            t = track[i][3]
            v[4], v[5], v[6], v[7] = track[i][0], t == "AV", t == "AGENT", t == "OTHERS"
            v[8], v[9] = len(out), i
            vecs.append(v)
        if vecs:
            out.append(np.array(vecs))
    return out


@pytest.mark.skipif(not FILES, reason=f"no Argoverse 1 CSVs under {AV1}")
@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_agent_vectors_equal_the_official_layout(path):
    expected = expected_vectors(path)
    scene = next(load("argoverse1", path))
    vs = vectorize(scene, frame="agent", min_vectors=1)
    assert vs.agent_vectors.shape[0] == len(expected)
    for a, rows in enumerate(expected):
        got = vs.agent_vectors[a][vs.agent_vector_mask[a]]
        assert got.shape == rows.shape
        np.testing.assert_allclose(got[:, :4], rows[:, :4], atol=2e-4, rtol=0)  # float32 metres
        np.testing.assert_allclose(got[:, 4], rows[:, 4], atol=1e-6, rtol=1e-6)
        np.testing.assert_array_equal(got[:, 5:], rows[:, 5:])
    # the official dataset then drops single-vector agents without renumbering
    default = vectorize(scene, frame="agent")
    multi = [i for i, r in enumerate(expected) if len(r) > 1]
    np.testing.assert_array_equal(default.agent_vectors[:, 0, 8], [expected[i][0, 8] for i in multi])
