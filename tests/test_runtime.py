"""The entry points' malloc set-up (adapt_jax.runtime): a re-exec with glibc's tunables."""
from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from adapt_jax.runtime import MALLOC_TUNABLES

CODE = ("from adapt_jax.runtime import reexec_with_malloc_tuning as r; r(); import os; "
        "print(os.environ.get('GLIBC_TUNABLES'), os.getpid())")


def _run(**env):
    full = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "ADAPT_MALLOC_TUNING")}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=full, check=True)
    return out.stdout.split()


@pytest.mark.skipif(sys.platform != "linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_entry_points_restart_once_with_the_malloc_tunables():
    tunables, _ = _run()
    assert tunables == MALLOC_TUNABLES
    kept, _ = _run(GLIBC_TUNABLES="glibc.malloc.arena_max=2")  # the user's own tunables come first
    assert kept == "glibc.malloc.arena_max=2:" + MALLOC_TUNABLES
    assert _run(ADAPT_MALLOC_TUNING="0")[0] == "None"  # turned off
    mine = "glibc.malloc.hugetlb=0"  # a hugetlb choice of the user's own is left alone
    assert _run(GLIBC_TUNABLES=mine)[0] == mine
