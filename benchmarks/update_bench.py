"""Gradient updates per second of flowrl.py, snqf.py and sac.py, without the environment.

Times each script's own `update` (the function its training chunk calls) under a jitted lax.scan of
`--scan` updates on minibatches gathered from a random on-device table, for several batch sizes. Used to
choose num_envs x updates_per_step x batch_size for a wall-clock budget (docs/BENCHMARKS.md).

The achieved matmul TFLOP/s divide the update's matmul FLOPs, counted exactly on its jaxpr (2 x output size x
contracted size for every dot_general, forward and backward, scan bodies times their length), by the measured
time. The count is the traced program's arithmetic, the same on every device; `--count-only` prints it without
compiling or timing anything (seconds on a CPU).

    python benchmarks/update_bench.py --batch-sizes 1024 4096 16384
    python benchmarks/update_bench.py --scripts flowrl --batch-sizes 4096 16384 --compute-dtypes float32 bfloat16
    python benchmarks/update_bench.py --count-only --scripts flowrl sac --batch-sizes 256 16384
    python benchmarks/update_bench.py --scripts flowrl --batch-sizes 16384 --compute-dtypes bfloat16 --profile /tmp/prof

`--profile` traces the timed program with jax.profiler and reports, per update, the device's kernel time, its busy
time and span (a span well above the busy time: the device waits on launches), and the matmul kernels' share.
"""

import argparse
import contextlib
import glob
import importlib
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import optax
from jax.extend import core as jcore

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import simba  # noqa: E402

OBS, ACT = 107, 37  # g1-window-v0


def matmul_flops(jaxpr) -> int:
    """FLOPs of every matrix product in a (closed) jaxpr: 2 x prod(output shape) x prod(contracted dims) per
    dot_general (vmapped and batched products included, as their batch dims are in the output), a scan's body
    times its length, the branch of a cond that a literal index selects (the largest branch otherwise), any other
    primitive's sub-jaxprs (jit, custom derivatives, remat) once. A while_loop with products in it has no trip
    count to multiply by, so it raises. Elementwise work (layer norms, activations, Adam) is not counted."""
    jaxpr = jaxpr.jaxpr if isinstance(jaxpr, jcore.ClosedJaxpr) else jaxpr
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lhs_contracting, _), _ = eqn.params["dimension_numbers"]
            lhs_shape = eqn.invars[0].aval.shape
            total += 2 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs_shape[d] for d in lhs_contracting)
        elif name == "scan":
            total += eqn.params["length"] * matmul_flops(eqn.params["jaxpr"])
        elif name == "cond":
            index, branches = eqn.invars[0], eqn.params["branches"]
            total += (matmul_flops(branches[int(index.val)]) if isinstance(index, jcore.Literal)
                      else max(matmul_flops(b) for b in branches))
        elif name == "while":
            if matmul_flops(eqn.params["body_jaxpr"]) or matmul_flops(eqn.params["cond_jaxpr"]):
                raise ValueError("matmul_flops: a while_loop holds matrix products, and its trip count is unknown")
        else:
            total += sum(matmul_flops(j) for j in jcore.jaxprs_in_params(eqn.params))
    return total


# Kernel names of the matrix-product libraries XLA calls on NVIDIA GPUs (cuBLAS, cuBLASLt, CUTLASS, Triton gemms).
MATMUL_KERNELS = ("gemm", "cutlass", "cublas", "xmma", "nvjet", "matmul")


def trace_summary(planes, updates: int) -> dict | None:
    """Where the device's time goes in a profiler trace of `updates` updates (the planes of a
    jax.profiler.ProfileData): per update, the summed kernel time, the busy time (the union of the kernels'
    intervals, so overlapping streams count once) and the span from the first kernel's start to the last one's
    end; the matmul kernels' share of the kernel time (by name, MATMUL_KERNELS), and the five kernels with the
    most time. Kernels are the events of the device planes' stream lines (all lines where none is named
    "Stream..."). None where the trace has no device plane (a CPU run)."""
    intervals, per_kernel, used = [], {}, set()
    for plane in planes:
        if not plane.name.startswith("/device:"):
            continue
        lines = list(plane.lines)
        streams = [line for line in lines if line.name.startswith("Stream")] or lines
        for line in streams:
            used.add(line.name)
            for e in line.events:
                intervals.append((e.start_ns, e.start_ns + e.duration_ns))
                per_kernel[e.name] = per_kernel.get(e.name, 0.0) + e.duration_ns
    if not intervals:
        return None
    intervals.sort()
    busy, end = 0.0, -math.inf
    for start, stop in intervals:
        busy += max(0.0, stop - max(start, end))
        end = max(end, stop)
    kernel_ns = sum(per_kernel.values())
    matmul_ns = sum(ns for name, ns in per_kernel.items() if any(m in name.lower() for m in MATMUL_KERNELS))
    top = sorted(per_kernel.items(), key=lambda item: -item[1])[:5]
    ms = lambda ns: round(ns / 1e6 / updates, 4)  # noqa: E731  ns in the trace -> ms per update
    return {"kernel_ms_per_update": ms(kernel_ns), "busy_ms_per_update": ms(busy),
            "span_ms_per_update": ms(end - intervals[0][0]), "kernels_per_update": round(len(intervals) / updates, 1),
            "matmul_share_of_kernel_time": round(matmul_ns / kernel_ns, 4) if kernel_ns else None,
            "top_kernels_ms_per_update": [[name[:100], ms(ns)] for name, ns in top], "lines": sorted(used)}


def make_update(name: str, batch_size: int, rows: int = 65536, **overrides):
    """The script `name`'s args, a fresh learner (targets equal to their networks, Adam's state fresh) and
    one_update(learner, key, i, do_policy) -> (learner, qf_loss, losses): the script's own `update` on a minibatch
    gathered from a random on-device table of `rows` transitions; losses are its metrics and policy metrics."""
    mod = importlib.import_module(name)
    args = mod.Args(batch_size=batch_size, **overrides)
    tx = optax.flatten(optax.adam(args.learning_rate))
    k_params, k_data, _ = jax.random.split(jax.random.PRNGKey(0), 3)  # the third: bench's k_run
    params = mod.init_params(k_params, args, OBS, ACT)
    learner = mod.Learner(params, {n: params[n] for n in mod.TARGET_NETWORKS}, {n: tx.init(p) for n, p in params.items()})
    ks = jax.random.split(k_data, 4)
    table = mod.Batch(jax.random.normal(ks[0], (rows, OBS)), jnp.tanh(jax.random.normal(ks[1], (rows, ACT))),
                      jax.random.uniform(ks[2], (rows,)), jax.random.normal(ks[3], (rows, OBS)), jnp.zeros(rows))

    def one_update(learner, key, i, do_policy):
        k_batch, k_update = jax.random.split(jax.random.fold_in(key, i))
        idx = jax.random.randint(k_batch, (batch_size,), 0, rows)
        batch = jax.tree.map(lambda x: x[idx], table)
        learner, m, pm = mod.update(args, tx, learner, batch, k_update, do_policy)
        return learner, m["losses/qf_loss"], {**m, **pm}
    return args, learner, one_update


def timed_program(args, one_update, scan: int, guard: bool):
    """The jitted program bench times: (learner, key, warmup_until) -> (learner, the `scan` updates' qf_loss).
    Without `guard`, a lax.scan of the updates. With it, the updates as the script's chunk runs them: updates_per_step
    at a time, each batch of them followed by the warm-up's select over the learner (counted: a step counter >=
    warmup_until, traced as in the script), and at the end the chunk's non-finite guard: the isfinite checks of the
    stacked losses (where counted) and of every network's parameters, and one select of the learner at the call's
    start where any fails. warmup_until is unused without `guard`."""
    pf, per_step = args.policy_frequency, args.updates_per_step
    if guard and scan % per_step:
        raise ValueError(f"--scan ({scan}) must be a multiple of updates_per_step ({per_step}) with --guard 1: "
                         "the warm-up's select runs once per batched step's updates")

    def body(learner, key, i):
        learner, loss, losses = one_update(learner, key, i, i % pf == 0)
        return learner, (loss, losses)

    @jax.jit
    def run(learner, key, warmup_until):
        if not guard:
            return jax.lax.scan(lambda l, i: one_update(l, key, i, i % pf == 0)[:2], learner, jnp.arange(scan))

        def iteration(carry, indices):  # one batched env step's updates, then the warm-up's select (`chunk`)
            learner, step = carry
            new, (loss, losses) = jax.lax.scan(lambda l, i: body(l, key, i), learner, indices)
            counted = step >= warmup_until
            new = jax.tree.map(lambda n, o: jnp.where(counted, n, o), new, learner)
            return (new, step + 1), (loss, losses, counted)

        (new, _), (loss, losses, counted) = jax.lax.scan(iteration, (learner, jnp.zeros((), jnp.int32)),
                                                         jnp.arange(scan).reshape(-1, per_step))
        counted = jnp.broadcast_to(counted[:, None], loss.shape)  # per update, as the chunk's guard
        nonfinite = [jnp.any(~jnp.isfinite(v) & counted) for v in losses.values()]
        nonfinite += [~simba.all_finite(p) for p in new.params.values()]
        undo = jnp.any(jnp.stack(nonfinite))
        return jax.tree.map(lambda o, n: jnp.where(undo, o, n), learner, new), loss.reshape(-1)
    return run


def bench(name: str, batch_size: int, scan: int, repeats: int, rows: int = 65536, precision: str = "default",
          guard: bool = False, time_it: bool = True, profile_dir: str | None = None, **overrides) -> dict:
    """Time `scan` updates per call; `precision` is jax.default_matmul_precision for every matmul of the update
    ("default": XLA's choice for float32 on the device; "bfloat16": bf16 operands, float32 parameters and
    optimiser state). With `guard`, the updates run with the warm-up's selects and the non-finite guard of the
    script's training chunk, the `scan` updates of a call as one chunk (timed_program). FLOPs per update:
    `matmul_flops` of the update alone, averaged over one cycle of the delayed policy update. With `time_it` False
    only that count is returned (nothing is compiled). With `profile_dir`, `repeats` more calls run under
    jax.profiler's trace there, summarised by trace_summary ("profile")."""
    args, learner, one_update = make_update(name, batch_size, rows, **overrides)
    k_run, warmup_until = jax.random.split(jax.random.PRNGKey(0), 3)[2], jnp.int32(0)  # all counted: no warm-up

    def flops_of_one(do_policy: bool) -> int:  # a Python bool: the cond's index is a literal, one branch counted
        return matmul_flops(jax.make_jaxpr(lambda l, k: one_update(l, k, 0, do_policy)[:2])(learner, k_run))

    pf = args.policy_frequency
    flops = (flops_of_one(True) + (pf - 1) * flops_of_one(False)) / pf
    config = {"script": name, "batch_size": batch_size, "precision": precision, "guard": guard, **overrides,
              "matmul_flop_per_update": round(flops)}
    if not time_it:
        return config
    run = timed_program(args, one_update, scan, guard)

    with contextlib.nullcontext() if precision == "default" else jax.default_matmul_precision(precision):
        t0 = time.time()
        compiled = run.lower(learner, k_run, warmup_until).compile()
        compile_s = time.time() - t0
        learner, loss = compiled(learner, k_run, warmup_until)
        loss.block_until_ready()
        t0 = time.time()
        for r in range(repeats):
            learner, loss = compiled(learner, jax.random.fold_in(k_run, r + 1), warmup_until)
        loss.block_until_ready()
        seconds = (time.time() - t0) / (repeats * scan)
        profile = {}
        if profile_dir is not None:
            def traces() -> set:
                return set(glob.glob(os.path.join(profile_dir, "**", "*.xplane.pb"), recursive=True))
            before = traces()
            jax.profiler.start_trace(profile_dir)
            for r in range(repeats):
                learner, loss = compiled(learner, jax.random.fold_in(k_run, repeats + r + 1), warmup_until)
            loss.block_until_ready()
            jax.profiler.stop_trace()
            (trace,) = traces() - before
            profile = {"profile": trace_summary(jax.profiler.ProfileData.from_file(trace).planes, repeats * scan),
                       "trace": trace}
    return {**config, "compile_s": round(compile_s, 1), "ms_per_update": round(1e3 * seconds, 3),
            "updates_per_s": round(1.0 / seconds, 1), "samples_per_s": round(batch_size / seconds),
            "matmul_tflop_per_s": round(flops / seconds / 1e12, 2), "finite": bool(jnp.all(jnp.isfinite(loss))),
            **profile}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scripts", nargs="+", default=["flowrl", "snqf", "sac"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1024, 4096, 16384])
    p.add_argument("--scan", type=int, default=64, help="updates per jitted call")
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the compiling one")
    p.add_argument("--hidden", type=int, default=None, help="network width (default: each script's own)")
    p.add_argument("--network", default=None, help='"simba" or "plain" (default: each script\'s own)')
    p.add_argument("--updates-per-step", type=int, default=None,
                   help="with --guard 1: updates per warm-up select, as in the chunk (default: each script's own)")
    p.add_argument("--compute-dtypes", nargs="+", default=["float32"], choices=["float32", "bfloat16"],
                   help="each script's --compute-dtype: bfloat16 runs the update on bf16 copies of the parameters")
    p.add_argument("--precisions", nargs="+", default=["default"],
                   help='matmul precisions: "default", "bfloat16", "tensorfloat32", "float32" (jax.default_matmul_precision)')
    p.add_argument("--guard", nargs="+", type=int, default=[0], choices=[0, 1],
                   help="1: time the updates with the script's non-finite guard, as its chunk runs it")
    p.add_argument("--count-only", action="store_true",
                   help="print each configuration's matmul FLOPs per update and exit: nothing compiled or timed")
    p.add_argument("--no-flops", action="store_true", help=argparse.SUPPRESS)  # accepted: the count costs no compile
    p.add_argument("--out", default=None, help="append one JSON line per result to this file")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace --repeats calls with jax.profiler into DIR and report where the device's time "
                        "goes (kernel, busy and span time per update, the matmul kernels' share, the top kernels)")
    a = p.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}", flush=True)
    overrides = {k: v for k, v in (("hidden", a.hidden), ("network", a.network),
                                   ("updates_per_step", a.updates_per_step)) if v is not None}
    results = []
    for name in a.scripts:
        for b, dtype, precision, guard in [(b, d, p, g) for b in a.batch_sizes for d in a.compute_dtypes
                                           for p in a.precisions for g in a.guard]:
            r = bench(name, b, a.scan, a.repeats, precision=precision, guard=bool(guard), compute_dtype=dtype,
                      time_it=not a.count_only, profile_dir=a.profile, **overrides)
            results.append(r)
            print(json.dumps(r), flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps({**r, "device": jax.devices()[0].device_kind, "jax": jax.__version__}) + "\n")
    if a.count_only:
        print(f"\n{'script':8} {'network':>8} {'hidden':>6} {'batch':>6} {'matmul GFLOP/update':>20}")
        for r in results:
            print(f"{r['script']:8} {r.get('network', '-'):>8} {r.get('hidden', '-'):>6} {r['batch_size']:>6} "
                  f"{r['matmul_flop_per_update'] / 1e9:>20.3f}")
        return
    print(f"\n{'script':8} {'batch':>6} {'dtype':>8} {'precision':>9} {'guard':>5} {'ms/update':>10} {'updates/s':>10} "
          f"{'samples/s':>11} {'matmul TFLOP/s':>14} {'compile s':>9}")
    for r in results:
        print(f"{r['script']:8} {r['batch_size']:>6} {r['compute_dtype']:>8} {r['precision']:>9} {r['guard']!s:>5} "
              f"{r['ms_per_update']:>10.3f} {r['updates_per_s']:>10.1f} {r['samples_per_s']:>11,} "
              f"{r['matmul_tflop_per_s']:>14.2f} {r['compile_s']:>9.1f}")
    for r in results:
        if r.get("profile"):
            q = r["profile"]
            print(f"\n{r['script']} batch {r['batch_size']} {r['compute_dtype']}: per update, kernels "
                  f"{q['kernel_ms_per_update']} ms, busy {q['busy_ms_per_update']} ms, span {q['span_ms_per_update']} "
                  f"ms (timed {r['ms_per_update']} ms); matmul kernels {q['matmul_share_of_kernel_time'] or 0:.0%} of "
                  f"the kernel time; {q['kernels_per_update']} kernels")
            for kernel, ms in q["top_kernels_ms_per_update"]:
                print(f"  {ms:>8.4f} ms  {kernel}")


if __name__ == "__main__":
    main()
