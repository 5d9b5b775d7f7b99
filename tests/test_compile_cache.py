"""JAX's persistent compilation cache: each script's command line points JAX at $JAX_COMPILATION_CACHE_DIR where it
is set ("" turns the cache off), else at ~/.cache/flowrl-g1/jax, shared by the four scripts, before anything is
built or compiled. That a second run then loads its programs from the cache instead of compiling them is checked on
the real script by tests/test_flowrl.py's G1 smoke run, whose subprocesses set JAX_COMPILATION_CACHE_DIR."""

import dataclasses
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from subprocess_env import cpu_env  # noqa: E402

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
# The script's __main__ up to its argument checks (--num-envs 0 stops it there), then JAX's cache directory.
PROBE = ("import runpy, sys, jax; sys.argv = ['{name}.py', '--num-envs', '0']\n"
         "try:\n    runpy.run_path('{name}.py', run_name='__main__')\nexcept SystemExit as e:\n    code = e.code\n"
         "print('CACHE', repr(jax.config.jax_compilation_cache_dir), 'EXIT', repr(code))")


def cache_dir(name: str, home: Path, **env) -> str:
    environ = {k: v for k, v in cpu_env().items() if k != "JAX_COMPILATION_CACHE_DIR"} | {"HOME": str(home)} | env
    out = subprocess.run([sys.executable, "-c", PROBE.format(name=name)], capture_output=True, text=True, cwd=ROOT,
                         env=environ, timeout=120)
    line = [x for x in out.stdout.splitlines() if x.startswith("CACHE ")][-1]
    assert "must be a positive integer" in line, line  # stopped at the argument checks, nothing built
    return eval(line.split()[1])  # noqa: S307 - our own repr of a str


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_cache_is_the_environment_variable_else_a_user_cache(name, tmp_path):
    assert cache_dir(name, tmp_path) == os.path.join(str(tmp_path), ".cache", "flowrl-g1", "jax")
    assert cache_dir(name, tmp_path, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "c")) == str(tmp_path / "c")
    assert cache_dir(name, tmp_path, JAX_COMPILATION_CACHE_DIR="~/x") == str(tmp_path / "x")
    assert cache_dir(name, tmp_path, JAX_COMPILATION_CACHE_DIR="") == ""  # no cache


@pytest.mark.parametrize("name", SCRIPTS)
def test_where_programs_are_cached_is_no_argument(name):
    mod = importlib.import_module(name)
    assert not hasattr(mod.Args(), "compile_cache") and "compile_cache" not in mod.RESUMABLE_CHANGES


def test_compile_report_names_each_top_level_program_and_its_parts():
    """The start-up line's per-program split (issue 42) from JAX's own compile events: a program jitted through
    over_seeds carries its function's name; a jit nested inside it is part of its caller, not a program."""
    import time

    import jax
    import jax.numpy as jnp

    from g1_window_env import compile_report, over_seeds
    inner = jax.jit(lambda x: x * 2.0)

    def chunk(x):
        return jnp.sin(inner(x)).sum()
    since = time.time()
    jax.jit(over_seeds(chunk))(jnp.ones((1, 8)))
    seconds, hits, report = compile_report(since)
    assert re.fullmatch(r"chunk \d+ s \(trace \d+ s, lower \d+ s, XLA \d+ s\)(, \d+ small programs? \d+ s)?", report)
    assert hits == 0 and 0 < seconds < time.time() - since
    assert compile_report(time.time()) == (0, 0, "")  # nothing compiled since


def test_compile_report_counts_a_cache_read_instead_of_xla(monkeypatch):
    """JAX records a persistent-cache read inside the compile step it replaces, so the read belongs to the next
    compile step to end (the real order: tests/test_flowrl.py's resumed G1 run)."""
    import g1_window_env
    events = [(10.0, "/jax/core/compile/jaxpr_trace_duration", 1.0, "init"),
              (11.0, "/jax/core/compile/jaxpr_to_mlir_module_duration", 2.0, "jit(init)"),
              (12.0, "/jax/core/compile/backend_compile_duration", 30.0, "jit(init)"),
              (13.0, "/jax/core/compile/jaxpr_trace_duration", 4.0, "chunk"),
              (13.5, "/jax/core/compile/jaxpr_trace_duration", 0.5, "step"),  # nested: no lowering of its own
              (14.0, "/jax/core/compile/jaxpr_to_mlir_module_duration", 3.0, "jit(chunk)"),
              (15.0, "/jax/compilation_cache/cache_retrieval_time_sec", 0.8, ""),
              (15.1, "/jax/core/compile/backend_compile_duration", 1.0, "jit(chunk)"),
              (16.0, "/jax/core/compile/jaxpr_to_mlir_module_duration", 0.25, "jit(squeeze)"),
              (16.0, "/jax/core/compile/backend_compile_duration", 0.25, "jit(squeeze)"),
              (17.0, "/jax/core/compile/jaxpr_to_mlir_module_duration", 0.25, "jit(squeeze)"),  # another shape
              (17.0, "/jax/core/compile/backend_compile_duration", 0.25, "jit(squeeze)")]
    monkeypatch.setattr(g1_window_env, "_COMPILES", events)
    assert g1_window_env.compile_report(0.0) == (
        42.0, 1, "init 33 s (trace 1 s, lower 2 s, XLA 30 s), chunk 8 s (trace 4 s, lower 3 s, from the cache 1 s), "
                 "2 small programs 1 s")
    assert g1_window_env.compile_report(12.5)[:2] == (9.0, 1)  # init's steps ended before
    assert g1_window_env.compile_report(16.5)[1:] == (0, "1 small program 0 s")


SMALL = dict(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256, learning_starts=16,
             total_timesteps=48, hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=5, num_steps=2,
             num_minibatches=2, update_epochs=1)


def small_args(mod):
    """mod.Args with the fields of SMALL it has: a toy-sized run of any of the four scripts."""
    fields = {f.name for f in dataclasses.fields(mod.Args)}
    return mod.Args(**{k: v for k, v in SMALL.items() if k in fields})


@pytest.mark.parametrize("name", SCRIPTS)
def test_another_seed_or_a_resumed_runs_fields_compile_the_same_programs(name):
    """The persistent cache serves a run with another --seed, and a resumed run with other RESUMABLE_CHANGES, only if
    neither enters the compiled programs as a constant (issue 42): init, chunk and evaluate lower to the same HLO."""
    import jax
    import jax.numpy as jnp

    from toy_env import ToyBandit
    mod = importlib.import_module(name)
    base = small_args(mod)
    other = dataclasses.replace(base, seed=7, exp_name="other", total_timesteps=4800, eval_every=24, time_limit=5.0,
                                checkpoint_every=32, tensorboard=not base.tensorboard)
    assert set(mod.RESUMABLE_CHANGES) >= {"total_timesteps", "eval_every", "checkpoint_every", "time_limit"}

    def programs(args):
        init, chunk, evaluate = mod.batched(mod.make_train(args, ToyBandit(), ToyBandit()), 1)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seed, args.seed + args.num_seeds))
        state = jax.eval_shape(init, keys)
        return [f.lower(*a).as_text() for f, a in ((init, (keys,)), (chunk, (state,)), (evaluate, (state, keys)))]
    first, second = programs(base), programs(other)
    assert [len(p) > 1000 for p in first] == [True] * 3
    assert first == second


def test_compile_threads_benchmark_compiles_the_three_programs_both_ways():
    """benchmarks/compile_threads.py (issue 42's measurement of compiling side by side) on the toy env: in threads, it
    compiles init, chunk and evaluate and times each; all of them together take at least the longest. (One after
    another is the same calls in a loop.)"""
    import importlib.util

    import flowrl
    from toy_env import ToyBandit
    spec = importlib.util.spec_from_file_location("compile_threads", ROOT / "benchmarks" / "compile_threads.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    seconds = bench.compile_programs(flowrl, small_args(flowrl), ToyBandit(), ToyBandit(), threaded=True)
    assert sorted(seconds) == ["all", "chunk", "evaluate", "init"]
    assert 0 < max(seconds[k] for k in ("init", "chunk", "evaluate")) <= seconds["all"]
