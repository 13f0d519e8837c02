"""INTERACTION lanes against lanelet2's own centerlines, on every map under ADAPT_DATA_DIR."""
from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyproj", reason="pyproj (the 'data' extra) reads OSM maps")
lanelet2 = pytest.importorskip("lanelet2", reason="lanelet2 (the 'lanelet2' extra) is the reference")

from adapt_jax.data import lanelet2_osm  # noqa: E402
from adapt_jax.data.lanelet2_osm import lanelet2_centerlines, load_lanes, parse_lanelets  # noqa: E402

DATA_DIR = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
MAPS = sorted((DATA_DIR / "interaction" / "maps").glob("*.osm"))
pytestmark = pytest.mark.realdata
TOLERANCE_M = 0.1  # 99th percentile of point-to-polyline distances


def point_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) distance of each of (N, 2) points to the polyline (P, 2)."""
    a, b = poly[:-1][None], poly[1:][None]  # (1, P-1, 2)
    p = points[:, None]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1).min(axis=1)


@pytest.mark.skipif(not MAPS, reason=f"no INTERACTION maps under {DATA_DIR / 'interaction' / 'maps'}")
@pytest.mark.parametrize("osm", MAPS, ids=[m.stem for m in MAPS])
def test_lanes_follow_lanelet2_centerlines(osm):
    assert lanelet2_osm.centerline_source() == "lanelet2"
    reference = lanelet2_centerlines(osm)
    by_lanelet = defaultdict(list)  # lane ids are <lanelet id>_<segment>
    for lane in load_lanes(osm):  # what the INTERACTION reader uses
        lanelet_id, k = lane.lane_id.rsplit("_", 1)
        by_lanelet[lanelet_id].append((int(k), lane.centerline))
    assert set(by_lanelet) == set(reference)
    ours_to_ref, ref_to_ours = [], []
    for lanelet_id, segments in by_lanelet.items():
        ours = np.concatenate([c for _, c in sorted(segments, key=lambda s: s[0])])
        ref = reference[lanelet_id]
        ours_to_ref.append(point_to_polyline(ours, ref))
        ref_to_ours.append(point_to_polyline(ref, ours))  # the whole centerline is covered
        # same direction of travel: our first point is lanelet2's first, our last its last
        assert np.linalg.norm(ours[0] - ref[0]) < TOLERANCE_M and np.linalg.norm(ours[-1] - ref[-1]) < TOLERANCE_M
    assert np.percentile(np.concatenate(ours_to_ref), 99) <= TOLERANCE_M
    assert np.percentile(np.concatenate(ref_to_ours), 99) <= TOLERANCE_M


@pytest.mark.skipif(not MAPS, reason="no INTERACTION maps")
def test_the_fallback_without_lanelet2_is_close_and_in_the_same_direction():
    osm = MAPS[0]
    reference = lanelet2_centerlines(osm)
    for ll in parse_lanelets(osm, centerlines="bounds"):
        ref = reference[ll.lanelet_id]
        assert np.linalg.norm(ll.centerline[0] - ref[0]) < np.linalg.norm(ll.centerline[0] - ref[-1])
        assert point_to_polyline(ll.centerline, ref).max() < 2.5
