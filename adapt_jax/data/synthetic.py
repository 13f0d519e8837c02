"""Synthetic traffic scenes: the package's embedded default dataset.

Each scene is a small road layout (`synthetic_roads`: four-way intersection, T-junction,
roundabout, or a multi-lane road with an on-ramp merge and an off-ramp), built as a lane graph of dense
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

from adapt_jax.data.scene import TURN_LEFT, Lane, Scene, split_polyline
from adapt_jax.data.synthetic_roads import _BUILDERS, _CONF_WHOLE, _CTRL_NONE, _CTRL_STOP, _CTRL_YIELD, _Layout

__all__ = ["LAYOUTS", "DT", "load", "generate"]

DT = 0.1  # s, 10 Hz
LAYOUTS = ("four_way", "t_junction", "roundabout", "merge")

_DS = 2.0  # m, sampling step of the curve speed limit along a route
_A_LAT = 2.5  # m/s^2, reference lateral acceleration for curve speeds
_B_CURVE = 2.0  # m/s^2, reference deceleration when slowing for a curve
_MAX_DECEL = 9.0  # m/s^2
_NEAR_TIME = 4.0  # s, time-to-entry under which a vehicle counts as approaching
_NEAR_DIST = 12.0  # m, ... or distance to entry
_MAX_ATTEMPTS = 20  # draws per scene index before giving up
_STRICT_ATTEMPTS = 8  # draws that insist on a fully observed focal agent
_BRANCH_U = 3.0  # m: a vehicle entering a branching lane still blocks the shared start

# --------------------------------------------------------------------------- scene specs


@dataclasses.dataclass
class _Spec:
    """One scene, drawn but not yet simulated (world frame)."""

    index: int
    attempt: int
    layout: _Layout
    rng: np.random.Generator
    lane_len: np.ndarray  # (NL,)
    lane_cum: list  # NL arrays (P_l,): arc length at each centerline point
    # per route (R routes)
    route_xy: np.ndarray  # (Q, 2) dense route polylines, end to end
    route_cum: np.ndarray  # (Q,) their arc length, shifted by route_sep[r] for route r
    route_sep: np.ndarray  # (R,)
    route_last: np.ndarray  # (R,) index of each route's last point in route_xy
    route_vlim2: np.ndarray  # (P,) squared curve speed limit every _DS m, routes end to end
    route_base: np.ndarray  # (R,) first sample of each route in route_vlim2
    route_n: np.ndarray  # (R,) number of samples of each route
    route_len: np.ndarray  # (R,)
    route_lanes: np.ndarray  # (R, K) lane ids, padded with the dummy lane NL
    route_starts: np.ndarray  # (R, K) route offset of each lane's start, inf padded
    route_lane_len: np.ndarray  # (R, K) inf padded
    offs: np.ndarray  # (R, NL+1) route offset of a lane (or a sibling lane), NaN if none
    branch: np.ndarray  # (R, NL+1) bool: a lane branching off the route (counts only while
    #                     a vehicle on it is within _BRANCH_U of its start)
    yl: np.ndarray  # (R,) yield lane, NL (dummy) if none
    ystart: np.ndarray  # (R,) route offset where the yield lane starts (inf if none)
    yctrl: np.ndarray  # (R,)
    yleft: np.ndarray  # (R,) bool: the yield lane turns left
    jpt: np.ndarray  # (R,) route offset of the junction / decision point (inf if none)
    conflict: np.ndarray  # (NL+1, NL+1) int8
    # per vehicle (V vehicles)
    veh: dict


def _flat_resample(pieces_xy: list, pieces_cum: list, owner: list, totals: np.ndarray,
                   n: np.ndarray, spacing: np.ndarray):
    """Resamples several polylines in one np.interp call. Polyline r is the concatenation
    of the pieces (points, arc length along r) whose owner is r, in order; its samples are
    at min(k * spacing[r], totals[r]), k = 0..n[r]-1. Returns the (sum(n), 2) samples
    (polylines one after another), and the dense polylines laid end to end: points (Q, 2),
    arc length (Q,) shifted by sep[r] for polyline r, and sep (R,)."""
    sep = np.arange(len(totals)) * (float(totals.max()) + 10.0)  # keeps polylines apart
    xy = np.concatenate(pieces_xy)
    cum = np.concatenate([c + sep[o] for c, o in zip(pieces_cum, owner)])
    starts = np.concatenate([[0], np.cumsum(n)[:-1]])
    rid = np.repeat(np.arange(len(n)), n)
    k = np.arange(int(n.sum())) - starts[rid]
    grid = np.minimum(k * spacing[rid], totals[rid]) + sep[rid]
    out = np.stack([np.interp(grid, cum, xy[:, 0]), np.interp(grid, cum, xy[:, 1])], axis=1)
    return out, xy, cum, sep


def _routes_geometry(lanes: list, lane_cum: list, lane_len: np.ndarray, routes: list):
    """All routes of a scene laid end to end.

    Returns (1) the dense route polylines: points (Q, 2), arc length (Q,) shifted by sep[r]
    for route r, sep (R,) and the index of each route's last point (R,); (2) the squared
    curve speed limit at reference comfort, sampled every _DS metres: vlim2 (P,), with
    base (R,) the first sample of each route and n (R,) its number of samples; (3) total
    (R,) the route lengths (exactly the sums of their lane lengths)."""
    R = len(routes)
    llen = lane_len.tolist()
    xy_p, cum_p, owner, total = [], [], [], []
    for r, route in enumerate(routes):
        off = 0.0
        for k, lane in enumerate(route):
            xy_p.append(lanes[lane][1 if k else 0 :])  # consecutive lanes share a point
            cum_p.append(lane_cum[lane][1 if k else 0 :] + off)
            owner.append(r)
            off += llen[lane]
        total.append(off)
    total = np.array(total)
    n = np.ceil(total / _DS).astype(np.int64) + 1
    base = np.concatenate([[0], np.cumsum(n)[:-1]])
    pts, dense_xy, dense_cum, sep = _flat_resample(xy_p, cum_p, owner, total, n,
                                                   np.full(R, _DS))
    P = len(pts)
    rid = np.repeat(np.arange(R), n)
    i = np.arange(P)
    first, last = base[rid], (base + n - 1)[rid]
    # direction of the segment ahead of each sample (the last one: the segment behind)
    d = np.diff(pts, axis=0, append=pts[-1:])
    d = d[np.where(i < last, i, i - 1)]
    t = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    # curvature |d heading / ds| ~ |t(i-1) x t(i+1)| / (2 ds), then a 3-sample mean
    lo, hi = np.maximum(i - 1, first), np.minimum(i + 1, last)
    t0, t1 = t[lo], t[hi]
    kappa = np.abs(t0[:, 0] * t1[:, 1] - t0[:, 1] * t1[:, 0]) / (np.maximum(hi - lo, 1) * _DS)
    kappa = (kappa[lo] + kappa + kappa[hi]) / 3.0
    vc2 = _A_LAT / np.maximum(kappa, _A_LAT / 1e4)
    # braking ahead of a curve: vlim(s)^2 = min_{m>=s} vc(m)^2 + 2 b (s_m - s), per route
    # (later routes are lifted by 1e6 per route so the running minimum never crosses)
    lift = rid * 1e6
    s_k = (i - first) * _DS
    q = vc2 + 2 * _B_CURVE * s_k + lift
    vlim2 = np.minimum.accumulate(q[::-1])[::-1] - lift - 2 * _B_CURVE * s_k
    dense_last = np.cumsum(np.bincount(owner, [len(c) for c in cum_p])).astype(np.int64) - 1
    return dense_xy, dense_cum, sep, dense_last, np.maximum(vlim2, 4.0), base, n, total


def _make_spec(index: int, seed: int, attempt: int, layouts: Sequence[str],
               min_agents: int, max_agents: int) -> _Spec:
    """Draws scene `index` (layout, lane graph in the world frame, route tables, vehicles
    and their parameters) from its own generator."""
    rng = np.random.default_rng([seed, index, attempt])
    name = layouts[int(rng.integers(len(layouts)))]
    lay = _BUILDERS[name](rng)
    # rigid motion plus a small scale, applied to every lane
    th, sc = rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1)
    m = sc * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    shift = rng.uniform(-500.0, 500.0, 2)
    nl = len(lay.lanes)
    npl = np.array([len(p) for p in lay.lanes])
    first = np.concatenate([[0], np.cumsum(npl)[:-1]])
    flat = np.concatenate(lay.lanes) @ m.T + shift  # all lanes at once
    lay.lanes = np.split(flat, first[1:])
    seg = np.hypot(*np.diff(flat, axis=0).T)
    seg[first[1:] - 1] = 0.0  # no segment between two lanes
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    lane_cum = [cum[a : a + n] - cum[a] for a, n in zip(first.tolist(), npl.tolist())]
    lane_len = cum[first + npl - 1] - cum[first]
    pred = [[] for _ in range(nl)]
    for a, ss in enumerate(lay.succ):
        for b in ss:
            pred[b].append(a)

    R = len(lay.routes)
    rxy, rcum, rsep, rlast, rvlim2, rbase, rn, rtotal = _routes_geometry(
        lay.lanes, lane_cum, lane_len, lay.routes)
    offs = np.full((R, nl + 1), np.nan)
    branch = np.zeros((R, nl + 1), bool)
    yl = np.full(R, nl)
    ystart, jpt = np.full(R, np.inf), np.full(R, np.inf)
    yctrl, yleft = np.zeros(R, np.int64), np.zeros(R, bool)
    llen = lane_len.tolist()
    K = max(len(rt) for rt in lay.routes)
    r_lanes = np.full((R, K), nl)  # lanes of each route, padded with the dummy lane
    r_starts = np.full((R, K), np.inf)  # route offset where each lane starts
    r_llen = np.full((R, K), np.inf)
    cells_r, cells_c, cells_o, cells_u = [], [], [], []
    for r, route in enumerate(lay.routes):
        starts, acc = [], 0.0
        for lane in route:
            starts.append(acc)
            acc += llen[lane]
        r_lanes[r, : len(route)] = route
        r_starts[r, : len(route)] = starts
        r_llen[r, : len(route)] = lane_len[route]
        seen = {lane: (starts[k], False) for k, lane in enumerate(route)}
        for k, lane in enumerate(route):
            if lane in lay.yield_ctrl and yl[r] == nl:
                yl[r], ystart[r], yctrl[r] = lane, starts[k], lay.yield_ctrl[lane]
                yleft[r] = lay.turn[lane] == TURN_LEFT
            if k > 0 and len(lay.succ[route[k - 1]]) > 1 and jpt[r] == math.inf:
                jpt[r] = starts[k]
        for k, lane in enumerate(route):
            for p in pred[lane]:  # lanes merging into this one: projected onto it
                if p not in seen:
                    seen[p] = (starts[k] - llen[p], False)
            if k > 0:
                for q in lay.succ[route[k - 1]]:  # lanes branching off: only near their start
                    if q not in seen:
                        seen[q] = (starts[k], True)
        jpt[r] = min(jpt[r], ystart[r])
        cells_r += [r] * len(seen)
        cells_c += list(seen)
        cells_o += [o for o, _ in seen.values()]
        cells_u += [u for _, u in seen.values()]
    offs[cells_r, cells_c] = cells_o
    branch[cells_r, cells_c] = cells_u
    conflict = np.zeros((nl + 1, nl + 1), np.int8)
    for a, b, t in lay.conflicts:
        conflict[a, b] = t

    # vehicles: queues on the source lanes
    src = list(lay.sources)
    wts = np.array([lay.sources[s][0] for s in src])
    n_target = int(rng.integers(min_agents, max_agents + 1))
    counts = rng.multinomial(n_target, wts / wts.sum())
    routes_from = {}
    for s in src:
        cand = [r for r, rt in enumerate(lay.routes) if rt[0] == s]
        routes_from[s] = (np.array(cand), np.cumsum([lay.route_weight[r] for r in cand]))
    used = np.nonzero(counts)[0]
    cnt = counts[used]
    L = lane_len[[src[u] for u in used]]
    approach = np.array([lay.sources[src[u]][1] for u in used])
    # queue heads: on approaches mostly close to the junction, elsewhere anywhere
    h = rng.random(len(used))
    head = np.where(approach, L - 4.0 - (0.8 * L - 4.0) * h * h, 0.05 * L + 0.9 * L * h)
    gaps = rng.uniform(7.0, 25.0, int(cnt.sum()))  # centre to centre, to the one ahead
    q = np.repeat(np.arange(len(used)), cnt)  # queue of each vehicle
    qfirst = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    gaps[qfirst] = 0.0
    behind = np.cumsum(gaps)
    vs = head[q] - (behind - behind[qfirst][q])
    gap_ahead = np.where(gaps > 0, gaps, np.inf)
    keep = vs > -40.0  # further back would not enter in time
    vs, gap_ahead, q = vs[keep], gap_ahead[keep], q[keep]
    u = rng.random(len(vs))
    vr = np.empty(len(vs), np.int64)
    for j, k in enumerate(used.tolist()):  # route choice per source lane
        cand, cw = routes_from[src[k]]
        on = q == j
        vr[on] = cand[np.searchsorted(cw, u[on] * cw[-1], side="right")]
    V = len(vr)
    # desired speed, max accel, comfortable decel, time headway, min gap, length, curve factor
    lo = np.array([lay.v0_range[0], 1.0, 1.5, 0.9, 1.5, 4.2, 0.7])
    hi = np.array([lay.v0_range[1], 2.5, 3.0, 1.8, 3.0, 5.2, 1.3])
    par = rng.uniform(lo[:, None], hi[:, None], (len(lo), V))
    v0 = par[0]
    veh = dict(route=vr, s=vs, v0=v0, amax=par[1], b=par[2], thw=par[3], s0=par[4],
               length=par[5], curve=par[6])
    # start speeds: below desired, and consistent with the queue and a stop line ahead
    v = v0 * rng.uniform(0.6, 1.0, V)
    v = np.minimum(v, np.maximum(gap_ahead - veh["length"] - veh["s0"], 0.0) / veh["thw"])
    d_line = ystart[vr] - vs - veh["length"] / 2 - 1.0
    stop = yctrl[vr] == _CTRL_STOP
    v[stop] = np.minimum(v[stop], np.sqrt(2 * 2.0 * np.maximum(d_line[stop], 0.0)))
    veh["v"] = v
    return _Spec(index, attempt, lay, rng, lane_len, lane_cum, rxy, rcum, rsep, rlast, rvlim2,
                 rbase, rn, rtotal, r_lanes, r_starts, r_llen, offs, branch, yl, ystart,
                 yctrl, yleft, jpt, conflict, veh)


# --------------------------------------------------------------------------- simulation


def _pad_stack(arrs: list, length: int, fill) -> np.ndarray:
    out = np.full((len(arrs), length) + arrs[0].shape[1:], fill, dtype=np.asarray(arrs[0]).dtype)
    for i, a in enumerate(arrs):
        out[i, : len(a)] = a
    return out


def _simulate(specs: list, warmup: int, steps: int):
    """Runs the IDM / yield simulation for a batch of scenes: `warmup` steps, then `steps`
    recorded ones. Returns the arc length of every vehicle along its route (steps, S, V);
    scene b's vehicles are [:, b, :V_b]."""
    S = len(specs)
    V = max(len(sp.veh["route"]) for sp in specs)
    R = max(len(sp.route_len) for sp in specs)
    NL1 = max(sp.offs.shape[1] for sp in specs)
    K = max(sp.route_lanes.shape[1] for sp in specs)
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
    def rfield(get, fill):
        return _pad_stack([np.asarray(get(sp)) for sp in specs], R, fill)

    bidx = np.arange(S)[:, None]
    offs = rfield(lambda sp: _pad_nl(sp.offs, NL1, np.nan), np.nan)[bidx, route]  # (S,V,NL1)
    branch = rfield(lambda sp: _pad_nl(sp.branch, NL1, False), False)[bidx, route]
    # two tables per vehicle: [lanes incl. branches | lanes excl. branches] (S, V, 2 NL1)
    offs2 = np.concatenate([offs, np.where(branch, np.nan, offs)], axis=-1)
    yl = rfield(lambda sp: np.where(sp.yl == sp.offs.shape[1] - 1, NL1 - 1, sp.yl), NL1 - 1)
    yl = yl[bidx, route]  # the dummy lane is NL1 - 1 in the batch
    ystart = rfield(lambda sp: sp.ystart, np.inf)[bidx, route]
    yctrl = rfield(lambda sp: sp.yctrl, 0)[bidx, route]
    yleft = rfield(lambda sp: sp.yleft, False)[bidx, route]
    rlen = rfield(lambda sp: sp.route_len, 0.0)[bidx, route]

    def kfield(name, fill, dummy=False):  # (S, R, K) -> per vehicle (N, K)
        out = np.full((S, R, K), fill, dtype=getattr(specs[0], name).dtype)
        for b, sp in enumerate(specs):
            a = getattr(sp, name)
            if dummy:
                a = np.where(a == sp.offs.shape[1] - 1, NL1 - 1, a)
            out[b, : a.shape[0], : a.shape[1]] = a
        return out[bidx, route].reshape(N, K)

    rl = kfield("route_lanes", NL1 - 1, dummy=True)
    rst = kfield("route_starts", np.inf)
    rll = kfield("route_lane_len", np.inf)
    # curve limit lookup in the batch's routes laid end to end
    base_r, npts = np.zeros((S, V), np.int64), np.full((S, V), 2, np.int64)
    off = 0
    for b, sp in enumerate(specs):
        nv = len(sp.veh["route"])
        base_r[b, :nv] = off + sp.route_base[sp.veh["route"]]
        npts[b, :nv] = sp.route_n[sp.veh["route"]]
        off += len(sp.route_vlim2)
    flat_vlim2 = np.concatenate([sp.route_vlim2 for sp in specs])

    conf = np.zeros((S, NL1, NL1), np.int8)
    for b, sp in enumerate(specs):
        n1 = sp.conflict.shape[0]
        conf[b, : n1 - 1, : n1 - 1] = sp.conflict[:-1, :-1]
    conf_flat = (conf.astype(np.uint8) - 1).reshape(-1)  # 255 none, 0 whole, 1 tail
    offs_flat = offs2.reshape(-1)
    base_pair = ((bidx * V + np.arange(V)[None, :]) * (2 * NL1))[:, :, None]  # (S,V,1)
    base_conf = ((bidx * NL1 + yl) * NL1)[:, :, None]  # (S,V,1)
    noteye = ~np.eye(V, dtype=bool)[None]
    # static: conflicts between yield lanes (for priority among approaching vehicles)
    cy = conf[bidx[:, :, None], yl[:, :, None], yl[:, None, :]] == _CONF_WHOLE  # (S,V,V)
    cy &= noteye & exists[:, None, :]
    half_len = 0.5 * length
    has_yl = np.isfinite(ystart)
    tie = np.arange(V)[None, :] * 1e-6  # strict priority order
    rowk = np.arange(N) * K
    kmax = rowk + K - 1
    kk = np.clip((rst <= s.reshape(N, 1)).sum(1) - 1, 0, K - 1) + rowk  # lane slot (flat)
    rowv = np.arange(N) * V
    rows = bidx * V
    ctrl_none, ctrl_yield = yctrl == _CTRL_NONE, yctrl == _CTRL_YIELD
    ctrl_stop = yctrl == _CTRL_STOP
    left_pen = 1.5 * yleft

    stopped = np.zeros((S, V), bool)
    stop_step = np.zeros((S, V))
    rec = np.empty((steps, S, V))
    for t in range(warmup + steps):
        if t >= warmup:
            rec[t - warmup] = s
        present = exists & (s <= rlen)
        # the lane each vehicle is on, and its offset into it
        # (s never decreases and every lane is longer than a step: at most one lane on)
        kk += (s.reshape(N) >= rst.take(np.minimum(kk + 1, kmax))) & (kk < kmax)
        cur = rl.take(kk).reshape(S, V)
        u = s - rst.take(kk).reshape(S, V)
        rem = rll.take(kk).reshape(S, V) - u
        # leader: nearest vehicle ahead on (or merging into / just leaving) my route.
        # bumper gap = offs[i, lane_j] + u_j - len_j/2 - (s_i + len_i/2); a vehicle counts
        # when its gap > -4 m (i.e. its centre is about ahead of mine; never i itself,
        # whose "gap" is -len_i <= -4.2 m).
        col = cur + (u > _BRANCH_U) * NL1
        gap = offs_flat.take(base_pair + col[:, None, :])
        gap += (u - half_len - 1e9 * ~present)[:, None, :]
        gap -= (s + half_len)[:, :, None]
        gap = np.where(gap > -4.0, gap, np.inf)  # NaN > -4 is False
        jl = gap.argmin(-1)  # (S, V) leader slot
        g = gap.reshape(-1).take(jl.reshape(N) + rowv).reshape(S, V)
        vlead = v.reshape(-1).take(jl + rows)
        # junction: approach state, priority keys, waiting
        d_line = ystart - s - 0.5 * length
        before = has_yl & (s < ystart)
        tte = d_line / np.maximum(v, 1.0)
        near = before & (d_line < 50.0) & ((tte < _NEAR_TIME) | (d_line < _NEAR_DIST))
        newly = near & ctrl_stop & ~stopped & (d_line < 3.0) & (v < 0.8)
        stopped |= newly
        stop_step = np.where(newly, t, stop_step)
        key = np.where(ctrl_none, tte + left_pen, np.where(ctrl_yield, 100.0 + tte,
                                                           100.0 + 0.1 * stop_step))
        key = np.where(near & (~ctrl_stop | stopped), key + tie, np.inf)
        prio = (cy & (key[:, None, :] < key[:, :, None])).any(-1)
        # occupancy: conflicting lane taken (anywhere / close to its end)
        level = present * (1 + (rem < 3.0 + 1.5 * v))  # 0 absent, 1 whole only, 2 also tail
        cm = conf_flat.take(base_conf + cur[:, None, :])
        occ = (cm < level.astype(np.uint8)[:, None, :]).any(-1)
        wait = near & ((ctrl_stop & ~stopped) | occ | prio)
        wait &= d_line - 1.0 > v * v / (2 * 5.0)  # too close to stop comfortably: go
        g_line = d_line - 1.0 + s0  # the front stops about 1 m before the junction
        use_line = wait & (g_line < g)
        g = np.where(use_line, g_line, g)
        vlead = np.where(use_line, 0.0, vlead)
        # IDM
        idx = np.minimum((np.maximum(s, 0.0) * (1 / _DS)).astype(np.int64), npts - 1)
        vd = np.minimum(v0, np.sqrt(curve * flat_vlim2.take(base_r + idx)))
        r4 = v / vd
        r4 = r4 * r4
        sstar = s0 + np.maximum(0.0, v * thw + v * (v - vlead) / sqrt_ab2)
        inter = sstar / np.maximum(g, 0.1)  # 0 without a leader (g = inf)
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


def _exposed_lanes(sp: _Spec, spacing: float) -> list[Lane]:
    """Every lane of the layout, resampled to 9 m + 1 points and cut into m segments of
    10 points (about `spacing` metres apart)."""
    lay = sp.layout
    m = np.maximum(1, np.ceil(sp.lane_len / (9 * spacing)).astype(np.int64))
    n = 9 * m + 1
    pts = _flat_resample(lay.lanes, sp.lane_cum, list(range(len(lay.lanes))), sp.lane_len, n,
                         sp.lane_len / (n - 1))[0]
    base = np.concatenate([[0], np.cumsum(n)[:-1]])
    out = []
    for i in range(len(lay.lanes)):
        ctrl, turn, inter = int(lay.control[i]), int(lay.turn[i]), int(lay.inter[i])
        for j, seg in enumerate(split_polyline(pts[base[i] : base[i] + n[i]])):
            out.append(Lane(centerline=seg, has_traffic_control=ctrl, turn_direction=turn,
                            is_intersection=inter, lane_id=f"{i}_{j}"))
    return out


def _to_scene(sp: _Spec, s_rec: np.ndarray, seed: int, num_observed: int, noise: float,
              lane_spacing: float, min_agents: int) -> Optional[Scene]:
    """Turns recorded arc lengths (T, V) into a Scene, or None if the draw is unusable:
    fewer than min_agents vehicles seen at >= 2 observed steps, or (in the first
    _STRICT_ATTEMPTS draws) no fully observed vehicle to be the focal agent."""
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
    levels = [enters, involved, full & moved, full]
    if sp.attempt >= _STRICT_ATTEMPTS:  # long horizons: the longest-observed vehicle
        nvalid = np.where(valid[:, num_observed - 1], valid.sum(1), -1)
        levels.append(nvalid == nvalid.max())
    for level in levels:
        cand = np.nonzero(level & keep)[0]
        if len(cand):
            break
    else:
        return None
    focal_v = int(cand[sp.rng.integers(len(cand))])

    # positions and headings from the route geometry
    kv = np.nonzero(keep)[0]
    A = len(kv)
    rk = r[kv]
    x = np.clip(s_t[kv], 0.0, sp.route_len[rk][:, None]) + sp.route_sep[rk][:, None]  # (A, T)
    cum, xy = sp.route_cum, sp.route_xy
    pos = np.stack([np.interp(x, cum, xy[:, 0]), np.interp(x, cum, xy[:, 1])], axis=-1)
    # heading: direction of the dense segment the vehicle is on
    seg = np.minimum(np.searchsorted(cum, x, side="right") - 1, sp.route_last[rk][:, None] - 1)
    dxy = xy[seg + 1] - xy[seg]
    pos += sp.rng.normal(0.0, noise, pos.shape)
    val = valid[kv]
    pos[~val] = np.nan
    head = np.where(val, np.arctan2(dxy[..., 1], dxy[..., 0]), np.nan)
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
        lanes=_exposed_lanes(sp, lane_spacing),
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
    simulation. Per scene, min_agents..max_agents vehicles are drawn; those seen at fewer
    than 2 observed steps are left out, and a draw with fewer than min_agents left (or no
    fully observed vehicle) is redrawn. `layouts` picks the road layouts (uniformly),
    `noise_std` is the observation noise (m) on positions, `lane_spacing` the point spacing
    (m) of the exposed lane segments. `batch_size` (scenes simulated together) changes
    the speed only, never a scene."""
    del path
    layouts = tuple(layouts)
    for lay in layouts:
        if lay not in _BUILDERS:
            raise ValueError(f"unknown layout {lay!r}; choose from {LAYOUTS}")
    if not 1 <= min_agents <= max_agents:
        raise ValueError(f"need 1 <= min_agents <= max_agents, got {min_agents}, {max_agents}")
    if num_observed < 2 or num_future < 1:
        raise ValueError("need num_observed >= 2 and num_future >= 1")
    opts = dict(seed=seed, num_observed=num_observed, num_future=num_future, layouts=layouts,
                min_agents=min_agents, max_agents=max_agents, noise_std=noise_std,
                warmup_steps=warmup_steps, lane_spacing=lane_spacing, batch_size=batch_size)
    chunk = 4 * batch_size
    stop = start + num_scenes
    for c0 in range(start, stop, chunk):
        yield from _chunk(c0, min(c0 + chunk, stop), **opts)


def _chunk(i0: int, i1: int, *, seed: int, num_observed: int, num_future: int,
           layouts: tuple, min_agents: int, max_agents: int, noise_std: float,
           warmup_steps: int, lane_spacing: float, batch_size: int) -> Iterator[Scene]:
    """Scenes i0..i1-1, simulated in batches of similar vehicle counts."""
    T = num_observed + num_future
    todo = [(i, 0) for i in range(i0, i1)]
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
                    raise RuntimeError(
                        f"synthetic scene {sp.index} (seed {seed}): no usable draw in "
                        f"{_MAX_ATTEMPTS} attempts (each had fewer than min_agents="
                        f"{min_agents} visible vehicles or no fully observed one)")
    for i in sorted(done):
        yield done[i]


def generate(num_scenes: int, seed: int = 0, **options) -> list[Scene]:
    """The scenes of `load(num_scenes=..., seed=..., **options)` as a list."""
    return list(load(None, num_scenes=num_scenes, seed=seed, **options))
