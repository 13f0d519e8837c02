"""The training set-up the measuring scripts share with `adapt-jax train`: config, mesh,
data, compiled steps, the packing plan and the training iterator. Import after
`set_host_devices()` (the scripts do so before JAX starts)."""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Callable

from adapt_jax.config import Config, load_config
from adapt_jax.data import PrefetchIterator
from adapt_jax.input_pipeline import PackPlan
from adapt_jax.model.adapt import ModelConfig, resolve_cpu_kernels
from adapt_jax.train import (_step_key, bucket_spec, build_datasets, compiled_steps, make_augment, make_mesh,
                             reads_narrow)


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with --config and --set, as for adapt-jax train."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--config", default="interaction", help="config name or file (default: interaction)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, as for adapt-jax train")
    return ap


@dataclasses.dataclass
class LoopSetup:
    cfg: Config
    model_cfg: ModelConfig  # cpu_kernels resolved
    mesh: Any
    train_ds: Any
    steps: Any  # train.Steps
    balance: Any  # the iterator's slot groups (None: unbalanced)
    plan: Any  # input_pipeline.PackPlan of the train set
    step_fn: Callable  # the train step with the plan's budgets, as the loop packs batches
    iterator: Callable[[], PrefetchIterator]  # a fresh training iterator (augmentation on)


def setup(args) -> LoopSetup:
    cfg = load_config(args.config, args.overrides)
    tc, dc = cfg.train, cfg.data
    mesh = make_mesh()
    train_ds, _ = build_datasets(dc, progress=True)
    model_cfg, _ = resolve_cpu_kernels(cfg.model)
    steps = compiled_steps(model_cfg, _step_key(tc), mesh)
    balance = steps.train_step.slot_groups(tc.batch_size)
    plan = PackPlan.of(train_ds, bucket_spec(dc), steps.train_step, tc.batch_size, balanced=balance is not None)

    def iterator() -> PrefetchIterator:
        return PrefetchIterator(train_ds, tc.batch_size, bucket_spec(dc), seed=tc.seed, shuffle=True,
                                drop_last=True, augment=make_augment(dc), prefetch=dc.prefetch,
                                balance=balance, narrow=reads_narrow(cfg.model))

    return LoopSetup(cfg, model_cfg, mesh, train_ds, steps, balance, plan, steps.train_step.with_plan(plan), iterator)
