"""Figures written by training and prediction (matplotlib, Agg backend, PNG).

- `plot_scene`: one scene in its normalized frame: lane segments (grey), observed tracks,
  ground-truth futures, and the K predicted modes of the scored agents (the focal agent's
  probabilities in the legend, every agent's mode endpoints sized by probability).
- `plot_loss_curve`: training loss and validation loss (and validation minFDE_6) by step.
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
               "gold", "tab:gray")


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


def plot_scene(
    example,
    path,
    *,
    title: Optional[str] = None,
    max_agents_with_modes: int = 12,
    margin: float = 10.0,
) -> Path:
    """Writes one scene (an `adapt_jax.evaluate.Example`) to `path` (PNG)."""
    b = example.batch
    agent_vectors = np.asarray(b.agent_vectors)[0]
    agent_vector_mask = np.asarray(b.agent_vector_mask)[0]
    agent_mask = np.asarray(b.agent_mask)[0]
    targets = np.asarray(b.targets)[0]
    target_valid = np.asarray(b.target_valid)[0]
    traj, probs, scored = np.asarray(example.trajectories), np.asarray(example.probs), np.asarray(example.scored)

    K = traj.shape[1]
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    segs = _lane_segments(np.asarray(b.lane_vectors)[0], np.asarray(b.lane_vector_mask)[0])
    ax.add_collection(LineCollection(segs, colors="0.7", linewidths=1.3, zorder=1))

    focus = []  # points that set the view: scored agents' tracks, truths and predictions
    for a in np.flatnonzero(agent_mask):
        track = _agent_track(agent_vectors[a], agent_vector_mask[a])
        is_scored = bool(scored[a])
        ax.plot(track[:, 0], track[:, 1], color="tab:blue" if is_scored else "0.45",
                lw=2.0 if a == 0 else 1.2, zorder=4,
                label="observed" if a == 0 else None)
        if len(track):
            ax.plot(*track[-1], "o", color="tab:blue" if is_scored else "0.45", ms=3, zorder=5)
        v = target_valid[a]
        if v.any():
            gt = np.concatenate([track[-1:], targets[a][v]], 0) if len(track) else targets[a][v]
            ax.plot(gt[:, 0], gt[:, 1], color="tab:green" if is_scored else "0.6",
                    lw=2.0 if is_scored else 1.0, ls="-" if is_scored else ":", zorder=3,
                    label="ground truth" if a == 0 else None)
            if is_scored:
                focus.append(gt)
        if is_scored:
            focus.append(track)
    scored_idx = [int(a) for a in np.flatnonzero(scored & agent_mask)][:max_agents_with_modes]
    main = scored_idx[0] if scored_idx else None  # its modes are drawn bold, named in the legend
    for a in scored_idx:
        order = np.argsort(-probs[a])
        start = _agent_track(agent_vectors[a], agent_vector_mask[a])[-1:]
        bold = a == main
        for k in order:
            line = np.concatenate([start, traj[a, k]], 0)
            p = float(probs[a, k])
            color = MODE_COLORS[k % len(MODE_COLORS)]
            ax.plot(line[:, 0], line[:, 1], color=color, lw=2.0 if bold else 0.9,
                    alpha=(0.4 + 0.6 * p) if bold else (0.2 + 0.5 * p), zorder=7 if bold else 6,
                    label=f"mode {k}: p={p:.2f}" if bold else None)
            ax.plot(*traj[a, k, -1], "*" if bold else "o", color=color,
                    ms=(5 + 10 * p) if bold else (2 + 4 * p), zorder=8 if bold else 6)
            focus.append(traj[a, k])
    if focus:
        pts = np.concatenate([f for f in focus if len(f)], 0)
        lo, hi = pts.min(0) - margin, pts.max(0) + margin
        c, half = (lo + hi) / 2, max(hi - lo) / 2
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m, normalized frame)")
    ax.set_ylabel("y (m)")
    n_scored = int((scored & agent_mask).sum())
    head = title or getattr(example, "name", "") or "validation scene"
    detail = ""
    if main is not None and target_valid[main].any():
        last = np.flatnonzero(target_valid[main])[-1]
        fde = np.linalg.norm(traj[main, :, last] - targets[main, last], axis=-1).min()
        detail = f", its minFDE_{K} = {fde:.2f} m"
    ax.set_title(f"{head}\n{int(agent_mask.sum())} agents, {n_scored} scored; bold: modes of agent "
                 f"{main if main is not None else '-'}{detail}", fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, fontsize=7, loc="upper left", framealpha=0.85)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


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


def plot_loss_curve(log_path, path) -> Path:
    """Training loss (per logging window) and validation loss by step; validation
    minFDE_6 in a second panel when logged."""
    records = read_log(log_path)
    tr = [r for r in records if r.get("kind") == "train"]
    va = [r for r in records if r.get("kind") == "val"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    x, y = _finite([r["step"] for r in tr], [r.get("loss") for r in tr])
    ax1.plot(x, y, color="tab:blue", lw=1.2, label="train loss")
    x, y = _finite([r["step"] for r in va], [r.get("val_loss") for r in va])
    ax1.plot(x, y, "o-", color="tab:red", lw=1.2, ms=4, label="validation loss")
    ax1.set_xlabel("step")
    ax1.set_ylabel("loss")
    ax1.set_title("loss")
    if ax1.get_legend_handles_labels()[0]:
        ax1.legend()
    ax1.grid(alpha=0.3)
    x, y = _finite([r["step"] for r in va], [r.get("minFDE_6") for r in va])
    ax2.plot(x, y, "o-", color="tab:green", lw=1.2, ms=4, label="validation minFDE_6")
    x, y = _finite([r["step"] for r in va], [r.get("minADE_6") for r in va])
    ax2.plot(x, y, "s--", color="tab:olive", lw=1.0, ms=3, label="validation minADE_6")
    x, y = _finite([r["step"] for r in va], [r.get("cv_minFDE_6") for r in va])
    ax2.plot(x, y, ":", color="0.4", lw=1.2, label="constant velocity FDE")
    ax2.set_xlabel("step")
    ax2.set_ylabel("m")
    ax2.set_title("validation displacement errors")
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_all(workdir, examples: Sequence, log_path, *, multi_agent: bool = True) -> list[Path]:
    """workdir/plots/scene_<i>.png for each example and workdir/plots/loss.png."""
    out_dir = Path(workdir) / "plots"
    out = [plot_scene(ex, out_dir / f"scene_{i:02d}.png") for i, ex in enumerate(examples)]
    out.append(plot_loss_curve(log_path, out_dir / "loss.png"))
    return out
