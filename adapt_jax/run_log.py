"""What a training run records: log.jsonl, TensorBoard scalars, the loop's clock and the
versions and commit that ran."""
from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Optional, Sequence

from adapt_jax import jsonio


class JsonlLog:
    """Appends one JSON object per line to `path` (only on process 0)."""

    def __init__(self, path: Path, enabled: bool = True):
        self.path, self.enabled = Path(path), enabled

    def truncate_after(self, step: int) -> None:
        """Drops records past `step` (a resumed run redoes those steps)."""
        if not self.enabled or not self.path.exists():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) <= step:
                    keep.append(line)
            except ValueError:
                continue
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(l + "\n" for l in keep))
        os.replace(tmp, self.path)

    def write(self, record: dict) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record, default=jsonio.plain) + "\n")


class TensorBoardLog:
    """The log's numeric fields as TensorBoard scalars ("train/loss", "val/minFDE_6", ...)
    in event files under `logdir` (tensorboardX: no TensorFlow). Off with a one-line warning
    where tensorboardX is missing. `tensorboard --logdir runs/` shows every run."""

    def __init__(self, logdir: Path, enabled: bool = True):
        self.writer = None
        if not enabled:
            return
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            warnings.warn("TensorBoard logs off: tensorboardX is not installed (pip install tensorboardX)",
                          stacklevel=2)
            return
        self.writer = SummaryWriter(str(logdir), flush_secs=30)

    def write(self, record: dict) -> None:
        if self.writer is None:
            return
        kind, step = record.get("kind", "train"), int(record.get("step", 0))
        prefix = "val_final" if record.get("final") else kind
        for key, value in record.items():
            if key in ("kind", "step", "final") or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self.writer.add_scalar(f"{prefix}/{key}", value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class RunLog:
    """log.jsonl and, if on, TensorBoard: the same records."""

    def __init__(self, workdir: Path, enabled: bool = True, tensorboard: bool = True):
        self.jsonl = JsonlLog(workdir / "log.jsonl", enabled=enabled)
        self.tb = TensorBoardLog(workdir / "tensorboard", enabled=enabled and tensorboard)
        self.path = self.jsonl.path

    def truncate_after(self, step: int) -> None:
        self.jsonl.truncate_after(step)

    def write(self, record: dict) -> None:
        self.jsonl.write(record)
        self.tb.write(record)

    def close(self) -> None:
        self.tb.close()


def _clean(d: dict) -> dict:
    """NaN/inf -> None so that the JSON is standard."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _clean(v)
        elif isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        else:
            out[k] = v
    return out


class LoopClock:
    """Where the training loop's time goes after its first step: waiting for the next host
    batch (`next(it)`) or running the step (dispatch, device time, metrics back)."""

    def __init__(self):
        self.n, self.wait, self.total = 0, 0.0, 0.0
        self._mark = (0, 0.0, 0.0)  # at the last `window()`

    def add(self, wait_s: float, total_s: float) -> None:
        self.n, self.wait, self.total = self.n + 1, self.wait + wait_s, self.total + total_s

    def window(self) -> tuple[float, float]:
        """(steps/s, data-wait fraction) since the last call."""
        n, w, t = self.n - self._mark[0], self.wait - self._mark[1], self.total - self._mark[2]
        self._mark = (self.n, self.wait, self.total)
        return (n / t if t > 0 else float("nan")), (w / t if t > 0 else float("nan"))

    def rate(self) -> float:
        return self.n / self.total if self.total > 0 else float("nan")

    def step_s(self) -> float:
        """Mean loop time per step minus its data wait: the step itself."""
        return (self.total - self.wait) / self.n if self.n else float("nan")

    def wait_fraction(self) -> float:
        return self.wait / self.total if self.total > 0 else float("nan")

    def state(self) -> list[float]:
        return [self.n, self.wait, self.total]

    def restore(self, state: Optional[Sequence[float]]) -> None:
        if state:
            self.n, self.wait, self.total = int(state[0]), float(state[1]), float(state[2])
        self._mark = (self.n, self.wait, self.total)


def _version(package: str) -> Optional[str]:
    import importlib.metadata

    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None





def git_commit() -> Optional[str]:
    """The commit of the checkout this package runs from (a dirty tree gets "+dirty"), or None."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
