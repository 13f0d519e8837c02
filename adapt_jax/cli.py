"""`adapt-jax` command line (also `python -m adapt_jax`).

    adapt-jax train [--config FILE] [--set key=value ...] [--workdir DIR]
    adapt-jax eval --checkpoint DIR [--data FORMAT:PATH | --format F --input PATH] [--out FILE]
    adapt-jax predict --checkpoint DIR [--data FORMAT:PATH | --format F --input PATH] --out preds.npz [--plot DIR]
    adapt-jax experiments [--budget smoke|full] [--experiment head,components,noise] [--out DIR]
    adapt-jax analyze --checkpoint DIR [--compare DIR] [--out DIR]

`experiments` and `analyze` come from `adapt_jax.experiments` and `adapt_jax.analysis`;
`convert`, `compare-torch` and `predict --official-ex-list FILE` come from
`adapt_jax.interop.cli_commands` when that module is present. Errors print one line
(`adapt-jax: error: ...`) and exit with status 1 (2 for usage errors); `--debug` shows the
traceback instead.
"""
from __future__ import annotations

import argparse
import gc
import json
import logging
import signal
import sys
import warnings
from pathlib import Path
from typing import Optional, Sequence

PROG = "adapt-jax"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _interop():
    try:
        from adapt_jax.interop import cli_commands
    except ImportError:
        return None
    return cli_commands


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks instead of one-line errors")


def build_parser() -> argparse.ArgumentParser:
    from adapt_jax.data import FORMATS

    formats = ", ".join(sorted(FORMATS))
    parser = _Parser(prog=PROG, description="ADAPT trajectory prediction in JAX: train, evaluate, predict.")
    parser.add_argument("--version", action=_VersionAction,
                        help="print the versions of adapt-jax, jax and flax, the devices and whether the "
                             "C++ kernels can run here, then exit")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("train", help="train a model (resumes when the workdir has a checkpoint)")
    p.add_argument("--config", help="config file (configs/*.py defining config(), or a config.json); "
                                    "a bare name like 'interaction' means configs/<name>.py "
                                    "(default: configs/synthetic.py)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.batch_size=32 (repeatable)")
    p.add_argument("--workdir", help="run folder (default: runs/<config name>)")
    p.add_argument("--fresh", action="store_true",
                   help="start over: remove the workdir's checkpoints, logs and results first (else a run "
                        "resumes, and a finished run is left as it is)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved config (after --set) as JSON and exit; the keys are the ones "
                        "--set takes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or status lines")
    _add_common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint (metrics table on stdout, JSON with --out)")
    p.add_argument("--checkpoint", required=True, help="training or converted workdir (or a step folder)")
    p.add_argument("--which", choices=("best", "latest"), default="best",
                   help="the best checkpoint by validation (train.best_metric) or the latest (default: best)")
    _add_data_options(p, formats, "evaluate on (default: the run's validation data)")
    p.add_argument("--max-scenes", type=int, help="evaluate at most this many scenes")
    p.add_argument("--batch-size", type=int, help="scenes per batch (default: the run's train.batch_size)")
    p.add_argument("--out", help="write the metrics as JSON here")
    _add_common(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("predict", help="predict trajectories (world coordinates) into an .npz")
    p.add_argument("--checkpoint", required=True, help="training or converted workdir (or a step folder)")
    p.add_argument("--which", choices=("best", "latest"), default="best",
                   help="the best checkpoint by validation (train.best_metric) or the latest (default: best)")
    _add_data_options(p, formats, "predict")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--plot", metavar="DIR", help="also write one PNG per scene (first --max-plots) here")
    p.add_argument("--max-plots", type=int, default=20, help="scenes plotted with --plot (default: 20)")
    p.add_argument("--max-scenes", type=int, help="predict at most this many scenes")
    p.add_argument("--batch-size", type=int, default=16, help="scenes per batch (default: 16)")
    p.add_argument("--official-ex-list", metavar="FILE",
                   help="predict an official preprocessed ex_list instead (interop)")
    _add_common(p)
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("benchmark", add_help=False,
                       help="speed benchmark: JAX vs the torch reference (and the official code); "
                            "its options: `adapt-jax benchmark --help`")
    p.set_defaults(func=lambda args: _benchmark([]))

    interop = _interop()
    if interop is not None and hasattr(interop, "register"):
        interop.register(sub)
    from adapt_jax import analysis, experiments  # `experiments` and `analyze` (light imports)

    experiments.register(sub)
    analysis.register(sub)
    return parser


def _add_data_options(p: argparse.ArgumentParser, formats: str, what: str) -> None:
    """The same data options for eval and predict: --data FORMAT:PATH, or --format and --input."""
    p.add_argument("--data", metavar="FORMAT:PATH", help=f"data to {what}, e.g. interaction:FILE.csv "
                                                         f"(formats: {formats})")
    p.add_argument("--format", help=f"data format of --input, one of: {formats}")
    p.add_argument("--input", help="data file or folder (with --format)")


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_report())
        parser.exit(0)


def version_report() -> str:
    """adapt-jax, jax and flax versions, the devices, and whether the C++ kernels run here."""
    import importlib.metadata

    import jax

    def version(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    from adapt_jax.model.adapt import ModelConfig, resolve_cpu_kernels

    _, reason = resolve_cpu_kernels(ModelConfig(cpu_kernels=None), say=False)
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return "\n".join([
        f"adapt-jax {version('adapt-jax')}",
        f"jax {jax.__version__} (jaxlib {version('jaxlib')}), flax {version('flax')}",
        f"devices: {len(devices)} x {', '.join(kinds)} ({jax.default_backend()})",
        "C++ kernels: available" if reason is None else f"C++ kernels: not available: {reason}",
    ])


# --------------------------------------------------------------------------- helpers


class CLIError(Exception):
    """A one-line user error (exit status 1)."""


class UsageError(CLIError):
    """A command line that cannot be run as given (exit status 2, like argparse's errors)."""


def _check_format(fmt: Optional[str], option: str = "--format") -> str:
    from adapt_jax.data import FORMATS

    if not fmt:
        raise UsageError(f"{option} is required")
    if fmt not in FORMATS:
        raise UsageError(f"unknown data format {fmt!r}; valid formats: {', '.join(sorted(FORMATS))}")
    return fmt


def _check_input(path: Optional[str], fmt: str, option: str = "--input") -> Optional[str]:
    if fmt == "synthetic":
        return path
    if not path:
        raise UsageError(f"{option} is required")
    if not Path(path).exists():
        raise CLIError(f"{path}: no such file or folder")
    return path


def _data_source(args) -> Optional[tuple[str, Optional[str]]]:
    """(format, path) from --data FORMAT:PATH or --format/--input; None when neither."""
    if args.data:
        if args.format or args.input:
            raise UsageError("give either --data FORMAT:PATH or --format/--input, not both")
        fmt, _, path = args.data.partition(":")
        fmt = _check_format(fmt, "the FORMAT of --data FORMAT:PATH")
        return fmt, _check_input(path or None, fmt, "the PATH of --data FORMAT:PATH")
    if args.format or args.input:
        fmt = _check_format(args.format)
        return fmt, _check_input(args.input, fmt)
    return None


def _scenes(cfg, fmt: str, path: Optional[str], max_scenes: Optional[int]):
    """Vectorized scenes of (fmt, path) with the run's vectorization options."""
    import dataclasses

    from adapt_jax.train import _vectorized

    load_options = dict(cfg.data.load_options) if fmt == cfg.data.format else {}
    dc = dataclasses.replace(cfg.data, cache_dir=None)
    return _vectorized(fmt, path, load_options, dc, extra_focals=False, max_scenes=max_scenes,
                       progress=False, what=str(path or fmt))


# --------------------------------------------------------------------------- commands


def cmd_train(args) -> int:
    from adapt_jax.config import ConfigError, load_config, resolve_config_path
    from adapt_jax.train import train

    cfg_path = resolve_config_path(args.config)
    try:
        cfg = load_config(cfg_path, args.overrides)
    except ConfigError:
        raise
    except Exception as e:  # e.g. a typo in the file's config(): name the file
        raise CLIError(f"{cfg_path}: config() failed: {type(e).__name__}: {e}") from e
    if args.print_config:
        from adapt_jax.config import config_to_dict

        print(json.dumps(config_to_dict(cfg), indent=2))
        return 0
    workdir = Path(args.workdir) if args.workdir else Path("runs") / cfg_path.stem
    summary = train(cfg, workdir, progress=not args.no_progress, fresh=args.fresh)
    import jax

    from adapt_jax.evaluate import format_table

    if jax.process_index() == 0:  # one report per multi-host run: process 0 wrote the files
        print(format_table(summary))
        print(f"wrote {workdir / 'eval.json'}, checkpoints in {workdir / 'checkpoints'}, plots in {workdir / 'plots'}")
    return 0


def cmd_eval(args) -> int:
    import dataclasses

    from adapt_jax.checkpoint import restore_for_inference
    from adapt_jax.evaluate import evaluate, format_table
    from adapt_jax.input_pipeline import PackPlan
    from adapt_jax.train import (Subset, _clean, _step_key, batch_putter, bucket_spec, build_datasets,
                                 check_batch_size, compiled_steps, eval_batches, make_mesh, reads_narrow,
                                 replicate)

    if args.batch_size is not None and args.batch_size < 1:
        raise CLIError(f"--batch-size must be >= 1, got {args.batch_size}")
    if not Path(args.checkpoint).exists():
        raise CLIError(f"{args.checkpoint}: no such checkpoint folder")
    source = _data_source(args)
    variables, cfg = restore_for_inference(args.checkpoint, which=args.which)
    if source is None:
        dc = dataclasses.replace(cfg.data, max_scenes=args.max_scenes or cfg.data.max_scenes)
        _, scenes = build_datasets(dc, train=False)
        if args.max_scenes is not None:
            scenes = Subset(scenes, range(min(len(scenes), args.max_scenes)))
    else:
        scenes = _scenes(cfg, source[0], source[1], args.max_scenes)
    if len(scenes) == 0:
        raise CLIError("no scenes to evaluate")
    mesh = make_mesh()  # data-parallel like training (and the same compiled step)
    batch_size = args.batch_size or cfg.train.batch_size
    check_batch_size(batch_size, mesh, "--batch-size")
    from adapt_jax.model.adapt import resolve_cpu_kernels

    import time

    import jax

    from adapt_jax.run_log import _version, git_commit

    t0 = time.perf_counter()
    model_cfg, kernels_off = resolve_cpu_kernels(cfg.model)
    step = compiled_steps(model_cfg, _step_key(cfg.train), mesh).eval_step
    step = step.with_plan(PackPlan.of(scenes, bucket_spec(cfg.data), step, batch_size))
    with eval_batches(scenes, batch_size, bucket_spec(cfg.data), reads_narrow(cfg.model)) as batches:
        res = evaluate(step, replicate(variables, mesh), batches, multi_agent=cfg.train.multi_agent,
                       put=batch_putter(mesh))
    out = _clean(res.to_json())
    out["runtime"] = dict(cpu_kernels=bool(model_cfg.cpu_kernels), cpu_kernels_off_reason=kernels_off,
                          devices=int(mesh.devices.size), device_kind=jax.devices()[0].device_kind,
                          batch_size=batch_size, wall_s=time.perf_counter() - t0, jax=jax.__version__,
                          flax=_version("flax"), commit=git_commit(), checkpoint=str(args.checkpoint))
    print(format_table(out))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")
    else:
        print(json.dumps(out))
    return 0


def cmd_predict(args) -> int:
    if args.official_ex_list:
        interop = _interop()
        if interop is None or not hasattr(interop, "predict_official"):
            raise CLIError("--official-ex-list needs adapt_jax.interop.cli_commands, which is not available")
        if not Path(args.official_ex_list).exists():
            raise CLIError(f"{args.official_ex_list}: no such file")
        return int(interop.predict_official(args) or 0)
    import numpy as np

    from adapt_jax.checkpoint import restore_for_inference
    from adapt_jax.data import batches as make_batches
    from adapt_jax.evaluate import Example, make_predict_step
    from adapt_jax.input_pipeline import PackPlan
    from adapt_jax.loss import scored_mask
    from adapt_jax.model.adapt import ADAPT, resolve_cpu_kernels
    from adapt_jax.train import batch_putter, bucket_spec, check_batch_size, make_mesh, reads_narrow, replicate

    source = _data_source(args)
    if source is None:
        raise UsageError("give the data to predict: --data FORMAT:PATH or --format F --input PATH")
    fmt, path = source
    if args.batch_size < 1:
        raise CLIError(f"--batch-size must be >= 1, got {args.batch_size}")
    if not Path(args.checkpoint).exists():
        raise CLIError(f"{args.checkpoint}: no such checkpoint folder")
    variables, cfg = restore_for_inference(args.checkpoint, which=args.which)
    scenes = _scenes(cfg, fmt, path, args.max_scenes)
    if len(scenes) == 0:
        raise CLIError(f"{path}: no scenes to predict")
    mesh = make_mesh()  # the batch sharded over the devices, like eval
    check_batch_size(args.batch_size, mesh, "--batch-size")
    step = make_predict_step(ADAPT(resolve_cpu_kernels(cfg.model)[0]), mesh)
    step = step.with_plan(PackPlan.of(scenes, bucket_spec(cfg.data), step, args.batch_size))
    variables, put = replicate(variables, mesh), batch_putter(mesh)
    multi = cfg.train.multi_agent
    rows: dict[str, list] = {k: [] for k in ("scene_index", "agent_id", "scored", "is_focal",
                                              "trajectories", "probabilities")}
    scene_info: dict[str, list] = {k: [] for k in ("scenario_id", "source", "origin", "rotation")}
    plotted = 0
    for batch, group in make_batches(iter(scenes), args.batch_size, bucket_spec(cfg.data), with_scenes=True,
                                     narrow=reads_narrow(cfg.model)):
        traj, probs = (np.asarray(x) for x in step(variables, put(batch), pack=step.pack_for(batch)))
        scored = np.asarray(scored_mask(batch, multi))
        for i, vs in enumerate(group):
            s = len(scene_info["scenario_id"])
            A = vs.num_agents
            world = vs.to_world(traj[i, :A].astype(np.float64))  # (A, K, T, 2) world frame
            rows["scene_index"].append(np.full(A, s, np.int64))
            rows["agent_id"].append(np.asarray(vs.agent_ids, str))
            rows["scored"].append(scored[i, :A])
            rows["is_focal"].append((np.arange(A) == 0) & vs.has_focal)
            rows["trajectories"].append(world)
            rows["probabilities"].append(probs[i, :A])
            scene_info["scenario_id"].append(vs.scenario_id)
            scene_info["source"].append(vs.source)
            scene_info["origin"].append(vs.origin)
            scene_info["rotation"].append(vs.rotation)
            if args.plot and plotted < args.max_plots:
                from adapt_jax.plots import plot_scene
                import jax

                one = jax.tree.map(lambda x: np.asarray(x)[i : i + 1], batch)
                ex = Example(one, traj[i], probs[i], scored[i], vs.name)
                safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in vs.scenario_id)
                plot_scene(ex, Path(args.plot) / f"{plotted:03d}_{safe}.png", title=vs.scenario_id,
                           to_world=vs.to_world)
                plotted += 1
    out = {k: np.concatenate(v) for k, v in rows.items()}
    out.update(scenario_id=np.asarray(scene_info["scenario_id"], str),
               source=np.asarray(scene_info["source"], str),
               origin=np.stack(scene_info["origin"]), rotation=np.asarray(scene_info["rotation"]))
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, **out)
    n_agents = len(out["scene_index"])
    print(f"wrote {out_path}: {len(out['scenario_id'])} scenes, {n_agents} agents, "
          f"trajectories {out['trajectories'].shape} (world coordinates)"
          + (f"; {plotted} plots in {args.plot}" if args.plot else ""))
    return 0


# --------------------------------------------------------------------------- entry point


MAX_DETAIL = 400  # characters of a message's second line shown after a first line ending in ":"


def _one_line(e: BaseException) -> str:
    lines = [l.strip() for l in str(e).strip().splitlines() if l.strip()]
    msg = lines[0] if lines else type(e).__name__
    if msg.endswith(":") and len(lines) > 1:  # e.g. torch's "Error(s) in loading state_dict for X:"
        detail = lines[1]
        msg = f"{msg} {detail[:MAX_DETAIL] + ' ...' if len(detail) > MAX_DETAIL else detail}"
    if isinstance(e, MemoryError) or ("RESOURCE_EXHAUSTED" in msg and "memory" in msg.lower()):
        where = "host" if isinstance(e, MemoryError) else "device"
        return (f"out of {where} memory ({msg}); use a smaller train.batch_size (--batch-size for eval and "
                f"predict) or smaller padding buckets (data.agent_buckets, data.lane_buckets)")
    known = ("CLIError", "UsageError", "ConfigError", "CheckpointError", "DataError", "NonFiniteError")
    return msg if type(e).__name__ in known else f"{type(e).__name__}: {msg}"


def _benchmark(argv: Sequence[str]) -> int:
    """benchmark/speed.py of the checkout this package runs from (tooling, not in the wheel)."""
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "benchmark" / "speed.py"
    if not script.is_file():
        raise UsageError("the benchmark runs from a checkout of adapt-jax (benchmark/speed.py); "
                         "this installation has none")
    spec = importlib.util.spec_from_file_location("adapt_benchmark", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return int(module.main(list(argv)) or 0)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """`warnings.showwarning` for the command line: `adapt-jax: warning: ...`, no source line."""
    lines = str(message).strip().splitlines()
    kind = "" if category is UserWarning else f"{category.__name__}: "
    print(f"{PROG}: warning: {kind}{lines[0] if lines else category.__name__}", file=file or sys.stderr, flush=True)


def main(argv: Optional[Sequence[str]] = None) -> int:
    if argv is None:  # the program itself (not a call from Python): malloc and devices set up for XLA
        from adapt_jax.runtime import reexec_with_malloc_tuning, set_host_devices

        reexec_with_malloc_tuning()
        set_host_devices()
    raw = list(sys.argv[1:] if argv is None else argv)
    if raw[:1] == ["benchmark"]:  # its own parser (benchmark/speed.py)
        try:
            code = _benchmark(raw[1:])
        except UsageError as e:
            print(f"{PROG}: error: {e}", file=sys.stderr)
            code = 2
        if argv is None:
            sys.exit(code)
        return code
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    # orbax's failed checkpoint writes leave asyncio tasks whose errors would be logged as
    # tracebacks after ours; the error itself is reported (CheckpointError) on one line
    quiet = logging.getLogger("asyncio")
    asyncio_level = quiet.level
    if not debug:
        quiet.setLevel(logging.CRITICAL)
    if argv is None and not debug:  # the real command: each warning is one line
        warnings.showwarning = _one_line_warning
    code = 1
    try:
        code = args.func(args)
    except KeyboardInterrupt as e:
        if debug:
            raise
        # training saves a checkpoint first and says where (see adapt_jax.train.train)
        print(f"{PROG}: {str(e).strip() or 'interrupted'}", file=sys.stderr)
        code = 128 + int(getattr(e, "signum", signal.SIGINT))  # 130 for Ctrl-C, 143 for SIGTERM
    except SystemExit:
        raise
    except UsageError as e:
        if debug:
            raise
        print(f"{PROG}: error: {_one_line(e)} (see --help)", file=sys.stderr)
        code = 2
    except BaseException as e:  # one clear line unless --debug
        if debug:
            raise
        gc.collect()  # what a failure left behind goes now, while the asyncio logger is quiet
        # coroutines of a failed orbax write that are only collected at shutdown
        warnings.filterwarnings("ignore", message="coroutine .* was never awaited", category=RuntimeWarning)
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        code = 1
        if argv is None:  # exiting: nothing after the error line (no "Exception ignored in ...")
            sys.unraisablehook = lambda unraisable: None
    finally:
        if code == 0:  # after a failure asyncio stays quiet: tasks orbax left behind may still
            quiet.setLevel(asyncio_level)  # report it (again) when collected, even at shutdown
    if argv is None:
        sys.exit(code)
    return code
