"""A short training run on the real INTERACTION recordings: does the validation loss fall,
and does the model beat constant velocity after a few hundred steps?

    python scripts/train_interaction_short.py                   # 400 steps, batch 16
    python scripts/train_interaction_short.py --steps 200 --set train.learning_rate=5e-4
    python scripts/train_interaction_short.py --recipe          # keep dropout and augmentation

It is `adapt-jax train --config interaction` with a short budget (the paper's model; a
higher learning rate than the 2e-4 of the full recipe, since the run is 150x shorter; no
dropout or scale/drop augmentation, which only slow the fit in a run this short), then a
table of the validation records of workdir/log.jsonl. Not part of CI: 21.5 minutes on
the 2-core machine for 400 steps, a few more the first time to build the preprocessing
cache (README, "Measured runs"). Data: $ADAPT_DATA_DIR/interaction (default ../shared/data).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without install

from adapt_jax.config import load_config  # noqa: E402
from adapt_jax.train import train  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--eval-batches", type=int, default=25, help="validation batches per periodic eval")
    ap.add_argument("--recipe", action="store_true", help="keep the full recipe's dropout and augmentation")
    ap.add_argument("--workdir", default="runs/interaction_short")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    overrides = [f"train.num_steps={args.steps}", f"train.batch_size={args.batch_size}",
                 f"train.learning_rate={args.lr}", f"train.eval_every={args.eval_every}",
                 f"train.eval_batches={args.eval_batches}", f"train.checkpoint_every={args.eval_every}",
                 "train.num_plots=4",
                 *(() if args.recipe else ("model.dropout=0.0", "data.augment_scale=false",
                                           "data.augment_drop_static=false")),
                 *args.overrides]
    cfg = load_config(ROOT / "configs" / "interaction.py", overrides)
    t0 = time.perf_counter()
    summary = train(cfg, args.workdir)
    wall = time.perf_counter() - t0
    records = [json.loads(line) for line in (Path(args.workdir) / "log.jsonl").read_text().splitlines()]
    print(f"\n{'step':>6} {'val_loss':>9} {'minADE_6':>9} {'minFDE_6':>9} {'CV minFDE_6':>12}")
    for r in records:
        if r.get("kind") == "val":
            print(f"{r['step']:>6} {r['val_loss']:9.3f} {r['minADE_6']:9.3f} {r['minFDE_6']:9.3f} "
                  f"{r['cv_minFDE_6']:12.3f}{'  (final, all val scenes)' if r.get('final') else ''}")
    cv = summary["constant_velocity"]
    print(f"\nfinal: minFDE_6 {summary['minFDE_6']:.3f} vs constant velocity {cv['minFDE_6']:.3f} "
          f"(ratio {summary['minFDE_6'] / cv['minFDE_6']:.3f}); minADE_6 {summary['minADE_6']:.3f} vs "
          f"{cv['minADE_6']:.3f}; {summary['num_scenes']} val scenes; wall {wall / 60:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
