"""--compile-cache: where each script's Args puts JAX's persistent compilation cache, and that use_compile_cache
points JAX there (or leaves JAX alone for ""). That a second run then loads its programs from the cache instead of
compiling them is checked on the real script by tests/test_flowrl.py's G1 smoke run, whose subprocesses take the
cache directory from JAX_COMPILATION_CACHE_DIR through this default."""

import sys
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flowrl  # noqa: E402
import ppo  # noqa: E402
import sac  # noqa: E402
import snqf  # noqa: E402

SCRIPTS = [flowrl, snqf, sac, ppo]


@pytest.mark.parametrize("mod", SCRIPTS, ids=lambda m: m.__name__)
def test_default_is_the_environment_variable_else_a_user_cache(mod, monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/somewhere/jax-cache")
    assert mod.Args().compile_cache == "/somewhere/jax-cache"
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    assert mod.Args().compile_cache == "~/.cache/flowrl-g1/jax"
    assert "compile_cache" in mod.RESUMABLE_CHANGES  # where programs are cached changes nothing a run computes


def test_use_compile_cache_points_jax_there_and_empty_leaves_it(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    try:
        flowrl.use_compile_cache("")
        assert jax.config.jax_compilation_cache_dir == before
        flowrl.use_compile_cache(str(tmp_path / "c"))
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
        flowrl.use_compile_cache("~/x")
        assert jax.config.jax_compilation_cache_dir == str(Path.home() / "x")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
