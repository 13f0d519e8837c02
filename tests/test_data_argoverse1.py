"""Argoverse 1 forecasting reader and vector-map parser.

Real-data tests read `$ADAPT_DATA_DIR/argoverse1/forecasting` (default ../shared/data) and are
skipped when it is absent. Expectations are recomputed here from the documented rules of the
official preprocessing with the `csv` module, independently of the reader's code.
"""
from __future__ import annotations

import csv
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from adapt_jax.data import argoverse1, argoverse1_map
from adapt_jax.data.scene import DataError

DATA_DIR = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))
AV1_DIR = DATA_DIR / "argoverse1" / "forecasting"
HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"

needs_data = pytest.mark.skipif(
    not AV1_DIR.is_dir(), reason=f"Argoverse 1 forecasting CSVs not found at {AV1_DIR} (set ADAPT_DATA_DIR)"
)


def real_files() -> list[Path]:
    return sorted(AV1_DIR.glob("*.csv"))


# ---------------------------------------------------------------- independent expectations


def expected(path: Path) -> dict:
    """The documented rules, recomputed with plain Python."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    t0 = float(rows[0]["TIMESTAMP"])
    tracks: dict[str, list[tuple[float, float, float, str]]] = {}
    for r in rows:
        tracks.setdefault(r["TRACK_ID"], []).append(
            (float(r["TIMESTAMP"]) - t0, float(r["X"]), float(r["Y"]), r["OBJECT_TYPE"])
        )
    agent = next(k for k, v in tracks.items() if v[0][3] == "AGENT")
    avs = [k for k, v in tracks.items() if v[0][3] == "AV"]
    times = [row[0] for row in tracks[agent]]
    two = times[19]
    order = [agent] + avs + [k for k in tracks if k != agent and k not in avs]
    kept = [k for k in order if tracks[k][0][0] <= two + 1e-5]
    step_of = {t: i for i, t in enumerate(times)}
    positions = {k: {step_of[t]: (x, y) for t, x, y, _ in tracks[k] if t in step_of} for k in kept}
    multi = []
    for k in kept:
        p = positions[k]
        full = len(p) == len(times)
        multi.append(k == agent or (full and math.hypot(p[19][0] - p[0][0], p[19][1] - p[0][1]) > 6.0))
    return dict(
        times=times,
        two=two,
        kept=kept,
        dropped=[k for k in order if k not in kept],
        types=[tracks[k][0][3] for k in kept],
        positions=positions,
        multi=multi,
        observed=[[(t, x, y) for t, x, y, _ in tracks[k] if t <= two + 1e-5] for k in kept],
        city=rows[0]["CITY_NAME"],
    )


@needs_data
@pytest.mark.realdata
def test_every_real_file_loads_and_matches_the_rules(recwarn):
    files = real_files()
    assert len(files) == 200
    scenes = list(argoverse1.load(AV1_DIR, scored="multi"))
    assert not [w for w in recwarn if "skipping" in str(w.message)]
    assert [s.scenario_id for s in scenes] == [f.stem for f in files]
    n_dropped = n_scored_others = n_full_but_still = 0
    for f, s in zip(files, scenes):
        e = expected(f)
        assert s.source == str(f) and s.city == e["city"] and s.city in ("MIA", "PIT")
        assert s.positions.shape == (len(e["kept"]), 50, 2) and s.positions.dtype == np.float64
        assert s.num_observed == 20 and s.num_future == 30 and s.focal == 0 and s.av == 1
        assert list(s.agent_types) == e["types"]
        assert s.agent_types[0] == "AGENT" and s.agent_types[1] == "AV"
        assert set(s.agent_types[2:]) <= {"OTHERS"}
        assert list(s.agent_ids) == e["kept"]
        assert s.timestamps.tolist() == e["times"]  # exact: same float arithmetic
        assert s.valid[0].all()
        for a, k in enumerate(e["kept"]):
            p = e["positions"][k]
            assert sorted(p) == np.flatnonzero(s.valid[a]).tolist()
            if p:
                steps = sorted(p)
                np.testing.assert_array_equal(s.positions[a, steps], [p[i] for i in steps])
            assert np.isnan(s.positions[a, ~s.valid[a]]).all()
        assert s.scored.tolist() == e["multi"]
        n_dropped += len(e["dropped"])
        n_scored_others += sum(e["multi"][1:])
        n_full_but_still += sum(s.valid[a].all() and not s.scored[a] for a in range(1, s.num_agents))
    # the data exercises each rule both ways
    assert n_dropped > 0 and n_scored_others > 0 and n_full_but_still > 0


@needs_data
@pytest.mark.realdata
def test_focal_scored_and_observed_rows_on_real_files():
    for f in real_files()[:10]:
        e = expected(f)
        (s,) = argoverse1.load(f)
        assert s.scored.tolist() == [True] + [False] * (s.num_agents - 1)
        obs = argoverse1.observed_rows(f)
        assert [t for t, _ in obs] == e["types"]
        for (_, rows), want in zip(obs, e["observed"]):
            assert rows.shape == (len(want), 3) and rows.dtype == np.float64
            np.testing.assert_array_equal(rows, np.array(want).reshape(-1, 3))
        assert obs[0][1].shape == (20, 3) and obs[0][1][-1, 0] == e["two"]


@needs_data
@pytest.mark.realdata
def test_test_set_style_file_has_no_future(tmp_path):
    f = real_files()[3]
    e = expected(f)
    lines = f.read_text().splitlines()
    t0 = float(lines[1].split(",")[0])
    keep = [ln for ln in lines[1:] if float(ln.split(",")[0]) - t0 <= e["two"] + 1e-5]
    short = tmp_path / f.name
    short.write_text("\n".join([lines[0], *keep]) + "\n")
    (full,) = argoverse1.load(f, scored="multi")
    (s,) = argoverse1.load(short, scored="multi")
    assert s.num_steps == 20 and s.num_observed == 20 and s.num_future == 0
    assert list(s.agent_ids) == list(full.agent_ids)
    np.testing.assert_array_equal(s.valid, full.valid[:, :20])
    np.testing.assert_array_equal(s.positions, full.positions[:, :20])
    assert s.scored[0]


# ---------------------------------------------------------------- synthetic CSVs


def write_csv(path: Path, rows: list[tuple[float, str, str, float, float]], city: str = "MIA") -> Path:
    path.write_text(HEADER + "\n" + "".join(f"{t!r},{i},{o},{x!r},{y!r},{city}\n" for t, i, o, x, y in rows))
    return path


def synthetic_rows(t0: float = 1000.0) -> list[tuple[float, str, str, float, float]]:
    """An OTHERS track seen before the AGENT, no AV, a track starting exactly at step 19, one
    starting at step 20 (dropped), one with off-grid timestamps (never valid)."""
    rows = [(t0 - 0.05, "early", "OTHERS", 0.0, 0.0)]
    for i in range(50):
        t = t0 + 0.1 * i
        rows.append((t, "ego", "AGENT", float(i), 0.0))
        rows.append((t, "early", "OTHERS", 0.0, 0.5 * i))
        if i >= 19:
            rows.append((t, "at19", "OTHERS", 5.0, float(i)))
        if i >= 20:
            rows.append((t, "at20", "OTHERS", 6.0, float(i)))
        rows.append((t + 0.03, "offgrid", "OTHERS", 7.0, float(i)))
    return rows


def test_synthetic_order_drop_and_time_matching(tmp_path):
    rows = synthetic_rows()
    f = write_csv(tmp_path / "seq.csv", rows)
    (s,) = argoverse1.load(f, scored="multi")
    assert list(s.agent_ids) == ["ego", "early", "offgrid", "at19"]  # first appearance; at20 dropped
    assert list(s.agent_types) == ["AGENT", "OTHERS", "OTHERS", "OTHERS"]
    assert s.av is None and s.focal == 0 and s.city == "MIA" and s.scenario_id == "seq"
    want_t = [(1000.0 + 0.1 * i) - (1000.0 - 0.05) for i in range(50)]  # relative to the first row
    assert s.timestamps.tolist() == want_t
    assert s.valid[0].all() and s.valid[1].all()
    assert not s.valid[2].any()
    assert s.valid[3].tolist() == [False] * 19 + [True] * 31
    np.testing.assert_array_equal(s.positions[1, :, 1], 0.5 * np.arange(50))
    # "early" is valid everywhere and moved 9.5 m by step 19; the others are not valid throughout
    assert s.scored.tolist() == [True, True, False, False]
    obs = argoverse1.observed_rows(f)
    assert [len(r) for _, r in obs] == [20, 21, 19, 1]  # offgrid: t+0.03 <= two only up to step 18


def test_multi_rule_threshold_is_strict(tmp_path):
    rows = []
    for i in range(50):
        t = 10.0 + 0.1 * i
        rows.append((t, "ego", "AGENT", 0.0, 0.0))
        rows.append((t, "av", "AV", 6.0 * min(i, 19) / 19, 0.0))  # exactly 6 m by step 19
        rows.append((t, "mover", "OTHERS", 0.0, 6.5 * min(i, 19) / 19))
    (s,) = argoverse1.load(write_csv(tmp_path / "m.csv", rows), scored="multi")
    assert list(s.agent_types) == ["AGENT", "AV", "OTHERS"] and s.av == 1
    assert s.scored.tolist() == [True, False, True]


def _real_like_rows() -> str:
    return "".join(f"{10 + 0.1 * i!r},ego,AGENT,{i}.0,1.0,PIT\n" for i in range(50))


@pytest.mark.parametrize(
    "name,text,problem",
    [
        ("empty.csv", "", "empty file"),
        ("header_only.csv", HEADER + "\n", "no data rows"),
        ("missing_col.csv", "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME\n1.0,a,AGENT,1.0,PIT\n", "missing column"),
        ("bad_x.csv", HEADER + "\n" + _real_like_rows() + "15.0,ego,AGENT,abc,1.0,PIT\n", "line 52: X"),
        ("nan_y.csv", HEADER + "\n" + _real_like_rows().replace(",1.0,PIT", ",nan,PIT", 1), "line 2: Y"),
        ("short_row.csv", HEADER + "\n" + _real_like_rows() + "15.0,ego\n", "line 52"),
        ("no_agent.csv", HEADER + "\n" + _real_like_rows().replace("AGENT", "OTHERS"), "no AGENT"),
        ("few_agent.csv", HEADER + "\n" + "".join(_real_like_rows().splitlines(True)[:5]), "AGENT has 5 rows"),
        ("two_agents.csv", HEADER + "\n" + _real_like_rows() + "20.0,other,AGENT,1.0,1.0,PIT\n", "TRACK_IDs"),
    ],
)
def test_bad_csv_raises_data_error_naming_the_file(tmp_path, name, text, problem):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(DataError) as err:
        list(argoverse1.load(f))
    assert str(f) in str(err.value) and problem in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(DataError):
        argoverse1.observed_rows(f)


def test_folder_skips_and_reports_a_bad_file(tmp_path):
    write_csv(tmp_path / "a.csv", synthetic_rows())
    (tmp_path / "b.csv").write_text(HEADER + "\n1.0,x,AGENT,oops,2.0,MIA\n")
    write_csv(tmp_path / "c.csv", synthetic_rows(t0=5.0))
    with pytest.warns(UserWarning) as rec:
        scenes = list(argoverse1.load(tmp_path))
    assert [s.scenario_id for s in scenes] == ["a", "c"]
    msgs = [str(w.message) for w in rec]
    assert any("b.csv" in m and "X" in m for m in msgs)
    assert any("1 of 3" in m for m in msgs)


def test_bad_arguments(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        list(argoverse1.load(tmp_path / "nope.csv"))
    with pytest.raises(DataError, match="no .csv"):
        list(argoverse1.load(tmp_path))
    with pytest.raises(ValueError, match="scored"):
        list(argoverse1.load(tmp_path, scored="all"))


# ---------------------------------------------------------------- vector maps


def write_map(path: Path, nodes: dict[int, tuple[float, float]], ways: list[dict]) -> Path:
    """A map file in the Argoverse 1 `pruned_argoverse_*_vector_map.xml` layout."""
    out = ["<ArgoverseVectorMap>"]
    out += [f' <node id="{i}" x="{x!r}" y="{y!r}" />' for i, (x, y) in nodes.items()]
    for w in ways:
        out.append(f' <way lane_id="{w["id"]}">')
        for k in ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id", "r_neighbor_id"):
            if k in w:
                out.append(f'  <tag k="{k}" v="{w[k]}" />')
        out += [f'  <nd ref="{r}" />' for r in w["refs"]]
        out += [f'  <tag k="predecessor" v="{p}" />' for p in w.get("pred", ())]
        out += [f'  <tag k="successor" v="{p}" />' for p in w.get("succ", ())]
        out.append(" </way>")
    out.append("</ArgoverseVectorMap>")
    path.write_text("\n".join(out) + "\n")
    return path


def sample_map(path: Path, origin=(0.0, 0.0)) -> tuple[Path, dict[int, tuple[float, float]]]:
    ox, oy = origin
    nodes = {i: (ox + 1.5 * i, oy + 0.25 * i * i) for i in range(10)}  # lane 100
    nodes.update({100 + i: (ox + 13.5 + i, oy + 20.0 - 0.5 * i) for i in range(13)})  # lane 200
    nodes.update({300: (ox - 4.0, oy - 4.0), 301: (ox - 4.0, oy + 6.0)})  # lane 300
    ways = [
        dict(id=100, has_traffic_control="False", turn_direction="NONE", is_intersection="False",
             l_neighbor_id="None", r_neighbor_id="None", refs=list(range(10)), succ=[200]),
        dict(id=200, has_traffic_control="True", turn_direction="LEFT", is_intersection="True",
             l_neighbor_id="300", r_neighbor_id="None", refs=list(range(100, 113)), pred=[100], succ=[300, 100]),
        dict(id=300, turn_direction="RIGHT", refs=[300, 301]),
    ]
    return write_map(path, nodes, ways), nodes


def test_vector_map_parses_centerlines_and_attributes(tmp_path):
    f, nodes = sample_map(tmp_path / "pruned_argoverse_MIA_10316_vector_map.xml")
    vmap = argoverse1_map.parse_vector_map(f)
    assert [lane.lane_id for lane in vmap.lanes] == ["100", "200", "300"]
    a, b, c = vmap.lanes
    np.testing.assert_array_equal(a.centerline, [nodes[i] for i in range(10)])
    np.testing.assert_array_equal(b.centerline, [nodes[i] for i in range(100, 113)])
    assert (a.has_traffic_control, a.turn_direction, a.is_intersection) == (-1, 0, -1)
    assert (b.has_traffic_control, b.turn_direction, b.is_intersection) == (1, -1, 1)
    assert (c.has_traffic_control, c.turn_direction, c.is_intersection) == (0, 1, 0)  # tags absent -> unknown
    assert a.l_neighbor_id is None and b.l_neighbor_id == "300" and b.r_neighbor_id is None
    assert a.successors == ("200",) and b.predecessors == ("100",) and b.successors == ("300", "100")
    segs = vmap.all_segments()
    assert [s.lane_id for s in segs] == ["100", "200", "200", "300"]
    assert [len(s.centerline) for s in segs] == [10, 10, 4, 2]
    np.testing.assert_array_equal(segs[1].centerline, b.centerline[:10])
    np.testing.assert_array_equal(segs[2].centerline, b.centerline[9:])  # shares the cut point
    assert [(s.has_traffic_control, s.turn_direction, s.is_intersection) for s in segs[1:3]] == [(1, -1, 1)] * 2
    # box query keeps whole lanes whose centerline box overlaps
    assert [s.lane_id for s in vmap.segments_in_box(-5.0, -5.0, -3.0, 0.0)] == ["300"]
    assert [s.lane_id for s in vmap.segments_in_box(13.0, 14.0, 13.6, 15.0)] == ["100", "200", "200"]


@pytest.mark.parametrize(
    "body,problem",
    [
        ('<ArgoverseVectorMap>\n <node id="0" x="1.0" y="2.0" />\n <way lane_id="7">\n', "malformed XML"),
        ('<ArgoverseVectorMap><node id="0" x="1" y="2"/><way lane_id="7"><nd ref="0"/><nd ref="9"/></way>'
         "</ArgoverseVectorMap>", "lane 7 references missing node 9"),
        ('<ArgoverseVectorMap><node id="0" x="east" y="2"/></ArgoverseVectorMap>', "node 0 x"),
        ('<ArgoverseVectorMap><node id="0" x="1" y="2"/><node id="1" x="1" y="3"/><way lane_id="7">'
         '<tag k="turn_direction" v="UP"/><nd ref="0"/><nd ref="1"/></way></ArgoverseVectorMap>', "turn_direction"),
        ('<ArgoverseVectorMap><way><nd ref="0"/></way></ArgoverseVectorMap>', "without lane_id"),
    ],
)
def test_bad_vector_map_raises_data_error_naming_the_file(tmp_path, body, problem):
    f = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    f.write_text(body)
    with pytest.raises(DataError) as err:
        argoverse1_map.parse_vector_map(f)
    assert str(f) in str(err.value) and problem in str(err.value)


@needs_data
@pytest.mark.realdata
def test_load_attaches_city_lanes_near_the_agents(tmp_path):
    f = next(p for p in real_files() if expected(p)["city"] == "PIT")
    (plain,) = argoverse1.load(f)
    assert plain.lanes == []
    x, y = map(float, plain.positions[0, 19])
    maps = tmp_path / "map_files"
    maps.mkdir()
    nodes = {0: (x, y), 1: (x + 5.0, y + 1.0), 2: (x + 1e4, y), 3: (x + 1e4 + 5.0, y)}
    ways = [
        dict(id=1, has_traffic_control="True", turn_direction="RIGHT", is_intersection="False", refs=[0, 1]),
        dict(id=2, has_traffic_control="False", turn_direction="NONE", is_intersection="False", refs=[2, 3]),
    ]
    write_map(maps / "pruned_argoverse_PIT_10314_vector_map.xml", nodes, ways)
    (s,) = argoverse1.load(f, map_dir=maps)
    assert [lane.lane_id for lane in s.lanes] == ["1"]
    np.testing.assert_array_equal(s.lanes[0].centerline, [nodes[0], nodes[1]])
    assert (s.lanes[0].has_traffic_control, s.lanes[0].turn_direction, s.lanes[0].is_intersection) == (1, 1, -1)
    (whole,) = argoverse1.load(f, map_dir=maps, map_range=None)
    assert [lane.lane_id for lane in whole.lanes] == ["1", "2"]
    # the agent side does not change with a map
    np.testing.assert_array_equal(s.positions, plain.positions)
    # a city without a map file is an error naming the map folder, in folder mode too
    mia = next(p for p in real_files() if expected(p)["city"] == "MIA")
    both = tmp_path / "seqs"
    both.mkdir()
    shutil.copy(f, both / "a.csv")
    shutil.copy(mia, both / "b.csv")
    with pytest.raises(DataError) as err:
        list(argoverse1.load(both, map_dir=maps))
    assert str(maps) in str(err.value) and "MIA" in str(err.value)
