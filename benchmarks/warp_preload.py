"""Warp's kernel build on a fresh machine, and whether building it beside the XLA compile hides it (issue 42).

With a CUDA driver of 12.3 or newer, MuJoCo Warp's modules are compiled one after another as the first env step
launches them, inside the training chunk's first call (docs/BENCHMARKS.md 4.22, 4.26: 100-200 s on a fresh machine,
the largest part of a cold start with Warp). `warp.force_load(device, modules, max_workers=W)` compiles a list of
modules in W threads. Here each mode runs in its own process with an empty Warp kernel cache (WARP_CACHE_PATH), so
every mode builds every kernel it needs:

    python benchmarks/warp_preload.py                          # modes lazy, warmstep:0, warmstep:16; 1024 envs
    python benchmarks/warp_preload.py --modes lazy preload:16 --num-envs 1024 --steps 10

- `lazy`: build the env, compile and run the reset, compile a `--steps`-step random rollout, run it (the kernels are
  built at that first call, as the training scripts do today).
- `preload:W`: the same, but right after the env is built a thread force-loads every module Warp has registered by
  then (`warp._src.context.user_modules`, a private registry: the modules imported with MuJoCo Warp, used or not)
  with W workers, while the main thread compiles; it is joined before the rollout's first call. Kernels that MuJoCo
  Warp creates only when a step first runs (its per-model "unique" modules) are still built at that call.
- `warmstep:W`: the thread force-loads the registered modules as `preload:W` does (`warmstep:0`: not at all), then
  runs `G1WindowEnv.build_warp_kernels`: one MuJoCo Warp step of one world on the env's model outside JAX, which
  builds every module the step launches, the unique ones included, as the first call would: the same modules by
  their hashes, so the first call finds them built (`modules_created_by_first_call` 0).

Each process prints one JSON line: seconds for the env build, reset, rollout compile, preload (its own wall time)
and the first call, the total from the env build to the end of the first call, and module counts (registered when
the env was built, loaded after the first call: in `lazy` those the reset and step need, created by the first
call). On a machine without a GPU it runs Warp's CPU backend (kernels compiled by LLVM instead of NVRTC): a check
that the benchmark works, not a measure of the GPU's build (docs/BENCHMARKS.md 4.27).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(mode: str, num_envs: int, steps: int) -> dict:
    import jax
    try:
        import warp as wp
        from warp._src import context as wp_context
    except ImportError:
        raise SystemExit("warp_preload.py: needs warp-lang (pip install -e \".[warp]\")") from None

    sys.path.insert(0, str(ROOT))
    from g1_window_env import EnvConfig, G1WindowEnv, random_rollout_fn, warp_device

    kind, _, workers = mode.partition(":")  # main() checked the mode
    t0 = time.perf_counter()
    env = G1WindowEnv(EnvConfig(impl="warp"), num_envs=num_envs)
    t_env = time.perf_counter()
    registered = list(wp_context.user_modules.values())
    preload = {}
    thread = None
    if kind != "lazy":
        def load():
            start = time.perf_counter()
            try:
                if kind == "preload" or int(workers):  # warmstep:0 is the step alone
                    wp.force_load(device=warp_device(), modules=registered, max_workers=int(workers))
                if kind == "warmstep":  # one MuJoCo Warp step of one world creates the unique modules
                    env.build_warp_kernels()
            except Exception as e:  # reported in the row; the first call then builds what is missing
                preload["error"] = repr(e)[:500]
            preload["s"] = time.perf_counter() - start
        thread = threading.Thread(target=load)
        thread.start()
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    state = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(keys))
    t_reset = time.perf_counter()
    compiled = random_rollout_fn(env, steps).lower(state, jax.random.PRNGKey(1)).compile()
    t_compile = time.perf_counter()
    if thread:
        thread.join()
    t_joined = time.perf_counter()
    before = set(wp_context.user_modules)
    jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))
    t_first = time.perf_counter()
    modules = wp_context.user_modules
    return dict(mode=mode, num_envs=num_envs, steps=steps, env_s=round(t_env - t0, 1),
                reset_s=round(t_reset - t_env, 1), compile_s=round(t_compile - t_reset, 1),
                preload_s=round(preload["s"], 1) if preload else None, preload_error=preload.get("error"),
                wait_for_preload_s=round(t_joined - t_compile, 1),
                first_call_s=round(t_first - t_joined, 1), total_s=round(t_first - t0, 1),
                modules_registered_at_env_build=len(registered),
                modules_loaded=sum(bool(m.execs) for m in modules.values()),  # lazy: those the reset and step need
                modules_created_by_first_call=len(set(modules) - before), device=str(jax.devices()[0]))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--modes", nargs="+", default=["lazy", "warmstep:0", "warmstep:16"])
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--timeout", type=int, default=480, help="seconds allowed per mode's process")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    for mode in a.modes:
        kind, _, workers = mode.partition(":")
        if mode != "lazy" and not (kind in ("preload", "warmstep") and workers.isdigit()):
            p.error(f"unknown mode {mode!r}: 'lazy', or 'preload:W' or 'warmstep:W' with W worker threads")
    if a.worker:
        print(json.dumps(worker(a.worker, a.num_envs, a.steps)), flush=True)
        return
    for mode in a.modes:
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "WARP_CACHE_PATH": cache, "JAX_COMPILATION_CACHE_DIR": ""}
            cmd = [sys.executable, __file__, "--worker", mode, "--num-envs", str(a.num_envs), "--steps", str(a.steps)]
            t0 = time.time()
            try:
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=a.timeout)
                lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
                row = json.loads(lines[-1]) if lines else dict(mode=mode, error=(done.stdout + done.stderr)[-1500:])
            except subprocess.TimeoutExpired:
                row = dict(mode=mode, error=f"timeout after {a.timeout} s")
            row["process_s"] = round(time.time() - t0, 1)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
