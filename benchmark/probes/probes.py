"""Probes of where the step's time goes (docs/performance.md): the dot shapes of the steps
and the rates XLA reaches on them.

    python benchmark/probes/probes.py dots                       # dot shapes of the b16 step and the b1 forward
    taskset -c 0 python benchmark/probes/probes.py rates --threads 1 --which train_b16
    python benchmark/probes/probes.py rates --threads 2 --which predict_b1
    taskset -c 0 python benchmark/probes/probes.py dot-trace --batch 8   # dots' rate inside the step
    python benchmark/probes/probes.py latency                    # b1 forward from the scene dict
    taskset -c 0 python benchmark/probes/probes.py latency       # the same, the process on one core
    python benchmark/probes/probes.py step --batch 16            # one process, 2 CPU devices
    python benchmark/probes/probes.py launch --batch 16          # 2 processes (jax.distributed), one core each
    python benchmark/probes/probes.py precision                  # bf16 (AMX) and float32 emulation vs float32
    python benchmark/probes/probes.py bf16-step --batch 16       # the step with bfloat16 dots
    taskset -c 0 python benchmark/probes/probes.py kernels --batch 8 --trace   # model.cpu_kernels vs XLA
    python benchmark/probes/probes.py kernels --batch 64 --flat --official-repo /tmp/official_adapt
    python benchmark/probes/probes.py kernels --latency

Full-size model (the official config, adaptive head), the benchmark's workload padded to
A=40, L=200 for training. Each run prints medians; compare runs made one after another.
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parents[2])]  # speed, adapt_jax
OUT = Path(os.environ.get("PROBE_DIR", "/tmp/adapt_probes"))
PAD = dict(A=40, Va=19, L=200, Vl=9)


def _median_ms(call, n: int, warmup: int) -> float:
    from speed import measure

    return measure(call, n, warmup)["median_s"] * 1e3


def _system(multi_process: bool = False, cpu_kernels: bool = False):
    import jax

    import speed as bm
    from adapt_jax.train import batch_putter, make_mesh

    variables, _ = bm.initial_weights(True, 0, False)
    js = bm.JaxSystem(variables, True, 1e-4, None, microbatch=16, cpu_kernels=cpu_kernels)
    if multi_process:  # the benchmark's system is single-process: a global mesh, local rows
        js.mesh = make_mesh(jax.devices())
        js.devices = js.mesh.devices.size
        js.put = batch_putter(js.mesh)
    return bm, js


def _train_call(bm, js, batch_size: int):
    import numpy as np

    host = bm.make_batch(bm.argoverse_like_scenes(np.random.default_rng(0), batch_size), PAD)
    pack = bm.JaxSystem.pack_for(js, [host])  # from the host batch (device rows may be remote)
    js.pack_for = lambda batches, pack_vectors=True: pack
    try:
        return js.stepper([js.put(host)])
    finally:
        del js.pack_for


def dots(_args) -> None:
    """The dot ops (batch, M, N, K) of the compiled b16 train step (2 devices, per device)
    and of the b1 forward, from the optimized HLO."""
    import numpy as np

    bm, js = _system()
    OUT.mkdir(parents=True, exist_ok=True)
    one, _ = _train_call(bm, js, 16)
    scene = bm.argoverse_like_scene(np.random.default_rng(1), 20, 150)
    batch, step = bm.make_batch([scene]), js._predictor(1)  # the one-scene predictor's program
    forward = step.fn.lower({"params": js.params}, batch, step.pack_for(batch)).compile()
    for name, text in (("train_b16", one.compiled.as_text()), ("predict_b1", forward.as_text())):
        found = _parse_dots(text)
        (OUT / f"{name}.dots.json").write_text(json.dumps(found))
        shapes = collections.Counter((d["b"], d["M"], d["N"], d["K"]) for d in found)
        print(f"{name}: {len(found)} dots, {sum(d['flops'] for d in found) / 1e9:.3f} GFLOP, "
              f"{len(shapes)} shapes")


def _parse_dots(hlo: str) -> list[dict]:
    assign = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = \w+\[([\d,]*)\]")
    shapes: dict[str, list[int]] = {}
    out = []
    for line in hlo.splitlines():
        m = assign.match(line)
        if m:
            shapes[m.group(1)] = [int(x) for x in m.group(2).split(",") if x]
        if " dot(" not in line:
            continue
        a, b = re.search(r" dot\(%([\w.\-]+), %([\w.\-]+)\)", line).groups()
        lhs, rhs = shapes[a], shapes[b]

        def dims(key):
            mm = re.search(key + r"=\{([\d,]*)\}", line)
            return [int(x) for x in mm.group(1).split(",") if x] if mm else []

        lb, rb, lc, rc = (dims(k) for k in ("lhs_batch_dims", "rhs_batch_dims", "lhs_contracting_dims",
                                            "rhs_contracting_dims"))
        size = lambda s, ix: math.prod(s[i] for i in ix)  # noqa: E731
        B, K = size(lhs, lb), size(lhs, lc)
        M = size(lhs, [i for i in range(len(lhs)) if i not in lb + lc])
        N = size(rhs, [i for i in range(len(rhs)) if i not in rb + rc])
        out.append(dict(b=B, M=M, N=N, K=K, flops=2 * B * M * N * K))
    return out


def _op_times(one, calls: int = 3) -> collections.Counter:
    """ms per call of each XLA op (top-level trace events, summed over threads) over
    `calls` calls of `one` after one untraced call."""
    import glob
    import tempfile

    import jax

    one()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                one()
        pd = jax.profiler.ProfileData.from_file(sorted(glob.glob(f"{d}/**/*.xplane.pb", recursive=True))[-1])
    op_ms: collections.Counter = collections.Counter()
    for plane in pd.planes:
        for line in plane.lines:
            if line.name == "python":
                continue
            end = -1
            for e in sorted((e for e in line.events if "::" not in e.name), key=lambda e: e.start_ns):
                if e.start_ns >= end:  # top-level events only
                    op_ms[e.name] += e.duration_ns / calls / 1e6
                    end = e.start_ns + e.duration_ns
    return op_ms


def dot_trace(args) -> None:
    """The train step at --batch on one device (run it under `taskset -c 0`): a profiler
    trace's time per op that is or fuses a dot, grouped by the dot's shape, against its
    FLOPs (the rate inside the program; compare `rates`)."""
    bm, js = _system()
    one, _ = _train_call(bm, js, args.batch)
    dots_of = _op_dots(one.compiled.as_text())
    op_ms = _op_times(one)
    shapes: dict = collections.defaultdict(lambda: [0.0, 0, 0])  # shape -> ms, flops, ops
    for name, ms in op_ms.items():
        for d in dots_of.get(name, ()):  # a fusion with several dots: its time split by FLOPs
            share = d["flops"] / sum(x["flops"] for x in dots_of[name])
            acc = shapes[(d["b"], d["M"], d["N"], d["K"])]
            acc[0] += ms * share
            acc[1] += d["flops"]
            acc[2] += 1
    dot_ms, dot_fl = sum(v[0] for v in shapes.values()), sum(v[1] for v in shapes.values())
    print(f"batch {args.batch}, CPUs {sorted(os.sched_getaffinity(0))}: {sum(op_ms.values()):.0f} ms of op "
          f"time per step, {dot_ms:.0f} ms in ops with dots ({dot_fl / 1e9:.2f} GFLOP, "
          f"{dot_fl / dot_ms / 1e6:.0f} GFLOP/s)")
    for (b, M, N, K), (ms, fl, n) in sorted(shapes.items(), key=lambda kv: -kv[1][0])[:args.top]:
        print(f"  ({b}, {M}, {K}) x ({b}, {K}, {N}) x{n}: {ms:.1f} ms, {fl / ms / 1e6:.0f} GFLOP/s")


def _op_dots(hlo: str) -> dict[str, list[dict]]:
    """HLO instruction name -> the dots it runs (itself, or those of the computation it calls)."""
    head = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{$")
    inst = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = .*? ([\w\-]+)\(")
    comps: dict[str, list[str]] = collections.defaultdict(list)
    comp = ""
    for line in hlo.splitlines():
        h = head.match(line)
        if h:
            comp = h.group(1)
        else:
            comps[comp].append(line)
    inner = {c: _parse_dots("\n".join(lines)) for c, lines in comps.items()}
    out: dict[str, list[dict]] = {}
    for lines in comps.values():
        plain = [line for line in lines if " dot(" not in line]
        for line in lines:
            m = inst.match(line)
            if not m:
                continue
            calls = re.search(r"calls=%([\w.\-]+)", line)
            if m.group(2) == "dot":
                out[m.group(1)] = _parse_dots("\n".join(plain + [line]))
            elif calls and inner.get(calls.group(1)):
                out[m.group(1)] = inner[calls.group(1)]
    return out


def rates(args) -> None:
    """Each dot shape alone, (b, M, K) @ (b, K, N) in the best layout, with XLA (one jitted
    call per product) and torch (MKL), medians; the sum over the program's dots."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    found = json.loads((OUT / f"{args.which}.dots.json").read_text())
    shapes = collections.Counter((d["b"], d["M"], d["N"], d["K"]) for d in found)
    mm = jax.jit(jnp.matmul)
    tot = dict(xla=0.0, torch=0.0, best=0.0)
    for (b, M, N, K), count in shapes.items():
        rng = np.random.default_rng(0)
        x, y = rng.standard_normal((b, M, K), np.float32), rng.standard_normal((b, K, N), np.float32)
        if b == 1:
            x, y = x[0], y[0]
        n = max(5, min(200, int(2e8 / (2 * b * M * N * K))))
        jx, jy = jnp.asarray(x), jnp.asarray(y)
        tx, ty = torch.from_numpy(x), torch.from_numpy(y)
        out = torch.matmul(tx, ty)
        t_x = _median_ms(lambda: mm(jx, jy).block_until_ready(), n, 2)
        t_t = _median_ms(lambda: torch.matmul(tx, ty, out=out), n, 2)
        tot["xla"] += count * t_x
        tot["torch"] += count * t_t
        tot["best"] += count * min(t_x, t_t)
    gflop = sum(d["flops"] for d in found) / 1e9
    print(f"{args.which}, {args.threads} thread(s): {gflop:.3f} GFLOP of dots; XLA {tot['xla']:.1f} ms, "
          f"torch {tot['torch']:.1f} ms, best per shape {tot['best']:.1f} ms "
          f"({gflop / tot['best'] * 1e3:.0f} GFLOP/s)")


def _latency_call(bm, js):
    """The benchmark's b1 prediction (20 agents, 150 lanes) from the scene dict: collate,
    device_put, forward."""
    import numpy as np

    scene = bm.argoverse_like_scene(np.random.default_rng(1), 20, 150)
    batch = bm.make_batch([scene])
    fn, _ = js.predict_fn(js.put(batch))
    pad = {k: batch.shape[k] for k in ("A", "Va", "L", "Vl")}
    return lambda: fn(js.put(bm.make_batch([scene], pad)))


def latency(_args) -> None:
    """`_latency_call`, medians of 60."""
    bm, js = _system()
    ms = _median_ms(_latency_call(bm, js), 60, 5)
    print(f"b1 latency {ms:.2f} ms on CPUs {sorted(os.sched_getaffinity(0))}")


def step(args) -> None:
    """The project's train step at --batch on every device of every process (medians of 10
    after 2 warm-up steps); XLA compile time."""
    import jax

    from adapt_jax.train import maybe_initialize_distributed

    multi = maybe_initialize_distributed()
    bm, js = _system(multi_process=multi)
    one, info = _train_call(bm, js, args.batch)
    ms = _median_ms(one, 10, 2)
    print(f"process {jax.process_index()}/{jax.process_count()}, {jax.device_count()} devices, "
          f"batch {args.batch} (devices x microbatches {js.layout(args.batch)}): step {ms:.0f} ms, "
          f"XLA compile {info['compile_s']:.1f} s", flush=True)


def launch(args) -> None:
    """`step` in 2 processes joined by jax.distributed (gloo), process i pinned to CPU i."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    procs = []
    for i in range(2):
        env = dict(os.environ, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                   JAX_PROCESS_ID=str(i))
        env.pop("XLA_FLAGS", None)
        procs.append(subprocess.Popen([sys.executable, __file__, "step", "--batch", str(args.batch)], env=env,
                                      preexec_fn=lambda i=i: os.sched_setaffinity(0, {i})))
    sys.exit(max(p.wait() for p in procs))


def _bf16_dots(mode: str):
    """A context manager making every float32 `lax.dot_general` traced inside it take
    bfloat16 operands: `unbatched` (products without batch dimensions, float32 result) or
    `all` (bfloat16 result: XLA-CPU's DotThunk has no BF16 x BF16 = F32 batched product)."""
    import contextlib

    import jax
    import jax.numpy as jnp
    from jax._src.lax import lax as lax_impl

    orig = lax_impl.dot_general

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kw):
        f32 = getattr(lhs, "dtype", None) == jnp.float32 and getattr(rhs, "dtype", None) == jnp.float32
        if f32 and (mode == "all" or not dimension_numbers[1][0]):
            out_type = jnp.bfloat16 if mode == "all" else jnp.float32
            return orig(lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16), dimension_numbers, precision,
                        preferred_element_type=out_type, **kw).astype(jnp.float32)
        return orig(lhs, rhs, dimension_numbers, precision, preferred_element_type=preferred_element_type, **kw)

    @contextlib.contextmanager
    def patched():
        lax_impl.dot_general = jax.lax.dot_general = dot_general
        try:
            yield
        finally:
            lax_impl.dot_general = jax.lax.dot_general = orig

    return patched()


def precision(_args) -> None:
    """Faster arithmetic than float32 at the model's product shapes? XLA-CPU's dot-algorithm
    presets, plain bfloat16 (AMX) and the bfloat16 x3 / x6 splits that emulate float32,
    each in a jitted loop of 20 dependent products; medians, relative error vs float64."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    bf = jnp.bfloat16

    def split(a):
        hi = a.astype(bf)
        r = a - hi.astype(jnp.float32)
        mid = r.astype(bf)
        return hi, mid, (r - mid.astype(jnp.float32)).astype(bf)

    def d(a, b):
        return jnp.dot(a, b, preferred_element_type=jnp.float32)

    def x3(a, b):
        (ah, am, _), (bh, bm, _) = split(a), split(b)
        return (d(ah, bm) + d(am, bh)) + d(ah, bh)

    def x6(a, b):
        (ah, am, al), (bh, bm, bl) = split(a), split(b)
        return ((d(am, bm) + d(ah, bl) + d(al, bh)) + (d(ah, bm) + d(am, bh))) + d(ah, bh)

    variants = {"float32": lambda a, b: a @ b, "bfloat16": lambda a, b: d(a.astype(bf), b.astype(bf)),
                "bf16 x3": x3, "bf16 x6": x6}
    for preset in ("BF16_BF16_F32_X3", "BF16_BF16_F32_X6"):
        variants[preset] = lambda a, b, p=getattr(lax.DotAlgorithmPreset, preset): jnp.dot(a, b, precision=p)
    rng = np.random.default_rng(0)
    for M, K, N in ((1600, 128, 128), (128, 1600, 128), (2048, 2048, 2048)):
        x = jnp.asarray(rng.standard_normal((M, K)), jnp.float32)
        w = jnp.asarray(rng.standard_normal((K, N)), jnp.float32)
        exact = np.asarray(x, np.float64) @ np.asarray(w, np.float64)
        reps = 3 if M * K * N > 1e9 else 20
        f32 = np.asarray(jax.jit(variants["float32"])(x, w))
        for name, f in variants.items():
            loop = jax.jit(lambda a, b, f=f: lax.fori_loop(  # each product depends on the last
                0, reps, lambda i, c: c + 1e-3 * f(a + 1e-30 * c[0, 0], b), jnp.zeros((M, N), jnp.float32)))
            ms = _median_ms(lambda: loop(x, w).block_until_ready(), 10, 1) / reps
            got = np.asarray(jax.jit(f)(x, w))
            err = np.abs(got - exact).max() / np.abs(exact).max()
            same = " (bitwise the float32 product)" if np.array_equal(got, f32) and name != "float32" else ""
            print(f"({M}, {K}) x ({K}, {N}) {name:17s} {ms * 1e3:8.1f} us {2 * M * K * N / ms / 1e6:6.0f} "
                  f"GFLOP/s  error {err:.1e}{same}")


def bf16_step(args) -> None:
    """The b16 train step (2 devices) with float32 dots against the same step with
    bfloat16 dots (`_bf16_dots`, both modes), interleaved, medians of 9 (first call
    dropped): what relaxing the matmul numerics would buy."""
    import time

    import numpy as np

    steps = {}
    for mode in ("none", "unbatched", "all"):
        bm, js = _system()
        if mode == "none":
            steps[mode] = _train_call(bm, js, args.batch)[0]
        else:
            with _bf16_dots(mode):
                steps[mode] = _train_call(bm, js, args.batch)[0]
            assert "bf16[" in steps[mode].compiled.as_text()
    times: dict = {m: [] for m in steps}
    for _ in range(10):
        for m, one in steps.items():
            t = time.perf_counter()
            one()
            times[m].append(time.perf_counter() - t)
    print(", ".join(f"{m} {np.median(v[1:]) * 1e3:.0f} ms" for m, v in times.items()))


def kernels(args) -> None:
    """The train step at --batch with the model as it is against `model.cpu_kernels`
    (adapt_jax.kernels), interleaved, medians of 9;
    first both variants' train-mode loss and gradient (same dropout masks) on 2 scenes. One
    device (run it under `taskset -c 0`), or with --flat 2 devices, both steps with
    `train.flat_all_reduce` (the kernels' steps use it anyway). --trace: the op time per
    step and the custom calls' share, from a profiler trace. --official-repo: the official
    code's step on the same scenes and weights in the same rounds. --latency: the b1
    prediction (`_latency_call`) per variant instead of the step."""
    import functools
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from adapt_jax import kernels as cpp
    from adapt_jax import train
    from adapt_jax.loss import adapt_loss

    if cpp.status() is not None:
        sys.exit(f"kernels: {cpp.status()}")
    variants = ("xla", "cpu_kernels")
    systems = {v: _system(cpu_kernels=v == "cpu_kernels") for v in variants}
    small = systems["xla"][0].make_batch(systems["xla"][0].argoverse_like_scenes(np.random.default_rng(1), 2), PAD)
    key = jax.random.PRNGKey(3)
    grads = {}
    for v, (bm, js) in systems.items():
        def loss(params, model=js.model):
            out = model.apply({"params": params}, small, deterministic=False, rngs={"dropout": key})
            return adapt_loss(out, small, True)[0]

        grads[v] = jax.jit(jax.value_and_grad(loss))(js.params)
    (l0, g0), (l1, g1) = grads["xla"], grads["cpu_kernels"]
    diff = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)))
    scale = max(float(jnp.abs(b).max()) for b in jax.tree.leaves(g0))
    print(f"cpu_kernels vs xla, train mode, 2 scenes: loss {float(l1):.6f} vs {float(l0):.6f}, "
          f"largest gradient difference {diff:.1e} (largest gradient {scale:.1e})")

    def rounds(calls: dict, n: int) -> dict:
        times: dict = {m: [] for m in calls}
        for _ in range(n):
            for m, call in calls.items():
                t = time.perf_counter()
                call()
                times[m].append(time.perf_counter() - t)
        return times

    if args.latency:  # the b1 prediction per variant instead of the train step, medians of 60
        calls = {v: _latency_call(bm, js) for v, (bm, js) in systems.items()}
        for call in calls.values():
            call()
        lat = rounds(calls, 65)
        print(f"b1 latency on CPUs {sorted(os.sched_getaffinity(0))}: " +
              ", ".join(f"{m} {np.median(v[5:]) * 1e3:.2f} ms" for m, v in lat.items()))
        return
    steps = {}
    orig_step = train.make_train_step
    if args.flat:
        train.make_train_step = functools.partial(orig_step, flat_all_reduce=True)
    try:
        for v, (bm, js) in systems.items():
            steps[v] = _train_call(bm, js, args.batch)[0]
    finally:
        train.make_train_step = orig_step
    if args.official_repo:  # the authors' model on the same scenes and weights, interleaved
        import torch

        torch.set_num_threads(2)
        bm = systems["xla"][0]
        _, sd = bm.initial_weights(True, 0, False)  # the weights the JAX steps use
        official = bm.OfficialSystem(Path(args.official_repo), sd, True, 1e-4)
        scenes = bm.argoverse_like_scenes(np.random.default_rng(0), args.batch)
        steps["official"] = official.train_call([official.put(scenes)])[0]
        steps["official"]()
    times = rounds(steps, 10)
    print(f"batch {args.batch}, {jax.device_count()} device(s){', flat all-reduce' if args.flat else ''}: " +
          ", ".join(f"{m} {np.median(v[1:]) * 1e3:.0f} ms" for m, v in times.items()))
    if "official" in times:
        off = np.median(times["official"][1:])
        print("vs official: " + ", ".join(f"{m} {off / np.median(v[1:]):.2f}x" for m, v in times.items()
                                          if m != "official"))
    if args.trace:
        for m in variants:
            op_ms = _op_times(steps[m])
            calls = {l.split(" = ")[0].split()[-1].lstrip("%") for l in steps[m].compiled.as_text().splitlines()
                     if " custom-call(" in l}
            print(f"{m}: {sum(op_ms.values()):.0f} ms of op time per step" + (
                f", {sum(op_ms.get(c, 0.0) for c in calls):.1f} ms of it in its {len(calls)} C++ calls"
                if calls else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probe", choices=("dots", "rates", "dot-trace", "latency", "step", "launch", "precision",
                                     "bf16-step", "kernels"))
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--top", type=int, default=12, help="dot-trace: shapes listed")
    ap.add_argument("--flat", action="store_true", help="kernels: 2 devices, train.flat_all_reduce")
    ap.add_argument("--trace", action="store_true", help="kernels: also the op times from a trace")
    ap.add_argument("--official-repo", help="kernels: also time the official code's step (a checkout)")
    ap.add_argument("--latency", action="store_true", help="kernels: the b1 prediction instead of the step")
    ap.add_argument("--which", choices=("train_b16", "predict_b1"), default="train_b16")
    args = ap.parse_args()
    if (args.probe in ("dots", "step", "bf16-step") or args.flat) and "JAX_COORDINATOR_ADDRESS" not in os.environ:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_force_host_platform_device_count=2").strip()
    globals()[args.probe.replace("-", "_")](args)


if __name__ == "__main__":
    main()
