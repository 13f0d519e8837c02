"""Process set-up for the command-line entry points (`adapt-jax`, scripts/*.py).

XLA-CPU maps a fresh block for each large temporary buffer of every step and frees it
afterwards, so a step spends much of its time in page faults: 20 % of a one-core training
step's samples were in the kernel's fault and page-zeroing paths (`perf`, see
docs/performance.md). glibc's malloc tunables (read once, at process start) cut that: huge
pages for its mappings (the machine's transparent huge pages are `madvise`) and freed
blocks of up to 32 MB kept for reuse. `reexec_with_malloc_tuning` restarts the program
with them set; `ADAPT_MALLOC_TUNING=0` turns it off. Library use (`import adapt_jax`) is
never changed; set `GLIBC_TUNABLES` to `MALLOC_TUNABLES` yourself to get the same.
"""
from __future__ import annotations

import os
import platform
import sys

MALLOC_TUNABLES = ("glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:"
                   "glibc.malloc.trim_threshold=4294967295")


def malloc_tuned() -> bool:
    """Whether this process started with `MALLOC_TUNABLES` (or its own hugetlb choice)."""
    return "glibc.malloc.hugetlb" in os.environ.get("GLIBC_TUNABLES", "")


def reexec_with_malloc_tuning() -> None:
    """Replace this process by the same command line with `MALLOC_TUNABLES` in
    GLIBC_TUNABLES, unless they are set already, turned off (ADAPT_MALLOC_TUNING=0) or the
    C library is not glibc. Call first thing in a program's entry point, never from
    library code (the process image is replaced). Returns only when nothing was done."""
    if os.environ.get("ADAPT_MALLOC_TUNING", "1") == "0" or malloc_tuned():
        return
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc" or not getattr(sys, "orig_argv", None):
        return
    env = dict(os.environ)
    env["GLIBC_TUNABLES"] = ":".join(t for t in (env.get("GLIBC_TUNABLES"), MALLOC_TUNABLES) if t)
    env["ADAPT_MALLOC_TUNING"] = "0"  # once: a glibc that ignores the tunables does not loop
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, list(sys.orig_argv), env)
    except OSError:
        return


HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def default_host_devices() -> int:
    """The CPU device count the command line uses unless XLA_FLAGS sets one: 2 on a machine
    with 2 or more usable cores (one device per core measured fastest for a training step on
    2 cores, against 1 and 4 devices), else 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


def set_host_devices() -> None:
    """Adds `HOST_DEVICE_FLAG`=`default_host_devices()` to XLA_FLAGS before JAX starts,
    unless XLA_FLAGS already sets it, several processes are configured (JAX_NUM_PROCESSES,
    or a coordinator address) or JAX_PLATFORMS names no CPU. Entry points only."""
    flags = os.environ.get("XLA_FLAGS", "")
    if HOST_DEVICE_FLAG in flags or os.environ.get("JAX_NUM_PROCESSES") or os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if platforms and "cpu" not in platforms.split(","):
        return
    n = default_host_devices()
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICE_FLAG}={n}".strip()
