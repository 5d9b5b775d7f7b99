"""JAX's persistent compilation cache: each script's command line points JAX at $JAX_COMPILATION_CACHE_DIR where it
is set ("" turns the cache off), else at ~/.cache/flowrl-g1/jax, shared by the four scripts, before anything is
built or compiled. That a second run then loads its programs from the cache instead of compiling them is checked on
the real script by tests/test_flowrl.py's G1 smoke run, whose subprocesses set JAX_COMPILATION_CACHE_DIR."""

import importlib
import os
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
