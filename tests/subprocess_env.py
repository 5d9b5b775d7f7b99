"""os.environ for the tests that start a script in a CPU-only subprocess (the real scripts' command lines, the
G1 smoke runs, the simulated-devices check)."""

import os

# XLA's CPU backend at optimisation level 0, for subprocesses that compile MJX programs and then run a few steps:
# flowrl.py's G1 smoke run compiles its three big programs (chunk, evaluation, init) in 127 s instead of 213 s
# on 2 cores, with the same logged returns. Not for runs that train long enough for the slower code to matter.
# XLA's older loop emitters instead of its MLIR fusion emitters (--xla_cpu_use_fusion_emitters=false) cut that
# further: the G1 init program compiles in 22 s instead of 31-35 s, the toy env's flowrl.py chunk in 6.4 s
# instead of 11.3 s (and 22 s at the default level), again with the same logged returns.
FAST_COMPILE = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                "--xla_cpu_use_fusion_emitters=false")


def cpu_env(*xla_flags: str, cache=None) -> dict:
    """A copy of os.environ with JAX_PLATFORMS=cpu, XLA_FLAGS extended by `xla_flags`, and, when `cache` (a
    directory) is given, JAX's persistent compilation cache there with every compile cached."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    if xla_flags:
        env["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *xla_flags]).strip()
    if cache is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return env
