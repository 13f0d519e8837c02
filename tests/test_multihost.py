"""Multi-host training, on one machine: two `adapt-jax train` processes with one CPU
device each, joined by `jax.distributed` (a local coordinator, gloo collectives), must
train exactly like one process with two devices, and stop together when a scheduler
signals only one of them.

The processes run the real CLI through the test driver (tests/train_driver.py), which
sends SIGTERM from inside a chosen step.
"""
from __future__ import annotations


import pytest

from train_driver import Runner, assert_same_params, disk_steps, metrics_of, params_at, steps_of, train_log

pytestmark = pytest.mark.slow  # a one-process run and two runs of two processes (~2 min)


def test_two_processes_train_like_one_process_with_two_devices_and_stop_together(tmp_path):
    runner = Runner(tmp_path)
    ref_dir = tmp_path / "one_process"
    # the two processes all-reduce one flat gradient buffer (the default across processes,
    # train.flat_all_reduce), so the one-process reference does too
    proc, _ = runner.run(ref_dir, env=dict(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                         sets=["train.flat_all_reduce=true"])
    assert proc.returncode == 0, proc.stderr[-3000:]

    # SIGTERM reaches process 1 only, inside step 5: both finish step 5, checkpoint it
    # together and exit 143 (process 0 learns of the signal from process 1)
    wd = tmp_path / "two_processes"
    (p0, r0), (p1, r1) = runner.run_processes(wd, [{}, dict(sigterm_in_step=5)])
    ckpt = wd.absolute() / "checkpoints" / "5"
    assert p1.returncode == 143, p1.stderr[-3000:]
    assert p0.returncode == 143, p0.stderr[-3000:]
    assert p1.stderr.strip().splitlines()[-1] == (
        f"adapt-jax: interrupted at step 5; saved checkpoint {ckpt}; run the same command again to resume")
    assert p0.stderr.strip().splitlines()[-1] == (
        f"adapt-jax: interrupted at step 5 (SIGTERM on another process); saved checkpoint {ckpt}; "
        f"run the same command again to resume")
    assert [s for s, _ in steps_of(r0)] == [s for s, _ in steps_of(r1)] == [1, 2, 3, 4, 5]
    assert disk_steps(wd) == [3, 5]

    # the same two processes again: they resume from step 5 and finish (so the parameters
    # at 6 and 8 below also check what was saved at 5)
    (p0, r0), (p1, r1) = runner.run_processes(wd, [{}, {}])
    assert p0.returncode == 0 and p1.returncode == 0, (p0.stderr[-3000:], p1.stderr[-3000:])
    assert [s for s, _ in steps_of(r0)] == [s for s, _ in steps_of(r1)] == [6, 7, 8]
    # one report per run, from process 0 (gloo itself prints a line on each one's stdout)
    assert "wrote" in p0.stdout and "metric" in p0.stdout
    assert "wrote" not in p1.stdout and "metric" not in p1.stdout, p1.stdout
    # each process fed its own half of every global batch
    assert all(a != b for (_, a), (_, b) in zip(steps_of(r0), steps_of(r1)))

    for step in (6, 8):
        assert_same_params(params_at(wd, step), params_at(ref_dir, step))
    # the same metrics; only the runtime block (wall time, processes, resumes) may differ
    assert metrics_of(wd) == metrics_of(ref_dir)
    assert train_log(wd) == train_log(ref_dir)
