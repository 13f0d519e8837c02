"""JSON for run outputs: numpy scalars/arrays as plain values, files replaced atomically."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def plain(x: Any) -> Any:
    """`json.dumps(default=...)` hook: numpy scalars and arrays as Python values."""
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def write_json(path: Path, obj: Any) -> None:
    """Write `obj` to `path` through a temporary file and a rename: never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(obj, indent=2, default=plain) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
