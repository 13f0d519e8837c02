"""Run configuration: typed frozen dataclasses, config files and `--set key=value` overrides.

A config file is a Python file (e.g. `configs/synthetic.py`) defining `config() -> Config`,
or a JSON dump written by `save_config` (every checkpointed run has one: workdir/config.json).

    cfg = load_config("configs/interaction.py", ["train.batch_size=32", "model.hidden=64"])

Override values are parsed by the field's type: bool (true/false/1/0/yes/no), int, float,
str, None ("none"/"null" for optional fields), tuples ("0.7,0.9", "(8, 16)" or "" for the
empty tuple) and dicts (JSON, or `data.load_options.stride=5` to set one entry).
Unknown keys and values of the wrong type raise `ConfigError` naming the key.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import json
import os
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

from adapt_jax.model.adapt import ModelConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # shipped in the package
DEFAULT_CONFIG = "synthetic"  # adapt_jax/configs/synthetic.py
DATA_DIR_VARIABLE = "ADAPT_DATA_DIR"


def data_dir() -> Path:
    """Where `$ADAPT_DATA_DIR` in a data path points: the environment variable, else
    `shared/data` beside the checkout this package runs from, else `../shared/data` from
    the working directory."""
    env = os.environ.get(DATA_DIR_VARIABLE)
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").exists() and (checkout.parent / "shared" / "data").is_dir():
        return checkout.parent / "shared" / "data"
    return Path("..") / "shared" / "data"


def expand_data_path(path: Optional[str]) -> Optional[str]:
    """`path` with a leading `$ADAPT_DATA_DIR` (or `${ADAPT_DATA_DIR}`) replaced by `data_dir()`."""
    if path is None:
        return None
    for token in (f"${{{DATA_DIR_VARIABLE}}}", f"${DATA_DIR_VARIABLE}"):
        if path.startswith(token):
            return str(data_dir()) + path[len(token):]
    return path


class ConfigError(ValueError):
    """A config file or an override is unusable; the message names the key or the file."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
    format: str = "synthetic"  # a name in adapt_jax.data.FORMATS
    path: Optional[str] = None  # training data (file or folder); unused for synthetic
    val_path: Optional[str] = None  # validation data; None: split off `path` (see val_fraction)
    load_options: dict = dataclasses.field(default_factory=dict)  # reader options (adapt_jax.data.load)
    frame: str = "scene"  # "scene" (multi-agent) | "agent" (focal-normalized)
    max_lane_distance: float = 50.0  # m, lanes near any observed agent position
    lane_metric: str = "l1"  # "l1" | "linf"
    max_scenes: Optional[int] = None  # use the first this many vectorized scenes of `path` (quick runs)
    val_fraction: float = 0.2  # held-out share of `path` when val_path is None
    # synthetic data: train scenes 0..num_train-1 of `synthetic_seed`, val scenes after them
    num_train: int = 2000
    num_val: int = 200
    synthetic_seed: int = 0
    # padding buckets (adapt_jax.data.BucketSpec); a dimension above its largest size grows
    agent_buckets: tuple[int, ...] = (8, 16, 32, 64, 128)
    lane_buckets: tuple[int, ...] = (32, 64, 128, 256, 512)
    grow_buckets: bool = True
    # training augmentation (the official recipe); evaluation never augments
    augment_scale: bool = True  # coordinates x U[0.75, 1.25] per scene
    augment_drop_static: bool = True  # drop non-focal agents that moved < 1 m with p = 0.1
    extra_focals: bool = False  # also train on each fully observed agent that moved > 6 m as focal
    cache_dir: Optional[str] = None  # preprocessing cache (adapt_jax.data.cached); None: in memory
    in_memory: bool = True  # read the whole cache into memory once (narrow: ~97 KB a scene, ~1.2 GB for INTERACTION)
    prefetch: int = 4  # batches built ahead by the background thread


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 64  # global batch (split over the devices)
    learning_rate: float = 1e-4
    num_steps: int = 10000
    # set: num_steps = ceil(num_epochs * training scenes / batch_size), fixed when the data is read
    num_epochs: Optional[float] = None
    milestones: tuple[float, ...] = (0.7, 0.9)  # fractions of num_steps where lr *= gamma
    gamma: float = 0.15
    seed: int = 0  # parameter init, dropout and data order
    multi_agent: bool = True  # loss/metrics over the scored set (else the focal, slot 0)
    log_every: int = 50
    eval_every: int = 1000  # 0: only at the end
    eval_batches: Optional[int] = None  # cap on validation batches during training (final eval: all)
    checkpoint_every: int = 1000
    keep_last: int = 3
    best_metric: str = "minFDE_6"  # validation key for the best checkpoint (lower is better), always
    # compared on the periodic evaluations' set (the first eval_batches batches)
    time_budget_s: Optional[float] = None  # stop early (checkpoint + final eval) after this
    num_plots: int = 6  # validation scenes plotted at the end
    tensorboard: bool = True  # the log's scalars also as TensorBoard events in WORKDIR/tensorboard
    pack_vectors: bool = True  # subgraphs on real vectors only (same function, faster)
    microbatch_size: Optional[int] = None  # accumulate each step's gradient over slices of this many scenes
    # gradients all-reduced as one flat buffer (each device its own rows); none: when the
    # devices span several processes, where gloo pays per array, or with model.cpu_kernels
    # (see train.make_train_step)
    flat_all_reduce: Optional[bool] = None


@dataclasses.dataclass(frozen=True)
class Config:
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


SECTIONS = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig}

_CHOICES = {
    "data.frame": ("scene", "agent"),
    "data.lane_metric": ("l1", "linf"),
}


# --------------------------------------------------------------------------- types


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def valid_keys() -> list[str]:
    return [f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]


def _unknown(key: str, candidates: Sequence[str]) -> ConfigError:
    close = difflib.get_close_matches(key, candidates, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"unknown key {key!r}{hint}; valid keys: {', '.join(candidates)}")


def _is_optional(tp) -> tuple[bool, Any]:
    origin = typing.get_origin(tp)
    if origin in (Union, getattr(types, "UnionType", Union)):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def _type_name(tp) -> str:
    opt, inner = _is_optional(tp)
    if opt:
        return f"{_type_name(inner)} or none"
    if typing.get_origin(tp) is tuple:
        (elem, *_) = typing.get_args(tp) or (str,)
        return f"tuple of {elem.__name__}"
    return getattr(tp, "__name__", str(tp))


def _parse_scalar(text: str, tp, key: str):
    s = text.strip()
    if tp is bool:
        low = s.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected a bool (true/false), got {text!r}")
    if tp is int:
        try:
            return int(s)
        except ValueError:
            raise ConfigError(f"{key}: expected an int, got {text!r}") from None
    if tp is float:
        try:
            return float(s)
        except ValueError:
            raise ConfigError(f"{key}: expected a float, got {text!r}") from None
    if tp is str:
        if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
            return s[1:-1]
        return s
    raise ConfigError(f"{key}: cannot parse a value of type {_type_name(tp)}")


def _json_value(text: str):
    """A JSON literal, or the bare string when `text` is not JSON."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_value(text: str, tp, key: str):
    """Override text -> a value of type `tp` (ConfigError naming `key` if it does not fit)."""
    opt, inner = _is_optional(tp)
    if opt:
        if text.strip().lower() in ("none", "null") or (inner is bool and text.strip().lower() == "auto"):
            return None
        return parse_value(text, inner, key)
    if typing.get_origin(tp) is tuple:
        elem = typing.get_args(tp)[0] if typing.get_args(tp) else str
        s = text.strip()
        if s[:1] in "([" and s[-1:] in ")]":
            s = s[1:-1]
        parts = [p for p in (q.strip() for q in s.split(",")) if p]
        return tuple(_parse_scalar(p, elem, key) for p in parts)
    if tp is dict or typing.get_origin(tp) is dict:
        try:
            value = json.loads(text)
        except ValueError:
            raise ConfigError(f"{key}: expected a JSON object, got {text!r}") from None
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a JSON object, got {text!r}")
        return value
    return _parse_scalar(text, tp, key)


def coerce_value(value: Any, tp, key: str):
    """A value read from a dict (JSON) or a config file -> `tp`, strictly."""
    opt, inner = _is_optional(tp)
    if opt:
        return None if value is None else coerce_value(value, inner, key)
    if typing.get_origin(tp) is tuple:
        elem = typing.get_args(tp)[0] if typing.get_args(tp) else str
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list of {elem.__name__}, got {value!r}")
        return tuple(coerce_value(v, elem, key) for v in value)
    if tp is dict or typing.get_origin(tp) is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected a bool, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a str, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {tp}")


# --------------------------------------------------------------------------- dicts


def config_to_dict(cfg: Config) -> dict:
    """{"model": {...}, "data": {...}, "train": {...}} of JSON types (tuples as lists)."""

    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        return v

    return {s: {f.name: plain(getattr(getattr(cfg, s), f.name)) for f in dataclasses.fields(cls)}
            for s, cls in SECTIONS.items()}


def config_from_dict(d: Mapping[str, Any]) -> Config:
    """Strict inverse of `config_to_dict`: unknown sections/keys and mistyped values raise
    ConfigError; keys left out take their defaults. The result is validated."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"a config must be a mapping of sections, got {type(d).__name__}")
    for s in d:
        if s not in SECTIONS:
            raise _unknown(str(s), list(SECTIONS))
    parts = {}
    for s, cls in SECTIONS.items():
        section = d.get(s, {})
        if not isinstance(section, Mapping):
            raise ConfigError(f"{s}: expected a mapping of keys, got {section!r}")
        hints = _field_types(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        values = {}
        for k, v in section.items():
            if k not in names:
                raise _unknown(f"{s}.{k}", [f"{s}.{n}" for n in names])
            values[k] = coerce_value(v, hints[k], f"{s}.{k}")
        parts[s] = cls(**values)
    return validate_config(Config(**parts))


def validate_config(cfg: Config) -> Config:
    """Checks values beyond their types; ConfigError naming the key."""
    try:
        cfg.model.validate()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    for key, allowed in _CHOICES.items():
        s, f = key.split(".")
        if getattr(getattr(cfg, s), f) not in allowed:
            raise ConfigError(f"{key} must be one of {allowed}, got {getattr(getattr(cfg, s), f)!r}")
    from adapt_jax.data import FORMATS

    if cfg.data.format not in FORMATS:
        raise ConfigError(f"data.format: unknown data format {cfg.data.format!r}; "
                          f"valid formats: {', '.join(sorted(FORMATS))}")
    t, d = cfg.train, cfg.data
    positive = {"train.batch_size": t.batch_size, "train.num_steps": t.num_steps,
                "train.log_every": t.log_every, "train.checkpoint_every": t.checkpoint_every,
                "train.keep_last": t.keep_last, "model.num_future": cfg.model.num_future,
                "model.num_modes": cfg.model.num_modes}
    for key, v in positive.items():
        if v < 1:
            raise ConfigError(f"{key} must be >= 1, got {v}")
    if t.microbatch_size is not None and (t.microbatch_size < 1 or t.batch_size % t.microbatch_size):
        raise ConfigError(f"train.microbatch_size must divide train.batch_size={t.batch_size}, "
                          f"got {t.microbatch_size}")
    if t.num_epochs is not None and t.num_epochs <= 0:
        raise ConfigError(f"train.num_epochs must be > 0, got {t.num_epochs}")
    if t.learning_rate <= 0:
        raise ConfigError(f"train.learning_rate must be > 0, got {t.learning_rate}")
    from adapt_jax.evaluate import eval_keys

    metrics = ("val_loss",) + tuple(k for k in eval_keys(t.multi_agent) if not k.startswith("num_"))
    if t.best_metric not in metrics:
        raise ConfigError(f"train.best_metric must be one of {', '.join(metrics)}, got {t.best_metric!r}")
    if t.eval_every < 0:
        raise ConfigError(f"train.eval_every must be >= 0, got {t.eval_every}")
    if any(not 0 < m < 1 for m in t.milestones) or list(t.milestones) != sorted(t.milestones):
        raise ConfigError(f"train.milestones must be ascending fractions in (0, 1), got {t.milestones}")
    if d.format == "synthetic" and (d.num_train < 1 or d.num_val < 1):
        raise ConfigError(f"data.num_train and data.num_val must be >= 1, got {d.num_train}, {d.num_val}")
    if not 0 <= d.val_fraction < 1:
        raise ConfigError(f"data.val_fraction must be in [0, 1), got {d.val_fraction}")
    for key in ("agent_buckets", "lane_buckets"):
        sizes = getattr(d, key)
        if any(s < 1 for s in sizes) or list(sizes) != sorted(set(sizes)):
            raise ConfigError(f"data.{key} must be strictly ascending positive sizes, got {sizes}")
    return cfg


# --------------------------------------------------------------------------- overrides


def apply_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    """`["train.batch_size=32", "data.load_options.stride=5", ...]` applied in order."""
    keys = valid_keys()
    changes: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if len(parts) == 3 and ".".join(parts[:2]) in keys:
            s, f, sub = parts
            hints = _field_types(SECTIONS[s])
            if hints[f] is not dict and typing.get_origin(hints[f]) is not dict:
                raise ConfigError(f"{s}.{f} has no entries (got {key!r})")
            current = dict(changes[s].get(f, getattr(getattr(cfg, s), f)))
            current[sub] = _json_value(text)
            changes[s][f] = current
            continue
        if key not in keys:
            raise _unknown(key, keys)
        s, f = parts
        changes[s][f] = parse_value(text, _field_types(SECTIONS[s])[f], key)
    out = Config(**{s: dataclasses.replace(getattr(cfg, s), **changes[s]) for s in SECTIONS})
    return validate_config(out)


# --------------------------------------------------------------------------- files


def resolve_config_path(path: Union[str, os.PathLike, None]) -> Path:
    """None -> configs/synthetic.py; a bare name ("interaction") -> configs/<name>.py."""
    if path is None:
        path = DEFAULT_CONFIG
    p = Path(path)
    if not p.exists() and p.suffix == "" and len(p.parts) == 1:
        candidate = CONFIG_DIR / f"{p.name}.py"
        if candidate.exists():
            return candidate
    if not p.exists():
        names = sorted(q.stem for q in CONFIG_DIR.glob("*.py")) if CONFIG_DIR.is_dir() else []
        hint = f" (configs: {', '.join(names)})" if names else ""
        raise ConfigError(f"{p}: no such config file{hint}")
    return p


def _config_from_python(p: Path) -> Config:
    spec = importlib.util.spec_from_file_location(f"adapt_jax_config_{p.stem}", p)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{p}: not a Python config file")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"{p}: failed to run config file: {type(e).__name__}: {e}") from None
    fn = getattr(module, "config", None)
    if not callable(fn):
        raise ConfigError(f"{p}: a config file must define `config() -> Config`")
    cfg = fn()
    if not isinstance(cfg, Config):
        raise ConfigError(f"{p}: config() returned {type(cfg).__name__}, not adapt_jax.config.Config")
    return cfg


def read_config_file(path: Union[str, os.PathLike]) -> Config:
    """A Python config file (defining `config()`) or a JSON dump."""
    p = Path(path)
    if p.suffix == ".json":
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"{p}: unreadable config JSON: {e}") from None
        try:
            return config_from_dict(d)
        except ConfigError as e:
            raise ConfigError(f"{p}: {e}") from None
    return _config_from_python(p)


def load_config(path: Union[str, os.PathLike, None], overrides: Sequence[str] = ()) -> Config:
    """The config of `path` (None: configs/synthetic.py) with `overrides` applied, validated."""
    cfg = read_config_file(resolve_config_path(path))
    return apply_overrides(cfg, list(overrides))


def save_config(cfg: Config, path: Union[str, os.PathLike]) -> Path:
    """Writes `cfg` as JSON, atomically (temporary file, then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(config_to_dict(cfg), indent=2) + "\n")
    os.replace(tmp, p)
    return p


def config_diff(a: Config, b: Config) -> dict[str, tuple[Any, Any]]:
    """{"section.key": (a's value, b's value)} where they differ."""
    da, db = config_to_dict(a), config_to_dict(b)
    return {f"{s}.{k}": (da[s][k], db[s][k]) for s in da for k in da[s] if da[s][k] != db[s][k]}
