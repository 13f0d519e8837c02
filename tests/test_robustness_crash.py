"""Crashes: real `adapt-jax train` runs in subprocesses, killed with SIGKILL in a training
step and again while a checkpoint is being written, interrupted with SIGTERM and with
SIGINT (Ctrl-C), and restarted. The run must resume from the last complete checkpoint, redo exactly the steps
after it with the same batches, and end with the parameters of an uninterrupted run.

The kills come from a small driver (written to tmp_path) that wraps the jitted train step
(to record each step's batch digest and kill the process inside step k) and orbax's
atomic-rename `finalize` (to kill the process after the checkpoint's files are written
but before it is committed). Everything else is the real code path: the train loop, the
Checkpointer, orbax, the data iterator, the CLI.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from adapt_jax.checkpoint import restore_for_inference

pytestmark = pytest.mark.slow  # seven training processes (1-2 min); still run in CI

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
            digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(batch)))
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

    def run(self, workdir: Path, **hooks) -> tuple[subprocess.CompletedProcess, list]:
        self.count += 1
        trace = self.tmp / f"trace{self.count}.jsonl"
        env = dict(os.environ, ROBUST_TRACE=str(trace), JAX_COMPILATION_CACHE_DIR=str(self.cache),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
                   JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        env.update({f"ROBUST_{k.upper()}": str(v) for k, v in hooks.items()})
        argv = [sys.executable, str(self.driver), "train", "--config", str(REPO / "configs" / "synthetic.py"),
                *_set(TINY), "--workdir", str(workdir), "--no-progress"]
        proc = subprocess.run(argv, cwd=self.tmp, env=env, capture_output=True, text=True, timeout=300)
        records = [json.loads(l) for l in trace.read_text().splitlines()] if trace.exists() else []
        return proc, records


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
    return recs


@pytest.fixture(scope="module")
def runner(tmp_path_factory):
    """One driver and one compilation cache for the module's runs."""
    return Runner(tmp_path_factory.mktemp("crash"))


def test_sigkill_in_a_step_and_in_a_checkpoint_write_then_sigterm_and_sigint_resume_exactly(runner):
    tmp_path = runner.tmp

    # the uninterrupted run: the truth for every step's batch and the final parameters
    ref_dir = tmp_path / "reference"
    proc, ref_trace = runner.run(ref_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref = dict(steps_of(ref_trace))
    assert sorted(ref) == list(range(1, 9)) and len(steps_of(ref_trace)) == 8
    assert disk_steps(ref_dir) == [3, 6, 8]

    wd = tmp_path / "interrupted"
    resumes = []  # (checkpoint step the run starts from, its traced steps)

    def started_after(start: int, rec) -> None:
        """The run began right after checkpoint `start` and ran each step on the batch the
        uninterrupted run used for it."""
        steps = steps_of(rec)
        numbers = [s for s, _ in steps]
        assert numbers == list(range(start + 1, start + 1 + len(numbers))), (start, numbers)
        for s, digest in steps:
            assert digest == ref[s], f"step {s} got another batch than in the uninterrupted run"
        resumes.append((start, steps))

    # 1. SIGKILL inside step 5: checkpoint 3 is the last complete one
    proc, rec = runner.run(wd, kill_in_step=5)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert ["sigkill in step", 5] in [r[1:] for r in rec] and steps_of(rec)[-1][0] == 5
    assert disk_steps(wd) == [3] and temporary_folders(wd) == []
    started_after(0, rec)

    # 2. restart; SIGKILL while checkpoint 6 is written (all its files are in the
    #    temporary folder, the commit is missing)
    proc, rec = runner.run(wd, kill_in_save=6)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    killed = [r for r in rec if r[1] == "sigkill in save"]
    assert killed and any(name.startswith("6.orbax-checkpoint-tmp") for name in killed[0][3]), rec
    assert steps_of(rec)[-1][0] == 6
    assert disk_steps(wd) == [3], "a half-written checkpoint must never be listed"
    assert temporary_folders(wd), "the kill left the temporary folder of step 6"
    variables, _ = restore_for_inference(wd, which="latest")  # the previous checkpoint is intact
    assert_same_params(variables["params"], params_at(ref_dir, 3))
    started_after(3, rec)

    # 3. restart; SIGTERM in step 5, then (4.) Ctrl-C (SIGINT) in step 7: each time a
    #    checkpoint of that step is saved and the process exits cleanly, 128 + the signal
    for step, hook, code, after, on_disk in ((5, "sigterm_in_step", 143, 3, [3, 5]),
                                            (7, "sigint_in_step", 130, 5, [3, 5, 6, 7])):
        proc, rec = runner.run(wd, **{hook: step})
        assert proc.returncode == code, proc.stderr[-3000:]
        err = proc.stderr.strip().splitlines()
        assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
        assert err[-1] == (f"adapt-jax: interrupted at step {step}; saved checkpoint "
                           f"{wd.absolute() / 'checkpoints' / str(step)}; run the same command again to resume"), err[-3:]
        assert disk_steps(wd) == on_disk and temporary_folders(wd) == [], "the temporary folder was cleaned up"
        assert not (wd / "eval.json").exists() and steps_of(rec)[-1][0] == step
        started_after(after, rec)

    # 5. restart and finish
    proc, rec = runner.run(wd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    started_after(7, rec)
    assert disk_steps(wd) == [3, 5, 6, 7, 8]

    # each run redid only the steps after its checkpoint (no step ran twice within a run,
    # none was skipped), the last one reached step 8 ...
    assert [start for start, _ in resumes] == [0, 3, 3, 5, 7] and resumes[-1][1][-1][0] == 8
    # ... and ended where the uninterrupted run did
    for step in (6, 8):
        assert_same_params(params_at(wd, step), params_at(ref_dir, step))
    assert json.loads((wd / "eval.json").read_text()) == json.loads((ref_dir / "eval.json").read_text())
    assert train_log(wd) == train_log(ref_dir)


def test_disk_full_while_checkpointing_ends_a_real_run_with_one_line(runner):
    """What a user sees in a terminal (see also tests/test_robustness_limits.py)."""
    wd = runner.tmp / "disk_full"
    proc, _ = runner.run(wd, fsize_in_save=6)
    assert proc.returncode == 1, proc.stderr[-3000:]
    ckpts = wd.absolute() / "checkpoints"
    assert proc.stderr.strip().splitlines() == [
        f"adapt-jax: error: {ckpts / '6'}: checkpoint not written: File too large (errno 27); the last complete "
        f"checkpoint is {ckpts / '3'} (free space and run again to resume from it)"], proc.stderr[-3000:]
    assert disk_steps(wd) == [3] and temporary_folders(wd) == []
    variables, _ = restore_for_inference(wd, which="latest")
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(variables))
