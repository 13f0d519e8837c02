"""Interop with the authors' PyTorch code: their preprocessed data, checkpoints and model.

Entry points (a stable contract):
  load_ex_list(path)             official "ex_list" file -> list of raw dicts (safe unpickling)
  preprocess(raw)                validation-mode preprocessing of one raw dict
  preprocess_file_scenes(raws, path)  the same for a file's scenes, errors naming file and index
  collate(scenes, narrow=...)    preprocessed dicts -> padded `Batch` (narrow: official columns only)
  load_checkpoint(path)          official checkpoint -> {key: np.ndarray}
  params_from_state_dict / state_dict_from_params
  apply(params, batch, multi_agent=...) -> (trajectories (B, A, 6, 30, 2), logits (B, A, 6))
  loss(params, batch, multi_agent=...)  -> scalar
  to_city_frame(trajectories, raw)      normalized frame -> city coordinates (float64)
"""
from __future__ import annotations

import io
import math
import pickle
import zlib
from pathlib import Path
from typing import Any, Sequence

import jax
import numpy as np

from adapt_jax.batch import (META_WIDTH, NUM_FUTURE, OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS, VECTOR_WIDTH,
                             Batch)
from adapt_jax.interop.convert import (StateDictError, official_config,  # noqa: F401 (re-export)
                                       params_from_state_dict, state_dict_from_params)
from adapt_jax.loss import adapt_loss
from adapt_jax.model import ADAPT

NUM_OBSERVED = 20  # Argoverse 1: 20 observed steps, 30 future


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list; nothing from it was executed."""


_ALLOWED_GLOBALS = {
    ("builtins", "slice"), ("builtins", "list"), ("builtins", "dict"), ("builtins", "tuple"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "int"), ("builtins", "float"),
    ("builtins", "complex"), ("builtins", "bool"), ("builtins", "str"), ("builtins", "bytes"),
    ("builtins", "bytearray"), ("collections", "OrderedDict"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    # pickle protocol 5 (Python 3.14's default) stores arrays as buffers read back by these
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
}
# numpy pickles its dtypes' classes by name, e.g. numpy.dtypes.Float64DType.
_ALLOWED_MODULE_PREFIXES = ("numpy.dtypes",)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED_GLOBALS or module in _ALLOWED_MODULE_PREFIXES:
            return super().find_class(module, name)
        raise UnsafePickleError(f"{self.source}: refused to load global '{module}.{name}' "
                                "(only numpy arrays, builtin containers, numbers, strings and slice "
                                "are allowed)")


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    return _RestrictedUnpickler(io.BytesIO(data), source).load()


def load_ex_list(path: str | Path) -> list[dict]:
    """Reads an official preprocessed-data file: a pickled list of zlib-compressed pickled
    dicts. Only allow-listed globals are resolved; anything else raises UnsafePickleError."""
    path = Path(path)
    try:
        outer = safe_loads(path.read_bytes(), str(path))
    except UnsafePickleError:
        raise
    except (OSError, pickle.UnpicklingError, EOFError, ValueError) as e:
        raise ValueError(f"{path}: not a readable ex_list file ({e})") from None
    if not isinstance(outer, list):
        raise ValueError(f"{path}: expected a list of compressed scenes, got {type(outer).__name__}")
    out = []
    for i, item in enumerate(outer):
        src = f"{path}[{i}]"
        try:
            raw = zlib.decompress(item) if isinstance(item, (bytes, bytearray)) else None
        except zlib.error as e:
            raise ValueError(f"{src}: not zlib-compressed ({e})") from None
        d = safe_loads(raw, src) if raw is not None else item
        if not isinstance(d, dict):
            raise ValueError(f"{src}: expected a dict, got {type(d).__name__}")
        out.append(d)
    return out


def preprocess_file_scenes(raws: Sequence[dict], source, start: int = 0) -> list[dict]:
    """`preprocess` of scenes start, start+1, ... of the ex_list `source`; a malformed one is
    a ValueError naming the file, the scene's index and what is wrong."""
    out = []
    for i, raw in enumerate(raws, start):
        try:
            out.append(preprocess(raw))
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
            what = f"missing field {e}" if isinstance(e, KeyError) else str(e)
            name = raw.get("file_name", "?") if isinstance(raw, dict) else "?"
            raise ValueError(f"{source}: scene {i} ({name}): {what}") from None
    return out


def preprocess(raw: dict) -> dict:
    """The official dataset's validation-mode preprocessing of one raw dict (no scaling,
    no agent drop): keeps agents with at least two observed points and more than one
    vector, splits agent and lane vectors, builds meta info, labels and the scored set."""
    matrix = np.asarray(raw["matrix"], dtype=np.float64)
    spans: Sequence[slice] = raw["polyline_spans"]
    n_agent_polys = int(raw["map_start_polyline_idx"])
    info = np.asarray(raw["information_matrix"], dtype=np.float64)  # (50, M)
    available = np.flatnonzero((info[:NUM_OBSERVED] == 1).sum(0) > 1)
    labels = np.asarray(raw["labels"], dtype=np.float64)[:, available]  # (30, M', 2)
    info = info[:, available]
    pos = np.asarray(raw["pos_matrix"], dtype=np.float64)[:, available]  # (50, M', 2)
    if labels.shape[1] != n_agent_polys:
        raise ValueError(f"{raw.get('file_name', '?')}: {n_agent_polys} agent polylines but "
                         f"{labels.shape[1]} agents with >= 2 observed points")

    agents, kept, lanes, meta = [], [], [], []
    for j, span in enumerate(spans):
        vectors = matrix[span]
        if j >= n_agent_polys:
            lanes.append(vectors.astype(np.float32))
            continue
        if len(vectors) == 1:  # single-vector agents are dropped
            continue
        agents.append(vectors.astype(np.float32))
        kept.append(j)
        x, y, px, py = vectors[-1, 2], vectors[-1, 3], vectors[-1, 0], vectors[-1, 1]
        meta.append([math.atan2(y - py, x - px), x, y, px, py])
    if not kept:
        raise ValueError(f"{raw.get('file_name', '?')}: no agent with more than one vector")
    kept_idx = np.asarray(kept)
    info_k = info[:, kept_idx]
    pos_k = pos[:, kept_idx]
    full = info_k.mean(0) == 1
    with np.errstate(invalid="ignore"):
        moving = np.linalg.norm(pos_k[NUM_OBSERVED - 1] - pos_k[0], axis=-1) > 6.0
    moving[0] = True
    valid = info_k[NUM_OBSERVED:].T.astype(bool)  # (A, 30)
    targets = np.transpose(labels[:, kept_idx], (1, 0, 2))  # (A, 30, 2)
    targets = np.where(valid[..., None], targets, 0.0)
    return dict(
        agent_data=agents, lane_data=lanes,
        meta_info=np.asarray(meta, np.float32),
        labels=targets.astype(np.float32), label_is_valid=valid,
        consider=np.flatnonzero(full & moving),
        **{k: raw.get(k) for k in ("cent_x", "cent_y", "angle", "file_name", "city_name",
                                   "origin_labels")},
    )


def scene_dict(vs) -> dict:
    """A `VectorizedScene` as a preprocessed dict: its agents' and lanes' real vectors
    (agent_data, lane_data), meta_info, labels, label_is_valid, consider (scored agents)."""
    return dict(
        agent_data=[vs.agent_vectors[i, vs.agent_vector_mask[i]] for i in range(vs.num_agents)],
        lane_data=[vs.lane_vectors[j, vs.lane_vector_mask[j]] for j in range(vs.num_lanes)],
        meta_info=vs.meta, labels=vs.targets, label_is_valid=vs.target_valid,
        consider=np.flatnonzero(vs.scored))


def collate(scenes: Sequence[dict], *, pad_to: dict | None = None, narrow: bool = False) -> Batch:
    """Preprocessed dicts -> padded numpy `Batch` (to the batch maximum, or `pad_to`
    sizes A, Va, L, Vl where given); `narrow`: only the official columns of the vectors
    (`Batch.narrowed`), the same batch without its zero columns."""
    pad_to = pad_to or {}
    B = len(scenes)
    lengths = [[np.fromiter(map(len, s[key]), np.int64, len(s[key])) for key in ("agent_data", "lane_data")]
               for s in scenes]  # per scene: its agents' and lanes' vector counts
    A = max(pad_to.get("A", 1), max(len(a) for a, _ in lengths))
    Va = max([pad_to.get("Va", 1)] + [int(a.max()) for a, _ in lengths if len(a)])
    L = max(pad_to.get("L", 1), max(len(lane) for _, lane in lengths))
    Vl = max([pad_to.get("Vl", 1)] + [int(lane.max()) for _, lane in lengths if len(lane)])
    (a0, a1), (l0, l1) = (OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS) if narrow else ((0, VECTOR_WIDTH),) * 2
    f32 = np.float32
    av, avm = np.zeros((B, A, Va, a1 - a0), f32), np.zeros((B, A, Va), bool)
    lv, lvm = np.zeros((B, L, Vl, l1 - l0), f32), np.zeros((B, L, Vl), bool)
    meta = np.zeros((B, A, META_WIDTH), f32)
    tgt, tv = np.zeros((B, A, NUM_FUTURE, 2), f32), np.zeros((B, A, NUM_FUTURE), bool)
    scored = np.zeros((B, A), bool)
    for b, (s, counts) in enumerate(zip(scenes, lengths)):
        for polylines, n, vec, mask, lo, hi in ((s["agent_data"], counts[0], av, avm, a0, a1),
                                               (s["lane_data"], counts[1], lv, lvm, l0, l1)):
            if len(n):  # every polyline's vectors at once: (P, V) slots in order
                real = np.arange(vec.shape[2]) < n[:, None]
                vec[b, :len(n)][real] = np.concatenate(polylines)[:, lo:hi]
                mask[b, :len(n)] = real
        n = len(s["agent_data"])
        meta[b, :n] = s["meta_info"]
        tgt[b, :n], tv[b, :n] = s["labels"], s["label_is_valid"]
        scored[b, np.asarray(s["consider"], int)] = True
    return Batch(agent_vectors=av, agent_vector_mask=avm, lane_vectors=lv, lane_vector_mask=lvm,
                 agent_mask=avm.any(-1), lane_mask=lvm.any(-1), meta=meta, targets=tgt,
                 target_valid=tv, scored=scored)


def _plain(message: str) -> str:
    """The first line of a library message without terminal colour codes."""
    import re

    lines = re.sub(r"\x1b\[[0-9;]*m", "", message).strip().splitlines()
    return lines[0][:200] if lines else ""


def load_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """An official checkpoint ({"state_dict": ...} or a bare state_dict) -> numpy arrays.
    Read with torch.load(weights_only=True): no code in the file is executed."""
    try:
        import torch
    except ImportError:
        raise ImportError("reading a PyTorch checkpoint needs torch (pip install torch==2.13.0)") from None
    import collections

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    # The official checkpoint carries its MultiStepLR state, whose milestones are a Counter.
    with torch.serialization.safe_globals([collections.Counter]):
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise UnsafePickleError(f"{path}: refused by torch.load(weights_only=True): "
                                    f"{_plain(str(e))}") from None
        except (EOFError, IndexError, RuntimeError, ValueError, KeyError) as e:  # truncated, text, ...
            raise StateDictError(f"{path}: not a readable PyTorch checkpoint "
                                 f"({type(e).__name__}: {_plain(str(e)) or 'empty file'})") from None
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not all(hasattr(v, "shape") for v in sd.values()):
        raise StateDictError(f"{path}: no state_dict of tensors found")
    return {k: v.detach().cpu().numpy() for k, v in sd.items()}


def _variables(params: dict) -> dict:
    return {"params": params["params"]} if "params" in params else {"params": params}


def apply(params: dict, batch: Batch, *, multi_agent: bool):
    """-> trajectories (B, A, 6, 30, 2), logits (B, A, 6); normalized frame, official agent
    order, deterministic (no dropout)."""
    out = ADAPT(official_config(multi_agent)).apply(_variables(params), batch, deterministic=True)
    return out.trajectories, out.logits


def loss(params: dict, batch: Batch, *, multi_agent: bool) -> jax.Array:
    """The official loss (no dropout) as a scalar; differentiable in params."""
    out = ADAPT(official_config(multi_agent)).apply(_variables(params), batch, deterministic=True)
    return adapt_loss(out, batch, multi_agent)[0]


def to_city_frame(trajectories, raw: dict) -> np.ndarray:
    """Inverse of the official normalization: (..., 2) normalized -> city frame, float64."""
    p = np.asarray(trajectories, dtype=np.float64)
    a = -float(raw["angle"])
    c, s = math.cos(a), math.sin(a)
    x, y = p[..., 0], p[..., 1]
    return np.stack([x * c - y * s + float(raw["cent_x"]), x * s + y * c + float(raw["cent_y"])], -1)


def probabilities(logits) -> np.ndarray:
    """Evaluation probabilities: softmax(logits / 0.3) over the modes."""
    z = np.asarray(logits, np.float64) / 0.3
    z = np.exp(z - z.max(-1, keepdims=True))
    return z / z.sum(-1, keepdims=True)
