"""Several seeds in one process when the env state holds a buffer that jax.vmap never maps.

MJX's Warp backend keeps its contact buffers in Data fields that jax.vmap leaves unbatched
(mujoco.mjx.warp.types.DATA_NON_VMAP): one buffer for every env of a batch, seeds included. Stacking
seeds with jnp.stack gave those fields a seed axis that Warp's FFI rejects, and so did the evaluation's
jax.lax.while_loop, which batches its whole carry once its predicate differs per seed. The toy env's
`Scratch` behaves the same way (and raises on an extra axis); with it, K seeds in one call must run and
give each seed's results of that seed alone (the one-seed path, which never vmaps over seeds).
"""

import importlib
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from g1_window_env import split_shared, vmap_mapped  # noqa: E402
from toy_env import Scratch, ToyBandit  # noqa: E402

SMALL = {"off": dict(num_envs=4, updates_per_step=2, batch_size=16, steps_per_chunk=4, buffer_size=512,
                     learning_starts=16),
         "ppo": dict(num_envs=4, num_steps=4, num_minibatches=2, update_epochs=1)}


def params_of(state):
    return state.learner.params if hasattr(state, "learner") else state.params


def test_vmap_mapped_finds_the_shared_buffer():
    tree = {"a": jnp.zeros((3, 2)), "s": Scratch(jnp.zeros(3), jnp.arange(4.0))}
    mapped = vmap_mapped(tree)
    assert mapped["a"] is True and mapped["s"].own is True and mapped["s"].shared is False
    leaves, rebuild = split_shared(tree)
    assert [x.shape for x in leaves] == [(3, 2), (3,)]  # the shared buffer is left out
    again = rebuild([x + 1 for x in leaves])
    np.testing.assert_array_equal(again["s"].shared, np.arange(4.0))
    np.testing.assert_array_equal(again["a"], np.ones((3, 2)))


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac", "ppo"])
def test_two_seeds_with_a_shared_buffer_match_each_seed_alone(name):
    mod = importlib.import_module(name)
    small = SMALL["ppo" if name == "ppo" else "off"]
    env = ToyBandit(episode_length=6, shared_scratch=True)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    results = {}
    for num_seeds in (2, 1):
        args = mod.Args(num_seeds=num_seeds, hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=12, **small)
        init, chunk, evaluate = mod.batched(mod.make_train(args, env))
        for i in ([0, 1] if num_seeds == 1 else [slice(0, 2)]):
            k = keys[i] if num_seeds == 2 else keys[i:i + 1]
            state = init(k)
            for _ in range(3):
                state, (metrics, nonfinite) = chunk(state)
                assert not any(np.any(v) for v in nonfinite.values())
            # The seed axis stays on every leaf between calls, the shared buffer included.
            assert state.env_state.data.scratch.shared.shape == (num_seeds, 4)
            np.testing.assert_array_equal(state.env_state.data.scratch.shared[-1], np.arange(4.0))
            results[(num_seeds, str(i))] = (jax.device_get(jax.tree.leaves(params_of(state))),
                                           jax.device_get(metrics), jax.device_get(evaluate(state, k)))
    p2, m2, e2 = results[(2, str(slice(0, 2)))]
    for i in (0, 1):
        p1, m1, e1 = results[(1, str(i))]
        assert max(float(np.max(np.abs(a[i] - b[0]))) for a, b in zip(p2, p1)) < 1e-4
        for k in e1:
            np.testing.assert_allclose(e2[k][i], e1[k][0], rtol=1e-4, atol=1e-5)
        for k in ("charts/episodic_return", "losses/qf_loss" if name != "ppo" else "losses/value_loss"):
            np.testing.assert_allclose(m2[k][i], m1[k][0], rtol=1e-4, atol=1e-5)
