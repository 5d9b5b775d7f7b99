"""Evaluation in all four scripts: stops once every env's first episode has ended, with the same metrics as
running to the horizon, and handles episodes that end at different steps."""

import importlib

import jax
import numpy as np
import pytest

from toy_env import ToyBandit

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
SMALL = {"flowrl": dict(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256,
                        learning_starts=16, total_timesteps=64),
         "ppo": dict(num_envs=4, num_steps=4, num_minibatches=2, update_epochs=1, total_timesteps=64)}
SMALL["snqf"] = SMALL["sac"] = SMALL["flowrl"]


class CountingBandit(ToyBandit):
    """ToyBandit whose step records, on the host, how many times the evaluation loop ran it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls = 0

    def _count(self, _):
        self.calls += 1

    def step(self, state, action):
        jax.debug.callback(self._count, state.t)
        return super().step(state, action)


def evaluate_with(name, eval_env, eval_max_steps, num_eval_envs=4):
    mod = importlib.import_module(name)
    args = mod.Args(hidden=16, expansion=1, num_eval_envs=num_eval_envs, eval_max_steps=eval_max_steps,
                    **SMALL[name])
    fns = mod.make_train(args, ToyBandit(), eval_env)
    state = jax.jit(fns.init)(jax.random.PRNGKey(0))
    return jax.device_get(jax.jit(fns.evaluate)(state, jax.random.PRNGKey(1)))


@pytest.mark.parametrize("name", SCRIPTS)
def test_evaluation_stops_when_all_episodes_ended(name):
    counted = CountingBandit(episode_length=6)
    long = evaluate_with(name, counted, eval_max_steps=50)
    calls_long = counted.calls
    short = evaluate_with(name, ToyBandit(episode_length=6), eval_max_steps=6)
    for k in long:
        np.testing.assert_allclose(long[k], short[k], rtol=1e-6, err_msg=k)
    assert long["eval/episodic_length"] == 6.0
    # 6 loop iterations: one callback per iteration (batched) or per env (4 envs), never 50 iterations' worth.
    assert calls_long in (6, 6 * 4), calls_long


@pytest.mark.parametrize("name", ["flowrl", "ppo"])
def test_evaluation_horizon_cuts_long_episodes(name):
    out = evaluate_with(name, ToyBandit(episode_length=20), eval_max_steps=5)
    assert out["eval/episodic_length"] == 5.0
    assert 0.0 < out["eval/episodic_return"] <= 5.0
