"""Checkpoint and policy-file sizes and save/load times of flowrl.py (docs/BENCHMARKS.md 6), on the CPU.

    python benchmarks/checkpoint_bench.py sizes                       # every script at its defaults, from shapes
    python benchmarks/checkpoint_bench.py time toy --before a121c23   # measured: tests/test_flowrl.py's toy config
    python benchmarks/checkpoint_bench.py time 100000 --before a121c23  # the G1 env (impl jax), defaults, that buffer

`sizes` sums the array bytes of each script's RunnerState template (jax.eval_shape of make_train(Args(),
env).init, G1 env impl "jax", nothing compiled), by field, and of the policy file's arrays (actor and normaliser).
`time` fills the template of one seed with random float32 (zeros elsewhere), then saves it `--reps` times with
this checkout's save_checkpoint (.npz) and, with `--before REV`, with save_checkpoint of flowrl.py at git revision
REV (a pickle, before the .npz format), alternately, then loads each back `--reps` times (this checkout:
load_checkpoints with every check; before: pickle.load and its load_checkpoints). Save times include the fsync.
Prints one JSON line.
"""

import argparse
import dataclasses
import importlib
import json
import math
import os
import pickle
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


def timed(f, reps):
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        out.append(round(time.perf_counter() - t0, 4))
    return out


def time_saves(config: str, reps: int, rev: str | None) -> None:
    if config == "toy":  # tests/test_flowrl.py's TOY
        from toy_env import ToyBandit
        args = flowrl.Args(num_envs=16, updates_per_step=4, batch_size=128, steps_per_chunk=25, buffer_size=20_000,
                           learning_starts=256, total_timesteps=4000, hidden=64, num_eval_envs=8)
        env = ToyBandit()
    else:
        from g1_window_env import EnvConfig, G1WindowEnv
        args = flowrl.Args(buffer_size=int(config))
        env = G1WindowEnv(EnvConfig(impl="jax"), num_envs=args.num_envs)
    template = jax.eval_shape(jax.vmap(flowrl.make_train(args, env).init), jax.random.PRNGKey(0)[None])
    rng = np.random.default_rng(0)
    state = jax.tree.map(lambda s: rng.standard_normal(s.shape, np.float32) if np.dtype(s.dtype) == np.float32
                         else np.zeros(s.shape, s.dtype), template)
    result = {"config": config, "array_bytes": sum(x.nbytes for x in jax.tree.leaves(state))}
    with tempfile.TemporaryDirectory(dir=".") as folder:
        npz, pkl = os.path.join(folder, "r", "checkpoint.npz"), os.path.join(folder, "r", "checkpoint.pkl")
        os.makedirs(os.path.dirname(npz))
        old = before_module(rev) if rev else None

        def load_old():
            with open(pkl, "rb") as f:
                old.load_checkpoints(pkl, template, pickle.load(f))
        saves = {"npz": lambda: flowrl.save_checkpoint(npz, args, state, 0, ["r"], 0),
                 "pickle": lambda: old.save_checkpoint(pkl, args, state, 0, ["r"], 0)}
        loads = {"npz": lambda: flowrl.load_checkpoints(npz, template), "pickle": load_old}
        formats = ["npz", "pickle"] if rev else ["npz"]
        for fmt in formats:
            result[fmt] = dict(save_s=[], load_s=[])
        for _ in range(reps):  # alternating, so that both see the same state of a shared machine's disk
            for fmt in formats:
                result[fmt]["save_s"] += timed(saves[fmt], 1)
        for _ in range(reps):
            for fmt in formats:
                result[fmt]["load_s"] += timed(loads[fmt], 1)
        for fmt, path in (("npz", npz), ("pickle", pkl)):
            if fmt in result:
                result[fmt]["bytes"] = os.path.getsize(path)
                os.remove(path)
        # Policy files: the .npz that tools/render.py --export-policy writes, and the pickle it wrote before.
        named = [(k, np.asarray(x[0])) for k, x in flowrl._named_leaves(state)]
        arrays = {k: x for k, x in named if k in policy_names(dict(named))}
        header = {"format": "g1-policy-2", "script": "flowrl.py", "args": dataclasses.asdict(args), "global_step": 0,
                  "run_name": "r", "arrays": [[k, list(x.shape), x.dtype.str] for k, x in arrays.items()]}
        flowrl._write_npz(os.path.join(folder, "policy.npz"), {flowrl.HEADER: np.array(json.dumps(header)), **arrays})
        result["policy_npz_bytes"] = os.path.getsize(os.path.join(folder, "policy.npz"))
        actor = jax.tree.map(lambda x: np.asarray(x[0]), state.learner.params["actor"])
        old_policy = {"format": "g1-policy-1", "script": "flowrl.py", "args": dataclasses.asdict(args),
                      "global_step": 0, "run_name": "r", "actor": actor,
                      "obs_norm": {k: np.asarray(v[0]) for k, v in state.obs_norm._asdict().items()}}
        result["policy_pickle_bytes"] = len(pickle.dumps(old_policy, protocol=pickle.HIGHEST_PROTOCOL))
    for fmt in ("npz", "pickle"):
        if fmt in result:
            result[fmt]["median_save_s"] = statistics.median(result[fmt]["save_s"])
            result[fmt]["median_load_s"] = statistics.median(result[fmt]["load_s"])
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("sizes", "time"))
    p.add_argument("config", nargs="?", default="toy", help="time: 'toy' or a buffer size for the G1 defaults")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--before", metavar="REV", help="also time flowrl.py's pickle checkpoints at this git revision")
    ns = p.parse_args()
    sizes() if ns.mode == "sizes" else time_saves(ns.config, ns.reps, ns.before)
