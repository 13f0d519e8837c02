"""Road layouts of the synthetic scenes (`adapt_jax.data.synthetic`): lane graphs of dense
centerlines with successor links, conflicts and yield control, for a four-way intersection,
a T-junction, a roundabout and a road with an on-ramp merge and an off-ramp."""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from adapt_jax.data.scene import (
    INTERSECTION_NO,
    INTERSECTION_YES,
    TRAFFIC_CONTROL_NO,
    TRAFFIC_CONTROL_YES,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
)

# Yield-lane control types (simulation only; the exposed attribute is has_traffic_control).
_CTRL_NONE, _CTRL_STOP, _CTRL_YIELD = 0, 1, 2
# Conflict table entries: a vehicle entering lane c checks vehicles on lane c'.
_CONF_WHOLE, _CONF_TAIL = 1, 2  # anywhere on c' / close to the end of c'


# --------------------------------------------------------------------------- geometry


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _line(p0, p1) -> np.ndarray:
    return np.array([p0, p1], dtype=float)


_BEZ_T = np.linspace(0.0, 1.0, 24)
_BEZ_W = np.stack([(1 - _BEZ_T) ** 3, 3 * (1 - _BEZ_T) ** 2 * _BEZ_T,
                   3 * (1 - _BEZ_T) * _BEZ_T**2, _BEZ_T**3], axis=1)  # (24, 4)


def _curves(p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray) -> np.ndarray:
    """Cubic Beziers from p0 (C, 2) heading h0 (C,) to p3 heading h3 -> (C, 24, 2). The
    handles are sized so a circular turn is matched (1/3 of the chord for a straight or an
    S-curve)."""
    phi = np.abs(_wrap(h3 - h0))
    chord = np.hypot(*(p3 - p0).T)
    f = np.where(phi < 1e-3, 1.0 / 3.0,
                 (4.0 / 3.0) * np.tan(phi / 4) / (2 * np.sin(np.maximum(phi, 1e-3) / 2)))
    h = (chord * f)[:, None]
    u0 = np.stack([np.cos(h0), np.sin(h0)], axis=1)
    u3 = np.stack([np.cos(h3), np.sin(h3)], axis=1)
    ctrl = np.stack([p0, p0 + h * u0, p3 - h * u3, p3], axis=1)  # (C, 4, 2)
    return np.einsum("tk,ckd->ctd", _BEZ_W, ctrl)


def _curve(p0, h0: float, p3, h3: float) -> np.ndarray:
    """One cubic Bezier (24, 2) from p0 heading h0 to p3 heading h3 (see `_curves`)."""
    return _curves(np.array([p0], float), np.array([h0], float), np.array([p3], float),
                   np.array([h3], float))[0]


def _arc(center, radius: float, a0: float, a1: float) -> np.ndarray:
    """Counter-clockwise arc from angle a0 to a1 (a1 > a0), about 1 m spacing."""
    n = max(3, int(math.ceil(radius * (a1 - a0))) + 1)
    a = np.linspace(a0, a1, n)
    return np.asarray(center, float) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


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
    conflicts: list  # (yield lane(s), other lane(s), _CONF_*): ints or index arrays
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


def _junction(rng: np.random.Generator, name: str, angles: np.ndarray, ctrl: list) -> _Layout:
    """Arms at `angles` (outward directions) around a junction box; one lane each way per
    arm, a connector for every (in-arm, out-arm) pair except U-turns. ctrl[k] is the
    control of in-arm k."""
    lay = _new_layout(name, (7.0, 14.0))
    n = len(angles)
    w = rng.uniform(3.2, 3.8)
    rj = rng.uniform(8.0, 12.0)
    arm = rng.uniform(45.0, 75.0, n)[:, None]
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (n, 2) outward
    off = np.stack([d[:, 1], -d[:, 0]], axis=1) * (w / 2)  # right of outward
    in_far, in_end = d * (rj + arm) - off, d * rj - off  # inbound lanes (n, 2) each
    out_start, out_far = d * rj + off, d * (rj + arm) + off
    inbound, outbound = [], []
    for k in range(n):
        c = TRAFFIC_CONTROL_YES if ctrl[k] != _CTRL_NONE else TRAFFIC_CONTROL_NO
        inbound.append(lay.add(np.stack([in_far[k], in_end[k]]), control=c))
        outbound.append(lay.add(np.stack([out_start[k], out_far[k]])))
    src, dst = [a.ravel() for a in np.nonzero(~np.eye(n, dtype=bool))]  # no U-turns
    h0, h3 = angles[src] + np.pi, angles[dst]
    curves = _curves(in_end[src], h0, out_start[dst], h3)  # (C, 24, 2)
    phi = _wrap(h3 - h0)
    turns = np.where(phi > 0.5, TURN_LEFT, np.where(phi < -0.5, TURN_RIGHT, TURN_NONE)).tolist()
    conn = []
    for i, (a, b) in enumerate(zip(src.tolist(), dst.tolist())):
        c = lay.add(curves[i], turn=turns[i], inter=INTERSECTION_YES)
        lay.route([inbound[a], c, outbound[b]])
        lay.yield_ctrl[c] = ctrl[a]
        conn.append(c)
    for a in range(n):
        lay.sources[inbound[a]] = (1.0, True)
    for b in outbound:  # vehicles that already went through
        lay.route([b])
        lay.sources[b] = (0.25, False)
    # Connectors from different arms conflict when they merge into one exit or cross.
    C = len(conn)
    sub = curves[:, ::2].reshape(-1, 2)  # (C * 12, 2)
    sq = (sub * sub).sum(1)
    d2 = (sq[:, None] + sq[None, :] - 2 * sub @ sub.T).reshape(C, 12, C, 12)
    close = d2.min(3).min(1) < (0.75 * w) ** 2
    conf = (src[:, None] != src[None, :]) & (close | (dst[:, None] == dst[None, :]))
    i, j = np.nonzero(conf)
    ci = np.asarray(conn)
    lay.conflicts.append((ci[i], ci[j], _CONF_WHOLE))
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
    arm = rng.uniform(45.0, 70.0, n)
    app, ex, ent, exc, ring_a, ring_b = [], [], [], [], [], []
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1)  # (n, 2) outward
    off = np.stack([d[:, 1], -d[:, 0]], axis=1) * (w / 2)
    app_end, ex_start = d * (rad + ext) - off, d * (rad + ext) + off
    far = d * (rad + ext + arm[:, None])
    for k in range(n):
        app.append(lay.add(np.stack([far[k] - off[k], app_end[k]]), control=TRAFFIC_CONTROL_YES))
        ex.append(lay.add(np.stack([ex_start[k], far[k] + off[k]])))
    a_in, a_out = phi + beta, phi - beta  # where entries merge / exits leave the ring
    p_in = rad * np.stack([np.cos(a_in), np.sin(a_in)], axis=1)
    p_out = rad * np.stack([np.cos(a_out), np.sin(a_out)], axis=1)
    curves = _curves(np.concatenate([app_end, p_out]),  # entries, then exits
                     np.concatenate([phi + np.pi, a_out + np.pi / 2]),
                     np.concatenate([p_in, ex_start]),
                     np.concatenate([a_in + np.pi / 2, phi]))
    for k in range(n):
        ent.append(lay.add(curves[k], turn=TURN_RIGHT, inter=INTERSECTION_YES))
        exc.append(lay.add(curves[n + k], turn=TURN_RIGHT, inter=INTERSECTION_YES))
        ring_a.append(lay.add(_arc((0, 0), rad, a_out[k], a_in[k]), inter=INTERSECTION_YES))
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
