"""INTERACTION dataset reader: continuous 10 Hz track recordings cut into prediction cases.

Release layout:
    <root>/maps/<scenario>.osm
    <root>/recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv
with columns `track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width`,
one row per vehicle per 100 ms frame, metres in the map's metric frame.

A recording is cut into cases of `num_observed + num_future` consecutive frames, a new case
every `stride` frames starting at the file's first frame. In a case, every vehicle of an
accepted type present at the last observed frame is an agent (ordered by track_id); those
valid at every future frame are `scored`. INTERACTION names no focal agent: `focal` is the
scored agent nearest (at the last observed frame) to the mean position of all agents at
that frame, ties to the lower index, among the scored agents observed at every observed
frame if there are any (an agent that appeared a frame ago has too short a past to be
the focal one); None when no agent is scored.

Train/val splits are by recording file, never by windows of one file (`split_files`).
"""
from __future__ import annotations

import dataclasses
import warnings
import zlib
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from adapt_jax.data.lanelet2_osm import load_lanes
from adapt_jax.data.scene import MAX_COORDINATE, DataError, Lane, Scene

PathLike = Union[str, Path]

FRAME_SECONDS = 0.1  # one frame is 100 ms
TRACK_GLOB = "vehicle_tracks_*.csv"
# Columns this reader uses; the rest of the release's columns may be absent.
_NUMERIC = ("track_id", "frame_id", "x", "y", "psi_rad")
_REQUIRED = ("track_id", "frame_id", "agent_type", "x", "y", "psi_rad")
_MAX_ID = 2.0**53  # track and frame ids beyond this are not exact integers in float64


@dataclasses.dataclass(frozen=True)
class Tracks:
    """One recording's rows sorted by (frame, track). N rows."""

    track_id: np.ndarray  # (N,) int64
    frame: np.ndarray  # (N,) int64
    agent_type: np.ndarray  # (N,) str
    xy: np.ndarray  # (N, 2) float64
    psi: np.ndarray  # (N,) float64 radians


def read_tracks(path: PathLike) -> Tracks:
    """Parses a track CSV. Raises DataError(path, problem) for an empty file, a missing
    column, a non-numeric or non-finite value, a coordinate beyond MAX_COORDINATE, or a
    repeated (track_id, frame_id)."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            header = f.readline()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    if not header.strip():
        raise DataError(path, "empty file (no header)")
    columns = [c.strip() for c in header.strip().split(",")]
    missing = [c for c in _REQUIRED if c not in columns]
    if missing:
        raise DataError(path, f"missing column(s) {', '.join(missing)} (header: {header.strip()})")
    idx = {c: columns.index(c) for c in _REQUIRED}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # loadtxt warns on a header-only file
        try:
            num = np.loadtxt(
                path, delimiter=",", skiprows=1, usecols=[idx[c] for c in _NUMERIC],
                dtype=np.float64, ndmin=2, encoding="utf-8-sig",
            )  # (N, 5)
            types = np.loadtxt(
                path, delimiter=",", skiprows=1, usecols=[idx["agent_type"]],
                dtype=str, ndmin=1, encoding="utf-8-sig",
            )  # (N,)
        except (ValueError, IndexError) as e:
            raise DataError(path, f"bad row: {e}") from None
    if len(num) == 0:
        raise DataError(path, "no data rows")
    bad = ~np.isfinite(num)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DataError(path, f"non-finite {_NUMERIC[c]} in data row {r + 1}")
    far = np.abs(num[:, 2:4]) > MAX_COORDINATE  # caught here, before any case is yielded
    if far.any():
        r, c = np.argwhere(far)[0]
        raise DataError(path, f"{_NUMERIC[2 + c]} {num[r, 2 + c]:g} in data row {r + 1} is beyond "
                              f"+-{MAX_COORDINATE:g} m")
    ids = num[:, :2]
    if np.any(np.abs(ids) > _MAX_ID):
        r, c = np.argwhere(np.abs(ids) > _MAX_ID)[0]
        raise DataError(path, f"{_NUMERIC[c]} {ids[r, c]:g} in data row {r + 1} is out of range")
    if np.any(ids != np.round(ids)):
        r, c = np.argwhere(ids != np.round(ids))[0]
        raise DataError(path, f"non-integer {_NUMERIC[c]} {ids[r, c]} in data row {r + 1}")
    track, frame = ids[:, 0].astype(np.int64), ids[:, 1].astype(np.int64)
    order = np.lexsort((track, frame))
    track, frame = track[order], frame[order]
    dup = (np.diff(frame) == 0) & (np.diff(track) == 0)
    if dup.any():
        k = int(np.argmax(dup))
        raise DataError(path, f"track {track[k]} has two rows for frame {frame[k]}")
    return Tracks(
        track_id=track,
        frame=frame,
        agent_type=np.char.strip(types[order]),
        xy=num[order][:, 2:4],
        psi=num[order][:, 4],
    )


def scenario_of(csv_path: PathLike) -> str:
    """The scenario name: the folder holding the track file."""
    return Path(csv_path).parent.name


def find_map(csv_path: PathLike, map_path: Optional[PathLike] = None) -> Path:
    """The map of a track file: `map_path` itself if it is a file, `<map_path>/<scenario>.osm`
    if it is a folder, else the release layout `<root>/maps/<scenario>.osm` for a file in
    `<root>/recorded_trackfiles/<scenario>/`."""
    csv_path = Path(csv_path)
    scenario = scenario_of(csv_path)
    if map_path is not None:
        m = Path(map_path)
        return m / f"{scenario}.osm" if m.is_dir() else m
    return csv_path.resolve().parent.parent.parent / "maps" / f"{scenario}.osm"


def _val_count(n: int, val_fraction: float) -> int:
    if val_fraction <= 0 or n == 0:
        return 0
    if val_fraction >= 1:
        return n
    if n == 1:
        return 0
    return int(np.clip(round(val_fraction * n), 1, n - 1))


def split_files(
    files: Iterable[PathLike], val_fraction: float = 0.2, seed: int = 0
) -> tuple[list[Path], list[Path]]:
    """Splits recording files into (train, val), both sorted. Files are grouped by their
    folder (the scenario); in each group a permutation of the sorted files seeded by `seed`
    and the scenario name picks round(val_fraction * n) val files, at least one and at
    most n - 1 when the group has >= 2 files (0 < val_fraction < 1). Deterministic."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    groups: dict[Path, list[Path]] = {}
    for f in sorted({Path(f) for f in files}):
        groups.setdefault(f.parent, []).append(f)
    train: list[Path] = []
    val: list[Path] = []
    for folder, members in groups.items():
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(folder.name.encode())])
        perm = rng.permutation(len(members))
        n_val = _val_count(len(members), val_fraction)
        chosen = set(perm[:n_val].tolist())
        for i, f in enumerate(members):
            (val if i in chosen else train).append(f)
    return sorted(train), sorted(val)


def _cases(
    tracks: Tracks,
    lanes: Sequence[Lane],
    *,
    csv_path: Path,
    scenario: str,
    num_observed: int,
    num_future: int,
    stride: int,
) -> Iterator[Scene]:
    """Cuts one recording into validated scenes."""
    T = num_observed + num_future
    frames = tracks.frame
    timestamps = np.arange(T, dtype=np.float64) * FRAME_SECONDS
    f_first, f_last = int(frames[0]), int(frames[-1])
    # Window starts f_first + k * stride whose last observed frame has rows (the others have
    # nobody to predict), found from the frames present: a gap in the frame numbers costs
    # nothing, however large.
    starts = np.unique(frames) - (num_observed - 1)
    starts = starts[(starts >= f_first) & ((starts - f_first) % stride == 0) & (starts <= f_last - T + 1)]
    for f0 in starts.tolist():
        lo, hi = np.searchsorted(frames, [f0, f0 + T])
        fr = frames[lo:hi]
        tid = tracks.track_id[lo:hi]
        last = np.flatnonzero(fr == f0 + num_observed - 1)
        agents = tid[last]  # sorted: rows are sorted by (frame, track)
        a = np.searchsorted(agents, tid)
        keep = (a < len(agents)) & (agents[np.minimum(a, len(agents) - 1)] == tid)
        a, t = a[keep], (fr - f0)[keep]
        A = len(agents)
        positions = np.full((A, T, 2), np.nan)
        headings = np.full((A, T), np.nan)
        valid = np.zeros((A, T), dtype=bool)
        positions[a, t] = tracks.xy[lo:hi][keep]
        headings[a, t] = tracks.psi[lo:hi][keep]
        valid[a, t] = True
        scored = valid[:, num_observed:].all(axis=1)

        focal = None
        if scored.any():
            now = positions[:, num_observed - 1]  # (A, 2), all valid
            dist = np.linalg.norm(now - now.mean(axis=0), axis=1)
            candidates = scored & valid[:, :num_observed].all(axis=1)
            if not candidates.any():
                candidates = scored
            focal = int(np.argmin(np.where(candidates, dist, np.inf)))

        yield Scene(
            scenario_id=f"{scenario}/{csv_path.stem}/{f0}",
            agent_ids=agents.astype(str),
            agent_types=tracks.agent_type[lo:hi][last].astype(str),
            positions=positions,
            valid=valid,
            num_observed=num_observed,
            timestamps=timestamps.copy(),
            lanes=list(lanes),
            scored=scored,
            focal=focal,
            headings=headings,
            source=str(csv_path),
            city=scenario,
        ).validate()


def load_file(
    csv_path: PathLike,
    *,
    map_path: Optional[PathLike] = None,
    num_observed: int = 10,
    num_future: int = 30,
    stride: int = 10,
    agent_types: Optional[Sequence[str]] = ("car",),
    centerlines: str = "auto",
) -> Iterator[Scene]:
    """The cases of one track file. The file and its map are read before the first scene
    is yielded, so a bad file raises DataError on the first `next()`. `centerlines`: see
    `lanelet2_osm.parse_lanelets` ("auto": lanelet2's where it is installed)."""
    csv_path = Path(csv_path)
    tracks = read_tracks(csv_path)
    if agent_types is not None:
        sel = np.isin(tracks.agent_type, np.asarray(list(agent_types), dtype=str))
        tracks = Tracks(*(getattr(tracks, f.name)[sel] for f in dataclasses.fields(Tracks)))
    m = find_map(csv_path, map_path)
    if not m.is_file():
        raise DataError(csv_path, f"map not found: {m} (pass map_path=...)")
    lanes = load_lanes(m, centerlines=centerlines)
    if len(tracks.frame) == 0:
        return
    yield from _cases(
        tracks, lanes, csv_path=csv_path, scenario=scenario_of(csv_path),
        num_observed=num_observed, num_future=num_future, stride=stride,
    )


def load(
    path: PathLike,
    *,
    map_path: Optional[PathLike] = None,
    num_observed: int = 10,
    num_future: int = 30,
    stride: int = 10,
    agent_types: Optional[Sequence[str]] = ("car",),
    split: Optional[str] = None,
    val_fraction: float = 0.2,
    seed: int = 0,
    centerlines: str = "auto",
) -> Iterator[Scene]:
    """Scenes from a track CSV or a folder of them (`vehicle_tracks_*.csv`, searched
    recursively, sorted). `map_path`: the map file or a folder of `<scenario>.osm`; by
    default the release layout. `agent_types=None` keeps every type. `centerlines`: the
    lanes' source ("auto": lanelet2's centerlines where lanelet2 is installed, else
    "bounds", the mean of the boundaries; `lanelet2_osm.parse_lanelets`). `split` None, "train"
    or "val" keeps only that part of `split_files` (computed over the track files of each
    file's folder, so the same file lands in the same part however it is loaded).

    Arguments and the path are checked at the call; files are read lazily. A single bad
    file raises DataError (at the first `next()`); in a folder each bad file is reported
    with a warning naming it and the problem, skipped, and the failures are counted at the
    end. All scenes of a map share its `Lane` objects, whose arrays are read-only."""
    if num_observed < 1 or num_future < 0 or stride < 1:
        raise ValueError(
            f"need num_observed >= 1, num_future >= 0, stride >= 1; got "
            f"{num_observed}, {num_future}, {stride}"
        )
    if split not in (None, "train", "val"):
        raise ValueError(f"split must be None, 'train' or 'val', got {split!r}")
    path = Path(path)
    if centerlines not in ("auto", "lanelet2", "bounds"):
        raise ValueError(f"centerlines must be 'auto', 'lanelet2' or 'bounds', got {centerlines!r}")
    opts = dict(map_path=map_path, num_observed=num_observed, num_future=num_future,
                stride=stride, agent_types=agent_types, centerlines=centerlines)

    if path.is_dir():
        files = sorted(path.rglob(TRACK_GLOB))
        if not files:
            raise DataError(path, f"no {TRACK_GLOB} files in this folder")
    elif path.is_file():
        files = [path]
    else:
        raise DataError(path, "no such file or folder")

    if split is not None:
        # The split is made among all recordings of each file's folder.
        universe = set(files) | {g for f in files for g in f.parent.glob(TRACK_GLOB)}
        train, val = split_files(universe, val_fraction, seed)
        chosen = set(train if split == "train" else val)
        files = [f for f in files if f in chosen]

    if path.is_file():
        return load_file(path, **opts) if files else iter(())  # else: not in the split
    return _load_folder(path, files, opts)


def _load_folder(path: Path, files: list[Path], opts: dict) -> Iterator[Scene]:
    """Scenes of several files; a failing file is reported and skipped."""
    # A local name: an unfinished generator closed at interpreter exit may outlive globals.
    data_error = DataError
    failed = 0
    for f in files:
        try:
            yield from load_file(f, **opts)
        except data_error as e:
            failed += 1
            warnings.warn(f"skipped {f}: {e.problem if e.path == str(f) else e}", stacklevel=2)
    if failed:
        warnings.warn(f"{path}: {failed} of {len(files)} track files failed and were skipped",
                      stacklevel=2)
