"""Crashes: real `adapt-jax train` runs in subprocesses, killed with SIGKILL in a training
step and again while a checkpoint is being written, interrupted with SIGTERM and with
SIGINT (Ctrl-C), and restarted. The run must resume from the last complete checkpoint, redo exactly the steps
after it with the same batches, and end with the parameters of an uninterrupted run.

The kills come from a small driver (tests/train_driver.py, written to tmp_path) that wraps the jitted train step
(to record each step's batch digest and kill the process inside step k) and orbax's
atomic-rename `finalize` (to kill the process after the checkpoint's files are written
but before it is committed). Everything else is the real code path: the train loop, the
Checkpointer, orbax, the data iterator, the CLI.
"""
from __future__ import annotations

import signal

import jax
import numpy as np
import pytest

from adapt_jax.checkpoint import restore_for_inference
from train_driver import (Runner, assert_same_params, disk_steps, metrics_of, params_at, steps_of,
                          temporary_folders, train_log)

pytestmark = pytest.mark.slow  # seven training processes (1-2 min); still run in CI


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
    # the same metrics; only the runtime block (wall time, processes, resumes) may differ
    assert metrics_of(wd) == metrics_of(ref_dir)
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
