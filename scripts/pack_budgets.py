"""What the data-derived packing budgets cost: the train step with each shape's budget from
`input_pipeline.PackPlan` against the tightest budget one compilation per shape can have,
the largest need among the run's first batches (a budget fitted to them after the fact).

    python scripts/pack_budgets.py                      # configs/interaction.py
    python scripts/pack_budgets.py --batches 20 --rounds 5 --out results/pack_budgets.json

Both run the same batches on the devices (the training iterator's first `--batches`, with
augmentation and balancing): each batch's two steps one right after the other, in
alternating order. Reports the budgets, the per-step medians and the median of the
per-batch ratios with its quartiles.
"""
from __future__ import annotations

import functools
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without install

from adapt_jax.runtime import set_host_devices  # noqa: E402

set_host_devices()  # as the command line: before JAX starts

import jax  # noqa: E402

import loop_setup  # noqa: E402  (scripts/loop_setup.py)
from adapt_jax.model.adapt import PackBudget  # noqa: E402
from adapt_jax.run_log import git_commit  # noqa: E402
from adapt_jax.train import batch_putter, init_state  # noqa: E402


def _shape(batch) -> tuple:
    s = batch.shape
    return s["A"], s["Va"], s["L"], s["Vl"]


def main(argv=None) -> int:
    ap = loop_setup.parser(__doc__)
    ap.add_argument("--batches", type=int, default=20, help="timed steps per round (default 20)")
    ap.add_argument("--fit", type=int, default=64, help="batches the fitted budget holds (default 64)")
    ap.add_argument("--rounds", type=int, default=5, help="passes over the batches (default 5)")
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args(argv)

    run = loop_setup.setup(args)
    tc, mesh, steps, step_fn, plan, model_cfg = run.cfg.train, run.mesh, run.steps, run.step_fn, run.plan, run.model_cfg
    with run.iterator() as it:
        host = [next(it) for _ in range(max(args.fit, args.batches))]
    needs: dict[tuple, PackBudget] = {}
    for b in host[: args.fit]:
        need = steps.train_step.pack_for(b)  # no plan: the batch's own need
        needs[_shape(b)] = functools.reduce(PackBudget.merge, [need] + ([needs[_shape(b)]] if _shape(b) in needs else []))
    timed = [b for b in host[: args.batches] if _shape(b) in needs]
    put = batch_putter(mesh)
    device = [put(b) for b in timed]
    schemes = {"plan": [step_fn.pack_for(b) for b in timed], "fitted": [needs[_shape(b)] for b in timed]}
    state = init_state(steps.model, steps.tx, tc.seed, mesh, steps.init)
    for packs in schemes.values():  # every program compiled before timing
        for b, p in zip(device, packs):
            state, m = step_fn(state, b, pack=p)
            jax.device_get(m)
    times: dict[str, list] = {k: [] for k in schemes}
    pairs = []  # (plan / fitted) of one batch, the two steps one right after the other
    for r in range(args.rounds):
        for i, b in enumerate(device):
            t = {}
            for name in (("plan", "fitted") if (r + i) % 2 == 0 else ("fitted", "plan")):
                t0 = time.perf_counter()
                state, m = step_fn(state, b, pack=schemes[name][i])
                jax.device_get(m)
                t[name] = time.perf_counter() - t0
            pairs.append(t["plan"] / t["fitted"])
            for name in schemes:
                times[name].append(t[name])
        print(f"round {r + 1}: plan {statistics.median(times['plan'][-len(device):]):.3f} s, fitted "
              f"{statistics.median(times['fitted'][-len(device):]):.3f} s", file=sys.stderr)
    ratios = pairs
    shapes = sorted({_shape(b) for b in timed})
    out = dict(config=args.config, overrides=args.overrides, batch_size=tc.batch_size,
               devices=int(mesh.devices.size), microbatches=tc.batch_size // (tc.microbatch_size or tc.batch_size),
               cpu_kernels=bool(model_cfg.cpu_kernels), batches=len(timed), fit_batches=args.fit, rounds=args.rounds,
               budgets={str(s): dict(plan=[list(p) for p in plan.planned(s) if p is not None],
                                     fitted=[list(p) for p in needs[s] if p is not None]) for s in shapes},
               plan_s=statistics.median(times["plan"]), fitted_s=statistics.median(times["fitted"]),
               ratio=statistics.median(ratios), ratio_quartiles=[float(q) for q in statistics.quantiles(ratios, n=4)],
               steps_s=times,
               commit=git_commit(), date=time.strftime("%Y-%m-%d"))
    print(json.dumps({k: out[k] for k in ("budgets", "plan_s", "fitted_s", "ratio", "ratio_quartiles")}, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
