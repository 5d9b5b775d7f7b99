"""G1WindowEnv.build_warp_kernels (issue 42, docs/BENCHMARKS.md 4.27): one MuJoCo Warp step outside JAX builds every
kernel the jitted step launches, so its first call builds none; with impl 'jax' it does nothing. The Warp test needs
warp-lang (not in the test extra: it runs on Warp's CPU backend where warp-lang is installed, and is skipped in CI)."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from g1_window_env import ACTION_SIZE, EnvConfig, G1WindowEnv


def test_the_jax_backend_builds_nothing():
    assert G1WindowEnv(EnvConfig(impl="jax"), num_envs=1).build_warp_kernels() == 0.0


@pytest.mark.skipif(importlib.util.find_spec("warp") is None, reason="needs warp-lang")
def test_prebuilt_warp_kernels_leave_the_first_step_nothing_to_build():
    from warp._src import context as wp_context

    env = G1WindowEnv(EnvConfig(impl="warp"), num_envs=2)
    assert env.build_warp_kernels() > 0

    def kernels():  # the modules that hold kernels (MJX's FFI wrapper registers one without) and those loaded
        with_kernels = {name for name, m in wp_context.user_modules.items() if m.kernels}
        return with_kernels, {name for name in with_kernels if wp_context.user_modules[name].execs}

    built = kernels()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2))
    state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((2, ACTION_SIZE)))
    assert kernels() == built  # the jitted step created and loaded no kernel
    assert len(built[1]) > 10
    assert np.isfinite(np.asarray(state.obs)).all() and not np.asarray(state.info["nonfinite"]).any()
