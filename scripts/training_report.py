"""A training workdir -> results/<name>.json (final metrics beside constant velocity and the
paper, the learning curve, what ran) and results/<name>.png (the learning curve).

    python scripts/training_report.py runs/interaction_final --name interaction_training \\
        --command "adapt-jax train --config interaction --workdir runs/interaction_final"
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without install

from adapt_jax.plots import learning_curve, plot_learning_curve, read_log  # noqa: E402

# ADAPT on the INTERACTION validation set, multi-agent (Aydemir et al., ICCV 2023);
# its MR is the INTERACTION benchmark's miss definition.
PAPER = {"minADE_6": 0.161, "minFDE_6": 0.344, "MR_interaction_6": 0.010}
KEYS = ("minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "MR_interaction_1", "MR_interaction_6",
        "brier_minFDE_6", "joint_minADE_6", "joint_minFDE_6")


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir")
    ap.add_argument("--name", required=True, help="results/<name>.json and .png")
    ap.add_argument("--command", required=True, help="the command that trained it (recorded)")
    ap.add_argument("--date", help="the run's date (default: eval.json's modification date)")
    args = ap.parse_args(argv)
    wd = Path(args.workdir)
    ev = json.loads((wd / "eval.json").read_text())
    cv = ev["constant_velocity"]
    date = args.date or time.strftime("%Y-%m-%d", time.gmtime((wd / "eval.json").stat().st_mtime))
    out = dict(
        command=args.command, date=date, hardware=f"{cpu_name()}, {os.cpu_count()} cores",
        runtime=ev["runtime"], config=json.loads((wd / "config.json").read_text()),
        final=dict(model={k: ev.get(k) for k in KEYS}, constant_velocity={k: cv.get(k) for k in KEYS},
                   paper=PAPER, num_scored_agents=ev.get("num_scored_agents"), num_scenes=ev.get("num_scenes")),
        learning_curve=learning_curve(read_log(wd / "log.jsonl")),
    )
    res = ROOT / "results"
    res.mkdir(exist_ok=True)
    (res / f"{args.name}.json").write_text(json.dumps(out, indent=1) + "\n")
    plot_learning_curve(wd / "log.jsonl", res / f"{args.name}.png", constant_velocity=cv, paper=PAPER)
    m, c = out["final"]["model"], out["final"]["constant_velocity"]
    print("| metric | ADAPT (this run) | constant velocity | paper |\n|---|---|---|---|")
    for k in KEYS:
        print(f"| {k} | {m[k]:.3f} | {c[k]:.3f} | {PAPER.get(k, '') if k in PAPER else ''} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
