"""Times the synthetic scene generator and, optionally, plots a few scenes.

    python scripts/bench_synthetic.py                     # generate(10000), prints scenes/s
    python scripts/bench_synthetic.py -n 2000 --plot /tmp/synthetic.png
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from adapt_jax.data import synthetic


def plot_scenes(scenes, path: str, cols: int = 4) -> None:
    """Lanes (grey, junction lanes darker), observed tracks (blue), futures (red), focal
    agent thicker; one panel per scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = int(np.ceil(len(scenes) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    for ax, sc in zip(axes.flat, scenes):
        for lane in sc.lanes:
            c = lane.centerline
            ax.plot(c[:, 0], c[:, 1], color="0.45" if lane.is_intersection == 1 else "0.75",
                    lw=0.8, zorder=1)
            if lane.has_traffic_control == 1:
                ax.plot(c[-1, 0], c[-1, 1], "s", color="orange", ms=2, zorder=2)
        H = sc.num_observed
        for a in range(sc.num_agents):
            lw = 2.2 if a == sc.focal else 1.0
            p = sc.positions[a]
            ax.plot(p[:H, 0], p[:H, 1], color="tab:blue", lw=lw, zorder=3)
            ax.plot(p[H - 1 :, 0], p[H - 1 :, 1], color="tab:red", lw=lw, zorder=3)
            last = np.nonzero(sc.valid[a, :H])[0]
            if len(last):
                ax.plot(*p[last[-1]], "o", color="k" if sc.scored[a] else "0.6", ms=2.5, zorder=4)
        f = sc.positions[sc.focal, sc.num_observed - 1]
        ax.set_xlim(f[0] - 60, f[0] + 60)
        ax.set_ylim(f[1] - 60, f[1] + 60)
        ax.set_aspect("equal")
        ax.set_title(sc.scenario_id, fontsize=9)
    for ax in list(axes.flat)[len(scenes) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", "--num-scenes", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", help="write a PNG of the first scenes here")
    ap.add_argument("--plot-count", type=int, default=12)
    ap.add_argument("--layout", action="append", help="restrict to this layout (repeatable)")
    args = ap.parse_args()
    opts = {"layouts": tuple(args.layout)} if args.layout else {}

    t0, c0 = time.perf_counter(), time.process_time()
    scenes = synthetic.generate(args.num_scenes, seed=args.seed, **opts)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    agents = np.array([s.num_agents for s in scenes])
    lanes = np.array([len(s.lanes) for s in scenes])
    print(f"generate({args.num_scenes}): {dt:.2f} s wall ({cpu:.2f} s CPU), "
          f"{args.num_scenes / dt:.0f} scenes/s; "
          f"agents/scene {agents.mean():.1f} (min {agents.min()}, max {agents.max()}), "
          f"lane segments/scene {lanes.mean():.1f}")
    if args.plot:
        plot_scenes(scenes[: args.plot_count], args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
