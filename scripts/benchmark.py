"""Speed benchmark: JAX ADAPT vs the project's torch reference vs the official PyTorch code.

    python scripts/benchmark.py --official-repo /tmp/official_adapt --out benchmark/report.json
    python scripts/benchmark.py --quick --out /tmp/report.json

Thin wrapper around `adapt_jax.benchmark.main` (also `adapt-jax benchmark`); see --help.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from adapt_jax.benchmark import main  # noqa: E402
from adapt_jax.runtime import reexec_with_malloc_tuning  # noqa: E402

if __name__ == "__main__":
    reexec_with_malloc_tuning()
    raise SystemExit(main())
