"""Fuzzed inputs: property tests (hypothesis) over every reader with damaged files.

Each test builds a small valid file (or takes a real recording from ADAPT_DATA_DIR as the
seed, when present), damages it (truncated, shuffled or duplicated rows, NaN/inf/huge
values, unknown agent types, empty maps, lanes of one point, agents observed once,
timestamps out of order, garbage bytes) and checks the reader's contract:

- it either yields scenes or raises `adapt_jax.data.DataError` naming one of the files;
- nothing else escapes (no raw numpy/pyarrow/KeyError), nothing hangs (a SIGALRM guard);
- every accepted scene vectorizes (or is refused with DataError) to a `Batch` whose inputs
  are all finite (`Batch.validate()` plus explicit checks), so the model never gets NaN.

Runs are deterministic (`derandomize=True`; set ADAPT_FUZZ_EXAMPLES=N for a longer random
run); the damage cases listed above are pinned with `@example` so that each runs every time.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import random
import re
import shutil
import signal
import tempfile
import threading
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from adapt_jax.data import BucketSpec, DataError, Lane, collate, vectorize
from adapt_jax.data import argoverse1, argoverse1_map, interaction
from adapt_jax.data.lanelet2_osm import load_lanes
from adapt_jax.data.scene import MAX_COORDINATE

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("pyproj", reason="pyproj (the 'data' extra) reads OSM maps")

from adapt_jax.data import av2  # noqa: E402
from test_data_argoverse1 import HEADER as AV1_HEADER  # noqa: E402
from test_data_argoverse1 import sample_map, synthetic_rows  # noqa: E402
from test_data_av2 import _write_scenario  # noqa: E402
from test_data_interaction import HEADER as INTERACTION_HEADER  # noqa: E402
from test_data_interaction import write_osm  # noqa: E402

DATA_DIR = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
TIME_LIMIT_S = 10  # per example; a reader that takes longer is hanging

# ADAPT_FUZZ_EXAMPLES=2000 fuzzes longer, with fresh random inputs each run.
_DEEP = os.environ.get("ADAPT_FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_DEEP or 40), deadline=None, derandomize=_DEEP is None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])

# Cell values that break naive readers: non-finite, huge (finite in float64, not float32),
# out of integer range, empty, non-numeric, subnormal.
SPECIAL = ["nan", "NaN", "inf", "-inf", "1e300", "-1e300", "1e39", "3.5e38", "1e18", "9.3e18",
           "99999999999999999999", "-1", "0.5", "", "abc", "1e-320", "0x10"]
UNKNOWN_TYPES = ["zeppelin", "", "Car", "AGENT", "AV", "pedestrian/bicycle"]


class Hang(BaseException):
    """A reader ran past TIME_LIMIT_S (BaseException: no reader may swallow it)."""


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT_S):
    def on_alarm(signum, frame):
        raise Hang(f"still running after {seconds} s: the reader hangs on this input")

    if threading.current_thread() is not threading.main_thread():  # no SIGALRM there: unguarded
        yield
        return
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def scratch(tmp_path: Path):
    """A fresh folder per hypothesis example."""
    d = Path(tempfile.mkdtemp(dir=tmp_path))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


# ----------------------------------------------------------------------------- the contract


def assert_names_a_file(err: DataError, files: Sequence[Path]) -> None:
    msg = str(err)
    assert "\n" not in msg, f"multi-line DataError: {msg!r}"
    assert any(str(f) in msg for f in files), f"DataError names none of {[str(f) for f in files]}: {msg}"


def assert_finite_model_inputs(scene, files: Sequence[Path]) -> int:
    """Vectorizes `scene` in both frames and collates it; every accepted one must give a
    finite Batch. Returns how many vectorizations were accepted."""
    accepted = 0
    for frame in ("scene", "agent"):
        try:
            vs = vectorize(scene, frame=frame)
        except DataError as e:
            assert_names_a_file(e, files)
            continue
        for name in ("agent_vectors", "lane_vectors", "meta", "targets"):
            assert np.isfinite(getattr(vs, name)).all(), f"vectorize({frame}) gave non-finite {name}"
        batch = collate([vs], BucketSpec(grow=True), batch_size=2)
        batch.validate()  # shapes and finiteness: the model's boundary
        for name in ("agent_vectors", "lane_vectors", "meta", "targets"):
            assert np.isfinite(np.asarray(getattr(batch, name))).all(), name
        accepted += 1
    return accepted


def lanes_ok(lanes) -> list:
    """Asserts the map's lane segments fit the Lane contract; returns no scenes."""
    for lane in lanes:
        c = np.asarray(lane.centerline)
        assert c.ndim == 2 and c.shape[1] == 2 and 2 <= len(c) <= 10, c.shape
        assert np.isfinite(c).all(), "non-finite lane point"
        assert np.all(np.abs(c) <= MAX_COORDINATE), "lane point beyond the coordinate bound"
    return []


def check_reader(load: Callable[[], Iterable], files: Sequence[Path]) -> str:
    """Runs `load()` to the end under the time limit; returns "refused" or "loaded"."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # skipped lanelets etc. are reported as warnings
        with time_limit():
            try:
                scenes = list(load())
            except DataError as e:
                assert_names_a_file(e, files)
                event("refused with DataError")
                return "refused"
            for s in scenes:
                s.validate()
                assert s.positions.dtype == np.float64
                assert_finite_model_inputs(s, files)
    event(f"loaded {min(len(scenes), 3)}{'+' if len(scenes) >= 3 else ''} scene(s)")
    return "loaded"


# ----------------------------------------------------------------------------- mutations

# Row operations, applied in order to a list of dict rows; indices are taken modulo the
# current number of rows (so every drawn operation applies).
def row_ops(value_columns: Sequence[str], type_column: str, time_column: str, track_column: str):
    idx = st.integers(0, 10**6)
    return st.lists(st.one_of(
        st.tuples(st.just("shuffle"), st.integers(0, 2**32 - 1)),
        st.tuples(st.just("duplicate"), idx),
        st.tuples(st.just("drop"), idx),
        st.tuples(st.just("value"), idx, st.sampled_from(list(value_columns)), st.sampled_from(SPECIAL)),
        st.tuples(st.just("type"), idx, st.just(type_column), st.sampled_from(UNKNOWN_TYPES)),
        st.tuples(st.just("swap_time"), idx, idx, st.just(time_column)),
        st.tuples(st.just("observe_once"), idx, st.just(track_column)),
    ), max_size=4)


def apply_row_ops(rows: list[dict], ops) -> list[dict]:
    rows = [dict(r) for r in rows]
    for op in ops:
        if not rows:
            break
        kind, *a = op
        if kind == "shuffle":
            random.Random(a[0]).shuffle(rows)
        elif kind == "duplicate":
            rows.insert(a[0] % len(rows), dict(rows[a[0] % len(rows)]))
        elif kind == "drop":
            del rows[a[0] % len(rows)]
        elif kind in ("value", "type"):
            rows[a[0] % len(rows)][a[1]] = a[2]
        elif kind == "swap_time":
            i, j, col = a[0] % len(rows), a[1] % len(rows), a[2]
            rows[i][col], rows[j][col] = rows[j][col], rows[i][col]
        elif kind == "observe_once":  # keep one row of that row's track
            track = rows[a[0] % len(rows)][a[1]]
            first = next(k for k, r in enumerate(rows) if r[a[1]] == track)
            rows = [r for k, r in enumerate(rows) if r[a[1]] != track or k == first]
    return rows


text_ops = st.lists(st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("garbage"), st.floats(0, 1),
              st.sampled_from([b"\x00", b"\xff\xfe", b",,,", b"\n\n", b'"', b"<", b"\r"])),
    st.tuples(st.just("no_header"),),
), max_size=2)


def apply_text_ops(data: bytes, ops) -> bytes:
    for op in ops:
        if op[0] == "truncate":
            data = data[: int(op[1] * len(data))]
        elif op[0] == "garbage":
            k = int(op[1] * len(data))
            data = data[:k] + op[2] + data[k:]
        elif op[0] == "no_header":
            data = data.split(b"\n", 1)[1] if b"\n" in data else b""
    return data


def write_rows(path: Path, header: Sequence[str], rows: list[dict], ops=()) -> Path:
    text = ",".join(header) + "\n" + "".join(",".join(str(r.get(c, "")) for c in header) + "\n" for r in rows)
    path.write_bytes(apply_text_ops(text.encode(), ops))
    return path


def read_rows(path: Path, limit_rows: int | None = None) -> list[dict]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows[:limit_rows] if limit_rows else rows


# Element operations on an XML map (OSM lanelet2 or Argoverse 1 vector map).
def xml_ops(kinds: dict[str, Sequence[str]]):
    idx = st.integers(0, 10**6)
    kind = st.sampled_from(sorted(kinds))
    return st.lists(st.one_of(
        st.tuples(st.just("remove"), kind, idx),
        st.tuples(st.just("duplicate"), kind, idx),
        st.tuples(st.just("attr"), kind, idx, st.sampled_from(sorted({a for v in kinds.values() for a in v})),
                  st.sampled_from(SPECIAL + ["91", "-181", "80", "left", "right", "lanelet"])),
        st.tuples(st.just("one_point_lane"), idx),
        st.tuples(st.just("empty_map"),),
    ), max_size=4)


def apply_xml_ops(text: str, ops) -> str:
    root = ET.fromstring(text)
    for op in ops:
        kind, *a = op
        if kind == "empty_map":  # no lanes at all: only the nodes are left
            for child in [c for c in root if c.tag != "node"]:
                root.remove(child)
            continue
        if kind == "one_point_lane":
            ways = root.findall("way")
            if ways:
                way = ways[a[0] % len(ways)]
                for nd in way.findall("nd")[1:]:
                    way.remove(nd)
            continue
        parents = [(p, c) for p in root.iter() for c in p if c.tag == a[0]]
        if not parents:
            continue
        parent, elem = parents[a[1] % len(parents)]
        if kind == "remove":
            parent.remove(elem)
        elif kind == "duplicate":
            parent.insert(list(parent).index(elem), ET.fromstring(ET.tostring(elem)))
        elif kind == "attr":
            elem.set(a[2], a[3])
    return ET.tostring(root, encoding="unicode")


# ----------------------------------------------------------------------------- INTERACTION


INTERACTION_COLS = INTERACTION_HEADER.split(",")
REAL_INTERACTION = DATA_DIR / "interaction"
_real_tracks = sorted((REAL_INTERACTION / "recorded_trackfiles").glob("*/vehicle_tracks_000.csv"))


def interaction_rows(tracks: list[tuple[int, int, int, float]]) -> list[dict]:
    """tracks: (start frame, length, lane offset y, speed); along the straight map's lane."""
    rows = []
    for k, (start, length, y, speed) in enumerate(tracks, start=1):
        for f in range(start, start + length):
            rows.append(dict(track_id=k, frame_id=f, timestamp_ms=100 * f, agent_type="car",
                             x=round(5.0 + speed * 0.1 * (f - start) + 7 * k, 3), y=y, vx=speed, vy=0.0,
                             psi_rad=0.0, length=4.0, width=1.8))
    rows.sort(key=lambda r: (r["frame_id"], r["track_id"]))
    return rows


def straight_osm(path: Path) -> Path:
    nodes = {1: (0.0, 2.0), 2: (50.0, 2.0), 3: (100.0, 2.0), 4: (0.0, -2.0), 5: (100.0, -2.0),
             6: (0.0, 6.0), 7: (100.0, 9.0)}
    return write_osm(path, nodes, {10: [3, 2, 1], 11: [4, 5], 12: [6, 7]}, [(100, 10, 11), (101, 12, 10)])


track_strategy = st.lists(st.tuples(st.integers(0, 15), st.integers(1, 55), st.sampled_from([-1.0, 0.0, 1.0, 4.0]),
                                    st.floats(0.0, 15.0)), min_size=1, max_size=4)


def _interaction_seed(seed: str, tracks, folder: Path) -> tuple[list[dict], Path]:
    """(rows, map path) of a synthetic recording or of the start of a real one."""
    if seed == "real" and _real_tracks:
        f = _real_tracks[0]
        rows = [r for r in read_rows(f) if int(r["frame_id"]) <= 50]
        osm = folder / "map.osm"
        shutil.copy(REAL_INTERACTION / "maps" / f"{f.parent.name}.osm", osm)
        return rows, osm
    return interaction_rows(tracks), straight_osm(folder / "map.osm")


SEEDS = ["synthetic", "real"]
INTERACTION_OPTS = st.sampled_from([dict(), dict(num_observed=5, num_future=10, stride=3),
                                    dict(num_observed=2, num_future=0, stride=1, agent_types=None)])


@FUZZ
@given(seed=st.sampled_from(SEEDS), tracks=track_strategy, opts=INTERACTION_OPTS,
       ops=row_ops(["x", "y", "frame_id", "track_id", "psi_rad", "timestamp_ms"], "agent_type", "frame_id", "track_id"),
       tops=text_ops)
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0), (3, 45, 1.0, 8.0)], opts={}, ops=[("shuffle", 1)], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("duplicate", 7)], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[], tops=[("truncate", 0.37)])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 12, "x", "nan")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 12, "y", "inf")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0), (0, 50, 1.0, 5.0)], opts={},
         ops=[("value", 12, "x", "1e300")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 3, "frame_id", "1e18")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 3, "frame_id", "9.3e18")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 3, "frame_id", "99999999")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("value", 3, "frame_id", "1e15")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0), (0, 50, 1.0, 5.0)], opts={},
         ops=[("type", 0, "agent_type", "zeppelin")], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0), (9, 1, 1.0, 5.0)], opts={}, ops=[], tops=[])
@example(seed="synthetic", tracks=[(0, 50, 0.0, 10.0)], opts={}, ops=[("swap_time", 3, 30, "frame_id")], tops=[])
@example(seed="real", tracks=[(0, 1, 0.0, 0.0)], opts={}, ops=[("shuffle", 5), ("value", 40, "x", "-1e300")], tops=[])
def test_interaction_tracks(tmp_path, seed, tracks, opts, ops, tops):
    with scratch(tmp_path) as d:
        rows, osm = _interaction_seed(seed, tracks, d)
        csv_path = write_rows(d / "vehicle_tracks_000.csv", INTERACTION_COLS, apply_row_ops(rows, ops), tops)
        check_reader(lambda: interaction.load(csv_path, map_path=osm, **opts), [csv_path])


OSM_KINDS = {"node": ("lat", "lon", "id"), "nd": ("ref",), "member": ("ref", "role", "type"),
             "way": ("id",), "relation": ("id",), "tag": ("k", "v")}


@FUZZ
@given(seed=st.sampled_from(SEEDS), ops=xml_ops(OSM_KINDS), tops=text_ops)
@example(seed="synthetic", ops=[("empty_map",)], tops=[])
@example(seed="synthetic", ops=[("one_point_lane", 1)], tops=[])
@example(seed="synthetic", ops=[], tops=[("truncate", 0.5)])
@example(seed="synthetic", ops=[("attr", "node", 2, "lat", "nan")], tops=[])
@example(seed="synthetic", ops=[("attr", "node", 2, "lat", "1e300")], tops=[])
@example(seed="synthetic", ops=[("attr", "node", 2, "lat", "91")], tops=[])
@example(seed="synthetic", ops=[("attr", "node", 2, "lat", "80")], tops=[])
@example(seed="synthetic", ops=[("attr", "node", 2, "lon", "95")], tops=[])  # no UTM zone 31 projection
@example(seed="synthetic", ops=[("remove", "node", 1)], tops=[])
@example(seed="synthetic", ops=[("duplicate", "member", 0)], tops=[])
@example(seed="real", ops=[("attr", "node", 40, "lon", "-181")], tops=[])
def test_lanelet2_osm_map(tmp_path, seed, ops, tops):
    with scratch(tmp_path) as d:
        rows, osm = _interaction_seed(seed, [(0, 50, 0.0, 10.0), (2, 48, 1.0, 8.0)], d)
        osm.write_bytes(apply_text_ops(apply_xml_ops(osm.read_text(), ops).encode(), tops))
        csv_path = write_rows(d / "vehicle_tracks_000.csv", INTERACTION_COLS, rows)
        check_reader(lambda: lanes_ok(load_lanes(osm)), [osm])  # the parser alone names the map
        check_reader(lambda: interaction.load(csv_path, map_path=osm), [osm])


def _scene(**overrides):
    from adapt_jax.data import Scene

    base = dict(scenario_id="s", agent_ids=np.array(["a", "b"]), agent_types=np.array(["car", "car"]),
                positions=np.zeros((2, 3, 2)), valid=np.ones((2, 3), bool), num_observed=2,
                timestamps=np.arange(3) * 0.1, lanes=[], scored=np.ones(2, bool), source="f.csv")
    return Scene(**{**base, **overrides})


@pytest.mark.parametrize("what, overrides, problem", [
    ("huge coordinate", dict(positions=np.array([[[0.0, 0.0], [1e9, 0.0], [0.0, 0.0]], [[0.0, 0.0]] * 3])),
     "agent a at step 1: coordinates [1000000000.0, 0.0] beyond +-1e+08 m"),
    ("huge timestamp", dict(timestamps=np.array([0.0, 0.1, 1e9])), "timestamp 1e+09 s is not finite or beyond"),
    ("nan timestamp", dict(timestamps=np.array([0.0, np.nan, 0.2])), "timestamp nan s is not finite"),
    ("huge lane point", dict(lanes=[Lane(np.array([[0.0, 0.0], [0.0, -2e8]]), lane_id="L7")]),
     "lane 0 (L7) has points beyond +-1e+08 m"),
])
def test_scene_validate_refuses_absurd_values(what, overrides, problem):
    """The bounds every reader inherits through Scene.validate (float32 model inputs stay
    finite and meaningful); a huge value at an invalid step does not matter."""
    with pytest.raises(DataError, match=re.escape(f"f.csv: {problem}")):
        _scene(**overrides).validate()
    fine = _scene(**overrides)
    if what == "huge coordinate":
        fine.valid[0, 1] = False
        fine.validate()


@pytest.mark.parametrize("column, value, problem", [
    ("track_id", "1e19", "track_id 1e+19 in data row 4 is out of range"),  # int64 would wrap it
    ("frame_id", "-9.3e18", "frame_id -9.3e+18 in data row 4 is out of range"),
    ("frame_id", "1e16", "frame_id 1e+16 in data row 4 is out of range"),  # not exact in float64
])
def test_interaction_ids_out_of_range_are_refused(tmp_path, column, value, problem):
    rows = interaction_rows([(0, 50, 0.0, 10.0)])
    rows[3][column] = value
    f = write_rows(tmp_path / "vehicle_tracks_000.csv", INTERACTION_COLS, rows)
    with pytest.raises(DataError, match=re.escape(f"{f}: {problem}")):
        list(interaction.load(f, map_path=straight_osm(tmp_path / "map.osm")))


@pytest.mark.parametrize("attr, value, problem", [
    ("lat", "91", "has lat/lon 91.0/"),  # outside the globe
    ("lon", "95", "projects to [inf, inf] m"),  # 92 degrees from UTM zone 31's meridian: no projection
])
def test_lanelet2_nodes_off_the_map_frame_are_refused(tmp_path, attr, value, problem):
    osm = straight_osm(tmp_path / "map.osm")
    osm.write_text(apply_xml_ops(osm.read_text(), [("attr", "node", 2, attr, value)]))
    with pytest.raises(DataError, match=re.escape(problem)) as e:
        load_lanes(osm)
    assert str(e.value).startswith(f"{osm}: node ")


def test_shuffled_interaction_rows_load_the_same_scenes(tmp_path):
    rows = interaction_rows([(0, 50, 0.0, 10.0), (3, 45, 1.0, 8.0), (5, 40, 4.0, 3.0)])
    osm = straight_osm(tmp_path / "map.osm")
    a = list(interaction.load(write_rows(tmp_path / "a.csv", INTERACTION_COLS, rows), map_path=osm))
    random.Random(0).shuffle(rows)
    b = list(interaction.load(write_rows(tmp_path / "b.csv", INTERACTION_COLS, rows), map_path=osm))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.agent_ids, y.agent_ids)
        np.testing.assert_array_equal(x.positions, y.positions)


# ----------------------------------------------------------------------------- Argoverse 1


AV1_COLS = AV1_HEADER.split(",")
_real_av1 = sorted((DATA_DIR / "argoverse1" / "forecasting").glob("*.csv"))[:3]


def av1_rows(seed: str, extra: int) -> list[dict]:
    if seed == "real" and _real_av1:
        return read_rows(_real_av1[extra % len(_real_av1)])
    return [dict(TIMESTAMP=repr(t), TRACK_ID=i, OBJECT_TYPE=o, X=repr(x), Y=repr(y), CITY_NAME="MIA")
            for t, i, o, x, y in synthetic_rows(t0=1000.0 + extra)]


AV1_VALUES = ["TIMESTAMP", "X", "Y"]


@FUZZ
@given(seed=st.sampled_from(SEEDS), extra=st.integers(0, 5), scored=st.sampled_from(["focal", "multi"]),
       ops=row_ops(AV1_VALUES, "OBJECT_TYPE", "TIMESTAMP", "TRACK_ID"), tops=text_ops)
@example(seed="synthetic", extra=0, scored="multi", ops=[("shuffle", 3)], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("duplicate", 9)], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[], tops=[("truncate", 0.6)])
@example(seed="synthetic", extra=0, scored="focal", ops=[("value", 1, "X", "1e300")], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("value", 1, "X", "3.5e38")], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("value", 0, "TIMESTAMP", "-1e300")], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("value", 0, "TIMESTAMP", "inf")], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("value", 0, "TIMESTAMP", "-1e9")], tops=[])
@example(seed="synthetic", extra=0, scored="multi", ops=[("type", 5, "OBJECT_TYPE", "zeppelin")], tops=[])
@example(seed="synthetic", extra=0, scored="multi", ops=[("observe_once", 2, "TRACK_ID")], tops=[])
@example(seed="synthetic", extra=0, scored="focal", ops=[("swap_time", 1, 40, "TIMESTAMP")], tops=[])
@example(seed="real", extra=1, scored="multi", ops=[("value", 60, "Y", "nan")], tops=[])
def test_argoverse1_csv(tmp_path, seed, extra, scored, ops, tops):
    with scratch(tmp_path) as d:
        f = write_rows(d / "seq.csv", AV1_COLS, apply_row_ops(av1_rows(seed, extra), ops), tops)
        check_reader(lambda: argoverse1.load(f, scored=scored), [f])


AV1_MAP_KINDS = {"node": ("x", "y", "id"), "way": ("lane_id",), "nd": ("ref",), "tag": ("k", "v")}


@FUZZ
@given(ops=xml_ops(AV1_MAP_KINDS), tops=text_ops, map_range=st.sampled_from([50.0, None]))
@example(ops=[("empty_map",)], tops=[], map_range=50.0)
@example(ops=[("one_point_lane", 0)], tops=[], map_range=None)
@example(ops=[], tops=[("truncate", 0.5)], map_range=50.0)
@example(ops=[("attr", "node", 3, "x", "1e300")], tops=[], map_range=None)
@example(ops=[("attr", "node", 3, "y", "3.5e38")], tops=[], map_range=None)
@example(ops=[("attr", "node", 3, "x", "nan")], tops=[], map_range=50.0)
@example(ops=[("remove", "node", 0)], tops=[], map_range=50.0)
@example(ops=[("attr", "tag", 0, "v", "abc")], tops=[], map_range=50.0)
def test_argoverse1_vector_map(tmp_path, ops, tops, map_range):
    with scratch(tmp_path) as d:
        maps = d / "map_files"
        maps.mkdir()
        m, _ = sample_map(maps / "pruned_argoverse_MIA_10316_vector_map.xml")
        m.write_bytes(apply_text_ops(apply_xml_ops(m.read_text(), ops).encode(), tops))
        f = write_rows(d / "seq.csv", AV1_COLS, av1_rows("synthetic", 0))
        check_reader(lambda: lanes_ok(argoverse1_map.parse_vector_map(m).all_segments()), [m])
        check_reader(lambda: argoverse1.load(f, map_dir=maps, map_range=map_range), [m, maps])


# ----------------------------------------------------------------------------- Argoverse 2


_real_av2 = sorted((DATA_DIR / "av2").rglob("scenario_*.parquet"))
AV2_SPECIAL_FLOATS = [float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 1e39, 3.5e38, 1e-320]


def av2_seed(seed: str, folder: Path) -> tuple[list[dict], dict, Path, Path]:
    """(rows, map json, parquet path, map path) of a synthetic or a real scenario."""
    if seed == "real" and _real_av2:
        src = _real_av2[0]
        sid = src.name[len("scenario_"):-len(".parquet")]
        rows = pq.read_table(src).to_pylist()
        lanes = json.loads((src.parent / f"log_map_archive_{sid}.json").read_text())
    else:
        sid = "fz"
        tmp = _write_scenario(folder / "src", sid)
        rows = pq.read_table(tmp / f"scenario_{sid}.parquet").to_pylist()
        lanes = json.loads((tmp / f"log_map_archive_{sid}.json").read_text())
        shutil.rmtree(tmp)
    return rows, lanes, folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


av2_row_ops = st.lists(st.one_of(
    st.tuples(st.just("shuffle"), st.integers(0, 2**32 - 1)),
    st.tuples(st.just("duplicate"), st.integers(0, 10**6)),
    st.tuples(st.just("drop_many"), st.floats(0, 1)),
    st.tuples(st.just("value"), st.integers(0, 10**6), st.sampled_from(["position_x", "position_y", "heading"]),
              st.sampled_from(AV2_SPECIAL_FLOATS)),
    st.tuples(st.just("value"), st.integers(0, 10**6), st.just("timestep"),
              st.sampled_from([-1, 110, 10**12, 49, 0])),
    st.tuples(st.just("value"), st.integers(0, 10**6), st.just("object_category"), st.sampled_from([-1, 7, 3])),
    st.tuples(st.just("value"), st.integers(0, 10**6), st.just("object_type"),
              st.sampled_from(["zeppelin", "", None])),
    st.tuples(st.just("observe_once"), st.integers(0, 10**6), st.just("track_id")),
    st.tuples(st.just("swap_time"), st.integers(0, 10**6), st.integers(0, 10**6), st.just("timestep")),
    st.tuples(st.just("focal"), st.sampled_from(["nobody", "", "AV"])),
    st.tuples(st.just("as_text"), st.sampled_from(["position_x", "timestep"])),
), max_size=4)


def apply_av2_ops(rows: list[dict], ops) -> tuple[list[dict], list[str]]:
    """Row operations plus column-type changes (returned as the columns to write as text)."""
    as_text: list[str] = []
    for op in ops:
        if op[0] == "drop_many":  # a truncated recording: the first rows only
            rows = rows[: max(1, int(op[1] * len(rows)))]
        elif op[0] == "focal":
            rows = [dict(r, focal_track_id=op[1]) for r in rows]
        elif op[0] == "as_text":
            as_text.append(op[1])
        else:
            rows = apply_row_ops(rows, [op])
    return rows, as_text


def write_av2(path: Path, rows: list[dict], as_text: Sequence[str], tops) -> Path:
    cols = {k: [r.get(k) for r in rows] for k in (rows[0] if rows else {"track_id": None})}
    for c in as_text:
        if c in cols:
            cols[c] = [None if v is None else str(v) for v in cols[c]]
    buf = io.BytesIO()
    pq.write_table(pa.table(cols), buf)
    path.write_bytes(apply_text_ops(buf.getvalue(), tops))
    return path


json_ops = st.lists(st.one_of(
    st.tuples(st.just("empty"),),
    st.tuples(st.just("one_point"), st.integers(0, 10**6), st.sampled_from(["left_lane_boundary", "right_lane_boundary"])),
    st.tuples(st.just("point"), st.integers(0, 10**6), st.sampled_from(["x", "y"]),
              st.sampled_from([float("nan"), float("inf"), 1e300, 3.5e38, "abc", None, [1, 2], True])),
    st.tuples(st.just("remove_key"), st.integers(0, 10**6), st.sampled_from(["id", "left_lane_boundary"])),
    st.tuples(st.just("as_list"),),
    st.tuples(st.just("not_an_object"),),
), max_size=3)


def apply_json_ops(m, ops):
    m = json.loads(json.dumps(m))
    for op in ops:
        if not isinstance(m, dict):
            break
        segs = m.get("lane_segments")
        values = list(segs.values()) if isinstance(segs, dict) else segs if isinstance(segs, list) else []
        kind = op[0]
        if kind == "empty":
            m["lane_segments"] = {}
        elif kind == "as_list" and isinstance(segs, dict):
            m["lane_segments"] = values
        elif kind == "not_an_object":
            m = [m]
        elif values and kind == "one_point" and op[2] in values[op[1] % len(values)]:
            seg = values[op[1] % len(values)]
            seg[op[2]] = seg[op[2]][:1]
        elif values and kind == "point" and values[op[1] % len(values)].get("left_lane_boundary"):
            seg = values[op[1] % len(values)]
            seg["left_lane_boundary"][0][op[2]] = op[3]
        elif values and kind == "remove_key":
            values[op[1] % len(values)].pop(op[2], None)
    return m


@FUZZ
@given(seed=st.sampled_from(SEEDS), window=st.sampled_from(["native", "av1"]),
       scored=st.sampled_from(["file", "focal", "all"]), ops=av2_row_ops, tops=text_ops)
@example(seed="synthetic", window="native", scored="file", ops=[("shuffle", 2)], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[("duplicate", 5)], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[], tops=[("truncate", 0.8)])
@example(seed="synthetic", window="native", scored="all", ops=[("value", 4, "position_x", float("nan"))], tops=[])
@example(seed="synthetic", window="native", scored="all", ops=[("value", 4, "position_x", 1e300)], tops=[])
@example(seed="synthetic", window="av1", scored="all", ops=[("value", 40, "position_y", 3.5e38)], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[("value", 4, "object_type", "zeppelin")], tops=[])
@example(seed="synthetic", window="native", scored="all", ops=[("observe_once", 120, "track_id")], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[("swap_time", 3, 70, "timestep")], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[("value", 3, "timestep", 10**12)], tops=[])
@example(seed="synthetic", window="native", scored="file", ops=[("as_text", "position_x")], tops=[])
@example(seed="real", window="av1", scored="all", ops=[("value", 100, "position_x", 1e39)], tops=[])
def test_av2_parquet(tmp_path, seed, window, scored, ops, tops):
    with scratch(tmp_path) as d:
        rows, lanes, parquet, map_path = av2_seed(seed, d)
        rows, as_text = apply_av2_ops(rows, ops)
        write_av2(parquet, rows, as_text, tops)
        map_path.write_text(json.dumps(lanes))
        check_reader(lambda: av2.load(parquet, window=window, scored=scored), [parquet, map_path])


@FUZZ
@given(seed=st.sampled_from(SEEDS), ops=json_ops, tops=text_ops)
@example(seed="synthetic", ops=[("empty",)], tops=[])
@example(seed="synthetic", ops=[("one_point", 0, "left_lane_boundary")], tops=[])
@example(seed="synthetic", ops=[("one_point", 0, "left_lane_boundary"), ("one_point", 0, "right_lane_boundary")], tops=[])
@example(seed="synthetic", ops=[], tops=[("truncate", 0.5)])
@example(seed="synthetic", ops=[("point", 0, "x", float("nan"))], tops=[])
@example(seed="synthetic", ops=[("point", 0, "x", 1e300)], tops=[])
@example(seed="synthetic", ops=[("point", 1, "y", 3.5e38)], tops=[])
@example(seed="synthetic", ops=[("point", 1, "y", [1, 2])], tops=[])
@example(seed="synthetic", ops=[("remove_key", 0, "id")], tops=[])
@example(seed="synthetic", ops=[("not_an_object",)], tops=[])
@example(seed="real", ops=[("point", 3, "x", 1e300)], tops=[])
def test_av2_map_json(tmp_path, seed, ops, tops):
    with scratch(tmp_path) as d:
        rows, lanes, parquet, map_path = av2_seed(seed, d)
        write_av2(parquet, rows, [], [])
        map_path.write_bytes(apply_text_ops(json.dumps(apply_json_ops(lanes, ops)).encode(), tops))
        check_reader(lambda: lanes_ok(av2.read_map(map_path)), [map_path])
        check_reader(lambda: av2.load(parquet), [map_path])


def test_shuffled_av2_rows_give_the_same_tracks(tmp_path):
    rows, lanes, parquet, map_path = av2_seed("synthetic", tmp_path)
    map_path.write_text(json.dumps(lanes))
    (a,) = av2.load(write_av2(parquet, rows, [], []))
    random.Random(1).shuffle(rows)
    (b,) = av2.load(write_av2(parquet, rows, [], []))
    ia, ib = {k: i for i, k in enumerate(a.agent_ids)}, {k: i for i, k in enumerate(b.agent_ids)}
    assert set(ia) == set(ib)
    for k in ia:
        np.testing.assert_array_equal(a.positions[ia[k]], b.positions[ib[k]])
    assert a.agent_ids[a.focal] == b.agent_ids[b.focal]
