"""Training: optax Adam with the official step schedule, a jitted data-parallel step, the loop.

    from adapt_jax.config import load_config
    from adapt_jax.train import train
    summary = train(load_config("configs/synthetic.py"), "runs/synthetic")

Data parallelism (adapt_jax.sharding): one `Mesh` over every device (axis "data"); each batch is sharded on its
leading (scene) axis with `NamedSharding(mesh, P("data"))`, parameters and optimizer state
are replicated, and XLA inserts the gradient all-reduce. The same code runs on 1 and N
devices; the global batch size must be divisible by the device count. When the devices
span several processes each one computes its rows' gradient and one flat buffer is
all-reduced instead (`train.flat_all_reduce`; gloo pays per array).
With `train.microbatch_size` the step accumulates the gradient over slices of the batch
(`accumulated_value_and_grad`): a fraction of the activation memory, and without dropout
the same update up to float rounding (dropout masks are drawn per microbatch, so with
dropout the update is an equally distributed but different sample).

Multi-host: when the usual cluster variables are set (`JAX_COORDINATOR_ADDRESS` with
`JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`, or a multi-task Slurm / Open MPI job),
`jax.distributed.initialize()` is called first. Every process then builds the same global
batch order and feeds its own rows (`jax.make_array_from_process_local_data`); only process
0 writes logs, config and plots (orbax coordinates the checkpoint writes). After each step
the processes agree on stopping (a signal or the time budget on any one of them), so that
they all checkpoint the same step and none waits in a collective for one that has left.
tests/test_multihost.py runs two processes on one machine.

Resume is exact: the dropout key of step s is `fold_in(state.rng, s)`, the data order is a
function of (seed, epoch, position) and the checkpoint stores the iterator position, so a
run stopped and resumed ends with the same parameters as one that was never interrupted.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from adapt_jax import jsonio
from adapt_jax.batch import Batch, empty_batch
from adapt_jax.config import Config, ConfigError, TrainConfig, config_diff, save_config
from adapt_jax.data import PrefetchIterator
from adapt_jax.evaluate import EvalResult, evaluate, make_eval_step
# The input pipeline and the device helpers live in their own modules; their names are
# also reachable from here (adapt_jax.train.build_datasets, ...).
from adapt_jax.input_pipeline import (Subset, _is_val, _split, _vectorized, bucket_spec,  # noqa: F401
                                      PackPlan, build_datasets, eval_batches, make_augment, reads_narrow,
                                      vectorize_options)
from adapt_jax.loss import adapt_loss, loss_mask
from adapt_jax.model.adapt import ADAPT, PackBudget, PackedStep, resolve_cpu_kernels
from adapt_jax.model.init import torch_like
from adapt_jax.run_log import JsonlLog, LoopClock, RunLog, TensorBoardLog, _clean, _version, git_commit  # noqa: F401
from adapt_jax.sharding import (agree_to_stop, batch_putter, check_batch_size, make_mesh,  # noqa: F401
                                maybe_initialize_distributed, replicate)

# Keys that may change between a run and its resume (they do not alter the trajectory of
# the parameters up to the step already reached).
RESUMABLE_KEYS = {"train.num_steps", "train.log_every", "train.eval_every", "train.eval_batches",
                  "train.checkpoint_every", "train.keep_last", "train.time_budget_s",
                  "train.num_plots", "train.tensorboard", "data.prefetch", "data.cache_dir", "data.in_memory"}


class Interrupted(KeyboardInterrupt):
    """Training stopped by a signal (`signum`) after checkpointing the step it was in."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = signum


class NonFiniteError(RuntimeError):
    """The loss or the gradient norm became NaN/inf; the bad state was not saved."""


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32: optimizer steps taken
    params: Any
    opt_state: Any
    rng: jax.Array  # (2,) uint32 base key; step s uses fold_in(rng, s)


# --------------------------------------------------------------------------- optimizer


def lr_schedule(tc: TrainConfig) -> optax.Schedule:
    """learning_rate, multiplied by `gamma` from step floor(m * num_steps) on, for each m in
    `milestones` (official: x0.15 at 70 % and again at 90 %)."""
    scales: dict[int, float] = {}
    for m in tc.milestones:
        b = int(m * tc.num_steps)
        scales[b] = scales.get(b, 1.0) * tc.gamma  # coinciding milestones compound
    return optax.piecewise_constant_schedule(tc.learning_rate, scales)


def make_optimizer(tc: TrainConfig) -> tuple[optax.GradientTransformation, optax.Schedule]:
    schedule = lr_schedule(tc)
    return optax.adam(schedule), schedule


# --------------------------------------------------------------------------- state and step


def init_params(model: ADAPT, key: jax.Array) -> dict:
    """Trainable parameters of `model` (the "official" collection is left out)."""
    sample = empty_batch(1, 1, 1, 1, 1, model.config.num_future)
    params = model.init({"params": key}, sample)["params"]
    if model.config.init == "torch":
        params = torch_like(params, jax.random.fold_in(key, 1))
    return params


def make_init(model: ADAPT, tx: optax.GradientTransformation, mesh: Optional[Mesh] = None):
    """Jitted `init(seed) -> TrainState`: params from fold_in(PRNGKey(seed), 0), the dropout
    base key fold_in(PRNGKey(seed), 1), Adam state; replicated over `mesh`."""

    def init(seed):
        root = jax.random.PRNGKey(seed)
        params = init_params(model, jax.random.fold_in(root, 0))
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                          rng=jax.random.fold_in(root, 1))

    if mesh is None:
        return jax.jit(init)
    return jax.jit(init, out_shardings=NamedSharding(mesh, P()))


def init_state(model: ADAPT, tx: optax.GradientTransformation, seed: int, mesh: Optional[Mesh] = None,
               init_fn=None) -> TrainState:
    """A fresh TrainState (see `make_init`; pass `init_fn` to reuse a compiled one)."""
    init_fn = make_init(model, tx, mesh) if init_fn is None else init_fn
    return init_fn(jnp.asarray(seed, jnp.uint32))


def split_microbatches(batch: Batch, microbatches: int) -> Batch:
    """(B, ...) leaves -> (M, B/M, ...): scene i·M + j goes to microbatch j, so that under a
    batch sharded on its leading axis every microbatch is spread evenly over the devices."""
    def split(x):
        x = x.reshape(x.shape[0] // microbatches, microbatches, *x.shape[1:])
        return jnp.swapaxes(x, 0, 1)
    return jax.tree.map(split, batch)


def microbatch(batch: Batch, j: jax.Array, microbatches: int) -> Batch:
    """`split_microbatches(batch, microbatches)[j]` for a traced j without building the
    split: (B, ...) leaves -> (B/M, ...), a strided slice of one microbatch's rows (the
    split's transpose would copy the whole batch, twice under `lax.scan`)."""
    def take(x):
        x = x.reshape(x.shape[0] // microbatches, microbatches, *x.shape[1:])
        return jax.lax.dynamic_index_in_dim(x, j, axis=1, keepdims=False)
    return jax.tree.map(take, batch)


def merge_microbatches(tree: Any) -> Any:
    """The inverse of `split_microbatches`: (M, B/M, ...) leaves -> (B, ...)."""
    def merge(x):
        x = jnp.swapaxes(x, 0, 1)
        return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])
    return jax.tree.map(merge, tree)


def accumulated_value_and_grad(loss_fn: Callable, params: Any, batch: Batch, rng: jax.Array,
                               microbatches: int = 1):
    """`jax.value_and_grad(loss_fn, has_aux=True)` of a weighted-mean loss over the batch,
    computed on M microbatches one after another (a `lax.scan`; activations for one
    microbatch at a time).

    loss_fn(params, batch, rng) -> (loss, (terms, weight)): loss and terms are means over
    the batch weighted by per-scene counts whose sum is `weight`. Then the batch's loss is
    Σ_j w_j loss_j / Σ_j w_j over microbatches j, and so are its terms and gradient; M = 1
    is the plain call with `rng` as given, M > 1 gives microbatch j the key fold_in(rng, j).
    -> ((loss, terms), grads)."""
    if microbatches == 1:
        (loss, (terms, _)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, rng)
        return (loss, terms), grads
    return _normalized(*weighted_sums(loss_fn, params, batch, rng, microbatches))


def weighted_sums(loss_fn: Callable, params: Any, batch: Batch, rng: jax.Array, microbatches: int = 1):
    """The unnormalized parts of `accumulated_value_and_grad`: (W, (Σ w·loss, Σ w·terms),
    Σ w·grads) over the M microbatches (weights w, W = Σ w), so that parts computed on
    different devices can be summed before dividing by the total weight."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if microbatches == 1:
        (loss, (terms, w)), grads = grad_fn(params, batch, rng)
        return w, jax.tree.map(lambda x: w * x, (loss, terms)), jax.tree.map(lambda g: w * g, grads)

    def body(acc, j):
        mb = microbatch(batch, j, microbatches)
        (loss, (terms, w)), grads = grad_fn(params, mb, jax.random.fold_in(rng, j))
        return jax.tree.map(lambda a, g: a + w * g, acc, grads), (w, loss, terms)

    zeros = jax.tree.map(jnp.zeros_like, params)
    grads, (w, loss, terms) = jax.lax.scan(body, zeros, jnp.arange(microbatches))
    return w.sum(), jax.tree.map(lambda x: (w * x).sum(), (loss, terms)), grads


def _normalized(total, sums, grads):
    inv = jnp.where(total > 0, 1.0 / jnp.where(total > 0, total, 1.0), 0.0)
    return jax.tree.map(lambda x: x * inv, sums), jax.tree.map(lambda g: g * inv, grads)


def sharded_value_and_grad(loss_fn: Callable, params: Any, batch: Batch, rng: jax.Array, mesh: Mesh,
                           microbatches: int = 1):
    """`accumulated_value_and_grad` with the batch split over the devices of `mesh` (axis
    "data"): each device runs its own rows (its microbatches one after another, the
    dropout key folded with its index) and the weighted sums of all devices are added in
    one all-reduce of a single flat buffer. XLA would otherwise all-reduce each of the ~270
    gradient arrays as one operand of a tuple; with gloo between two processes that took
    438 ms (of a 1.08 s step) against 13 ms for one buffer (docs/performance.md). The price is
    compile time: splitting the buffer back into ~270 arrays doubles the full-size step's
    XLA compile (13 -> 26 s).
    `loss_fn(params, local_batch, rng)` sees the device's rows only."""
    from jax.flatten_util import ravel_pytree

    def local(params, batch, rng):
        rng = jax.random.fold_in(rng, jax.lax.axis_index("data"))
        flat, unravel = ravel_pytree(weighted_sums(loss_fn, params, batch, rng, microbatches))
        return _normalized(*unravel(jax.lax.psum(flat, "data")))

    # check_vma off: the custom VJPs (LayerNorm, ...) do not declare how their cotangents
    # vary over devices; the psum above makes every output the same on all of them.
    return jax.shard_map(local, mesh=mesh, in_specs=(P(), P("data"), P()), out_specs=P(),
                         check_vma=False)(params, batch, rng)


def make_train_step(model: ADAPT, tx: optax.GradientTransformation, schedule: optax.Schedule,
                    multi_agent: bool, mesh: Optional[Mesh] = None, pack_vectors: bool = True,
                    microbatches: int = 1, flat_all_reduce: Optional[bool] = None) -> PackedStep:
    """The jitted `train_step(state, batch) -> (state, metrics)`; the input state is donated.
    With `pack_vectors` the subgraphs run on the batch's real vectors only (one compilation
    per distinct `PackBudget`; pass `pack=step.pack_for(host_batch)` to skip reading it back).
    With `microbatches` M > 1 the gradient of the batch is accumulated over M slices of it
    (`accumulated_value_and_grad`): with a fraction of the activation memory (faster on a
    CPU, where big temporaries are slow); the same loss and gradient up to float rounding
    when dropout is off (each microbatch draws its own dropout masks).
    With `flat_all_reduce` (default: when the mesh spans several processes or the model uses
    the C++ kernels, `model.cpu_kernels`) each device
    computes its rows' gradient and one flat buffer is all-reduced
    (`sharded_value_and_grad`; dropout masks then drawn per device); otherwise XLA
    partitions the whole-batch gradient and all-reduces each gradient array.

    metrics: loss, loss_reg, loss_cls, loss_end, grad_norm, lr (of this step) and finite.
    When the loss or the gradient norm is not finite the returned state is the input state
    unchanged (`finite` False): the caller stops, and nothing bad can be saved."""

    if flat_all_reduce is None:  # C++ kernels run per device, under shard_map (adapt_jax.kernels)
        flat_all_reduce = mesh is not None and (len({d.process_index for d in mesh.devices.flat}) > 1
                                                or model.config.cpu_kernels)
    sharded = flat_all_reduce and mesh is not None and mesh.devices.size > 1

    def train_step(state: TrainState, batch: Batch, pack: Optional[PackBudget]):
        rng = jax.random.fold_in(state.rng, state.step)

        def loss_fn(params, batch, rng, pack):
            out = model.apply({"params": params}, batch, deterministic=False, rngs={"dropout": rng}, pack=pack)
            loss, terms = adapt_loss(out, batch, multi_agent)
            return loss, (terms, loss_mask(batch, multi_agent).sum().astype(jnp.float32))

        if sharded:
            local_pack = pack and pack.per_device()
            (loss, terms), grads = sharded_value_and_grad(functools.partial(loss_fn, pack=local_pack), state.params,
                                                          batch, rng, mesh, microbatches)
        else:
            (loss, terms), grads = accumulated_value_and_grad(functools.partial(loss_fn, pack=pack),
                                                              state.params, batch, rng, microbatches)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)

        def update(state, grads):
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
            return state.replace(step=state.step + 1, params=params, opt_state=opt_state)

        # A branch, not a select over the state: the update runs only when finite, in place.
        new = jax.lax.cond(finite, update, lambda state, _: state, state, grads)
        metrics = dict(loss=loss, loss_reg=terms["reg"], loss_cls=terms["cls"], loss_end=terms["end"],
                       grad_norm=grad_norm, lr=jnp.asarray(schedule(state.step), jnp.float32),
                       finite=finite)
        return new, metrics

    if mesh is None:
        return PackedStep(jax.jit(train_step, donate_argnums=0, static_argnums=2), 1, pack_vectors,
                          microbatches, rows=model.config.cpu_kernels)
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    fn = jax.jit(train_step, donate_argnums=0, static_argnums=2, in_shardings=(repl, data),
                 out_shardings=(repl, repl))
    return PackedStep(fn, mesh.devices.size, pack_vectors, microbatches, rows=model.config.cpu_kernels)


class Steps(NamedTuple):
    model: ADAPT
    tx: optax.GradientTransformation
    train_step: Callable  # (state, batch) -> (state, metrics), see make_train_step
    eval_step: Callable  # (variables, batch) -> dict, see adapt_jax.evaluate.make_eval_step
    init: Callable  # seed -> TrainState, see make_init


@functools.lru_cache(maxsize=8)
def compiled_steps(model_cfg, tc: TrainConfig, mesh: Optional[Mesh]) -> Steps:
    """The jitted functions of a config, built once per process, so that runs of the same
    config (a resume in the same process, `adapt-jax eval` after training in tests) reuse
    their compilations. Only the fields that shape the computation are part of the key:
    pass `_step_key(tc)`."""
    model = ADAPT(model_cfg)
    tx, schedule = make_optimizer(tc)
    microbatches = tc.batch_size // (tc.microbatch_size or tc.batch_size)
    return Steps(model, tx, make_train_step(model, tx, schedule, tc.multi_agent, mesh, tc.pack_vectors,
                                            microbatches, tc.flat_all_reduce),
                 make_eval_step(model, tc.multi_agent, mesh, tc.pack_vectors), make_init(model, tx, mesh))


def _step_key(tc: TrainConfig) -> TrainConfig:
    """`tc` with the fields that do not change the compiled steps set to defaults."""
    return TrainConfig(learning_rate=tc.learning_rate, num_steps=tc.num_steps, milestones=tc.milestones,
                       gamma=tc.gamma, multi_agent=tc.multi_agent, pack_vectors=tc.pack_vectors,
                       microbatch_size=tc.microbatch_size, flat_all_reduce=tc.flat_all_reduce,
                       batch_size=tc.batch_size if tc.microbatch_size else TrainConfig.batch_size)


# --------------------------------------------------------------------------- loop


def _check_resume_config(workdir: Path, cfg: Config) -> None:
    from adapt_jax.config import read_config_file

    saved_path = workdir / "config.json"
    if not saved_path.exists():
        return
    saved = read_config_file(saved_path)
    changed = config_diff(saved, cfg)
    if "train.num_steps" in changed:
        def drops(c: Config) -> list[int]:
            return [int(m * c.train.num_steps) for m in c.train.milestones]
        warnings.warn(f"{workdir}: train.num_steps {saved.train.num_steps} -> {cfg.train.num_steps} moves "
                      f"the learning-rate drops from steps {drops(saved)} to {drops(cfg)}; the resumed "
                      f"run follows the new schedule from its current step on", stacklevel=3)
    diff = {k: v for k, v in changed.items() if k not in RESUMABLE_KEYS}
    if diff:
        shown = "; ".join(f"{k}: {a!r} in the run, {b!r} now" for k, (a, b) in list(diff.items())[:4])
        raise ConfigError(f"{workdir} holds a run with a different config ({shown}); "
                          f"resume with the same config or use another --workdir")


def steps_for_epochs(tc: TrainConfig, num_train: int) -> int:
    """The steps of `tc.num_epochs` passes over `num_train` scenes in batches of `tc.batch_size`."""
    return max(1, math.ceil(float(tc.num_epochs) * num_train / tc.batch_size))


RUN_FILES = ("checkpoints", "best", "log.jsonl", "eval.json", "plots", "tensorboard", "config.json")


def clear_run(workdir: Path) -> None:
    """Removes what `train` wrote in `workdir` (`RUN_FILES`); other files stay."""
    import shutil

    for name in RUN_FILES:
        p = Path(workdir) / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def finished_run(workdir: Path, latest_step: Optional[int]) -> Optional[dict]:
    """eval.json of `workdir` when it holds a run that ended at its latest checkpoint, else None."""
    path = Path(workdir) / "eval.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    done = summary.get("runtime", {}).get("num_steps") if isinstance(summary, dict) else None
    return summary if done is not None and latest_step is not None and int(done) == int(latest_step) else None


def train(cfg: Config, workdir, *, progress: bool = True, stop_after: Optional[int] = None,
          fresh: bool = False) -> dict:
    """Trains `cfg` in `workdir` (resuming from its latest checkpoint, if any) and returns
    the final evaluation (the content of workdir/eval.json).

    Writes workdir/config.json, log.jsonl (train and validation records), checkpoints/
    (last `keep_last`), best/ (best `best_metric`), eval.json and plots/*.png.
    `stop_after`: return right after that global step without saving or evaluating, as if
    the process were killed there (tests of the resume). Ctrl-C (SIGINT) in the loop
    finishes the step, saves a checkpoint and raises KeyboardInterrupt naming it. A workdir
    whose run has finished is left as it is (its eval.json returned); `fresh`: remove the
    workdir's run first (`RUN_FILES`) and train from step 0."""
    from adapt_jax import plots
    from adapt_jax.checkpoint import Checkpointer

    t_wall = time.perf_counter()

    def say(message: str) -> None:
        if progress and jax.process_index() == 0:
            tqdm.write(message, file=sys.stderr)

    commit = git_commit()  # of the code that runs (read now: the checkout may change during the run)
    maybe_initialize_distributed()
    tc, dc = cfg.train, cfg.data
    workdir = Path(workdir)
    primary = jax.process_index() == 0
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = make_mesh()
    check_batch_size(tc.batch_size, mesh)
    if tc.microbatch_size:
        check_batch_size(tc.microbatch_size, mesh, "train.microbatch_size")

    if fresh and primary:
        clear_run(workdir)
    ckpt = Checkpointer(workdir, keep_last=tc.keep_last)
    resuming = ckpt.latest_step() is not None
    if resuming:
        _check_resume_config(workdir, cfg)
        finished = finished_run(workdir, ckpt.latest_step())
        if finished is not None:
            ckpt.close()
            say(f"{workdir} holds a finished run ({ckpt.latest_step()} steps): nothing to do; its results are in "
                f"{workdir / 'eval.json'} (--fresh trains it again)")
            return finished
    if primary:
        save_config(cfg, workdir / "config.json")

    t_data = time.perf_counter()
    train_ds, val_ds = build_datasets(dc, progress=progress)
    data_s = time.perf_counter() - t_data
    if tc.num_epochs is not None:
        tc = dataclasses.replace(tc, num_steps=steps_for_epochs(tc, len(train_ds)))
    spec = bucket_spec(dc)
    model_cfg, kernels_off = resolve_cpu_kernels(cfg.model)
    model, tx, step_fn, eval_step, init_fn = compiled_steps(model_cfg, _step_key(tc), mesh)
    state = init_state(model, tx, tc.seed, mesh, init_fn)
    drop_last = len(train_ds) >= tc.batch_size
    balance = step_fn.slot_groups(tc.batch_size)  # scenes evened out over devices and microbatches
    narrow = reads_narrow(cfg.model)
    it = PrefetchIterator(train_ds, tc.batch_size, spec, seed=tc.seed, shuffle=True, drop_last=drop_last,
                          augment=make_augment(dc), prefetch=dc.prefetch, balance=balance, narrow=narrow)
    log = RunLog(workdir, enabled=primary, tensorboard=tc.tensorboard)
    best: Optional[float] = None
    elapsed0 = 0.0
    clock = LoopClock()
    prior = dict(wall_s=0.0, data_prep_s=0.0)  # what earlier processes of a resumed run spent
    window: list[dict] = []  # training metrics since the last log record
    # the packing budgets, one per batch shape, from the datasets (the same on resume)
    train_plan = PackPlan.of(train_ds, spec, step_fn, tc.batch_size, balanced=balance is not None)
    eval_plan = PackPlan.of(val_ds, spec, eval_step, tc.batch_size)
    if resuming:
        say(f"resuming from step {ckpt.latest_step()} of {tc.num_steps} in {workdir}")
        state, meta = ckpt.restore(state)
        it.restore(meta["data"])
        best = meta.get("best")
        elapsed0 = float(meta.get("elapsed_s", 0.0))
        prior = dict(wall_s=float(meta.get("wall_s", 0.0)), data_prep_s=float(meta.get("data_prep_s", 0.0)))
        clock.restore(meta.get("clock"))
        window = list(meta.get("window", []))
        log.truncate_after(int(state.step))
    else:
        log.truncate_after(-1)

    put = batch_putter(mesh)

    def run_eval(max_batches: Optional[int], num_examples: int = 0) -> EvalResult:
        with eval_batches(val_ds, tc.batch_size, spec, narrow) as batches:
            return evaluate(eval_step, {"params": state.params}, batches, multi_agent=tc.multi_agent,
                            put=put, max_batches=max_batches, num_examples=num_examples, plan=eval_plan)

    step = int(state.step)
    start_step, t_start = step, time.perf_counter()
    last_val: dict = {}

    def meta() -> dict:
        return dict(step=step, rng=np.asarray(jax.device_get(state.rng)).tolist(), data=it.state(),
                    val=_clean(last_val), best=best, best_metric=tc.best_metric, window=window,
                    elapsed_s=elapsed0 + time.perf_counter() - t_start, clock=clock.state(),
                    wall_s=prior["wall_s"] + time.perf_counter() - t_wall,
                    data_prep_s=prior["data_prep_s"] + data_s)

    bar = tqdm(total=tc.num_steps, initial=step, unit="step", desc="train", disable=not (progress and primary),
               dynamic_ncols=True)
    # Ctrl-C (SIGINT) or SIGTERM (what schedulers send) in the loop: the step under way is
    # finished and checkpointed, then `Interrupted` is raised; a second signal stops at once.
    # (Main thread only.)
    interrupted: list[int] = []

    def on_signal(signum, frame):
        if interrupted:
            raise KeyboardInterrupt
        interrupted.append(signum)
        what = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        print(f"\ninterrupted: finishing this step and saving a checkpoint ({what} again to stop at once)",
              file=sys.stderr, flush=True)

    previous: dict[int, Any] = {}  # the handlers to put back, while ours are installed

    def restore_handlers() -> None:
        while previous:
            signum, handler = previous.popitem()
            signal.signal(signum, handler)

    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            handler = signal.signal(signum, on_signal)
            previous[signum] = signal.SIG_DFL if handler is None else handler
    try:
        if step < tc.num_steps:
            say(f"compiling the training step ({model_cfg.hidden} wide, {int(mesh.devices.size)} device(s), "
                f"{tc.batch_size // (tc.microbatch_size or tc.batch_size)} microbatch(es), C++ kernels "
                f"{'on' if model_cfg.cpu_kernels else 'off'})")
        while step < tc.num_steps:
            t0 = time.perf_counter()
            host_batch = next(it)
            t1 = time.perf_counter()
            pack = train_plan.budget(host_batch) if train_plan is not None else step_fn.pack_for(host_batch)
            state, m = step_fn(state, put(host_batch), pack=pack)
            m = jax.device_get(m)
            t2 = time.perf_counter()
            if step == start_step:  # the first step of a process compiles
                say(f"first step (with compilation) took {t2 - t0:.0f} s")
            else:
                clock.add(t1 - t0, t2 - t0)
            if not bool(m["finite"]):
                what = "loss" if not math.isfinite(float(m["loss"])) else "gradient norm"
                ckpt.wait()
                last = ckpt.latest_path()
                raise NonFiniteError(f"non-finite {what} at step {step + 1}; last good checkpoint: "
                                     f"{last if last is not None else 'none'}")
            step += 1
            window.append({k: float(v) for k, v in m.items() if k != "finite"})
            bar.update(1)
            if step % tc.log_every == 0 or step == tc.num_steps:
                mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                mean["lr"] = window[-1]["lr"]
                rate, wait = clock.window()
                log.write(dict(kind="train", step=step, time_s=elapsed0 + time.perf_counter() - t_start,
                               steps_per_s=rate, data_wait_fraction=wait, **mean))
                bar.set_postfix(loss=f"{mean['loss']:.3f}", lr=f"{mean['lr']:.1e}", data_wait=f"{wait:.0%}")
                window = []
            over_budget = (tc.time_budget_s is not None
                           and elapsed0 + time.perf_counter() - t_start >= tc.time_budget_s)
            signum, over_budget = agree_to_stop(interrupted[0] if interrupted else 0, over_budget)
            if tc.eval_every and step % tc.eval_every == 0 and step < tc.num_steps and not over_budget:
                res = run_eval(tc.eval_batches)
                last_val = dict(res.metrics, val_loss=res.loss, cv_minADE_6=res.constant_velocity["minADE_6"],
                                cv_minFDE_6=res.constant_velocity["minFDE_6"])
                log.write(dict(kind="val", step=step, time_s=elapsed0 + time.perf_counter() - t_start,
                               **_clean(last_val)))
                best = _maybe_save_best(ckpt, state, last_val, best, tc, step, meta)
            if step % tc.checkpoint_every == 0 or step == tc.num_steps or over_budget:
                ckpt.save(state, meta())
            if interrupted and jax.process_count() == 1:  # also a signal during that eval or save
                signum = interrupted[0]
            if signum:
                if ckpt.latest_step() != step:
                    ckpt.save(state, meta())
                ckpt.wait()
                where = "" if interrupted else f" ({signal.Signals(signum).name} on another process)"
                raise Interrupted(signum, f"interrupted at step {step}{where}; saved checkpoint "
                                  f"{ckpt.latest_path()}; run the same command again to resume")
            if stop_after is not None and step >= stop_after:
                ckpt.wait()
                return {"stopped_at": step}
            if over_budget:
                bar.write(f"time budget of {tc.time_budget_s:.0f} s reached at step {step}")
                break
        bar.close()
        restore_handlers()  # a signal from here on acts as without training
        if int(ckpt.latest_step() or -1) != step:  # e.g. a resumed run that was already done
            ckpt.save(state, meta())
        res = run_eval(None, num_examples=tc.num_plots)
        last_val = dict(res.metrics, val_loss=res.loss, cv_minADE_6=res.constant_velocity["minADE_6"],
                        cv_minFDE_6=res.constant_velocity["minFDE_6"])
        log.write(dict(kind="val", step=step, final=True, time_s=elapsed0 + time.perf_counter() - t_start,
                       **_clean(last_val)))
        candidate = last_val
        if tc.eval_batches is not None and best is not None:
            # the best so far was scored on the first eval_batches batches: compare on those
            capped = run_eval(tc.eval_batches)
            candidate = dict(capped.metrics, val_loss=capped.loss)
        best = _maybe_save_best(ckpt, state, candidate, best, tc, step, meta)
        summary = _clean(res.to_json())
        summary["runtime"] = dict(
            cpu_kernels=bool(model_cfg.cpu_kernels), cpu_kernels_off_reason=kernels_off,
            devices=int(mesh.devices.size), device_kind=jax.devices()[0].device_kind,
            microbatches=tc.batch_size // (tc.microbatch_size or tc.batch_size), batch_size=tc.batch_size,
            num_steps=tc.num_steps, train_scenes=len(train_ds), val_scenes=len(val_ds),
            steps_per_s=clock.rate(), step_s=clock.step_s(), data_wait_fraction=clock.wait_fraction(),
            data_prep_s=data_s + float(prior.get("data_prep_s", 0.0)),
            wall_s=float(prior.get("wall_s", 0.0)) + time.perf_counter() - t_wall,
            processes=jax.process_count(), jax=jax.__version__, flax=_version("flax"),
            commit=commit, resumed=resuming)
        if primary:
            jsonio.write_json(workdir / "eval.json", summary)
            plots.write_all(workdir, res.examples, log.path, multi_agent=tc.multi_agent,
                            frame="agent frame" if dc.frame == "agent" else "scene frame")
        wall = summary["runtime"]["wall_s"]
        say(f"done: {step} steps, {int(wall // 3600)}:{int(wall % 3600 // 60):02d}:{int(wall % 60):02d} wall; "
            f"results in {workdir} (eval.json, plots/, tensorboard/, checkpoints/)")
        return summary
    finally:
        restore_handlers()
        bar.close()
        it.close()
        ckpt.close()
        log.close()


def _maybe_save_best(ckpt, state: TrainState, val: dict, best: Optional[float], tc: TrainConfig,
                     step: int, meta: Callable[[], dict]) -> Optional[float]:
    value = val.get(tc.best_metric)
    if value is None or not math.isfinite(value):
        return best
    if best is None or value < best:
        best = float(value)
        m = meta()
        m["best"] = best
        ckpt.save_best(state.params, m)
    return best


