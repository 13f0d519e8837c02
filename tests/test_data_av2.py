"""Tests for the Argoverse 2 reader (`adapt_jax.data.av2`).

Real-data tests read `$ADAPT_DATA_DIR/av2` (default ../shared/data/av2 from the repo root)
and are skipped when it is absent; the bad-input and synthetic tests always run.
"""
from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pc = pytest.importorskip("pyarrow.compute")

from adapt_jax.data import av2  # noqa: E402
from adapt_jax.data.scene import (  # noqa: E402
    INTERSECTION_NO,
    INTERSECTION_YES,
    MAX_LANE_POINTS,
    TURN_NONE,
    UNKNOWN,
    DataError,
)

DATA_DIR = Path(
    os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data")
)
AV2_DIR = DATA_DIR / "av2"
REAL = sorted(AV2_DIR.rglob("scenario_*.parquet")) if AV2_DIR.is_dir() else []
needs_real = pytest.mark.skipif(
    not REAL, reason=f"no Argoverse 2 scenarios under {AV2_DIR} (set ADAPT_DATA_DIR)"
)
realdata = [pytest.mark.realdata, needs_real]


def _table(path: Path):
    """The parquet read independently of the reader, as pandas."""
    return pq.read_table(path).to_pandas()


def _index(scene) -> dict[str, int]:
    return {str(a): i for i, a in enumerate(scene.agent_ids)}


# ----------------------------------------------------------------------------- synthetic files


def _write_scenario(folder: Path, sid: str, *, steps: int = 110, av: bool = True) -> Path:
    """A small valid scenario folder: a focal track over all steps, a scored track, a
    fragment seen only at steps 0..9, optionally an AV; two lanes."""
    folder.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list] = {k: [] for k in (
        "observed", "track_id", "object_type", "object_category", "timestep", "position_x",
        "position_y", "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp",
        "end_timestamp", "num_timestamps", "focal_track_id", "city")}
    tracks = [("f1", "vehicle", 3, range(steps)), ("s2", "cyclist", 2, range(steps)),
              ("x3", "pedestrian", 0, range(10))]
    if av:
        tracks.append(("AV", "vehicle", 1, range(steps)))
    for k, (tid, typ, cat, ts) in enumerate(tracks):
        for t in ts:
            vals = dict(observed=t < 50, track_id=tid, object_type=typ, object_category=cat,
                        timestep=t, position_x=100.0 + k + 0.5 * t, position_y=-20.0 - k + 0.25 * t,
                        heading=0.1 * k, velocity_x=5.0, velocity_y=2.5, scenario_id=sid,
                        start_timestamp=1.0e17, end_timestamp=1.0e17 + 10.9e9,
                        num_timestamps=110, focal_track_id="f1", city="pittsburgh")
            for c, v in vals.items():
                rows[c].append(v)
    pq.write_table(pa.table(rows), folder / f"scenario_{sid}.parquet")

    def pts(xy):
        return [{"x": float(x), "y": float(y), "z": 1.0} for x, y in xy]

    lanes = {
        "11": {"id": 11, "is_intersection": False, "lane_type": "VEHICLE",
               "left_lane_boundary": pts([(0, 2), (10, 2), (30, 2)]),
               "right_lane_boundary": pts([(0, -2), (30, -2)]),
               "successors": [12], "predecessors": []},
        "12": {"id": 12, "is_intersection": True, "lane_type": "BIKE",
               "left_lane_boundary": pts([(30, 2), (32, 6), (34, 12)]),
               "right_lane_boundary": pts([(30, -2), (36, 4), (38, 12)]),
               "successors": [], "predecessors": [11]},
    }
    with open(folder / f"log_map_archive_{sid}.json", "w") as f:
        json.dump({"lane_segments": lanes, "drivable_areas": {}, "pedestrian_crossings": {}}, f)
    return folder


def test_synthetic_scene_contents(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    (scene,) = list(av2.load(folder))
    assert scene.scenario_id == "s1" and scene.city == "pittsburgh"
    assert list(scene.agent_ids) == ["f1", "s2", "x3", "AV"]  # file order
    assert list(scene.agent_types) == ["vehicle", "cyclist", "pedestrian", "vehicle"]
    assert scene.positions.shape == (4, 110, 2) and scene.positions.dtype == np.float64
    assert scene.num_observed == 50 and scene.focal == 0 and scene.av == 3
    assert list(scene.scored) == [True, True, False, False]
    assert scene.valid[2, :10].all() and not scene.valid[2, 10:].any()
    assert np.isnan(scene.positions[2, 10:]).all() and np.isnan(scene.headings[2, 10:]).all()
    np.testing.assert_array_equal(scene.positions[1, 7], [101.0 + 3.5, -21.0 + 1.75])
    np.testing.assert_allclose(scene.timestamps, np.arange(110) * 0.1)
    assert scene.source.endswith("scenario_s1.parquet")
    # lanes: straight lane -> centerline y = 0 from x = 0 to 30 at 10 equal steps
    lane11 = [ln for ln in scene.lanes if ln.lane_id == "11"]
    assert len(lane11) == 1
    np.testing.assert_allclose(
        lane11[0].centerline, np.stack([np.linspace(0, 30, 10), np.zeros(10)], 1), atol=1e-12
    )
    assert lane11[0].is_intersection == INTERSECTION_NO
    lane12 = [ln for ln in scene.lanes if ln.lane_id == "12"][0]
    assert lane12.is_intersection == INTERSECTION_YES
    assert all(ln.turn_direction == TURN_NONE and ln.has_traffic_control == UNKNOWN
               for ln in scene.lanes)


def test_synthetic_no_av_and_scored_modes(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1", av=False)
    (scene,) = list(av2.load(folder, scored="focal"))
    assert scene.av is None and list(scene.scored) == [True, False, False]
    (scene,) = list(av2.load(folder, scored="all"))
    assert list(scene.scored) == [True, True, False]  # x3 gone by step 49


def test_synthetic_lane_points_split(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    (scene,) = list(av2.load(folder, lane_points=25))
    pieces = [ln.centerline for ln in scene.lanes if ln.lane_id == "11"]
    assert [len(p) for p in pieces] == [10, 10, 7]  # 25 points, shared end points
    assert all(len(ln.centerline) <= MAX_LANE_POINTS for ln in scene.lanes)
    np.testing.assert_allclose(np.concatenate([pieces[0], pieces[1][1:], pieces[2][1:]])[:, 0],
                               np.linspace(0, 30, 25), atol=1e-12)


def test_options_rejected(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    with pytest.raises(ValueError, match="window"):
        list(av2.load(folder, window="av3"))
    with pytest.raises(ValueError, match="scored"):
        list(av2.load(folder, scored="some"))


# ----------------------------------------------------------------------------- centerline vs av2


def test_centerline_matches_av2_compute_midpoint_line():
    interp = pytest.importorskip("av2.geometry.interpolate")
    rng = np.random.default_rng(0)
    for _ in range(300):
        n_l, n_r = rng.integers(2, 15, size=2)
        # random walks with steps of at least 0.05 m (av2 divides by zero on repeats)
        def walk(n):
            steps = rng.normal(size=(n - 1, 2))
            steps *= (0.05 + rng.exponential(3.0, size=(n - 1, 1))) / np.linalg.norm(steps, axis=1, keepdims=True)
            return rng.uniform(-1e3, 1e3, size=2) + np.concatenate([[[0, 0]], np.cumsum(steps, 0)])
        left, right = walk(n_l), walk(n_r)
        k = int(rng.integers(2, 30))
        ours = av2.centerline_from_boundaries(left, right, k)
        ref, _ = interp.compute_midpoint_line(left, right, num_interp_pts=k)
        assert ours.shape == (k, 2)
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-8)


def test_resample_polyline_degenerate():
    one = av2.resample_polyline(np.array([[1.0, 2.0]]), 4)
    np.testing.assert_array_equal(one, [[1.0, 2.0]] * 4)
    rep = av2.resample_polyline(np.array([[0.0, 0], [0, 0], [2, 0], [2, 0], [4, 0]]), 5)
    np.testing.assert_allclose(rep, [[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-12)


# ----------------------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def real_scenes():
    if not REAL:
        pytest.skip(f"no Argoverse 2 scenarios under {AV2_DIR} (set ADAPT_DATA_DIR)")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no scenario may be skipped
        scenes = list(av2.load(AV2_DIR))
    return {Path(s.source): s for s in scenes}


@pytest.mark.realdata
@needs_real
def test_every_real_scenario_loads(real_scenes):
    assert sorted(real_scenes) == REAL
    for path, scene in real_scenes.items():
        scene.validate()
        assert scene.scenario_id == path.parent.name
        assert scene.num_observed == 50 and scene.num_steps == 110
        assert scene.positions.dtype == np.float64 and len(scene.lanes) > 0
        np.testing.assert_allclose(scene.timestamps, np.arange(110) * 0.1)


@pytest.mark.realdata
@needs_real
def test_real_positions_equal_parquet(real_scenes):
    for path, scene in real_scenes.items():
        df = _table(path)
        idx = _index(scene)
        a = df.track_id.map(idx).to_numpy()
        t = df.timestep.to_numpy()
        assert scene.num_agents == df.track_id.nunique()
        np.testing.assert_array_equal(scene.positions[a, t, 0], df.position_x.to_numpy())
        np.testing.assert_array_equal(scene.positions[a, t, 1], df.position_y.to_numpy())
        np.testing.assert_array_equal(scene.headings[a, t], df.heading.to_numpy())
        assert scene.valid.sum() == len(df) and scene.valid[a, t].all()
        assert np.isnan(scene.positions[~scene.valid]).all()
        types = df.groupby("track_id").object_type.first()
        assert all(scene.agent_types[i] == types[tid] for tid, i in idx.items())
        assert scene.city == df.city.iloc[0]
        # 10 Hz, as the file's own start/end timestamps (ns) say
        dt = (df.end_timestamp.iloc[0] - df.start_timestamp.iloc[0]) / (df.num_timestamps.iloc[0] - 1)
        assert abs(dt * 1e-9 - 0.1) < 1e-6


@pytest.mark.realdata
@needs_real
def test_real_scored_focal_av_match_parquet(real_scenes):
    for path, scene in real_scenes.items():
        df = _table(path)
        ids = np.asarray(scene.agent_ids)
        cat = df.groupby("track_id").object_category.first()
        assert set(ids[scene.scored]) == set(cat[cat.isin([2, 3])].index)
        focal_id = df.focal_track_id.iloc[0]
        assert ids[scene.focal] == focal_id and cat[focal_id] == 3 and scene.scored[scene.focal]
        assert (ids == "AV").sum() == 1 and ids[scene.av] == "AV"
        assert scene.valid[scene.focal, :50].all()


@pytest.mark.realdata
@needs_real
def test_real_lanes_within_half_metre_of_av2(real_scenes):
    map_api = pytest.importorskip("av2.map.map_api")
    interp = pytest.importorskip("av2.geometry.interpolate")
    for path, scene in real_scenes.items():
        map_path = path.with_name(path.name.replace("scenario_", "log_map_archive_").replace(".parquet", ".json"))
        avm = map_api.ArgoverseStaticMap.from_json(map_path)
        assert {ln.lane_id for ln in scene.lanes} == {str(i) for i in avm.vector_lane_segments}
        for lane in scene.lanes:
            seg = avm.vector_lane_segments[int(lane.lane_id)]
            ref = avm.get_lane_segment_centerline(int(lane.lane_id))[:, :2]  # (10, 2)
            # distance of each of our points to av2's centerline polyline
            a, b = ref[:-1], ref[1:]
            ab = b - a
            p = lane.centerline[:, None, :]
            u = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
            d = np.linalg.norm(p - (a + u[..., None] * ab), axis=-1).min(axis=1)
            assert d.max() <= 0.5, (map_path, lane.lane_id, d.max())
            # same construction on the 2-D boundaries: equal to rounding
            ref2, _ = interp.compute_midpoint_line(
                seg.left_lane_boundary.xyz[:, :2], seg.right_lane_boundary.xyz[:, :2], 10
            )
            np.testing.assert_allclose(lane.centerline, ref2, rtol=0, atol=1e-8)
            want = INTERSECTION_YES if seg.is_intersection else INTERSECTION_NO
            assert lane.is_intersection == want and lane.turn_direction == TURN_NONE


@pytest.mark.realdata
@needs_real
def test_real_test_split_without_future_loads():
    tests = [p for p in REAL if p.parent.parent.name == "test"]
    if not tests:
        pytest.skip("no test-split scenario in the data")
    df = _table(tests[0])
    assert df.timestep.max() == 49  # the file really has no future
    (scene,) = list(av2.load(tests[0].parent))  # a scenario folder
    assert scene.num_steps == 110 and scene.num_observed == 50 and scene.num_future == 60
    assert not scene.valid[:, 50:].any() and np.isnan(scene.positions[:, 50:]).all()
    assert scene.valid[scene.focal, :50].all() and scene.scored[scene.focal]
    (short,) = list(av2.load(tests[0], window="av1"))  # the parquet file itself
    assert short.positions.shape[1:] == (50, 2) and short.num_observed == 20
    assert short.valid[short.focal, :20].all() and not short.valid[:, 20:].any()


@pytest.mark.realdata
@needs_real
def test_real_av1_window(real_scenes):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        short = {Path(s.source): s for s in av2.load(AV2_DIR, window="av1")}
    assert sorted(short) == REAL
    for path, s in short.items():
        full = real_scenes[path]
        keep = full.valid[:, 30:80].any(axis=1)
        assert s.positions.shape == (keep.sum(), 50, 2) and s.valid.shape == (keep.sum(), 50)
        assert s.headings.shape == (keep.sum(), 50) and s.num_observed == 20 and s.num_future == 30
        np.testing.assert_allclose(s.timestamps, np.arange(50) * 0.1)
        np.testing.assert_array_equal(s.agent_ids, full.agent_ids[keep])
        np.testing.assert_array_equal(s.positions, full.positions[keep, 30:80])
        np.testing.assert_array_equal(s.valid, full.valid[keep, 30:80])
        np.testing.assert_array_equal(s.scored, full.scored[keep])
        assert s.agent_ids[s.focal] == full.agent_ids[full.focal]
        assert s.agent_ids[s.av] == "AV"
        assert len(s.lanes) == len(full.lanes)


# ----------------------------------------------------------------------------- bad input


def _rewrite(parquet: Path, fn) -> None:
    pq.write_table(fn(pq.read_table(parquet)), parquet)


def test_missing_column_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    parquet = folder / "scenario_s1.parquet"
    _rewrite(parquet, lambda t: t.drop(["heading"]))
    with pytest.raises(DataError, match="heading") as e:
        list(av2.load(folder))
    assert e.value.path == str(parquet)


def test_unreadable_parquet_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    parquet = folder / "scenario_s1.parquet"
    parquet.write_bytes(b"PAR1 this is not a parquet file")
    with pytest.raises(DataError, match="unreadable parquet") as e:
        list(av2.load(folder))
    assert e.value.path == str(parquet)


def test_truncated_parquet_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    parquet = folder / "scenario_s1.parquet"
    parquet.write_bytes(parquet.read_bytes()[:-100])
    with pytest.raises(DataError) as e:
        list(av2.load(parquet))
    assert e.value.path == str(parquet)


def test_truncated_json_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    mp = folder / "log_map_archive_s1.json"
    mp.write_text(mp.read_text()[:200])
    with pytest.raises(DataError, match="unreadable map JSON") as e:
        list(av2.load(folder))
    assert e.value.path == str(mp)


def test_missing_map_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    mp = folder / "log_map_archive_s1.json"
    mp.unlink()
    with pytest.raises(DataError, match="map file is missing") as e:
        list(av2.load(folder))
    assert e.value.path == str(mp)


def test_bad_lane_names_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    mp = folder / "log_map_archive_s1.json"
    data = json.loads(mp.read_text())
    del data["lane_segments"]["12"]["right_lane_boundary"]
    mp.write_text(json.dumps(data))
    with pytest.raises(DataError, match="lane segment 12") as e:
        list(av2.load(folder))
    assert e.value.path == str(mp)


def test_bad_rows_name_file(tmp_path):
    folder = _write_scenario(tmp_path / "s1", "s1")
    parquet = folder / "scenario_s1.parquet"
    _rewrite(parquet, lambda t: pa.concat_tables([t, t.slice(0, 1)]))
    with pytest.raises(DataError, match="same timestep") as e:
        list(av2.load(folder))
    assert e.value.path == str(parquet)
    folder = _write_scenario(tmp_path / "s2", "s2")
    parquet = folder / "scenario_s2.parquet"
    _rewrite(parquet, lambda t: t.filter(pc.not_equal(t["track_id"], "f1")))
    with pytest.raises(DataError, match="focal track 'f1' has no rows") as e:
        list(av2.load(folder))
    assert e.value.path == str(parquet)


def test_folder_skips_and_reports_bad_scenario(tmp_path):
    for sid in ("a", "b", "c"):
        _write_scenario(tmp_path / "val" / sid, sid)
    bad_map = tmp_path / "val" / "b" / "log_map_archive_b.json"
    bad_map.write_text('{"lane_segments": {"1": {"id": 1, "left_lane_')
    with pytest.warns(UserWarning) as record:
        scenes = list(av2.load(tmp_path))
    assert [s.scenario_id for s in scenes] == ["a", "c"]
    messages = [str(w.message) for w in record]
    assert any(str(bad_map) in m for m in messages)
    assert any("skipped 1 of 3" in m for m in messages)


def test_folder_without_scenarios(tmp_path):
    with pytest.raises(DataError, match="no Argoverse 2 scenarios"):
        list(av2.load(tmp_path))
    with pytest.raises(DataError, match="no such file"):
        list(av2.load(tmp_path / "nowhere"))


def test_missing_pyarrow_is_a_clear_error(tmp_path, monkeypatch):
    folder = _write_scenario(tmp_path / "s1", "s1")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"adapt-jax\[data\]"):
        list(av2.load(folder))


@pytest.mark.realdata
@needs_real
def test_real_vectors_fill_only_the_official_columns(real_scenes):
    """model.input_columns="official" (the configs' choice) relies on this."""
    from adapt_jax.batch import OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
    from adapt_jax.data.augment import augment
    from adapt_jax.data.vectorize import vectorize

    for i, scene in enumerate(real_scenes.values()):
        for frame in ("agent", "scene"):
            vs = augment(vectorize(scene, frame), np.random.default_rng(i))
            for v, (lo, hi) in ((vs.agent_vectors, OFFICIAL_AGENT_COLUMNS), (vs.lane_vectors, OFFICIAL_LANE_COLUMNS)):
                assert np.any(v[..., lo:hi]) and not np.any(v[..., :lo]) and not np.any(v[..., hi:])
