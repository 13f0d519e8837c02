"""Training loop against the step alone: is the input pipeline keeping up?

    python scripts/step_vs_loop.py                       # configs/interaction.py, 40 batches, 5 rounds
    python scripts/step_vs_loop.py --config synthetic --out step_vs_loop.json

The same config, data and compiled step as `adapt-jax train`. Each round times
  * step alone: the step on batches already on the devices (put beforehand), one after
    another, each result fetched as the loop does;
  * loop: what the training loop does per step: the next host batch from the prefetching
    iterator (augmentation on), put on the devices, step, metrics fetched.
Both run the same batches (the iterator's batches 1..N, in order), so the packing budgets
and compiled programs are the same. Reports per-step medians over rounds and their ratio.
"""
from __future__ import annotations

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
from adapt_jax.train import batch_putter, init_state  # noqa: E402


def main(argv=None) -> int:
    ap = loop_setup.parser(__doc__)
    ap.add_argument("--batches", type=int, default=40, help="steps per round (default 40)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of each (default 5)")
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args(argv)

    run = loop_setup.setup(args)
    tc, mesh, steps, step_fn, iterator = run.cfg.train, run.mesh, run.steps, run.step_fn, run.iterator
    model_cfg = run.model_cfg
    state = init_state(steps.model, steps.tx, tc.seed, mesh, steps.init)
    put = batch_putter(mesh)

    with iterator() as it:  # batch 0 starts the loop untimed; batches 1..N are timed
        host = [next(it) for _ in range(args.batches + 1)]
    packs = [step_fn.pack_for(b) for b in host][1:]
    device = [put(b) for b in host[1:]]
    print(f"compiling ({len(set(map(str, packs)))} program(s)) ...", file=sys.stderr)
    for b, p in zip(device, packs):  # every program compiled before timing
        state, m = step_fn(state, b, pack=p)
        jax.device_get(m)

    alone, loop = [], []
    for r in range(args.rounds):
        t0 = time.perf_counter()
        for b, p in zip(device, packs):
            state, m = step_fn(state, b, pack=p)
            jax.device_get(m)
        alone.append((time.perf_counter() - t0) / args.batches)
        with iterator() as it:
            next(it)  # batch 0; then the worker fills its queue, as in a running loop
            time.sleep(1.0)
            t0 = time.perf_counter()
            for _ in range(args.batches):
                b = next(it)
                state, m = step_fn(state, put(b), pack=step_fn.pack_for(b))
                jax.device_get(m)
            loop.append((time.perf_counter() - t0) / args.batches)
        print(f"round {r + 1}: step alone {alone[-1]:.3f} s, loop {loop[-1]:.3f} s", file=sys.stderr)
    ratios = [lp / a for lp, a in zip(loop, alone)]
    out = dict(config=args.config, overrides=args.overrides, batch_size=tc.batch_size,
               devices=int(mesh.devices.size), microbatches=tc.batch_size // (tc.microbatch_size or tc.batch_size),
               cpu_kernels=bool(model_cfg.cpu_kernels), batches=args.batches, rounds=args.rounds,
               step_alone_s=statistics.median(alone), loop_s=statistics.median(loop),
               ratio_median=statistics.median(ratios), step_alone_rounds=alone, loop_rounds=loop,
               jax=jax.__version__, date=time.strftime("%Y-%m-%d"))
    print(json.dumps(out, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
