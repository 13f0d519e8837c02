"""A finished training workdir -> a published model folder: config.json, the parameters
(float32, no optimizer state) as an inference checkpoint, and the run's log.jsonl,
eval.json and learning curve. `adapt-jax eval/predict --checkpoint OUT` read it as it is.

    python scripts/export_pretrained.py runs/interaction pretrained/interaction
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without install

import jax  # noqa: E402
import numpy as np  # noqa: E402

from adapt_jax.checkpoint import Checkpointer, restore_for_inference, save_params_checkpoint  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", help="a finished `adapt-jax train` workdir")
    ap.add_argument("out", help="the folder to write (replaced)")
    ap.add_argument("--which", choices=("latest", "best"), default="latest",
                    help="the run's final parameters (default) or its best by validation")
    args = ap.parse_args(argv)
    workdir, out = Path(args.workdir), Path(args.out)
    if not (workdir / "eval.json").exists():
        ap.error(f"{workdir}: no eval.json (the run has not finished)")
    variables, cfg = restore_for_inference(workdir, which=args.which)
    step = Checkpointer(workdir).latest_step() if args.which == "latest" else 0
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), variables["params"])
    if out.exists():
        shutil.rmtree(out)
    save_params_checkpoint(out, {"params": params}, cfg, step=int(step or 0))
    for name in ("log.jsonl", "eval.json"):
        shutil.copy2(workdir / name, out / name)
    curve = workdir / "plots" / "learning_curve.png"
    if curve.exists():
        shutil.copy2(curve, out / "learning_curve.png")
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    print(json.dumps(dict(out=str(out), step=int(step or 0), parameters=n, bytes=size)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
