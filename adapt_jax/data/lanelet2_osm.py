"""Lanelet2 maps in OSM XML (the INTERACTION dataset's format).

Nodes carry lat/lon. The INTERACTION tools put them into the metric frame of the track
files with a UTM projection (WGS84 ellipsoid, zone from the origin's longitude, northern
hemisphere for an origin at lat >= 0) and subtract the projected origin; the dataset's
origin is lat 0, lon 0 (zone 31). `project_latlon` does the same with pyproj.

A lanelet is a `relation` tagged `type=lanelet` with a `left` and a `right` member way.
The XML is parsed and checked here. Centerlines are lanelet2's own where the lanelet2
package is installed (`centerline_source()`), with points added 1 m apart; without it,
the mean of the two boundaries after orienting the right boundary like the left one and
resampling both to the same number of points by normalized arc length (within ~1-2 m of
lanelet2's on tight curves). The ways are often stored against the driving direction, so
the lanelet (both bounds and the centerline) is reversed where needed to put the left
boundary on the left of the direction of travel. Each centerline is then cut into `Lane`
segments of at most 10 points.

Lane attributes: these maps have no turn or intersection tags, so `turn_direction` is
TURN_NONE and `is_intersection` UNKNOWN unless a lanelet tag `turn_direction` /
`is_intersection` says otherwise (none do in the INTERACTION release). `has_traffic_control`
is TRAFFIC_CONTROL_YES for a lanelet that must stop or yield by a regulatory element
(a `yield` member of an `all_way_stop` / `right_of_way` element, or a lanelet referring
to a `traffic_light` / `traffic_sign` / `all_way_stop` element), otherwise UNKNOWN.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Union

import numpy as np

from adapt_jax.data.scene import (
    MAX_COORDINATE,
    INTERSECTION_NO,
    INTERSECTION_YES,
    TRAFFIC_CONTROL_YES,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    UNKNOWN,
    DataError,
    Lane,
    split_polyline,
)

PathLike = Union[str, Path]

DEFAULT_ORIGIN = (0.0, 0.0)  # (lat, lon) of the INTERACTION maps' metric frame
DEFAULT_SPACING = 1.0  # metres between centerline points (at most)
MAX_LANELET_LENGTH = 1e5  # metres; a longer lanelet comes from corrupt node coordinates

# Regulatory element subtypes that control the lanelets they name as `yield` / refer to.
_CONTROL_SUBTYPES = {"traffic_light", "traffic_sign", "all_way_stop", "right_of_way", "stop_line"}


@dataclasses.dataclass(frozen=True)
class Lanelet:
    """One lanelet in metric coordinates (before cutting into 10-point lanes)."""

    lanelet_id: str
    left: np.ndarray  # (Pl, 2) left boundary, in the lanelet's direction
    right: np.ndarray  # (Pr, 2) right boundary, oriented like `left`
    centerline: np.ndarray  # (Pc, 2)
    tags: dict
    has_traffic_control: int = UNKNOWN


def utm_zone(lon: float) -> int:
    """Standard UTM zone number (1..60) for a longitude in degrees."""
    return int(math.floor((lon + 180.0) / 6.0)) % 60 + 1


def project_latlon(
    lat: np.ndarray, lon: np.ndarray, origin: tuple[float, float] = DEFAULT_ORIGIN
) -> np.ndarray:
    """(N,) lat, (N,) lon in degrees -> (N, 2) metres: UTM (WGS84) in the origin's zone,
    minus the projected origin."""
    try:
        import pyproj
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading lanelet2 OSM maps needs pyproj: pip install 'adapt-jax[data]'"
        ) from e
    lat0, lon0 = float(origin[0]), float(origin[1])
    epsg = (32600 if lat0 >= 0 else 32700) + utm_zone(lon0)  # WGS84 / UTM zone N or S
    tf = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    x, y = tf.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
    x0, y0 = tf.transform(lon0, lat0)
    return np.stack([np.asarray(x) - x0, np.asarray(y) - y0], axis=-1)


def _dedupe(points: np.ndarray) -> np.ndarray:
    """Drops consecutive repeated points of a (P, 2) polyline."""
    if len(points) < 2:
        return points
    keep = np.ones(len(points), bool)
    keep[1:] = np.any(np.diff(points, axis=0) != 0, axis=1)
    return points[keep]


def _arc_length(points: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P,) cumulative length from the first point."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def _resample(points: np.ndarray, n: int) -> np.ndarray:
    """(P, 2) polyline -> (n, 2) points equally spaced in normalized arc length."""
    s = _arc_length(points)
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])], axis=-1)


def centerline_from_bounds(
    left: np.ndarray, right: np.ndarray, spacing: float = DEFAULT_SPACING
) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the two boundaries. Returns (centerline (N, 2), right boundary oriented
    like `left`). N = max(points of either bound, length / spacing + 1)."""
    # Orient the right bound like the left one: reverse it if its ends match better so.
    same = np.linalg.norm(left[0] - right[0]) + np.linalg.norm(left[-1] - right[-1])
    flip = np.linalg.norm(left[0] - right[-1]) + np.linalg.norm(left[-1] - right[0])
    if flip < same:
        right = right[::-1]
    length = 0.5 * (_arc_length(left)[-1] + _arc_length(right)[-1])
    n = max(len(left), len(right), int(math.ceil(length / spacing)) + 1, 2)
    return 0.5 * (_resample(left, n) + _resample(right, n)), right


def _left_is_left(left: np.ndarray, right: np.ndarray, center: np.ndarray) -> bool:
    """Whether `left` lies left of the direction of `center` (bounds oriented alike)."""
    n = len(center)
    across = _resample(left, n) - _resample(right, n)  # (n, 2) right -> left
    d = np.gradient(center, axis=0)  # (n, 2) local direction
    return float(np.sum(d[:, 0] * across[:, 1] - d[:, 1] * across[:, 0])) >= 0.0


def _tags(elem: ET.Element) -> dict:
    return {t.get("k"): t.get("v") for t in elem.findall("tag")}


def _tag_value(tags: dict, key: str, mapping: dict, default: int) -> int:
    v = tags.get(key)
    return mapping.get(v.strip().lower(), default) if v is not None else default


def centerline_source() -> str:
    """"lanelet2" where the lanelet2 package is installed (`pip install 'adapt-jax[lanelet2]'`):
    centerlines are lanelet2's own; else "bounds" (the mean of the resampled boundaries,
    within about 1-2 m of lanelet2's on curved lanelets)."""
    try:
        import lanelet2  # noqa: F401
        from lanelet2.io import Origin  # noqa: F401
        from lanelet2.projection import UtmProjector  # noqa: F401
    except ImportError:
        return "bounds"
    return "lanelet2"


def lanelet2_centerlines(path: PathLike, origin: tuple[float, float] = DEFAULT_ORIGIN) -> dict[str, np.ndarray]:
    """{lanelet id: (P, 2) centerline} as lanelet2 computes it, in the same metric frame
    (lanelet2's UTM projector from `origin`). Needs the lanelet2 package."""
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    loaded = lanelet2.io.loadRobust(str(path), UtmProjector(Origin(float(origin[0]), float(origin[1]))))
    lmap = loaded[0] if isinstance(loaded, tuple) else loaded
    return {str(ll.id): np.array([[p.x, p.y] for p in ll.centerline], np.float64) for ll in lmap.laneletLayer}


def _densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """(P, 2) polyline -> the same polyline with points at most `spacing` apart: every
    vertex kept, each edge cut into equal pieces."""
    points = _dedupe(points)
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(int(math.ceil(np.linalg.norm(b - a) / spacing)), 1)
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def parse_lanelets(
    path: PathLike, origin: tuple[float, float] = DEFAULT_ORIGIN, spacing: float = DEFAULT_SPACING,
    centerlines: str = "auto",
) -> list[Lanelet]:
    """Parses every lanelet of an OSM map (not cached). Raises DataError(path, ...) for
    malformed XML, bad lat/lon, or references to missing nodes/ways. `centerlines`:
    "lanelet2" (lanelet2's own, points at most `spacing` apart), "bounds" (`centerline_from_bounds`)
    or "auto" (`centerline_source()`)."""
    path = Path(path)
    if centerlines == "auto":
        centerlines = centerline_source()
    if centerlines not in ("lanelet2", "bounds"):
        raise ValueError(f"centerlines must be 'auto', 'lanelet2' or 'bounds', got {centerlines!r}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise DataError(path, f"malformed XML: {e}") from None
    except OSError as e:
        raise DataError(path, f"cannot read map: {e.strerror or e}") from None
    if root.tag != "osm":
        raise DataError(path, f"root element is <{root.tag}>, expected <osm>")

    # Nodes: id -> row of the lat/lon arrays.
    node_row: dict[str, int] = {}
    lat, lon = [], []
    for node in root.iter("node"):
        nid = node.get("id")
        try:
            la, lo = float(node.get("lat")), float(node.get("lon"))
        except (TypeError, ValueError):
            raise DataError(
                path, f"node {nid} has non-numeric lat/lon {node.get('lat')!r}/{node.get('lon')!r}"
            ) from None
        if not (math.isfinite(la) and math.isfinite(lo)):
            raise DataError(path, f"node {nid} has non-finite lat/lon {la}/{lo}")
        if not (-90.0 <= la <= 90.0 and -180.0 <= lo <= 180.0):
            raise DataError(path, f"node {nid} has lat/lon {la}/{lo} outside -90..90 / -180..180")
        node_row[nid] = len(lat)
        lat.append(la)
        lon.append(lo)
    xy = project_latlon(np.array(lat), np.array(lon), origin) if lat else np.zeros((0, 2))
    bad = ~np.all(np.abs(xy) <= MAX_COORDINATE, axis=1)  # inf/NaN where the projection fails
    if bad.any():
        nid = list(node_row)[int(np.argmax(bad))]
        raise DataError(path, f"node {nid} (lat/lon {lat[node_row[nid]]}/{lon[node_row[nid]]}) projects to "
                              f"{xy[node_row[nid]].tolist()} m, not within +-{MAX_COORDINATE:g} m of the origin")

    # Ways: id -> (P, 2) polyline.
    ways: dict[str, np.ndarray] = {}
    for way in root.iter("way"):
        wid = way.get("id")
        rows = []
        for nd in way.findall("nd"):
            ref = nd.get("ref")
            if ref not in node_row:
                raise DataError(path, f"way {wid} references missing node {ref}")
            rows.append(node_row[ref])
        ways[wid] = xy[np.array(rows, dtype=np.int64)] if rows else np.zeros((0, 2))

    relations = list(root.iter("relation"))
    rel_tags = {r.get("id"): _tags(r) for r in relations}
    for rel in relations:
        for m in rel.findall("member"):
            if m.get("type") == "way" and m.get("ref") not in ways:
                raise DataError(path, f"relation {rel.get('id')} references missing way {m.get('ref')}")

    # Lanelets that a regulatory element makes stop or yield.
    controlled: set[str] = set()
    for rel in relations:
        tags = rel_tags[rel.get("id")]
        if tags.get("type") != "regulatory_element" or tags.get("subtype") not in _CONTROL_SUBTYPES:
            continue
        for m in rel.findall("member"):
            if m.get("type") == "relation" and m.get("role") == "yield":
                controlled.add(m.get("ref"))

    official: dict[str, np.ndarray] = {}
    if centerlines == "lanelet2":
        official = lanelet2_centerlines(path, origin)
    lanelets: list[Lanelet] = []
    skipped = []
    for rel in relations:
        rid = rel.get("id")
        tags = rel_tags[rid]
        if tags.get("type") != "lanelet":
            continue
        bounds: dict[str, str] = {}
        control = TRAFFIC_CONTROL_YES if rid in controlled else UNKNOWN
        for m in rel.findall("member"):
            role = m.get("role")
            if m.get("type") == "way" and role in ("left", "right"):
                if role in bounds:
                    raise DataError(path, f"lanelet {rid} has two '{role}' boundaries")
                bounds[role] = m.get("ref")
            elif m.get("type") == "relation" and role == "regulatory_element":
                reg = rel_tags.get(m.get("ref"), {})
                if reg.get("subtype") in ("traffic_light", "traffic_sign", "all_way_stop"):
                    control = TRAFFIC_CONTROL_YES
        for role in ("left", "right"):
            if role not in bounds:
                raise DataError(path, f"lanelet {rid} has no '{role}' boundary way")
        left, right = _dedupe(ways[bounds["left"]]), _dedupe(ways[bounds["right"]])
        if len(left) < 2 or len(right) < 2:
            skipped.append(rid)  # a boundary of one point: no direction, no centerline
            continue
        length = max(_arc_length(left)[-1], _arc_length(right)[-1])
        if length > MAX_LANELET_LENGTH:
            raise DataError(path, f"lanelet {rid} is {length:.3g} m long (more than {MAX_LANELET_LENGTH:g} m): "
                                  f"its nodes' lat/lon are wrong")
        center, right = centerline_from_bounds(left, right, spacing)
        if not _left_is_left(left, right, center):
            # The ways are stored against the driving direction: the lanelet runs the
            # way that puts its left boundary on the left, as lanelet2 reads it.
            left, right, center = left[::-1], right[::-1], center[::-1]
        if rid in official and len(_dedupe(official[rid])) >= 2:
            c2 = official[rid]  # lanelet2's centerline, run in the direction found above
            if (np.linalg.norm(c2[0] - center[-1]) + np.linalg.norm(c2[-1] - center[0])
                    < np.linalg.norm(c2[0] - center[0]) + np.linalg.norm(c2[-1] - center[-1])):
                c2 = c2[::-1]
            center = _densify(c2, spacing)
        tc = _tag_value(tags, "has_traffic_control", {"yes": TRAFFIC_CONTROL_YES, "no": -1}, control)
        lanelets.append(
            Lanelet(
                lanelet_id=rid,
                left=left,
                right=right,
                centerline=center,
                tags=tags,
                has_traffic_control=tc,
            )
        )
    if skipped:
        warnings.warn(f"{path}: skipped {len(skipped)} lanelet(s) with a degenerate boundary: {skipped}")
    return lanelets


def lanes_from_lanelets(lanelets: list[Lanelet]) -> list[Lane]:
    """Cuts each lanelet's centerline into segments of at most 10 points. Lane ids are
    `<lanelet id>_<segment index>`."""
    lanes = []
    for ll in lanelets:
        turn = _tag_value(ll.tags, "turn_direction", {"left": TURN_LEFT, "right": TURN_RIGHT}, TURN_NONE)
        inter = _tag_value(
            ll.tags, "is_intersection", {"yes": INTERSECTION_YES, "no": INTERSECTION_NO}, UNKNOWN
        )
        for k, seg in enumerate(split_polyline(ll.centerline)):
            seg = np.array(seg, dtype=np.float64)
            seg.setflags(write=False)  # shared by every scene of the map (cached)
            lanes.append(
                Lane(
                    centerline=seg,
                    has_traffic_control=ll.has_traffic_control,
                    turn_direction=turn,
                    is_intersection=inter,
                    lane_id=f"{ll.lanelet_id}_{k}",
                )
            )
    return lanes


@functools.lru_cache(maxsize=32)
def _load_lanes_cached(
    resolved: str, mtime_ns: int, size: int, origin: tuple[float, float], spacing: float, centerlines: str
) -> tuple[Lane, ...]:
    return tuple(lanes_from_lanelets(parse_lanelets(resolved, origin, spacing, centerlines)))


def load_lanes(
    path: PathLike, origin: tuple[float, float] = DEFAULT_ORIGIN, spacing: float = DEFAULT_SPACING,
    centerlines: str = "auto",
) -> list[Lane]:
    """All lane segments of a lanelet2 OSM map, metric frame. Parsed once per file
    (cached on the resolved path and its modification time); the returned list is new
    on each call, its `Lane`s and their read-only arrays are shared."""
    p = Path(path)
    try:
        resolved = p.resolve(strict=True)
        st = resolved.stat()
    except OSError as e:
        raise DataError(path, f"cannot read map: {e.strerror or e}") from None
    origin = (float(origin[0]), float(origin[1]))
    source = centerline_source() if centerlines == "auto" else centerlines
    return list(_load_lanes_cached(str(resolved), st.st_mtime_ns, st.st_size, origin, float(spacing), source))
