"""CLI subcommands for the official PyTorch code: `convert`, `compare-torch`, and
`predict --official-ex-list` (called from adapt_jax.cli)."""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
from pathlib import Path

import numpy as np

# Parity tolerances: outputs and loss in float32, as tests/test_parity_torch.py;
# gradients in float64 (see `compare`).
TOL_OUTPUT = 1e-4  # max |Δ| of trajectories and logits
TOL_LOSS = 1e-5  # relative
TOL_GRAD = 1e-6  # float64, per parameter: max |Δ| / max |g_torch|
ZERO_GRAD_KEY = "trajectory_decoder.get_prob.layer2.bias"  # log_softmax is shift-invariant


def register(sub) -> None:
    p = sub.add_parser("convert", help="official PyTorch checkpoint -> adapt-jax checkpoint folder")
    p.add_argument("--from-official", required=True, metavar="CKPT.pt",
                   help="the authors' checkpoint ({'state_dict': ...} or a bare state_dict)")
    p.add_argument("--multi-agent", action="store_true", help="adaptive-head (multi-agent) checkpoint")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (orbax checkpoint + config.json)")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks instead of one-line errors")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("compare-torch", help="run the torch reference and the JAX model on the same "
                                             "batch and weights; print max |Δ|")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--official", metavar="CKPT.pt", help="weights from an official checkpoint")
    src.add_argument("--checkpoint", metavar="DIR", help="weights from an adapt-jax checkpoint")
    p.add_argument("--multi-agent", action="store_true",
                   help="adaptive head (with --official or random weights)")
    p.add_argument("--ex-list", metavar="FILE", help="official preprocessed scenes (default: synthetic)")
    p.add_argument("--scenes", type=int, default=8, help="number of scenes in the batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights and scenes (default 0)")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks instead of one-line errors")
    p.set_defaults(func=cmd_compare_torch)


def _official_run_config(multi_agent: bool):
    """The run config of a converted official checkpoint: the Argoverse 1 recipe, with the
    adaptive head and the scored-set loss for a multi-agent checkpoint."""
    from adapt_jax.config import load_config
    from adapt_jax.interop.convert import official_config

    cfg = load_config("argoverse1", [])
    return dataclasses.replace(cfg, model=official_config(multi_agent),
                               train=dataclasses.replace(cfg.train, multi_agent=multi_agent))


def _params_of(sd, multi_agent: bool, source) -> dict:
    """params_from_state_dict, its error naming `source` and the likely wrong head flag."""
    from adapt_jax.interop.convert import StateDictError, params_from_state_dict

    try:
        return params_from_state_dict(sd, multi_agent=multi_agent)
    except StateDictError as e:
        hint = ""
        if "endpoint_predictor" in str(e):
            hint = (" (a static-head checkpoint? drop --multi-agent)" if multi_agent
                    else " (an adaptive-head checkpoint? pass --multi-agent)")
        raise StateDictError(f"{source}: {e}{hint}") from None


def cmd_convert(args) -> int:
    from adapt_jax.checkpoint import save_params_checkpoint
    from adapt_jax.interop.official import load_checkpoint

    sd = load_checkpoint(args.from_official)
    variables = _params_of(sd, args.multi_agent, args.from_official)
    path = save_params_checkpoint(args.out, variables, _official_run_config(args.multi_agent))
    from adapt_jax.interop.convert import count_trainable

    print(f"converted {len(sd)} tensors ({count_trainable(variables):,} trainable parameters, "
          f"{'adaptive' if args.multi_agent else 'static'} head) -> {path}")
    return 0


def _bucket(n: int) -> int:
    return 1 << max(0, math.ceil(math.log2(max(n, 1))))


def predict_official(args) -> int:
    """Predicts an official ex_list with a checkpoint: writes trajectories (S, 6, 30, 2) of the
    focal agent in city coordinates, probabilities (S, 6) = softmax(logits / 0.3), file_names."""
    import jax
    from tqdm import tqdm

    from adapt_jax.checkpoint import restore_for_inference
    from adapt_jax.interop import official
    from adapt_jax.interop.convert import official_config

    variables, cfg = restore_for_inference(args.checkpoint, which=getattr(args, "which", "best"))
    multi = cfg.model.head == "adaptive"
    same = dict(dropout=official_config(multi).dropout, input_columns="all")  # neither changes the weights
    if dataclasses.replace(cfg.model, **same) != official_config(multi):
        raise ValueError(f"{args.checkpoint}: not an official-architecture model ({cfg.model})")
    raws = official.load_ex_list(args.official_ex_list)
    if getattr(args, "max_scenes", None):
        raws = raws[: args.max_scenes]
    apply = jax.jit(official.apply, static_argnames="multi_agent")
    bs = max(1, int(getattr(args, "batch_size", 16) or 16))
    trajs, probs, names = [], [], []
    for i in tqdm(range(0, len(raws), bs), desc="predict", unit="batch", leave=False):
        chunk = raws[i: i + bs]
        scenes = official.preprocess_file_scenes(chunk, args.official_ex_list, start=i)
        # power-of-two padding budgets: a handful of compiled shapes for the whole file
        pad = dict(A=_bucket(max(len(s["agent_data"]) for s in scenes)),
                   L=_bucket(max(len(s["lane_data"]) for s in scenes)), Va=19, Vl=9)
        scenes += [scenes[-1]] * (bs - len(scenes))  # fixed batch size; extra rows dropped below
        traj, logits = apply(variables, official.collate(scenes, pad_to=pad), multi_agent=multi)
        traj, logits = np.asarray(traj)[: len(chunk), 0], np.asarray(logits)[: len(chunk), 0]
        for r, t, lg in zip(chunk, traj, logits):
            trajs.append(official.to_city_frame(t, r))
            probs.append(official.probabilities(lg))
            names.append(str(r.get("file_name", "")))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:  # a file object: np.savez appends no ".npz" to the name
        np.savez(f, trajectories=np.asarray(trajs).reshape(-1, 6, 30, 2),
                 probabilities=np.asarray(probs).reshape(-1, 6), file_names=np.asarray(names))
    os.replace(tmp, out)  # never a truncated file under the final name
    print(f"predicted {len(names)} scenes -> {out}")
    return 0


def _synthetic_batch(n: int, seed: int, frame: str):
    from adapt_jax.data import batching, load, vectorize

    scenes = [vectorize(s, frame=frame) for s in load("synthetic", num_scenes=n, seed=seed)]
    return batching.collate(scenes)


def _float64(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda a: jnp.asarray(np.asarray(a), jnp.float64)
                        if np.asarray(a).dtype.kind == "f" else a, tree)


def compare(tm, variables, batch, multi_agent: bool) -> dict:
    """Runs the torch module `tm` and the JAX model on one batch; returns the max differences.

    Outputs and loss are compared in float32, as both run. Gradients are compared in float64:
    a max-pool's gradient jumps when its two largest entries swap, and in float32 most
    batches hold a pair within rounding of each other (a gap of 1e-7 relative or less), so
    the two implementations may route one entry's gradient to different vectors."""
    import jax
    import torch

    from adapt_jax.interop import official
    from adapt_jax.interop.convert import state_dict_from_params
    from adapt_jax.interop.torch_reference import batch_to_torch

    tm = tm.eval()
    tb = batch_to_torch(batch)
    with torch.no_grad():
        traj_t, logits_t, _ = tm(tb)
        loss_t = tm.loss(tb)
    traj_j, logits_j = jax.jit(official.apply, static_argnames="multi_agent")(
        variables, batch, multi_agent=multi_agent)
    loss_j = jax.jit(official.loss, static_argnames="multi_agent")(
        variables["params"], batch, multi_agent=multi_agent)
    t64 = copy.deepcopy(tm).double()
    t64.loss({k: v.double() if v.is_floating_point() else v for k, v in tb.items()}).backward()
    with jax.enable_x64(True):
        grads = jax.jit(jax.grad(official.loss), static_argnames="multi_agent")(
            _float64(variables["params"]), _float64(batch), multi_agent=multi_agent)
        g_jax = {k: np.asarray(v) for k, v in state_dict_from_params(grads, multi_agent=multi_agent).items()}
    mask = np.asarray(batch.agent_mask)
    grad_rel, worst = 0.0, ""
    for name, p in t64.named_parameters():
        if p.grad is None or name.endswith("key.bias") or name == ZERO_GRAD_KEY:
            continue
        g = p.grad.numpy()
        rel = float(np.abs(g_jax[name] - g).max()) / max(float(np.abs(g).max()), 1e-300)
        if rel > grad_rel:
            grad_rel, worst = rel, name
    return dict(
        trajectories=float(np.abs(traj_t.numpy() - np.asarray(traj_j))[mask].max()),
        logits=float(np.abs(logits_t.numpy() - np.asarray(logits_j))[mask].max()),
        loss_torch=float(loss_t), loss_jax=float(loss_j),
        loss_rel=abs(float(loss_j) - float(loss_t)) / max(abs(float(loss_t)), 1e-12),
        grad_rel=grad_rel, grad_worst=worst)


def cmd_compare_torch(args) -> int:
    import torch

    from adapt_jax.interop import official
    from adapt_jax.interop.convert import StateDictError, state_dict_from_params
    from adapt_jax.interop.torch_reference import TorchADAPT

    torch.manual_seed(args.seed)
    if args.checkpoint:
        from adapt_jax.checkpoint import restore_for_inference

        variables, cfg = restore_for_inference(args.checkpoint)
        multi = cfg.model.head == "adaptive"
        try:
            sd = state_dict_from_params(variables, multi_agent=multi)
        except StateDictError as e:  # e.g. a shared-subgraph run: not the official model
            raise StateDictError(f"{args.checkpoint}: {e}") from None
        source = f"checkpoint {args.checkpoint}"
    elif args.official:
        multi = args.multi_agent
        sd = official.load_checkpoint(args.official)
        source = f"official checkpoint {args.official}"
    else:
        multi = args.multi_agent
        sd = {k: v.numpy() for k, v in TorchADAPT(multi).state_dict().items()}
        source = f"random torch init (seed {args.seed})"
    tm = TorchADAPT(multi)
    tm.load_state_dict({k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in sd.items()}, strict=True)
    variables = _params_of(sd, multi, source)
    if args.ex_list:
        raws = official.load_ex_list(args.ex_list)[: args.scenes]
        batch = official.collate(official.preprocess_file_scenes(raws, args.ex_list))
        data = f"{len(raws)} scenes of {args.ex_list}"
    else:
        batch = _synthetic_batch(args.scenes, args.seed, "scene" if multi else "agent")
        data = f"{args.scenes} synthetic scenes (seed {args.seed})"
    r = compare(tm, variables, batch, multi)
    ok = (r["trajectories"] <= TOL_OUTPUT and r["logits"] <= TOL_OUTPUT and r["loss_rel"] <= TOL_LOSS
          and r["grad_rel"] <= TOL_GRAD)
    print(f"weights: {source}; head: {'adaptive' if multi else 'static'}; data: {data}")
    print(f"  trajectories   max |Δ| = {r['trajectories']:.3g}   (tolerance {TOL_OUTPUT:g})")
    print(f"  logits         max |Δ| = {r['logits']:.3g}   (tolerance {TOL_OUTPUT:g})")
    print(f"  loss           torch {r['loss_torch']:.6f}  jax {r['loss_jax']:.6f}  "
          f"relative |Δ| = {r['loss_rel']:.3g}   (tolerance {TOL_LOSS:g})")
    print(f"  gradients      max relative |Δ| = {r['grad_rel']:.3g} ({r['grad_worst']}; float64)   "
          f"(tolerance {TOL_GRAD:g})")
    print("MATCH" if ok else "MISMATCH")
    return 0 if ok else 1
