"""Figures written by training and prediction (matplotlib, Agg backend, PNG).

- `plot_scene`: one scene (its frame, or world coordinates): lanes, and per scored agent
  one colour for its past, its K modes (endpoint markers sized by probability) and a
  dashed ground truth.
- `plot_loss_curve`: training and validation loss, validation minADE_6 / minFDE_6 by step.
- `plot_learning_curve`: validation minADE_6, minFDE_6 and miss rates by step and wall time.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from adapt_jax.data.vectorize import A_PRE_X, A_X, L_PRE_X, L_PRE_Y, L_X, L_Y  # noqa: E402

MODE_COLORS = ("tab:orange", "tab:purple", "tab:cyan", "tab:pink", "tab:olive", "tab:brown",
               "gold", "tab:gray")  # per mode (analysis figures)


def _save(fig, path, dpi: int) -> Path:
    """Writes `fig` to `path` (PNG, parent folders made) and closes it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _lane_segments(lane_vectors: np.ndarray, lane_mask: np.ndarray) -> np.ndarray:
    """(L, Vl, F), (L, Vl) -> (n, 2, 2) segments start -> end of the real lane vectors."""
    v = lane_vectors[lane_mask]
    start = np.stack([v[:, L_PRE_X], v[:, L_PRE_Y]], -1)
    end = np.stack([v[:, L_X], v[:, L_Y]], -1)
    return np.stack([start, end], 1)


def _agent_track(vectors: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(Va, F), (Va,) -> (n + 1, 2) observed points of one agent."""
    v = vectors[mask]
    if len(v) == 0:
        return np.zeros((0, 2))
    return np.concatenate([v[:1, A_PRE_X : A_PRE_X + 2], v[:, A_X : A_X + 2]], 0)


AGENT_COLORS = tuple(c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7)  # grey: other agents


def _wrap(text: str, width: int = 60) -> str:
    """`text` cut to lines of at most `width` characters (long paths: their tail)."""
    import textwrap

    if len(text) > 2 * width and "/" in text:
        text = "…/" + "/".join(text.split("/")[-2:])
    return "\n".join(textwrap.wrap(text, width)) or text


def plot_scene(
    example,
    path,
    *,
    title: Optional[str] = None,
    max_agents_with_modes: int = 12,
    margin: float = 10.0,
    to_world=None,
    frame: str = "scene frame",
) -> Path:
    """Writes one scene (an `adapt_jax.evaluate.Example`) to `path` (PNG): lanes in grey;
    per scored agent one colour: its observed past (solid), ground truth (dashed, black)
    and its K modes (thin lines, endpoint markers sized by probability); other agents grey.
    `to_world` ((..., 2) -> (..., 2), e.g. `VectorizedScene.to_world`): draw in world
    coordinates; `frame` names the coordinates on the axes."""
    b = example.batch
    agent_vectors = np.asarray(b.agent_vectors)[0]
    agent_vector_mask = np.asarray(b.agent_vector_mask)[0]
    agent_mask = np.asarray(b.agent_mask)[0]
    targets = np.asarray(b.targets, np.float64)[0]
    target_valid = np.asarray(b.target_valid)[0]
    traj = np.asarray(example.trajectories, np.float64)
    probs, scored = np.asarray(example.probs), np.asarray(example.scored)
    world = to_world if to_world is not None else (lambda x: np.asarray(x, np.float64))
    if to_world is not None:
        frame = "world frame"

    K = traj.shape[1]
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    segs = world(_lane_segments(np.asarray(b.lane_vectors)[0], np.asarray(b.lane_vector_mask)[0]))
    ax.add_collection(LineCollection(segs, colors="0.78", linewidths=1.2, zorder=1))

    scored_idx = [int(a) for a in np.flatnonzero(scored & agent_mask)][:max_agents_with_modes]
    color_of = {a: AGENT_COLORS[i % len(AGENT_COLORS)] for i, a in enumerate(scored_idx)}
    focus = []  # points that set the view: scored agents' tracks, truths and predictions
    for a in np.flatnonzero(agent_mask):
        track = world(_agent_track(agent_vectors[a], agent_vector_mask[a]))
        color = color_of.get(int(a), "0.55")
        mine = int(a) in color_of
        ax.plot(track[:, 0], track[:, 1], color=color, lw=2.2 if mine else 1.0, zorder=5, solid_capstyle="round")
        if len(track):
            ax.plot(*track[-1], "o", color=color, ms=4 if mine else 2.5, zorder=6)
        v = target_valid[a]
        if v.any() and mine:
            gt = np.concatenate([track[-1:], world(targets[a][v])], 0) if len(track) else world(targets[a][v])
            ax.plot(gt[:, 0], gt[:, 1], color="black", lw=1.4, ls="--", zorder=4)
            ax.plot(*gt[-1], "x", color="black", ms=6, mew=1.5, zorder=8)
            focus.append(gt)
        if mine:
            focus.append(track)
    for a in scored_idx:
        start = world(_agent_track(agent_vectors[a], agent_vector_mask[a])[-1:])
        modes = world(traj[a])  # (K, T, 2)
        for k in np.argsort(-probs[a]):
            line = np.concatenate([start, modes[k]], 0)
            p = float(probs[a, k])
            ax.plot(line[:, 0], line[:, 1], color=color_of[a], lw=0.9, alpha=0.75, zorder=3)
            ax.plot(*modes[k, -1], "o", color=color_of[a], ms=3 + 12 * math.sqrt(max(p, 0.0)),
                    alpha=0.85, mec="white", mew=0.5, zorder=7)
            focus.append(modes[k])
    if focus:
        pts = np.concatenate([f for f in focus if len(f)], 0)
        lo, hi = pts.min(0) - margin, pts.max(0) + margin
        c, half = (lo + hi) / 2, max(hi - lo) / 2
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"x (m, {frame})")
    ax.set_ylabel(f"y (m, {frame})")
    n_scored = int((scored & agent_mask).sum())
    head = title or getattr(example, "name", "") or "validation scene"
    fdes = []
    for a in scored_idx:
        if target_valid[a].any():
            last = np.flatnonzero(target_valid[a])[-1]
            fdes.append(np.linalg.norm(traj[a, :, last] - targets[a, last], axis=-1).min())
    detail = f"; mean minFDE_{K} {np.mean(fdes):.2f} m" if fdes else ""
    ax.set_title(f"{_wrap(head)}\n{int(agent_mask.sum())} agents, {n_scored} scored{detail}", fontsize=9)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="tab:blue", lw=2.2, label="observed past (one colour per agent)"),
               Line2D([], [], color="black", lw=1.4, ls="--", marker="x", label="ground truth"),
               Line2D([], [], color="tab:blue", lw=0.9, marker="o", ms=6,
                      label=f"{K} predicted modes (marker area ~ probability)"),
               Line2D([], [], color="0.55", lw=1.0, label="other agents")]
    ax.legend(handles=handles, fontsize=7, loc="upper left", framealpha=0.85)
    return _save(fig, path, dpi=110)


def read_log(log_path) -> list[dict]:
    p = Path(log_path)
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def _finite(xs, ys):
    pairs = [(x, y) for x, y in zip(xs, ys) if y is not None and math.isfinite(y)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _series(ax, records, key, style, color, label, ms=4):
    x, y = _finite([r["step"] for r in records], [r.get(key) for r in records])
    if x:
        ax.plot(x, y, style, color=color, lw=1.2, ms=ms, label=label)
    return x, y


def _baseline(ax, records, key, label):
    """A horizontal line at the last value of `key` (the constant-velocity baseline)."""
    _, y = _finite([r["step"] for r in records], [r.get(key) for r in records])
    if y:
        ax.axhline(y[-1], color="0.35", ls=":", lw=1.3, label=label)


def plot_loss_curve(log_path, path) -> Path:
    """Training loss (per logging window) and validation loss by step; validation
    minADE_6 / minFDE_6 against constant velocity in a second panel. Markers on every
    point, so that a short run's few points show."""
    records = read_log(log_path)
    tr = [r for r in records if r.get("kind") == "train"]
    va = [r for r in records if r.get("kind") == "val"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    _series(ax1, tr, "loss", ".-" if len(tr) < 100 else "-", "tab:blue", "train loss", ms=5)
    _series(ax1, va, "val_loss", "o-", "tab:red", "validation loss")
    ax1.set_xlabel("step")
    ax1.set_ylabel("loss")
    ax1.set_title("loss")
    ax2.set_title("validation displacement errors")
    _series(ax2, va, "minFDE_6", "o-", "tab:green", "minFDE_6")
    _series(ax2, va, "minADE_6", "s-", "tab:olive", "minADE_6")
    _baseline(ax2, va, "cv_minFDE_6", "constant velocity minFDE_6")
    ax2.set_xlabel("step")
    ax2.set_ylabel("m")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    return _save(fig, path, dpi=100)


def learning_curve(records: Sequence[dict]) -> list[dict]:
    """The periodic validation records with their wall time (s since the run's start):
    step, time_s, minADE_6, minFDE_6, MR_6, MR_interaction_6 and the constant-velocity
    minADE_6 / minFDE_6 (the final record marked `final`)."""
    times = {r["step"]: r.get("time_s") for r in records if r.get("kind") == "train"}
    keys = ("minADE_6", "minFDE_6", "MR_6", "MR_interaction_6", "cv_minADE_6", "cv_minFDE_6")
    out = []
    for r in records:
        if r.get("kind") != "val":
            continue
        row = dict(step=r["step"], time_s=r.get("time_s", times.get(r["step"])), final=bool(r.get("final")))
        row.update({k: r.get(k) for k in keys})
        out.append(row)
    return out


def _interp_linear(x, xp, fp):
    """np.interp, extended past both ends along the first and last segments (not clamped:
    an axis' ticks beyond the data keep their places)."""
    x = np.asarray(x, np.float64)
    y = np.interp(x, xp, fp)
    lo, hi = (fp[1] - fp[0]) / (xp[1] - xp[0]), (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    return np.where(x < xp[0], fp[0] + (x - xp[0]) * lo, np.where(x > xp[-1], fp[-1] + (x - xp[-1]) * hi, y))


def plot_learning_curve(log_path, path, *, constant_velocity: Optional[dict] = None,
                        paper: Optional[dict] = None) -> Path:
    """Validation minADE_6, minFDE_6 and miss rates against step (bottom axis) and wall
    time (top axis), with constant velocity (`constant_velocity`: eval.json's block, else
    the log's) and optional reference values (`paper`: {metric: value}) as lines."""
    every = learning_curve(read_log(log_path))
    rows = [r for r in every if not r["final"]]
    final = [r for r in every if r["final"]][-1:]  # the whole validation split, drawn as a star
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    cv = constant_velocity or {}
    panels = [("minADE_6", "minADE_6 (m)"), ("minFDE_6", "minFDE_6 (m)"), ("MR_interaction_6", "miss rate")]
    for ax, (key, ylabel) in zip(axes, panels):
        x, y = _finite([r["step"] for r in rows], [r.get(key) for r in rows])
        ax.plot(x, y, "o-", color="tab:blue", ms=4, lw=1.3, label="ADAPT (validation)")
        fx, fy = _finite([r["step"] for r in final], [r.get(key) for r in final])
        if fx:
            ax.plot(fx, fy, "*", color="tab:blue", ms=11, label=f"final: {fy[0]:.3g}")
        if key == "MR_interaction_6":
            x2, y2 = _finite([r["step"] for r in rows], [r.get("MR_6") for r in rows])
            ax.plot(x2, y2, "s--", color="tab:purple", ms=3, lw=1.0, label="MR_6 (2 m)")
            ax.lines[0].set_label("MR_interaction_6")
            fx, fy = _finite([r["step"] for r in final], [r.get("MR_6") for r in final])
            if fx:
                ax.plot(fx, fy, "*", color="tab:purple", ms=9, label=f"final MR_6: {fy[0]:.3g}")
        base = cv.get(key) if cv else (rows[-1].get(f"cv_{key}") if rows else None)
        if base is not None:
            ax.axhline(base, color="0.35", ls=":", lw=1.3, label="constant velocity")
        if paper and paper.get(key) is not None:
            ax.axhline(paper[key], color="tab:red", ls="-.", lw=1.0, label="paper")
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        times = [(r["step"], r["time_s"]) for r in rows + final if r.get("time_s") is not None]
        if len(times) >= 2:
            steps, secs = np.array(times, np.float64).T
            top = ax.secondary_xaxis("top", functions=(lambda s: _interp_linear(s, steps, secs) / 60,
                                                       lambda m: _interp_linear(m * 60, secs, steps)))
            top.set_xlabel("training time (min)")
    return _save(fig, path, dpi=110)


def write_all(workdir, examples: Sequence, log_path, *, multi_agent: bool = True,
              frame: str = "scene frame") -> list[Path]:
    """workdir/plots/scene_<i>.png for each example, loss.png and learning_curve.png."""
    out_dir = Path(workdir) / "plots"
    out = [plot_scene(ex, out_dir / f"scene_{i:02d}.png", frame=frame) for i, ex in enumerate(examples)]
    out.append(plot_loss_curve(log_path, out_dir / "loss.png"))
    if any(r.get("kind") == "val" and not r.get("final") for r in read_log(log_path)):
        out.append(plot_learning_curve(log_path, out_dir / "learning_curve.png"))
    return out
