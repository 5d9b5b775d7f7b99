"""Issue 42: would a script's programs compile sooner side by side? Compiles the three programs `run` compiles (init,
chunk, evaluate) from their shapes, one after another and then in three threads, with JAX's persistent cache off
and its in-memory caches cleared between the two, and prints each way's wall-clock and each program's seconds.

XLA's compile releases Python's GIL, so threads overlap where a compile leaves cores idle. On the 2-core development
VM XLA's CPU compile already keeps both busy, and the threads gain nothing (docs/BENCHMARKS.md 4.24); on a GPU
machine, with 16 cores, this is the measurement that decides whether `run` should compile that way.

    python benchmarks/compile_threads.py flowrl                      # the script's defaults (impl jax)
    python benchmarks/compile_threads.py sac --impl warp --reps 2    # any of the script's flags
"""

import importlib
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from g1_window_env import EnvConfig, G1WindowEnv, batched  # noqa: E402


def compile_programs(mod, args, env, eval_env, threaded: bool) -> dict:
    """Seconds to compile init, chunk and evaluate of a fresh make_train (nothing cached), each alone and all."""
    jax.clear_caches()
    init, chunk, evaluate = batched(mod.make_train(args, env, eval_env), 1)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seed, args.seed + args.num_seeds))
    state = jax.eval_shape(init, keys)  # traced here, outside the timing: run traces it for the checkpoint template
    seconds, started = {}, time.time()

    def build(name, fn, *spec):
        t = time.time()
        fn.trace(*spec).lower().compile()
        seconds[name] = time.time() - t
    jobs = [("init", init, keys), ("chunk", chunk, state), ("evaluate", evaluate, state, keys)]
    if threaded:
        threads = [threading.Thread(target=build, args=job) for job in jobs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    else:
        for job in jobs:
            build(*job)
    return seconds | {"all": time.time() - started}


def main(argv: list) -> None:
    name, reps = argv[0], 1
    if "--reps" in argv:
        i = argv.index("--reps")
        reps, argv = int(argv[i + 1]), argv[:i] + argv[i + 2:]
    mod = importlib.import_module(name)
    args = tyro.cli(mod.Args, args=argv[1:])
    mod.validate_args(args)
    jax.config.update("jax_enable_compilation_cache", False)
    env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_envs * args.num_seeds)
    eval_env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_eval_envs * args.num_seeds)
    print(f"{name}.py {' '.join(argv[1:])}; {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, "
          f"jax {jax.__version__}")
    for rep in range(reps):
        for threaded in (False, True):
            s = compile_programs(mod, args, env, eval_env, threaded)
            print(f"rep {rep + 1} {'threads   ' if threaded else 'sequential'}: all {s['all']:.1f} s (init "
                  f"{s['init']:.1f} s, chunk {s['chunk']:.1f} s, evaluate {s['evaluate']:.1f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
