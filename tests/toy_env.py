"""A tiny contextual-bandit environment with the same interface as g1_window_env.G1WindowEnv.

Each step draws a new context s ~ U(-1, 1)^3; the optimal action is a*(s) = 0.5 * s[:2]
and the reward is 1 - ||a - a*(s)||^2 / 2 (at most 1). Episodes end by truncation after
`episode_length` steps and never terminate, unless `terminate_above` is set, in which case
an action with a[0] > terminate_above terminates the episode. The learning tests use it
because its optimum is known and it compiles in a second.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from g1_window_env import EnvState


class ToyData(NamedTuple):
    context: jax.Array


class ToyBandit:
    observation_size = 3
    action_size = 2

    def __init__(self, episode_length: int = 10, terminate_above: float | None = None):
        self.episode_length = episode_length
        self.terminate_above = terminate_above
        self.reward_terms = ("distance",)

    @staticmethod
    def optimal_action(obs: jax.Array) -> jax.Array:
        return 0.5 * obs[..., :2]

    def _new_episode(self, key):
        key, sub = jax.random.split(key)
        obs = jax.random.uniform(sub, (self.observation_size,), minval=-1.0, maxval=1.0)
        return obs, key

    def reset(self, key: jax.Array) -> EnvState:
        obs, key = self._new_episode(key)
        zero = jnp.zeros(())
        info = {
            "episode_return": zero,
            "episode_length": zero,
            "success": zero,
            "nonfinite": zero,
            "terms": {"distance": zero},
        }
        return EnvState(
            data=ToyData(obs), obs=obs, final_obs=obs, reward=zero, terminated=zero,
            truncated=zero, t=jnp.zeros((), jnp.int32), episode_return=zero, key=key,
            task=jnp.zeros(()), info=info,
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        nonfinite = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(nonfinite, 0.0, jnp.clip(action, -1.0, 1.0))
        distance = jnp.sum((action - self.optimal_action(state.obs)) ** 2)
        reward = jnp.where(nonfinite, 0.0, 1.0 - 0.5 * distance)
        key, sub = jax.random.split(state.key)
        next_obs = jax.random.uniform(sub, (self.observation_size,), minval=-1.0, maxval=1.0)
        t = state.t + 1
        terminated = nonfinite
        if self.terminate_above is not None:
            terminated = terminated | (action[0] > self.terminate_above)
        truncated = (t >= self.episode_length) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward
        reset_obs, key = self._new_episode(key)
        obs = jnp.where(done, reset_obs, next_obs)
        info = {
            "episode_return": episode_return,
            "episode_length": t.astype(jnp.float32),
            "success": jnp.zeros(()),
            "nonfinite": nonfinite.astype(jnp.float32),
            "terms": {"distance": distance},
        }
        return EnvState(
            data=ToyData(obs), obs=obs, final_obs=next_obs, reward=reward,
            terminated=terminated.astype(jnp.float32), truncated=truncated.astype(jnp.float32),
            t=jnp.where(done, 0, t), episode_return=jnp.where(done, 0.0, episode_return),
            key=key, task=state.task, info=info,
        )
