"""Hashes of the programs a config compiles: the train step (its batch size, devices and
microbatches) and the one-scene prediction of `adapt-jax predict`, as lowered StableHLO
without source locations. Two checkouts that print the same hashes run the same programs,
so a refactoring that keeps them keeps the speed and the numerics.

    python scripts/program_hash.py                                  # configs/interaction.py
    python scripts/program_hash.py --set model.cpu_kernels=false
"""
from __future__ import annotations

import argparse
import hashlib
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without install

from adapt_jax.runtime import set_host_devices  # noqa: E402

set_host_devices()  # as the command line: before JAX starts

from adapt_jax import data  # noqa: E402
from adapt_jax.config import load_config  # noqa: E402
from adapt_jax.evaluate import make_predict_step  # noqa: E402
from adapt_jax.model.adapt import resolve_cpu_kernels  # noqa: E402
from adapt_jax.train import _step_key, compiled_steps, init_state, make_mesh  # noqa: E402


def _digest(lowered) -> str:
    text = re.sub(r"#loc[^\n]*", "", re.sub(r"loc\([^\n]*", "", lowered.as_text()))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="interaction", help="config name or file (default: interaction)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, as for adapt-jax train")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    model_cfg, _ = resolve_cpu_kernels(cfg.model)
    mesh = make_mesh()
    steps = compiled_steps(model_cfg, _step_key(cfg.train), mesh)
    scenes = [data.vectorize(s, frame="scene") for s in data.load("synthetic", num_scenes=cfg.train.batch_size)]
    batch = data.collate(scenes)
    state = init_state(steps.model, steps.tx, cfg.train.seed, mesh, steps.init)
    train = steps.train_step.fn.lower(state, batch, steps.train_step.pack_for(batch))
    predict = make_predict_step(steps.model)
    one = data.collate(scenes[:1])
    print(f"cpu_kernels {model_cfg.cpu_kernels}, batch {cfg.train.batch_size}, {mesh.devices.size} device(s)")
    print(f"train step  {_digest(train)}")
    print(f"predict     {_digest(predict.fn.lower({'params': state.params}, one, predict.pack_for(one)))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
