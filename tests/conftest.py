"""Session-wide compile settings of the test suite, which on CPU is bound by XLA compile time (most tests train
for a few chunks, so the compiled code hardly runs):

- Every test, and every script a test starts, compiles with XLA's CPU backend at its lowest optimisation level
  (jax_disable_most_optimizations, the in-process form of subprocess_env.FAST_COMPILE) and with XLA's older loop
  emitters instead of its MLIR fusion emitters (--xla_cpu_use_fusion_emitters=false). Only the backend's code
  generation changes, not the programs (see tests/fast_jit.py). The tests that run long enough for the slower
  code to matter (full_opt below) keep the default optimisation level, with the older emitters too, which
  there cost no more (the four scripts' toy-env learning tests: 127 s instead of 149 s on 2 cores).
  G1_TESTS_FULL_XLA_OPT=1 leaves XLA's defaults alone.
- One persistent compilation cache for the whole session, shared by the xdist workers and the subprocesses they
  start (cpu_env copies os.environ): a program that several tests compile (the same script at the same small
  configuration, the same compile settings) is compiled once. It lives in a fresh directory under the system
  temp, made by the first process (the xdist controller, whose environment the workers inherit) and removed by
  it at the end. flowrl.py's G1 smoke run keeps its own cache (cpu_env(cache=...)), whose contents it checks.
"""

import os
import shutil
import tempfile

import pytest

FUSION_EMITTERS_OFF = "--xla_cpu_use_fusion_emitters=false"
CACHE_ENV = "G1_TESTS_JAX_CACHE"
_fast = not os.environ.get("G1_TESTS_FULL_XLA_OPT")
_created = None

if _fast:
    if FUSION_EMITTERS_OFF not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), FUSION_EMITTERS_OFF]).strip()
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"  # read by jax at import: this process and subprocesses
if CACHE_ENV not in os.environ:
    _created = os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="g1-tests-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[CACHE_ENV]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"  # the programs worth a file, not eager ops

import jax  # noqa: E402  (after the environment above, which jax and XLA read when they start)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def full_opt(item) -> bool:
    """The tests that keep XLA's default optimisation level, where the slower code would cost more than the faster
    compile saves (each measured both ways, on 2 cores): those that step MJX for tens of steps (test_env.py) or
    train the toy envs for thousands of steps: the probes (test_probes.py compiles its short-running parts fast
    itself, with fast_jit), snqf.py's toy bandit, and flowrl.py's toy run (the `toy` fixture) with the tests
    that go on from its compiled programs."""
    name = item.path.name
    return (name in ("test_env.py", "test_probes.py") or (name == "test_flowrl.py" and "toy" in item.fixturenames)
            or (name == "test_snqf.py" and item.originalname == "test_snqf_learns_toy_bandit"))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before the test's fixtures: a module-scoped fixture compiles with the settings of the first test using it."""
    if _fast:
        jax.config.update("jax_disable_most_optimizations", not full_opt(item))


def pytest_unconfigure(config):
    if _created and not hasattr(config, "workerinput"):
        shutil.rmtree(_created, ignore_errors=True)
