"""Shared by the subprocess training tests (crash/resume, multi-host): a tiny config, a
driver that runs the real `adapt-jax` CLI with test hooks, and helpers that read a run's
checkpoints and log."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Optional, Sequence

import jax
import numpy as np

from adapt_jax.checkpoint import restore_for_inference

REPO = Path(__file__).resolve().parents[1]

# A tiny run: dropout and scale augmentation on (both draw from the step / position
# seeds that the resume must reproduce), checkpoints at steps 3, 6 and 8 (all kept).
TINY = [
    "model.hidden=16", "model.num_heads=2", "model.depth=1", "model.subgraph_depth=1", "model.dropout=0.1",
    "data.num_train=16", "data.num_val=4", "data.load_options.max_agents=6", "data.max_lane_distance=15",
    "data.agent_buckets=8", "data.lane_buckets=64", "data.prefetch=2", "data.augment_scale=true",
    "train.batch_size=4", "train.num_steps=8", "train.learning_rate=1e-3", "train.log_every=1",
    "train.eval_every=0", "train.checkpoint_every=3", "train.keep_last=10", "train.num_plots=0",
    "train.pack_vectors=false",  # one compiled step shape: the runs share it through the cache
]

DRIVER = textwrap.dedent('''
    """`adapt-jax ARGS...` with test hooks set by ROBUST_* environment variables."""
    import hashlib, json, os, resource, signal, sys
    from pathlib import Path

    import jax
    import numpy as np
    from orbax.checkpoint._src.path import atomicity

    from adapt_jax import train as T
    from adapt_jax.checkpoint import Checkpointer
    from adapt_jax.cli import main

    TRACE = os.environ["ROBUST_TRACE"]
    KILL_IN_STEP = int(os.environ.get("ROBUST_KILL_IN_STEP", 0))
    KILL_IN_SAVE = int(os.environ.get("ROBUST_KILL_IN_SAVE", 0))
    SIGINT_IN_STEP = int(os.environ.get("ROBUST_SIGINT_IN_STEP", 0))
    SIGTERM_IN_STEP = int(os.environ.get("ROBUST_SIGTERM_IN_STEP", 0))


    def trace(*record):
        with open(TRACE, "a") as f:
            f.write(json.dumps([os.getpid(), *record]) + "\\n")
            f.flush()
            os.fsync(f.fileno())


    class TracedStep:
        """The real train step, recording (step, digest of its batch) and killing on cue."""

        def __init__(self, fn):
            self._fn = fn

        def __getattr__(self, name):
            return getattr(self._fn, name)

        def __call__(self, state, batch, *args, **kwargs):
            step = int(state.step) + 1
            # this process's rows (all of them in a single process: its shards in order)
            digest = hashlib.sha256(b"".join(np.asarray(sh.data).tobytes() for x in jax.tree.leaves(batch)
                                             for sh in x.addressable_shards))
            trace("step", step, digest.hexdigest()[:20])
            out = self._fn(state, batch, *args, **kwargs)
            if step == KILL_IN_STEP:  # the step ran, the loop never sees its result
                jax.block_until_ready(out)
                trace("sigkill in step", step)
                os.kill(os.getpid(), signal.SIGKILL)
            if step == SIGINT_IN_STEP:  # what Ctrl-C delivers, from inside step k
                trace("sigint in step", step)
                os.kill(os.getpid(), signal.SIGINT)
            if step == SIGTERM_IN_STEP:  # what a scheduler (Slurm, Kubernetes) sends
                trace("sigterm in step", step)
                os.kill(os.getpid(), signal.SIGTERM)
            return out


    real_compiled_steps = T.compiled_steps


    def compiled_steps(*args, **kwargs):
        steps = real_compiled_steps(*args, **kwargs)
        return steps._replace(train_step=TracedStep(steps.train_step))


    T.compiled_steps = compiled_steps

    real_finalize = atomicity.AtomicRenameTemporaryPath.finalize


    async def finalize(self, *args, **kwargs):
        final = Path(str(self._final_path))
        if KILL_IN_SAVE and final.parent.name == "checkpoints" and final.name == str(KILL_IN_SAVE):
            # every item of the checkpoint is written into its temporary folder; the
            # commit (rename to checkpoints/<step>) is what the kill prevents
            trace("sigkill in save", KILL_IN_SAVE, sorted(p.name for p in final.parent.iterdir()))
            os.kill(os.getpid(), signal.SIGKILL)
        return await real_finalize(self, *args, **kwargs)


    atomicity.AtomicRenameTemporaryPath.finalize = finalize

    FSIZE_IN_SAVE = int(os.environ.get("ROBUST_FSIZE_IN_SAVE", 0))
    real_save = Checkpointer.save


    def save(self, state, meta):
        """The checkpoint of step FSIZE_IN_SAVE meets a full disk (writes past 16 kB fail)."""
        if int(meta["step"]) != FSIZE_IN_SAVE:
            return real_save(self, state, meta)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (16_000, hard))
        try:
            return real_save(self, state, meta)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


    Checkpointer.save = save
    sys.exit(main(sys.argv[1:]))
''')


def _set(items):
    out = []
    for item in items:
        out += ["--set", item]
    return out


class Runner:
    """Starts the driver on a workdir; each run appends to its own trace file."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.driver = tmp / "driver.py"
        self.driver.write_text(DRIVER)
        self.cache = tmp / "jax-cache"  # shared: the later processes reuse the compiled steps
        self.count = 0

    def _env(self, trace: Path, hooks: dict, extra: dict) -> dict:
        env = dict(os.environ, ROBUST_TRACE=str(trace), JAX_COMPILATION_CACHE_DIR=str(self.cache),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
                   JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        env.update({f"ROBUST_{k.upper()}": str(v) for k, v in hooks.items()}, **extra)
        return env

    def _argv(self, workdir: Path, sets: Sequence[str] = ()) -> list[str]:
        return [sys.executable, str(self.driver), "train", "--config", str(REPO / "configs" / "synthetic.py"),
                *_set([*TINY, *sets]), "--workdir", str(workdir), "--no-progress"]

    def _trace(self) -> Path:
        self.count += 1
        return self.tmp / f"trace{self.count}.jsonl"

    def run(self, workdir: Path, env: Optional[dict] = None, sets: Sequence[str] = (),
            **hooks) -> tuple[subprocess.CompletedProcess, list]:
        trace = self._trace()
        proc = subprocess.run(self._argv(workdir, sets), cwd=self.tmp, env=self._env(trace, hooks, env or {}),
                              capture_output=True, text=True, timeout=300)
        return proc, _records(trace)

    def run_processes(self, workdir: Path, hooks: Sequence[dict]) -> list[tuple[subprocess.CompletedProcess, list]]:
        """One multi-host run on the local host: len(hooks) processes (one CPU device each)
        joined by `jax.distributed` through a local coordinator; hooks[i] for process i."""
        with socket.socket() as sock:  # a free port for the coordinator
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        traces, procs = [], []
        for i, h in enumerate(hooks):
            traces.append(self._trace())
            env = self._env(traces[-1], h, dict(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                                JAX_NUM_PROCESSES=str(len(hooks)), JAX_PROCESS_ID=str(i)))
            env.pop("XLA_FLAGS", None)
            procs.append(subprocess.Popen(self._argv(workdir), cwd=self.tmp, env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        out = []
        try:
            for p in procs:
                stdout, stderr = p.communicate(timeout=300)
                out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
        finally:
            for p in procs:  # a process left waiting for a peer must not outlive the test
                if p.poll() is None:
                    p.kill()
                    p.communicate()
        return [(proc, _records(t)) for proc, t in zip(out, traces)]


def _records(trace: Path) -> list:
    return [json.loads(l) for l in trace.read_text().splitlines()] if trace.exists() else []


def steps_of(records) -> list[tuple[int, str]]:
    return [(r[2], r[3]) for r in records if r[1] == "step"]


def disk_steps(workdir: Path) -> list[int]:
    """Committed checkpoints, read from the folder names (opening an orbax manager here
    would clean up the temporary folders this test looks at)."""
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def temporary_folders(workdir: Path) -> list[str]:
    d = workdir / "checkpoints"
    return sorted(p.name for p in d.iterdir() if "tmp" in p.name) if d.is_dir() else []


def params_at(workdir: Path, step: int):
    variables, _ = restore_for_inference(workdir / "checkpoints" / str(step))
    return variables["params"]


def assert_same_params(a, b) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) == len(lb) > 10
    for x, y in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def train_log(workdir: Path) -> list[dict]:
    recs = [json.loads(l) for l in (workdir / "log.jsonl").read_text().splitlines()]
    for r in recs:  # wall-clock fields differ between runs
        r.pop("time_s", None)
        r.pop("steps_per_s", None)
        r.pop("data_wait_fraction", None)
    return recs


def metrics_of(workdir):
    """eval.json of `workdir` without its runtime block."""
    out = json.loads((workdir / "eval.json").read_text())
    assert set(out["runtime"]) >= {"cpu_kernels", "devices", "microbatches", "steps_per_s", "data_wait_fraction",
                                   "wall_s", "jax", "commit"}
    out.pop("runtime")
    return out
