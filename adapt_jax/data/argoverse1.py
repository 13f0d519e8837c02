"""Argoverse 1.1 motion-forecasting CSVs -> `Scene`, following the official ADAPT preprocessing.

A sequence file has columns `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME` (matched by name),
one row per track per 10 Hz frame. The rules the official preprocessing applies, kept here:
- times are seconds relative to the FIRST ROW's timestamp;
- rows are grouped per track in order of first appearance, the AGENT's and the AV's rows
  keyed by their object type; the order is AGENT, AV, then the others;
- the observed window ends at the AGENT's 20th row (`two_seconds`); a track whose first row
  comes later than `two_seconds + 1e-5` is dropped;
- the scene's time steps are the AGENT's timestamps (50 in train/val), and a track is valid at
  step i where it has a row whose relative time equals the AGENT's i-th time exactly.

Test-set files hold only the 20 observed steps: they load as scenes with T = 20 and
num_future = 0 (no future to score; `scored` is still filled in).
"""
from __future__ import annotations

import csv
import dataclasses
import warnings
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from adapt_jax.data.argoverse1_map import VectorMap, load_city_map
from adapt_jax.data.scene import DataError, Scene

COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
NUM_OBSERVED = 20
MAX_STEPS = 50
LATE_TOLERANCE = 1e-5  # seconds: tracks starting after two_seconds + this are dropped
MULTI_MIN_DISPLACEMENT = 6.0  # metres between steps 0 and 19 for the multi-agent `consider` set
LANE_POLYGON_MARGIN = 5.0  # metres: the official selects lanes by their (wider) lane polygon


@dataclasses.dataclass(frozen=True)
class _Track:
    track_id: str  # TRACK_ID of the track's first row
    object_type: str  # "AGENT", "AV" or the OBJECT_TYPE of its first row
    rows: np.ndarray  # (N, 3) float64 [t_rel, x, y], file order


@dataclasses.dataclass(frozen=True)
class _Sequence:
    city: str
    tracks: list[_Track]  # official order (AGENT, AV, others), late tracks dropped
    times: np.ndarray  # (T,) the AGENT's relative timestamps
    two_seconds: float


def _parse_floats(values: list[str], column: str, path: Path) -> np.ndarray:
    """(N,) float64 of a CSV column; a bad cell raises DataError with its file line number."""
    try:
        out = np.fromiter(map(float, values), dtype=np.float64, count=len(values))
    except ValueError:
        out = None
    if out is None or not np.all(np.isfinite(out)):
        for i, v in enumerate(values):
            try:
                ok = np.isfinite(float(v))
            except ValueError:
                ok = False
            if not ok:
                raise DataError(path, f"line {i + 2}: {column} is not a finite number: {v!r}")
    return out


def _read_sequence(path: Path) -> _Sequence:
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise DataError(path, "empty file")
            names = [h.strip() for h in header]
            missing = [c for c in COLUMNS if c not in names]
            if missing:
                raise DataError(path, f"missing column(s) {', '.join(missing)} (header: {','.join(names)})")
            idx = [names.index(c) for c in COLUMNS]
            width = max(idx) + 1
            cols: list[list[str]] = [[] for _ in COLUMNS]
            for line_no, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) < width:
                    raise DataError(path, f"line {line_no}: {len(row)} fields, expected {len(names)}")
                for col, j in zip(cols, idx):
                    col.append(row[j])
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DataError(path, f"cannot read CSV: {e}") from None
    ts_s, track_ids, types, xs, ys, cities = cols
    if not ts_s:
        raise DataError(path, "no data rows")
    ts = _parse_floats(ts_s, "TIMESTAMP", path)
    xy = np.stack([_parse_floats(xs, "X", path), _parse_floats(ys, "Y", path)], axis=1)  # (R, 2)
    t_rel = ts - ts[0]  # (R,) relative to the first row, as the official code does

    # Grouping key: AGENT / AV rows by their type, all other rows by TRACK_ID.
    groups: dict[str, list[int]] = {}
    for r, (tid, typ) in enumerate(zip(track_ids, types)):
        groups.setdefault(typ if typ in ("AGENT", "AV") else tid, []).append(r)
    if "AGENT" not in groups:
        raise DataError(path, "no AGENT rows")
    for key in ("AGENT", "AV"):
        ids = {track_ids[r] for r in groups.get(key, ())}
        if len(ids) > 1:
            raise DataError(path, f"{key} rows carry {len(ids)} different TRACK_IDs")

    agent_rows = np.asarray(groups["AGENT"])
    times = t_rel[agent_rows]
    if not NUM_OBSERVED <= len(times) <= MAX_STEPS:
        raise DataError(path, f"AGENT has {len(times)} rows, expected {NUM_OBSERVED}..{MAX_STEPS}")
    if np.any(np.diff(times) <= 0):
        raise DataError(path, "AGENT timestamps are not strictly increasing")
    two_seconds = float(times[NUM_OBSERVED - 1])

    keys = ["AGENT"] + (["AV"] if "AV" in groups else []) + [k for k in groups if k not in ("AGENT", "AV")]
    tracks = []
    for key in keys:
        rows = np.asarray(groups[key])
        if t_rel[rows[0]] > two_seconds + LATE_TOLERANCE:
            continue  # appears only after the observed window
        tracks.append(
            _Track(
                track_id=track_ids[rows[0]],
                object_type=key if key in ("AGENT", "AV") else types[rows[0]],
                rows=np.column_stack([t_rel[rows], xy[rows]]),
            )
        )
    return _Sequence(city=cities[0].strip(), tracks=tracks, times=times, two_seconds=two_seconds)


def observed_rows(path: str | Path) -> list[tuple[str, np.ndarray]]:
    """Per kept agent, in official order: (object_type, rows (N, 3) [t_rel, x, y]) of the rows
    with t_rel <= two_seconds + 1e-5, in file order — what the official code turns into the
    agent's vectors."""
    seq = _read_sequence(Path(path))
    limit = seq.two_seconds + LATE_TOLERANCE
    return [(tr.object_type, tr.rows[tr.rows[:, 0] <= limit]) for tr in seq.tracks]


def _positions(seq: _Sequence) -> tuple[np.ndarray, np.ndarray]:
    """(A, T, 2) positions (NaN where invalid) and (A, T) valid, by exact time match."""
    T = len(seq.times)
    pos = np.full((len(seq.tracks), T, 2), np.nan)
    valid = np.zeros((len(seq.tracks), T), dtype=bool)
    for a, tr in enumerate(seq.tracks):
        t = tr.rows[:, 0]
        step = np.minimum(np.searchsorted(seq.times, t), T - 1)
        hit = seq.times[step] == t
        pos[a, step[hit]] = tr.rows[hit, 1:]  # a repeated time: the later row wins
        valid[a, step[hit]] = True
    return pos, valid


def multi_agent_scored(positions: np.ndarray, valid: np.ndarray, num_observed: int = NUM_OBSERVED) -> np.ndarray:
    """(A,) bool: the official multi-agent `consider` set — agents valid at every step that moved
    more than 6 m between step 0 and the last observed step, plus the focal agent (index 0)."""
    full = valid.all(axis=1)
    moved = np.linalg.norm(positions[:, num_observed - 1] - positions[:, 0], axis=-1)
    scored = full & (np.nan_to_num(moved, nan=0.0) > MULTI_MIN_DISPLACEMENT)
    scored[0] = True
    return scored


def _scene(path: Path, scored: str) -> Scene:
    """The scene of one file, without lanes."""
    seq = _read_sequence(path)
    positions, valid = _positions(seq)
    types = [tr.object_type for tr in seq.tracks]
    if scored == "focal":
        scored_mask = np.zeros(len(types), dtype=bool)
        scored_mask[0] = True
    else:
        scored_mask = multi_agent_scored(positions, valid)
    return Scene(
        scenario_id=path.stem,
        agent_ids=np.array([tr.track_id for tr in seq.tracks], dtype=str),
        agent_types=np.array(types, dtype=str),
        positions=positions,
        valid=valid,
        num_observed=NUM_OBSERVED,
        timestamps=seq.times.copy(),
        lanes=[],
        scored=scored_mask,
        focal=0,
        av=types.index("AV") if "AV" in types else None,
        source=str(path),
        city=seq.city,
    ).validate()


def _attach_lanes(scene: Scene, city_map: VectorMap, map_range: Optional[float]) -> Scene:
    if map_range is None:
        scene.lanes = city_map.all_segments()
    else:
        pts = scene.positions[scene.valid]  # (N, 2); the AGENT is always valid
        lo = pts.min(axis=0) - map_range - LANE_POLYGON_MARGIN
        hi = pts.max(axis=0) + map_range + LANE_POLYGON_MARGIN
        scene.lanes = city_map.segments_in_box(lo[0], lo[1], hi[0], hi[1])
    return scene.validate()


def load(
    path: str | Path,
    *,
    map_dir: str | Path | None = None,
    scored: str = "focal",
    map_range: Optional[float] = 50.0,
) -> Iterator[Scene]:
    """Yields one Scene per Argoverse 1 forecasting CSV (a file, or a folder's *.csv sorted).

    scored: "focal" marks only the AGENT; "multi" marks the official multi-agent set
      (`multi_agent_scored`).
    map_dir: an Argoverse 1 map folder (`pruned_argoverse_<CITY>_*_vector_map.xml`); without it
      lanes = [] (no-map mode). Map problems raise DataError even in folder mode.
    map_range: lanes are kept whose centerline bounding box comes within this many metres
      (Manhattan, plus a 5 m lane-polygon margin) of the agents' bounding box; None keeps the
      whole city. Vectorization applies the official range again.
    In folder mode a bad file is reported with warnings.warn and skipped, and the number of
    failures is reported at the end; a single bad file raises DataError.
    """
    if scored not in ("focal", "multi"):
        raise ValueError(f"scored must be 'focal' or 'multi', got {scored!r}")
    path = Path(path)
    maps: dict[str, VectorMap] = {}  # this call's parsed city maps

    def with_lanes(scene: Scene) -> Scene:
        # Map problems are not the CSV's fault: they propagate, in folder mode too.
        if map_dir is None:
            return scene
        if scene.city not in maps:
            maps[scene.city] = load_city_map(map_dir, scene.city)
        return _attach_lanes(scene, maps[scene.city], map_range)

    if path.is_dir():
        files = sorted(path.glob("*.csv"))
        if not files:
            raise DataError(path, "folder holds no .csv files")
        failed = 0
        for file in files:
            try:
                scene = _scene(file, scored)
                if map_dir is not None and not scene.city:
                    raise DataError(file, "CITY_NAME is empty, cannot pick a map")
            except DataError as e:
                failed += 1
                warnings.warn(f"skipping {e}", stacklevel=2)
                continue
            yield with_lanes(scene)
        if failed:
            warnings.warn(f"{path}: {failed} of {len(files)} Argoverse 1 files failed and were skipped", stacklevel=2)
    elif path.is_file():
        scene = _scene(path, scored)
        if map_dir is not None and not scene.city:
            raise DataError(path, "CITY_NAME is empty, cannot pick a map")
        yield with_lanes(scene)
    else:
        raise DataError(path, "no such file or folder")
