"""Checkpoint and policy-file sizes and save/load times of flowrl.py (docs/BENCHMARKS.md 6), on the CPU.

    python benchmarks/checkpoint_bench.py sizes                       # every script at its defaults, from shapes
    python benchmarks/checkpoint_bench.py time toy                    # measured: tests/test_flowrl.py's toy config
    python benchmarks/checkpoint_bench.py time 100000 --before 92382ac  # the G1 env (impl jax), defaults, that buffer

`sizes` sums the array bytes of each script's RunnerState template (jax.eval_shape of make_train(Args(),
env).init, G1 env impl "jax", nothing compiled), by field, and of the policy file's tensors (actor and normaliser).
`time` fills the template of one seed with random float32 (zeros elsewhere), then saves it `--reps` times with this
checkout's save_checkpoints (checkpoint.safetensors) and loads it back `--reps` times with its load_checkpoints
(every check: names, shapes, dtypes, finite values). With `--before REV`, flowrl.py at git revision REV does the same
with its own template, save_checkpoints and load_checkpoints, alternately with this checkout's: REV must have
save_checkpoints(paths, args, state, run_names, global_step), as the .npz checkpoints of 92382ac (issue 22) do. Save
times include the fsync. The policy file is written as tools/render.py --export-policy writes it. Prints one JSON
line.
"""

import argparse
import importlib
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import jax  # noqa: E402
import numpy as np  # noqa: E402
import safetensors.numpy  # noqa: E402

import flowrl  # noqa: E402


def policy_names(names):
    return [k for k in names if k.startswith(".learner.params['actor']") or k.startswith(".obs_norm")]


def sizes() -> None:
    from g1_window_env import EnvConfig, G1WindowEnv
    envs = {}
    for name in ("flowrl", "snqf", "sac", "ppo"):
        mod = importlib.import_module(name)
        args = mod.Args()
        env = envs.setdefault(args.num_envs, G1WindowEnv(EnvConfig(impl="jax"), num_envs=args.num_envs))
        leaves = mod._named_leaves(jax.eval_shape(mod.make_train(args, env).init, jax.random.PRNGKey(0)))
        nbytes = {k: math.prod(s.shape) * np.dtype(s.dtype).itemsize for k, s in leaves}
        fields = {}
        for k, b in nbytes.items():
            field = ".".join(k.split("[")[0].split(".")[:3 if k.startswith(".learner") else 2])
            fields[field] = fields.get(field, 0) + b
        total = sum(nbytes.values())
        print(json.dumps({"script": name, "num_envs": args.num_envs, "buffer_size": getattr(args, "buffer_size", None),
                          "hidden": args.hidden, "arrays": len(leaves), "MB": round(total / 1e6, 2),
                          "MB_without_buffer": round((total - fields.get(".buffer", 0)) / 1e6, 2),
                          "policy_MB": round(sum(nbytes[k] for k in policy_names(nbytes)) / 1e6, 2),
                          "fields_MB": {k: round(v / 1e6, 2) for k, v in fields.items() if v >= 1e4}}), flush=True)


def before_module(rev: str):
    """flowrl.py at git revision `rev`, imported as flowrl_before."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:flowrl.py"], capture_output=True, text=True,
                            check=True).stdout
    folder = tempfile.mkdtemp()
    Path(folder, "flowrl_before.py").write_text(source)
    sys.path.insert(0, folder)
    return importlib.import_module("flowrl_before")


def timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return round(time.perf_counter() - t0, 4)


def time_saves(config: str, reps: int, rev: str | None) -> None:
    if config == "toy":  # tests/test_flowrl.py's TOY
        from toy_env import ToyBandit
        kwargs = dict(num_envs=16, updates_per_step=4, batch_size=128, steps_per_chunk=25, buffer_size=20_000,
                      learning_starts=256, total_timesteps=4000, hidden=64, num_eval_envs=8)
        env = ToyBandit()
    else:
        from g1_window_env import EnvConfig, G1WindowEnv
        kwargs = dict(buffer_size=int(config))
        env = G1WindowEnv(EnvConfig(impl="jax"), num_envs=flowrl.Args().num_envs)
    mods = {"now": flowrl, **({"before": before_module(rev)} if rev else {})}
    rng = np.random.default_rng(0)
    result, cases, states = {"config": config}, {}, {}
    with tempfile.TemporaryDirectory(dir=".") as folder:
        for label, mod in mods.items():
            args = mod.Args(**kwargs)
            template = jax.eval_shape(jax.vmap(mod.make_train(args, env).init), jax.random.PRNGKey(0)[None])
            state = states[label] = jax.tree.map(lambda s: rng.standard_normal(s.shape, np.float32)
                                                 if np.dtype(s.dtype) == np.float32 else np.zeros(s.shape, s.dtype),
                                                 template)
            path = os.path.join(folder, label, "r", mod.CHECKPOINT_FILE)
            os.makedirs(os.path.dirname(path))
            cases[label] = (path, lambda mod=mod, args=args, state=state, path=path: mod.save_checkpoints(
                [path], args, state, ["r"], 0), lambda mod=mod, template=template, path=path: mod.load_checkpoints(
                path, template))
            result[label] = {"file": mod.CHECKPOINT_FILE, "array_bytes": sum(x.nbytes for x in jax.tree.leaves(state)),
                             "save_s": [], "load_s": []}
        for kind in ("save", "load"):
            for _ in range(reps):  # alternating, so that both see the same state of a shared machine's disk
                for label, (_, save, load) in cases.items():
                    result[label][f"{kind}_s"].append(timed(save if kind == "save" else load))
        for label, (path, _, _) in cases.items():
            result[label] |= {"bytes": os.path.getsize(path), **{f"median_{kind}_s": round(statistics.median(
                result[label][f"{kind}_s"]), 4) for kind in ("save", "load")}}
        # The policy file as tools/render.py --export-policy writes it: the actor's and normaliser's tensors.
        named = {k: np.asarray(x[0]) for k, x in flowrl._named_leaves(states["now"])}
        policy = os.path.join(folder, "policy.safetensors")
        safetensors.numpy.save_file({k: named[k] for k in policy_names(named)}, policy,
                                    metadata={"header": json.dumps({"format": "g1-policy-3", "script": "flowrl.py"})})
        result["policy_bytes"] = os.path.getsize(policy)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("sizes", "time"))
    p.add_argument("config", nargs="?", default="toy", help="time: 'toy' or a buffer size for the G1 defaults")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--before", metavar="REV", help="also time flowrl.py's checkpoints at this git revision (one with "
                   "save_checkpoints(paths, args, state, run_names, global_step), e.g. 92382ac's .npz)")
    ns = p.parse_args()
    sizes() if ns.mode == "sizes" else time_saves(ns.config, ns.reps, ns.before)
