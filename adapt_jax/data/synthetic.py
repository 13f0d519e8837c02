"""Synthetic traffic scenes: the package's embedded default dataset.

Each scene is a small road layout (four-way intersection, T-junction, roundabout, or a
multi-lane road with an on-ramp merge and an off-ramp), built as a lane graph of dense
centerlines with successor links and randomly rotated / translated / scaled. Vehicles drive
routes through that graph with random route choices at the junctions (so futures are
multi-modal), follow their leader with the Intelligent Driver Model, slow for curves, stop
at stop signs and yield when a conflicting vehicle occupies (or has priority for) the
junction. The simulation runs at 10 Hz, vectorized over all vehicles of a batch of scenes;
only the time loop is Python.

Scene `i` of seed `s` depends only on `(s, i)`: its random numbers come from
`np.random.default_rng([s, i, attempt])` (attempt > 0 only when a draw gave an unusable
scene, e.g. no fully observed vehicle), and the batched simulation is elementwise per
scene, so the same scene comes out whatever batch it was simulated in.

Shapes: S scenes in a batch, V vehicle slots, R route slots, K lanes per route, P route
points, NL lanes per scene (+1 dummy lane with no links and no conflicts).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Iterator, Optional, Sequence

import numpy as np

from adapt_jax.data.scene import (
    INTERSECTION_NO,
    INTERSECTION_YES,
    TRAFFIC_CONTROL_NO,
    TRAFFIC_CONTROL_YES,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    Lane,
    Scene,
    split_polyline,
)

__all__ = ["LAYOUTS", "DT", "load", "generate"]

DT = 0.1  # s, 10 Hz
LAYOUTS = ("four_way", "t_junction", "roundabout", "merge")

_DS = 0.5  # m, route resampling step
_A_LAT = 2.5  # m/s^2, reference lateral acceleration for curve speeds
_B_CURVE = 2.0  # m/s^2, reference deceleration when slowing for a curve
_MAX_DECEL = 9.0  # m/s^2
_NEAR_TIME = 4.0  # s, time-to-entry under which a vehicle counts as approaching
_NEAR_DIST = 12.0  # m, ... or distance to entry
_MAX_ATTEMPTS = 20

# Yield-lane control types (simulation only; the exposed attribute is has_traffic_control).
_CTRL_NONE, _CTRL_STOP, _CTRL_YIELD = 0, 1, 2
# Conflict table entries: a vehicle entering lane c checks vehicles on lane c'.
_CONF_WHOLE, _CONF_TAIL = 1, 2  # anywhere on c' / close to the end of c'


# --------------------------------------------------------------------------- geometry


def _unit(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _right(d: np.ndarray) -> np.ndarray:
    """d rotated by -90 degrees (the right-hand side when heading d)."""
    return np.array([d[1], -d[0]])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _line(p0, p1) -> np.ndarray:
    return np.stack([np.asarray(p0, float), np.asarray(p1, float)])


_BEZ_T = np.linspace(0.0, 1.0, 24)
_BEZ_W = np.stack([(1 - _BEZ_T) ** 3, 3 * (1 - _BEZ_T) ** 2 * _BEZ_T,
                   3 * (1 - _BEZ_T) * _BEZ_T**2, _BEZ_T**3], axis=1)  # (24, 4)


def _curve(p0, h0: float, p3, h3: float) -> np.ndarray:
    """Cubic Bezier (24, 2) from p0 heading h0 to p3 heading h3, with handles sized so a
    circular turn is matched (1/3 of the chord for an S-curve or a straight)."""
    p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
    phi = abs(float(_wrap(h3 - h0)))
    chord = float(np.hypot(*(p3 - p0)))
    f = 1.0 / 3.0 if phi < 1e-3 else (4.0 / 3.0) * math.tan(phi / 4) / (2 * math.sin(phi / 2))
    h = chord * f
    ctrl = np.stack([p0, p0 + h * _unit(h0), p3 - h * _unit(h3), p3])
    return _BEZ_W @ ctrl


def _arc(center, radius: float, a0: float, a1: float) -> np.ndarray:
    """Counter-clockwise arc from angle a0 to a1 (a1 > a0), about 1 m spacing."""
    n = max(3, int(math.ceil(radius * (a1 - a0))) + 1)
    a = np.linspace(a0, a1, n)
    return np.asarray(center, float) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def _length(p: np.ndarray) -> float:
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    """n points equally spaced in arc length along polyline p (P, 2)."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, 0]), np.interp(t, cum, p[:, 1])], axis=1)


# --------------------------------------------------------------------------- lane graphs


@dataclasses.dataclass
class _Layout:
    """A lane graph plus what the simulation needs to know about it."""

    name: str
    lanes: list  # NL dense centerlines (P_l, 2)
    control: list  # NL exposed has_traffic_control
    turn: list  # NL exposed turn_direction
    inter: list  # NL exposed is_intersection
    succ: list  # NL lists of successor lane ids
    routes: list  # lists of lane ids
    route_weight: list  # relative choice weight of each route among those of its source
    sources: dict  # first lane -> (spawn weight, is_approach)
    yield_ctrl: dict  # lane -> _CTRL_*: vehicles entering this lane check conflicts
    conflicts: list  # (yield lane, other lane, _CONF_*)
    v0_range: tuple

    def add(self, pts, control=TRAFFIC_CONTROL_NO, turn=TURN_NONE, inter=INTERSECTION_NO) -> int:
        self.lanes.append(np.asarray(pts, float))
        self.control.append(control)
        self.turn.append(turn)
        self.inter.append(inter)
        self.succ.append([])
        return len(self.lanes) - 1

    def route(self, lanes: Sequence[int], weight: float = 1.0) -> None:
        for a, b in zip(lanes[:-1], lanes[1:]):
            if b not in self.succ[a]:
                self.succ[a].append(b)
        self.routes.append(list(lanes))
        self.route_weight.append(weight)


def _new_layout(name: str, v0_range: tuple) -> _Layout:
    return _Layout(name, [], [], [], [], [], [], [], {}, {}, [], v0_range)


def _turn_of(h0: float, h3: float) -> int:
    phi = float(_wrap(h3 - h0))
    return TURN_LEFT if phi > 0.5 else TURN_RIGHT if phi < -0.5 else TURN_NONE


def _junction(rng: np.random.Generator, name: str, angles: np.ndarray, ctrl: list) -> _Layout:
    """Arms at `angles` (outward directions) around a junction box; one lane each way per
    arm, a connector for every (in-arm, out-arm) pair except U-turns. ctrl[k] is the
    control of in-arm k."""
    lay = _new_layout(name, (7.0, 14.0))
    w = rng.uniform(3.2, 3.8)
    rj = rng.uniform(8.0, 12.0)
    arm = rng.uniform(55.0, 85.0, len(angles))
    d = [_unit(a) for a in angles]
    inbound, outbound = [], []
    for k, dk in enumerate(d):
        off = _right(dk) * (w / 2)
        c = TRAFFIC_CONTROL_YES if ctrl[k] != _CTRL_NONE else TRAFFIC_CONTROL_NO
        inbound.append(lay.add(_line(dk * (rj + arm[k]) - off, dk * rj - off), control=c))
        outbound.append(lay.add(_line(dk * rj + off, dk * (rj + arm[k]) + off)))
    conn, origin = [], []
    for a in range(len(d)):
        for b in range(len(d)):
            if a == b:
                continue
            h0, h3 = float(angles[a] + np.pi), float(angles[b])
            turn = _turn_of(h0, h3)
            c = lay.add(_curve(lay.lanes[inbound[a]][-1], h0, lay.lanes[outbound[b]][0], h3),
                        turn=turn, inter=INTERSECTION_YES)
            lay.route([inbound[a], c, outbound[b]])
            lay.yield_ctrl[c] = ctrl[a]
            conn.append(c)
            origin.append((a, b))
        lay.sources[inbound[a]] = (1.0, True)
    for b in outbound:  # vehicles that already went through
        lay.route([b])
        lay.sources[b] = (0.25, False)
    # Connectors conflict when they merge into the same exit or their paths cross.
    pts = np.stack([lay.lanes[c] for c in conn])  # (C, 24, 2)
    dist = np.hypot(*(pts[:, None, :, None] - pts[None, :, None, :]).transpose(4, 0, 1, 2, 3))
    close = dist.min(axis=(2, 3)) < 0.75 * w
    for i, ci in enumerate(conn):
        for j, cj in enumerate(conn):
            if origin[i][0] != origin[j][0] and (close[i, j] or origin[i][1] == origin[j][1]):
                lay.conflicts.append((ci, cj, _CONF_WHOLE))
    return lay


def _four_way(rng: np.random.Generator) -> _Layout:
    angles = np.arange(4) * (np.pi / 2) + rng.uniform(-0.12, 0.12, 4)
    if rng.random() < 0.5:  # all-way stop
        ctrl = [_CTRL_STOP] * 4
    else:  # two-way stop: one road is minor
        m = int(rng.integers(2))
        ctrl = [_CTRL_STOP if k % 2 == m else _CTRL_NONE for k in range(4)]
    return _junction(rng, "four_way", angles, ctrl)


def _t_junction(rng: np.random.Generator) -> _Layout:
    angles = np.array([0.0, np.pi, -np.pi / 2]) + rng.uniform(-0.12, 0.12, 3)
    minor = _CTRL_STOP if rng.random() < 0.5 else _CTRL_YIELD
    return _junction(rng, "t_junction", angles, [_CTRL_NONE, _CTRL_NONE, minor])


def _roundabout(rng: np.random.Generator) -> _Layout:
    lay = _new_layout("roundabout", (7.0, 13.0))
    n = int(rng.integers(3, 5))
    phi = np.arange(n) * (2 * np.pi / n) + rng.uniform(-0.15, 0.15, n)
    w = rng.uniform(3.3, 3.8)
    rad = rng.uniform(11.0, 18.0)
    ext = rng.uniform(8.0, 12.0)  # approach ends this far outside the ring
    beta = (w / 2 + rng.uniform(2.5, 4.0)) / rad  # entry / exit points at phi +- beta
    arm = rng.uniform(50.0, 80.0, n)
    app, ex, ent, exc, ring_a, ring_b = [], [], [], [], [], []
    for k in range(n):
        dk = _unit(phi[k])
        off = _right(dk) * (w / 2)
        app.append(lay.add(_line(dk * (rad + ext + arm[k]) - off, dk * (rad + ext) - off),
                           control=TRAFFIC_CONTROL_YES))
        ex.append(lay.add(_line(dk * (rad + ext) + off, dk * (rad + ext + arm[k]) + off)))
    for k in range(n):
        a_in, a_out = phi[k] + beta, phi[k] - beta
        ent.append(lay.add(_curve(lay.lanes[app[k]][-1], phi[k] + np.pi,
                                  rad * _unit(a_in), a_in + np.pi / 2),
                           turn=TURN_RIGHT, inter=INTERSECTION_YES))
        exc.append(lay.add(_curve(rad * _unit(a_out), a_out + np.pi / 2,
                                  lay.lanes[ex[k]][0], phi[k]),
                           turn=TURN_RIGHT, inter=INTERSECTION_YES))
        ring_a.append(lay.add(_arc((0, 0), rad, a_out, a_in), inter=INTERSECTION_YES))
    for k in range(n):
        a1 = phi[(k + 1) % n] - beta + (2 * np.pi if k == n - 1 else 0.0)
        ring_b.append(lay.add(_arc((0, 0), rad, phi[k] + beta, a1), inter=INTERSECTION_YES))
    for a in range(n):
        lay.sources[app[a]] = (1.0, True)
        lay.yield_ctrl[ent[a]] = _CTRL_YIELD
        lay.conflicts.append((ent[a], ring_a[a], _CONF_WHOLE))
        lay.conflicts.append((ent[a], ring_b[(a - 1) % n], _CONF_TAIL))
        for step in range(1, n):  # exit `step` arms later; no U-turns
            b = (a + step) % n
            path = [app[a], ent[a], ring_b[a]]
            for m in range(1, step):
                path += [ring_a[(a + m) % n], ring_b[(a + m) % n]]
            lay.route(path + [exc[b], ex[b]])
    for b in ex:
        lay.route([b])
        lay.sources[b] = (0.25, False)
    return lay


def _merge(rng: np.random.Generator) -> _Layout:
    """Two-lane road (+ two lanes the other way) with an on-ramp merging into the right
    lane and, further on, an off-ramp leaving it."""
    lay = _new_layout("merge", (14.0, 24.0))
    w = rng.uniform(3.3, 3.8)
    up, dn = rng.uniform(110.0, 160.0), rng.uniform(150.0, 210.0)
    xd = rng.uniform(50.0, 90.0)  # diverge point
    taper, acc = rng.uniform(20.0, 35.0), rng.uniform(30.0, 70.0)
    y_l, y_r, y_ramp = -w / 2, -1.5 * w, -2.5 * w
    el = lay.add(_line((-up, y_l), (dn, y_l)))
    er1 = lay.add(_line((-up, y_r), (0.0, y_r)))
    er2 = lay.add(_line((0.0, y_r), (xd, y_r)))
    er3 = lay.add(_line((xd, y_r), (dn, y_r)))
    wl = lay.add(_line((dn, w / 2), (-up, w / 2)))
    wr = lay.add(_line((dn, 1.5 * w), (-up, 1.5 * w)))
    a_ramp = rng.uniform(0.15, 0.35)
    x_acc = -taper - acc
    start = np.array([x_acc - 60.0 * math.cos(a_ramp), y_ramp - 60.0 * math.sin(a_ramp)])
    ramp_curve = _curve(start, a_ramp, (x_acc, y_ramp), 0.0)
    ramp = lay.add(np.concatenate([ramp_curve, [[-taper, y_ramp]]]))
    mrg = lay.add(_curve((-taper, y_ramp), 0.0, (0.0, y_r), 0.0))
    off_end = np.array([xd + 40.0, y_ramp - 1.0])
    off = lay.add(_curve((xd, y_r), 0.0, off_end, -0.1))
    a_off = rng.uniform(0.2, 0.4)
    far = off_end + 90.0 * np.array([math.cos(a_off), -math.sin(a_off)])
    off_ramp = lay.add(_curve(off_end, -0.1, far, -a_off))
    p_off = rng.uniform(0.2, 0.5)
    lay.route([er1, er2, er3], 1 - p_off)
    lay.route([er1, er2, off, off_ramp], p_off)
    lay.route([ramp, mrg, er2, er3], 1 - p_off)
    lay.route([ramp, mrg, er2, off, off_ramp], p_off)
    lay.route([er2, er3], 1 - p_off)
    lay.route([er2, off, off_ramp], p_off)
    for lane in (el, wl, wr, er3):
        lay.route([lane])
    lay.sources.update({el: (1.0, False), er1: (1.0, False), ramp: (0.8, True),
                        er2: (0.5, False), wl: (1.0, False), wr: (1.0, False),
                        er3: (0.3, False)})
    lay.yield_ctrl[mrg] = _CTRL_YIELD
    lay.conflicts.append((mrg, er1, _CONF_TAIL))
    return lay


_BUILDERS = {"four_way": _four_way, "t_junction": _t_junction, "roundabout": _roundabout,
             "merge": _merge}


# --------------------------------------------------------------------------- scene specs


@dataclasses.dataclass
class _Spec:
    """One scene, drawn but not yet simulated (world frame)."""

    index: int
    attempt: int
    layout: _Layout
    rng: np.random.Generator
    lane_len: np.ndarray  # (NL,)
    # per route (R routes)
    route_pts: list  # R arrays (P_r, 2), resampled every _DS metres
    route_theta: list  # R arrays (P_r,) unwrapped tangent angle
    route_vlim2: list  # R arrays (P_r,) squared curve speed limit at reference comfort
    route_len: np.ndarray  # (R,)
    offs: np.ndarray  # (R, NL+1) route offset of a lane (or a sibling lane), NaN if none
    ulim: np.ndarray  # (R, NL+1) a vehicle on that lane counts only while its u <= ulim
    yl: np.ndarray  # (R,) yield lane, NL (dummy) if none
    ystart: np.ndarray  # (R,) route offset where the yield lane starts (inf if none)
    yctrl: np.ndarray  # (R,)
    yleft: np.ndarray  # (R,) bool: the yield lane turns left
    jpt: np.ndarray  # (R,) route offset of the junction / decision point (inf if none)
    conflict: np.ndarray  # (NL+1, NL+1) int8
    # per vehicle (V vehicles)
    veh: dict


def _route_geometry(lanes: list, lane_len: np.ndarray, route: list):
    """Resampled points, tangent angle and squared curve-speed limit of one route."""
    pts = np.concatenate([lanes[route[0]]] + [lanes[l][1:] for l in route[1:]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    total = float(lane_len[route].sum())
    cum *= total / cum[-1]  # exact agreement with the lane offsets
    n = int(math.ceil(total / _DS)) + 1
    grid = np.arange(n) * _DS
    rp = np.stack([np.interp(grid, cum, pts[:, 0]), np.interp(grid, cum, pts[:, 1])], axis=1)
    d = np.diff(rp, axis=0)
    ok = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    d = d[np.maximum.accumulate(np.where(ok, np.arange(len(d)), 0))]  # no zero segments
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    theta = np.concatenate([th[:1], 0.5 * (th[1:] + th[:-1]), th[-1:]])  # at points
    # curvature, smoothed over ~4 m
    kappa = np.abs(np.gradient(theta, _DS))
    win = 9
    c = np.concatenate([[0.0], np.cumsum(np.pad(kappa, win // 2, mode="edge"))])
    kappa = (c[win:] - c[:-win]) / win
    vc2 = _A_LAT / np.maximum(kappa, 1e-4)
    # braking ahead of a curve: vlim(s)^2 = min_{m>=s} vc(m)^2 + 2 b (s_m - s)
    q = vc2 + 2 * _B_CURVE * grid
    vlim2 = np.minimum.accumulate(q[::-1])[::-1] - 2 * _B_CURVE * grid
    return rp, theta, np.maximum(vlim2, 4.0), total


def _make_spec(index: int, seed: int, attempt: int, layouts: Sequence[str],
               min_agents: int, max_agents: int) -> _Spec:
    rng = np.random.default_rng([seed, index, attempt])
    name = layouts[int(rng.integers(len(layouts)))]
    lay = _BUILDERS[name](rng)
    # rigid motion plus a small scale, applied to every lane
    th, sc = rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1)
    m = sc * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    shift = rng.uniform(-500.0, 500.0, 2)
    lay.lanes = [p @ m.T + shift for p in lay.lanes]
    nl = len(lay.lanes)
    lane_len = np.array([_length(p) for p in lay.lanes])
    pred = [[] for _ in range(nl)]
    for a, ss in enumerate(lay.succ):
        for b in ss:
            pred[b].append(a)

    R = len(lay.routes)
    geo = [_route_geometry(lay.lanes, lane_len, r) for r in lay.routes]
    offs = np.full((R, nl + 1), np.nan)
    ulim = np.full((R, nl + 1), np.inf)
    yl = np.full(R, nl)
    ystart, jpt = np.full(R, np.inf), np.full(R, np.inf)
    yctrl, yleft = np.zeros(R, np.int64), np.zeros(R, bool)
    for r, route in enumerate(lay.routes):
        starts = np.concatenate([[0.0], np.cumsum(lane_len[route])[:-1]])
        on = set(route)
        for k, lane in enumerate(route):
            offs[r, lane] = starts[k]
            if lane in lay.yield_ctrl and yl[r] == nl:
                yl[r], ystart[r], yctrl[r] = lane, starts[k], lay.yield_ctrl[lane]
                yleft[r] = lay.turn[lane] == TURN_LEFT
            if k > 0 and len(lay.succ[route[k - 1]]) > 1 and not np.isfinite(jpt[r]):
                jpt[r] = starts[k]
        for k, lane in enumerate(route):
            for p in pred[lane]:  # lanes merging into this one: project onto it
                if p not in on and np.isnan(offs[r, p]):
                    offs[r, p] = starts[k] - lane_len[p]
            if k > 0:
                for q in lay.succ[route[k - 1]]:  # lanes branching off: only their start
                    if q not in on and np.isnan(offs[r, q]):
                        offs[r, q], ulim[r, q] = starts[k], 3.0
        jpt[r] = min(jpt[r], ystart[r])
    conflict = np.zeros((nl + 1, nl + 1), np.int8)
    for a, b, t in lay.conflicts:
        conflict[a, b] = t

    # vehicles: queues on the source lanes
    src = list(lay.sources)
    wts = np.array([lay.sources[s][0] for s in src])
    n_target = int(rng.integers(min_agents, max_agents + 1))
    counts = rng.multinomial(n_target, wts / wts.sum())
    routes_from = {s: [r for r, rt in enumerate(lay.routes) if rt[0] == s] for s in src}
    vr, vs = [], []
    for s, cnt in zip(src, counts):
        if cnt == 0:
            continue
        L = lane_len[s]
        lo, hi = (0.2 * L, L - 4.0) if lay.sources[s][1] else (0.05 * L, 0.95 * L)
        pos = rng.uniform(lo, hi) - np.concatenate([[0.0], np.cumsum(rng.uniform(7.0, 25.0, cnt - 1))])
        pos = pos[pos > -40.0]
        cand = routes_from[s]
        p = np.array([lay.route_weight[r] for r in cand])
        vr.append(np.asarray(cand)[rng.choice(len(cand), size=len(pos), p=p / p.sum())])
        vs.append(pos)
    vr, vs = np.concatenate(vr), np.concatenate(vs)
    V = len(vr)
    lo, hi = lay.v0_range
    v0 = rng.uniform(lo, hi, V)
    veh = dict(route=vr, s=vs, v0=v0, amax=rng.uniform(1.0, 2.5, V), b=rng.uniform(1.5, 3.0, V),
               thw=rng.uniform(0.9, 1.8, V), s0=rng.uniform(1.5, 3.0, V),
               length=rng.uniform(4.2, 5.2, V), curve=rng.uniform(0.7, 1.3, V))
    # start speeds: below desired, and consistent with the queue and a stop line ahead
    v = v0 * rng.uniform(0.5, 1.0, V)
    gap_ahead = np.full(V, np.inf)
    first = np.array([lay.routes[r][0] for r in vr])
    for s in np.unique(first):
        idx = np.nonzero(first == s)[0]
        idx = idx[np.argsort(-vs[idx])]
        gap_ahead[idx[1:]] = vs[idx[:-1]] - vs[idx[1:]]
    v = np.minimum(v, np.maximum(gap_ahead - veh["length"] - veh["s0"], 0.0) / veh["thw"])
    d_line = ystart[vr] - vs - veh["length"] / 2 - veh["s0"]
    stop = yctrl[vr] == _CTRL_STOP
    v[stop] = np.minimum(v[stop], np.sqrt(2 * 2.0 * np.maximum(d_line[stop], 0.0)))
    veh["v"] = v
    return _Spec(index, attempt, lay, rng, lane_len, [g[0] for g in geo], [g[1] for g in geo],
                 [g[2] for g in geo], np.array([g[3] for g in geo]), offs, ulim, yl, ystart,
                 yctrl, yleft, jpt, conflict, veh)


# --------------------------------------------------------------------------- simulation


def _pad_stack(arrs: list, length: int, fill) -> np.ndarray:
    out = np.full((len(arrs), length) + arrs[0].shape[1:], fill, dtype=np.asarray(arrs[0]).dtype)
    for i, a in enumerate(arrs):
        out[i, : len(a)] = a
    return out


def _simulate(specs: list, warmup: int, steps: int):
    """Runs the IDM / yield simulation for a batch of scenes. Returns, per scene, the
    recorded arc-length positions (steps, V_s) and the batch arrays for the gathers."""
    S = len(specs)
    V = max(len(sp.veh["route"]) for sp in specs)
    R = max(len(sp.route_len) for sp in specs)
    NL1 = max(sp.offs.shape[1] for sp in specs)
    K = max(len(r) for sp in specs for r in sp.layout.routes)
    N = S * V

    def vfield(name, fill):
        return _pad_stack([sp.veh[name] for sp in specs], V, fill)  # (S, V)

    exists = _pad_stack([np.ones(len(sp.veh["route"]), bool) for sp in specs], V, False)
    route = vfield("route", 0)
    s = vfield("s", -1e6).astype(float)
    v = vfield("v", 0.0)
    v0, amax, bb = vfield("v0", 10.0), vfield("amax", 1.0), vfield("b", 2.0)
    thw, s0, length = vfield("thw", 1.0), vfield("s0", 2.0), vfield("length", 4.5)
    curve = vfield("curve", 1.0)
    sqrt_ab2 = 2 * np.sqrt(amax * bb)

    # route tables (S, R, ...) -> per vehicle
    def rfield(get, fill, width=None):
        rows = []
        for sp in specs:
            a = np.asarray(get(sp))
            if width is not None:
                a2 = np.full((a.shape[0], width), fill, dtype=a.dtype)
                a2[:, : a.shape[1]] = a
                a = a2
            rows.append(a)
        return _pad_stack(rows, R, fill)

    bidx = np.arange(S)[:, None]
    offs = rfield(lambda sp: _pad_nl(sp.offs, NL1, np.nan), np.nan)[bidx, route]  # (S,V,NL1)
    ulim = rfield(lambda sp: _pad_nl(sp.ulim, NL1, np.inf), np.inf)[bidx, route]
    yl = rfield(lambda sp: np.where(sp.yl == sp.offs.shape[1] - 1, NL1 - 1, sp.yl), NL1 - 1)[bidx, route]
    ystart = rfield(lambda sp: sp.ystart, np.inf)[bidx, route]
    yctrl = rfield(lambda sp: sp.yctrl, 0)[bidx, route]
    yleft = rfield(lambda sp: sp.yleft, False)[bidx, route]
    rlen = rfield(lambda sp: sp.route_len, 0.0)[bidx, route]

    def lanes_of(sp):
        dummy = sp.offs.shape[1] - 1
        out = np.full((len(sp.layout.routes), K), NL1 - 1)
        for r, rt in enumerate(sp.layout.routes):
            out[r, : len(rt)] = [l if l != dummy else NL1 - 1 for l in rt]
        return out

    def starts_of(sp):
        out = np.full((len(sp.layout.routes), K), np.inf)
        for r, rt in enumerate(sp.layout.routes):
            out[r, : len(rt)] = np.concatenate([[0.0], np.cumsum(sp.lane_len[rt])[:-1]])
        return out

    def llen_of(sp):
        out = np.full((len(sp.layout.routes), K), np.inf)
        for r, rt in enumerate(sp.layout.routes):
            out[r, : len(rt)] = sp.lane_len[rt]
        return out

    rl = rfield(lanes_of, NL1 - 1)[bidx, route].reshape(N, K)
    rst = rfield(starts_of, np.inf)[bidx, route].reshape(N, K)
    rll = rfield(llen_of, np.inf)[bidx, route].reshape(N, K)
    vlim2 = [np.concatenate(sp.route_vlim2) for sp in specs]
    # curve limit lookup: flat array of all routes' points
    flat_v, base_r, npts = [], np.zeros((S, V), np.int64), np.zeros((S, V), np.int64)
    off = 0
    for b, sp in enumerate(specs):
        starts = off + np.concatenate([[0], np.cumsum([len(p) for p in sp.route_vlim2])[:-1]])
        nv = len(sp.veh["route"])
        base_r[b, :nv] = starts[sp.veh["route"]]
        npts[b, :nv] = [len(sp.route_vlim2[r]) for r in sp.veh["route"]]
        flat_v.append(vlim2[b])
        off += len(vlim2[b])
    flat_vlim2 = np.concatenate(flat_v)
    npts = np.maximum(npts, 2)

    conf = np.zeros((S, NL1, NL1), np.int8)
    for b, sp in enumerate(specs):
        n1 = sp.conflict.shape[0]
        conf[b, : n1 - 1, : n1 - 1] = sp.conflict[:-1, :-1]
    conf_flat = conf.reshape(-1)
    offs_flat, ulim_flat = offs.reshape(-1), ulim.reshape(-1)
    base_pair = ((bidx * V + np.arange(V)[None, :]) * NL1)[:, :, None]  # (S,V,1)
    base_conf = ((bidx * NL1 + yl) * NL1)[:, :, None]  # (S,V,1)
    eye = np.eye(V, dtype=bool)[None]
    # static: conflicts between yield lanes (for priority among approaching vehicles)
    cy = conf[bidx[:, :, None], yl[:, :, None], yl[:, None, :]] == _CONF_WHOLE  # (S,V,V)
    cy &= ~eye & exists[:, None, :]
    half_len = 0.5 * (length[:, :, None] + length[:, None, :])
    has_yl = np.isfinite(ystart)
    tie = np.arange(V)[None, :] * 1e-6  # strict priority order
    rowk = np.arange(N) * K

    stopped = np.zeros((S, V), bool)
    stop_step = np.zeros((S, V))
    rec = np.empty((steps, S, V))
    for t in range(warmup + steps):
        if t >= warmup:
            rec[t - warmup] = s
        present = exists & (s <= rlen)
        # the lane each vehicle is on, and its offset into it
        kk = np.clip((rst <= s.reshape(N, 1)).sum(1) - 1, 0, K - 1) + rowk
        cur = rl.take(kk).reshape(S, V)
        u = s - rst.take(kk).reshape(S, V)
        rem = rll.take(kk).reshape(S, V) - u
        # leader: nearest vehicle ahead on (or merging into / just leaving) my route
        pidx = base_pair + cur[:, None, :]
        ahead = offs_flat.take(pidx) + u[:, None, :] - s[:, :, None]
        ok = (ahead > 0) & (u[:, None, :] <= ulim_flat.take(pidx)) & present[:, None, :] & ~eye
        gap = np.where(ok, ahead - half_len, np.inf)
        jl = gap.argmin(-1)
        g = np.take_along_axis(gap, jl[:, :, None], -1)[:, :, 0]
        vlead = np.take_along_axis(v, jl, -1)
        # junction: approach state, priority keys, waiting
        d_line = ystart - s - 0.5 * length
        before = has_yl & (s < ystart)
        tte = d_line / np.maximum(v, 1.0)
        near = before & (d_line < 50.0) & ((tte < _NEAR_TIME) | (d_line < _NEAR_DIST))
        newly = near & (yctrl == _CTRL_STOP) & ~stopped & (d_line < s0 + 2.5) & (v < 0.5)
        stopped |= newly
        stop_step = np.where(newly, t, stop_step)
        key = np.full((S, V), np.inf)
        key = np.where(near & (yctrl == _CTRL_NONE), tte + 1.5 * yleft, key)
        key = np.where(near & (yctrl == _CTRL_YIELD), 100.0 + tte, key)
        key = np.where(near & (yctrl == _CTRL_STOP) & stopped, 100.0 + 0.1 * stop_step, key)
        key = key + tie
        prio = (cy & (key[:, None, :] < key[:, :, None])).any(-1)
        cm = conf_flat.take(base_conf + cur[:, None, :])
        occ = ((cm == _CONF_WHOLE) | ((cm == _CONF_TAIL) & (rem < 3.0 + 1.5 * v)[:, None, :]))
        occ = (occ & present[:, None, :] & ~eye).any(-1)
        wait = near & (((yctrl == _CTRL_STOP) & ~stopped) | occ | prio)
        wait &= d_line > v * v / (2 * 5.0)  # too close to stop comfortably: go
        use_line = wait & (d_line < g)
        g = np.where(use_line, d_line, g)
        vlead = np.where(use_line, 0.0, vlead)
        # IDM
        idx = np.minimum((np.maximum(s, 0.0) * (1 / _DS)).astype(np.int64), npts - 1)
        vd = np.minimum(v0, np.sqrt(curve * flat_vlim2.take(base_r + idx)))
        r4 = v / vd
        r4 = r4 * r4
        sstar = s0 + np.maximum(0.0, v * thw + v * (v - vlead) / sqrt_ab2)
        inter = np.where(np.isfinite(g), sstar / np.maximum(g, 0.1), 0.0)
        acc = amax * (1.0 - r4 * r4 - inter * inter)
        acc = np.clip(acc, -_MAX_DECEL, amax)
        vn = np.maximum(v + acc * DT, 0.0)
        s = np.where(exists, s + 0.5 * (v + vn) * DT, s)
        v = np.where(exists, vn, v)
    return rec


def _pad_nl(a: np.ndarray, nl1: int, fill) -> np.ndarray:
    """(R, nl+1) table -> (R, nl1), keeping the dummy lane as the last column."""
    out = np.full((a.shape[0], nl1), fill, dtype=a.dtype)
    out[:, : a.shape[1] - 1] = a[:, :-1]
    out[:, -1] = a[:, -1]
    return out


# --------------------------------------------------------------------------- scenes


def _exposed_lanes(lay: _Layout, spacing: float) -> list[Lane]:
    out = []
    for i, p in enumerate(lay.lanes):
        m = max(1, int(math.ceil(_length(p) / (9 * spacing))))
        for j, seg in enumerate(split_polyline(_resample(p, 9 * m + 1))):
            out.append(Lane(centerline=seg, has_traffic_control=int(lay.control[i]),
                            turn_direction=int(lay.turn[i]), is_intersection=int(lay.inter[i]),
                            lane_id=f"{i}_{j}"))
    return out


def _to_scene(sp: _Spec, s_rec: np.ndarray, seed: int, num_observed: int, noise: float,
              lane_spacing: float, min_agents: int) -> Optional[Scene]:
    """Turns recorded arc lengths (T, V) into a Scene, or None if the draw is unusable."""
    T = s_rec.shape[0]
    r = sp.veh["route"]
    L = sp.route_len[r]
    valid = ((s_rec >= 0) & (s_rec <= L)).T  # (V, T)
    keep = valid[:, :num_observed].sum(1) >= 2
    if keep.sum() < min_agents:
        return None
    full = valid.all(1)
    s_t = s_rec.T  # (V, T)
    moved = s_t[:, -1] - s_t[:, 0] > 1.0
    jp = sp.jpt[r]
    enters = full & (s_t[:, num_observed - 1] < jp) & (s_t[:, -1] > jp)
    involved = full & np.isfinite(jp) & (s_t[:, -1] > jp - 10.0) & (s_t[:, 0] < jp + 30.0)
    for level in (enters, involved, full & moved, full):
        cand = np.nonzero(level & keep)[0]
        if len(cand):
            break
    else:
        return None
    focal_v = int(cand[sp.rng.integers(len(cand))])

    # positions and headings from the route geometry
    kv = np.nonzero(keep)[0]
    A = len(kv)
    pos = np.empty((A, T, 2))
    head = np.empty((A, T))
    for a, i in enumerate(kv):  # A <= 30 gathers over T
        rp, th = sp.route_pts[r[i]], sp.route_theta[r[i]]
        x = np.clip(s_t[i] / _DS, 0.0, len(rp) - 1.0)
        i0 = np.minimum(x.astype(np.int64), len(rp) - 2)
        f = (x - i0)[:, None]
        pos[a] = rp[i0] * (1 - f) + rp[i0 + 1] * f
        head[a] = th[i0] * (1 - f[:, 0]) + th[i0 + 1] * f[:, 0]
    pos += sp.rng.normal(0.0, noise, pos.shape)
    val = valid[kv]
    pos[~val] = np.nan
    head = np.where(val, _wrap(head), np.nan)
    scored = full[kv] & moved[kv]
    name = sp.layout.name
    return Scene(
        scenario_id=f"synthetic/{seed}/{sp.index}/{name}",
        agent_ids=np.array([str(i) for i in kv]),
        agent_types=np.array(["car"] * A),
        positions=pos,
        valid=val,
        num_observed=num_observed,
        timestamps=np.arange(T) * DT,
        lanes=_exposed_lanes(sp.layout, lane_spacing),
        scored=scored,
        focal=int(np.searchsorted(kv, focal_v)),
        headings=head,
        source="synthetic",
        city=name,
    ).validate()


def load(path=None, *, num_scenes: int = 1000, seed: int = 0, num_observed: int = 10,
         num_future: int = 30, start: int = 0, layouts: Sequence[str] = LAYOUTS,
         min_agents: int = 4, max_agents: int = 30, noise_std: float = 0.05,
         warmup_steps: int = 30, lane_spacing: float = 2.0,
         batch_size: int = 64) -> Iterator[Scene]:
    """Yields `num_scenes` synthetic scenes (indices start..start+num_scenes-1) of `seed`.

    `path` is ignored (the common reader signature). Each scene has
    T = num_observed + num_future steps at 10 Hz, recorded after `warmup_steps` of
    simulation, and `min_agents..max_agents` vehicles drawn (fewer may remain visible)."""
    del path
    layouts = tuple(layouts)
    for lay in layouts:
        if lay not in _BUILDERS:
            raise ValueError(f"unknown layout {lay!r}; choose from {LAYOUTS}")
    if not 1 <= min_agents <= max_agents:
        raise ValueError(f"need 1 <= min_agents <= max_agents, got {min_agents}, {max_agents}")
    if num_observed < 2 or num_future < 1:
        raise ValueError("need num_observed >= 2 and num_future >= 1")
    T = num_observed + num_future
    chunk = 4 * batch_size
    for c0 in range(start, start + num_scenes, chunk):
        todo = [(i, 0) for i in range(c0, min(c0 + chunk, start + num_scenes))]
        done: dict[int, Scene] = {}
        while todo:
            specs = [_make_spec(i, seed, a, layouts, min_agents, max_agents) for i, a in todo]
            specs.sort(key=lambda sp: len(sp.veh["route"]))  # less padding per batch
            todo = []
            for b0 in range(0, len(specs), batch_size):
                group = specs[b0 : b0 + batch_size]
                rec = _simulate(group, warmup_steps, T)
                for g, sp in enumerate(group):
                    nv = len(sp.veh["route"])
                    sc = _to_scene(sp, rec[:, g, :nv], seed, num_observed, noise_std,
                                   lane_spacing, min_agents)
                    if sc is not None:
                        done[sp.index] = sc
                    elif sp.attempt + 1 < _MAX_ATTEMPTS:
                        todo.append((sp.index, sp.attempt + 1))
                    else:
                        raise RuntimeError(f"synthetic scene {sp.index} (seed {seed}): "
                                           f"no usable draw in {_MAX_ATTEMPTS} attempts")
        for i in sorted(done):
            yield done[i]


def generate(num_scenes: int, seed: int = 0, **options) -> list[Scene]:
    """The scenes of `load(num_scenes=..., seed=..., **options)` as a list."""
    return list(load(None, num_scenes=num_scenes, seed=seed, **options))
