"""Scene -> the official 128-wide agent and lane vectors (`VectorizedScene`).

Column layout (every other column is 0), as the official ADAPT code builds it:

Agent vector, one per pair of consecutive *valid observed* points of an agent:
  0, 1 previous x, y   2, 3 x, y   4 timestamp of the end point (s from scene start)
  5 is AV   6 is focal   7 is other (neither AV nor focal)
  8 polyline index (the agent's position in the output order)
  9 index of the end point among the agent's observed points (1 for the first vector)
Lane vector, one per pair of consecutive centerline points, counted from the end:
  -1, -2 previous x, y   -3, -4 x, y   -5 = 1   -6 point index (1 for the first vector)
  -7 polyline index (number of agents + the lane's position)   -8 traffic control
  -9 turn   -10 intersection   -17, -18 x, y of the point before the previous one
  (for the first vector, 2 * previous - current).

Shapes: A' kept agents, Va = num_observed - 1 vector slots per agent, L kept lanes,
Vl = 9 vector slots per lane, T_f future steps, F = 128.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree  # scipy comes with jax

from adapt_jax.batch import NARROW_WIDTHS, OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS, VECTOR_WIDTH
from adapt_jax.data.scene import MAX_LANE_POINTS, DataError, Scene

LANE_VECTORS = MAX_LANE_POINTS - 1  # Vl: vector slots per lane segment

# Agent columns.
A_PRE_X, A_PRE_Y, A_X, A_Y, A_TIME, A_IS_AV, A_IS_FOCAL, A_IS_OTHER, A_POLYLINE, A_POINT = range(10)
# Lane columns (negative: counted from the end of the 128).
L_PRE_X, L_PRE_Y, L_X, L_Y, L_ONE, L_POINT, L_POLYLINE = -1, -2, -3, -4, -5, -6, -7
L_TRAFFIC, L_TURN, L_INTERSECTION, L_PREPRE_X, L_PREPRE_Y = -8, -9, -10, -17, -18

HEADING_WINDOW = 6  # last observed points of the focal agent used for its heading
HEADING_INTERVAL = 2  # displacement p[j + 2] - p[j] inside that window
_METRICS = {"l1": 1, "linf": np.inf}  # lane filter distance -> Minkowski p


@dataclasses.dataclass
class VectorizedScene:
    """One scene in the official vector layout, unpadded (numpy)."""

    scenario_id: str
    agent_vectors: np.ndarray  # (A', Va, 128) float32, or (A', Va, 10) when `narrow`
    agent_vector_mask: np.ndarray  # (A', Va) bool
    lane_vectors: np.ndarray  # (L, Vl, 128) float32, or (L, Vl, 18) when `narrow`
    lane_vector_mask: np.ndarray  # (L, Vl) bool
    meta: np.ndarray  # (A', 5) float32: heading, x, y, pre_x, pre_y of the last vector
    targets: np.ndarray  # (A', T_f, 2) float32, in the frame; 0 where not valid
    target_valid: np.ndarray  # (A', T_f) bool
    scored: np.ndarray  # (A',) bool
    agent_index: np.ndarray  # (A',) int64: index of each kept agent in the scene
    lane_index: np.ndarray  # (L,) int64: index of each kept lane in scene.lanes
    agent_ids: np.ndarray  # (A',) str
    origin: np.ndarray  # (2,) float64: world position of the frame origin
    rotation: float  # angle a (rad) of the frame: frame = R(a) (world - origin)
    has_focal: bool  # agent 0 is the focal agent (column 6 set)
    source: str = ""

    @property
    def num_agents(self) -> int:
        return int(self.agent_vectors.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_vectors.shape[0])

    @property
    def name(self) -> str:
        """How messages name this scene."""
        return f"{self.source}:{self.scenario_id}" if self.source else self.scenario_id

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Frame coordinates (..., 2) -> world coordinates (float64)."""
        return to_world(points, self.origin, self.rotation)

    @property
    def narrow(self) -> bool:
        """Whether the vectors carry only the official columns (agents 10, lanes 18)."""
        return (self.agent_vectors.shape[-1], self.lane_vectors.shape[-1]) == NARROW_WIDTHS

    def can_narrow(self) -> bool:
        """Whether every column outside the official ones is 0 (as `vectorize` writes them)."""
        if self.narrow:
            return True
        (a0, a1), (l0, l1) = OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
        a, lane = self.agent_vectors, self.lane_vectors
        return not (a[..., :a0].any() or a[..., a1:].any() or lane[..., :l0].any() or lane[..., l1:].any())

    def narrowed(self) -> "VectorizedScene":
        """This scene with only the official vector columns (an eighth of the bytes; the same
        scene for a model with input_columns="official"). Itself if already narrow."""
        if self.narrow:
            return self
        (a0, a1), (l0, l1) = OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
        return dataclasses.replace(self, agent_vectors=np.ascontiguousarray(self.agent_vectors[..., a0:a1]),
                                   lane_vectors=np.ascontiguousarray(self.lane_vectors[..., l0:l1]))

    def widened(self) -> "VectorizedScene":
        """This scene with 128-wide vectors (the other columns 0). Itself if already wide."""
        if not self.narrow:
            return self
        (a0, a1), (l0, l1) = OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
        agent = np.zeros((*self.agent_vectors.shape[:-1], VECTOR_WIDTH), np.float32)
        agent[..., a0:a1] = self.agent_vectors
        lane = np.zeros((*self.lane_vectors.shape[:-1], VECTOR_WIDTH), np.float32)
        lane[..., l0:l1] = self.lane_vectors
        return dataclasses.replace(self, agent_vectors=agent, lane_vectors=lane)


def _rotation_matrix(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def to_frame(points: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """World (..., 2) -> frame: R(a) (p - origin), R(a) (x, y) = (x c - y s, x s + y c)."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return p @ _rotation_matrix(rotation).T


def to_world(points: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """Frame (..., 2) -> world: R(-a) p + origin (the inverse of `to_frame`), float64."""
    p = np.asarray(points, dtype=np.float64)
    return p @ _rotation_matrix(rotation) + np.asarray(origin, dtype=np.float64)


def heading_rotation(points: np.ndarray) -> float:
    """Angle a that turns the mean recent heading of an agent's observed points (n, 2),
    n >= 2, onto +y: a = pi/2 - atan2(dy, dx), (dx, dy) the mean of p[j + 2] - p[j] over
    the last 6 points (p[j + 1] - p[j] when only 2 points exist)."""
    window = points[-HEADING_WINDOW:]
    step = HEADING_INTERVAL if len(window) > HEADING_INTERVAL else 1
    dx, dy = (window[step:] - window[:-step]).mean(axis=0)
    return float(np.pi / 2 - np.arctan2(dy, dx))


def _agent_order(n_obs: np.ndarray, focal: Optional[int], av: Optional[int]) -> np.ndarray:
    """Kept agents (>= 2 observed points): focal first, then the AV, then scene order."""
    keep = n_obs >= 2
    head = [i for i in (focal, av) if i is not None and keep[i]]
    head = list(dict.fromkeys(head))  # the AV may be the focal agent
    rest = [i for i in np.flatnonzero(keep) if i not in head]
    return np.asarray(head + rest, dtype=np.int64)


def lanes_near(
    lane_points: list[np.ndarray], agent_points: np.ndarray, max_distance: float, metric: str = "l1"
) -> np.ndarray:
    """(L,) bool: lanes with any point within `max_distance` of any of the agent points
    (N, 2), in Manhattan distance (metric "l1": |dx| + |dy|) or in the square
    max(|dx|, |dy|) ("linf"). World frame."""
    if metric not in _METRICS:
        raise ValueError(f"lane metric must be one of {sorted(_METRICS)}, got {metric!r}")
    if not lane_points or len(agent_points) == 0:
        return np.zeros(len(lane_points), dtype=bool)
    counts = np.array([len(p) for p in lane_points])
    pts = np.concatenate(lane_points, axis=0)  # (P, 2)
    tree = cKDTree(np.unique(agent_points, axis=0))
    # nearest agent point in L1; inf when none is within the bound
    d, _ = tree.query(pts, k=1, p=_METRICS[metric], distance_upper_bound=max_distance * (1 + 1e-12) + 1e-9)
    near = d <= max_distance  # the bound above only widens the search; this is the test
    lane_of_point = np.repeat(np.arange(len(lane_points)), counts)
    return np.bincount(lane_of_point, weights=near, minlength=len(lane_points)) > 0


def vectorize(
    scene: Scene,
    frame: str = "agent",
    focal: Optional[int] = None,
    max_lane_distance: float = 50.0,
    lane_metric: str = "l1",
    min_vectors: int = 2,
) -> VectorizedScene:
    """Builds the official vectors of `scene`.

    frame="agent": normalized on the focal agent at its last observed point (origin there,
    mean recent heading along +y). frame="scene": translated to the mean position of the
    agents valid at the last observed step, not rotated (a = 0).
    `focal`: index of the agent to treat as focal (default `scene.focal`); the AV column
    still marks `scene.av`, so an AV used as focal gets both columns 5 and 6.
    Lanes: those with a centerline point within `max_lane_distance` of any valid observed
    agent position (any agent, kept or not), in the world frame, Manhattan distance
    (`lane_metric="l1"`) or the axis-aligned square ("linf").
    Scored agents are `scene.scored` plus the focal agent.
    `min_vectors`: agents with fewer vectors are left out. The official preprocessing numbers
    the polylines (column 8, lane column -7) over all agents with at least one vector, and
    its dataset then drops agents with a single vector without renumbering; the default 2
    reproduces that, 1 keeps single-vector agents.
    """
    src = scene.source or scene.scenario_id
    if frame not in ("agent", "scene"):
        raise ValueError(f"frame must be 'agent' or 'scene', got {frame!r}")
    A, T = scene.valid.shape
    T_obs = scene.num_observed
    focal = scene.focal if focal is None else int(focal)
    if focal is not None and not 0 <= focal < A:
        raise DataError(src, f"scene {scene.scenario_id}: focal index {focal} outside 0..{A - 1}")
    if frame == "agent" and focal is None:
        raise DataError(src, f"scene {scene.scenario_id}: frame='agent' needs a focal agent, the scene has none")

    obs_valid = np.asarray(scene.valid[:, :T_obs], dtype=bool)  # (A, T_obs)
    n_obs = obs_valid.sum(axis=1)
    if focal is not None and n_obs[focal] < 2:
        raise DataError(
            src, f"scene {scene.scenario_id}: focal agent {scene.agent_ids[focal]} has {n_obs[focal]} observed point(s), needs 2"
        )
    if not (n_obs >= 2).any():
        raise DataError(src, f"scene {scene.scenario_id}: no agent has 2 or more observed points")
    if focal is not None and n_obs[focal] < min_vectors + 1:
        raise DataError(src, f"scene {scene.scenario_id}: focal agent {scene.agent_ids[focal]} has "
                             f"{n_obs[focal] - 1} vector(s), needs {min_vectors}")
    order = _agent_order(n_obs, focal, scene.av)  # agents with >= 1 vector, polyline order
    num_polylines = len(order)
    polyline = np.arange(num_polylines)
    enough = n_obs[order] >= min_vectors + 1
    if not enough.any():
        raise DataError(src, f"scene {scene.scenario_id}: no agent has {min_vectors} or more vectors")
    order, polyline = order[enough], polyline[enough]  # (A',)
    A_, Va = len(order), T_obs - 1

    world = np.where(scene.valid[..., None], scene.positions, 0.0).astype(np.float64)  # (A, T, 2)
    if frame == "agent":
        fp = world[focal, :T_obs][obs_valid[focal]]  # (n, 2) focal's observed points
        origin, rotation = fp[-1].copy(), heading_rotation(fp)
    else:
        last = scene.valid[:, T_obs - 1]
        if last.any():
            origin = world[last, T_obs - 1].mean(axis=0)
        else:  # nobody at the last observed step: the kept agents' last observed points
            last_idx = T_obs - 1 - np.argmax(obs_valid[order, ::-1], axis=1)
            origin = world[order, last_idx].mean(axis=0)
        rotation = 0.0
    local = to_frame(world[order], origin, rotation)  # (A', T, 2)

    # Agent vectors: gather each agent's valid observed points to the front, in time order.
    ov = obs_valid[order]  # (A', T_obs)
    step_of = np.argsort(~ov, axis=1, kind="stable")  # (A', T_obs) valid steps first
    pts = np.take_along_axis(local[:, :T_obs], step_of[..., None], axis=1)  # (A', T_obs, 2)
    n = n_obs[order]  # (A',)
    vmask = np.arange(1, T_obs)[None, :] < n[:, None]  # (A', Va): vector k ends at point k+1
    av = np.zeros(A_, dtype=bool) if scene.av is None else order == scene.av
    is_focal = np.zeros(A_, dtype=bool) if focal is None else order == focal
    vec = np.zeros((A_, Va, VECTOR_WIDTH), dtype=np.float64)
    vec[..., A_PRE_X : A_PRE_Y + 1] = pts[:, :-1]
    vec[..., A_X : A_Y + 1] = pts[:, 1:]
    vec[..., A_TIME] = np.asarray(scene.timestamps, dtype=np.float64)[step_of[:, 1:]]
    vec[..., A_IS_AV] = av[:, None]
    vec[..., A_IS_FOCAL] = is_focal[:, None]
    vec[..., A_IS_OTHER] = (~av & ~is_focal)[:, None]
    vec[..., A_POLYLINE] = polyline[:, None]
    vec[..., A_POINT] = np.arange(1, T_obs)[None, :]
    vec[~vmask] = 0.0

    last_k = n - 2  # (A',) index of each agent's last vector
    end, pre = pts[np.arange(A_), last_k + 1], pts[np.arange(A_), last_k]  # (A', 2)
    heading = np.arctan2(end[:, 1] - pre[:, 1], end[:, 0] - pre[:, 0])
    meta = np.concatenate([heading[:, None], end, pre], axis=1)  # (A', 5)

    fut_valid = np.asarray(scene.valid[order, T_obs:], dtype=bool)  # (A', T_f)
    targets = np.where(fut_valid[..., None], local[:, T_obs:], 0.0)

    # Lanes near any valid observed agent position (world frame, all agents).
    centerlines = [np.asarray(l.centerline, dtype=np.float64) for l in scene.lanes]
    near = lanes_near(centerlines, world[:, :T_obs][obs_valid], max_lane_distance, lane_metric)
    lane_index = np.flatnonzero(near).astype(np.int64)
    lane_vec, lane_mask = _lane_vectors(scene, lane_index, origin, rotation, first_polyline=num_polylines)

    scored = np.asarray(scene.scored, dtype=bool)[order] | is_focal
    return VectorizedScene(
        scenario_id=str(scene.scenario_id),
        agent_vectors=vec.astype(np.float32),
        agent_vector_mask=vmask,
        lane_vectors=lane_vec.astype(np.float32),
        lane_vector_mask=lane_mask,
        meta=meta.astype(np.float32),
        targets=targets.astype(np.float32),
        target_valid=fut_valid,
        scored=scored,
        agent_index=order,
        lane_index=lane_index,
        agent_ids=np.asarray(scene.agent_ids)[order].astype(str),
        origin=np.asarray(origin, dtype=np.float64),
        rotation=float(rotation),
        has_focal=focal is not None,
        source=str(scene.source),
    )


def _lane_vectors(
    scene: Scene, lane_index: np.ndarray, origin: np.ndarray, rotation: float, first_polyline: int
) -> tuple[np.ndarray, np.ndarray]:
    """(L, Vl, 128) float64 vectors and (L, Vl) mask of the lanes `lane_index`."""
    L, P = len(lane_index), MAX_LANE_POINTS
    vec = np.zeros((L, LANE_VECTORS, VECTOR_WIDTH), dtype=np.float64)
    if L == 0:
        return vec, np.zeros((0, LANE_VECTORS), dtype=bool)
    lanes = [scene.lanes[i] for i in lane_index]
    counts = np.array([len(l.centerline) for l in lanes])  # (L,)
    pts = np.zeros((L, P, 2), dtype=np.float64)
    for j, lane in enumerate(lanes):
        pts[j, : counts[j]] = lane.centerline
    pts = to_frame(pts, origin, rotation)  # (L, P, 2)
    pre, cur = pts[:, :-1], pts[:, 1:]  # (L, Vl, 2)
    prepre = np.concatenate([2 * pts[:, :1] - pts[:, 1:2], pts[:, :-2]], axis=1)  # (L, Vl, 2)
    mask = np.arange(1, P)[None, :] < counts[:, None]  # (L, Vl)
    attr = np.array([[l.has_traffic_control, l.turn_direction, l.is_intersection] for l in lanes], dtype=np.float64)

    vec[..., L_PRE_X], vec[..., L_PRE_Y] = pre[..., 0], pre[..., 1]
    vec[..., L_X], vec[..., L_Y] = cur[..., 0], cur[..., 1]
    vec[..., L_ONE] = 1.0
    vec[..., L_POINT] = np.arange(1, P)[None, :]
    vec[..., L_POLYLINE] = (first_polyline + np.arange(L))[:, None]
    vec[..., L_TRAFFIC] = attr[:, 0:1]
    vec[..., L_TURN] = attr[:, 1:2]
    vec[..., L_INTERSECTION] = attr[:, 2:3]
    vec[..., L_PREPRE_X], vec[..., L_PREPRE_Y] = prepre[..., 0], prepre[..., 1]
    vec[~mask] = 0.0
    return vec, mask

