"""A tiny contextual-bandit environment with the same interface as g1_window_env.G1WindowEnv.

Each step draws a new context s ~ U(-1, 1)^3; the optimal action is a*(s) = 0.5 * s[:2]
and the reward is 1 - ||a - a*(s)||^2 / 2 (at most 1). Episodes end by truncation after
`episode_length` steps and never terminate, unless `terminate_above` is set, in which case
an action with a[0] > terminate_above terminates the episode. The learning tests use it
because its optimum is known and it compiles in a second. With `shared_scratch=True` its state also
holds a `Scratch`, a stand-in for the buffers MJX's Warp backend shares among all envs of a batch.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.interpreters import batching

from g1_window_env import EnvState


@jax.tree_util.register_pytree_node_class
class Scratch:
    """Like mujoco.mjx's Warp Data: `own` is per env, `shared` is one buffer for a whole batch of envs. jax.vmap
    leaves `shared` unbatched (batching.register_vmappable below, as mujoco.mjx.warp.types does for the fields in
    DATA_NON_VMAP), and ToyBandit.step rejects a `shared` with an extra axis, as Warp's FFI does."""

    def __init__(self, own, shared):
        self.own, self.shared = own, shared

    def tree_flatten(self):
        return (self.own, self.shared), None

    @classmethod
    def tree_unflatten(cls, _, children):
        return cls(*children)


batching.register_vmappable(
    Scratch, int, int,
    lambda cont, _, x, axis: Scratch(cont(x.own, axis), x.shared),
    lambda cont, axis_size, x, axis_dest: Scratch(cont(axis_size, x.own, axis_dest), x.shared), None)


class ToyData(NamedTuple):
    context: jax.Array
    scratch: Any = None


class ToyBandit:
    observation_size = 3
    action_size = 2

    def __init__(self, episode_length: int = 10, terminate_above: float | None = None,
                 shared_scratch: bool = False):
        self.episode_length = episode_length
        self.terminate_above = terminate_above
        self.shared_scratch = shared_scratch
        self.reward_terms = ("distance",)

    @staticmethod
    def optimal_action(obs: jax.Array) -> jax.Array:
        return 0.5 * obs[..., :2]

    def _new_episode(self, key):
        key, sub = jax.random.split(key)
        obs = jax.random.uniform(sub, (self.observation_size,), minval=-1.0, maxval=1.0)
        return obs, key

    def _data(self, obs, previous=None):
        if not self.shared_scratch:
            return ToyData(obs)
        shared = jnp.arange(4.0) if previous is None else previous.scratch.shared
        if shared.shape != (4,):
            raise ValueError(f"Scratch.shared has shape {shared.shape}, expected (4,): it gained a batch axis")
        return ToyData(obs, Scratch(jnp.sum(obs), shared))

    def reset(self, key: jax.Array) -> EnvState:
        obs, key = self._new_episode(key)
        zero = jnp.zeros(())
        info = {
            "episode_return": zero,
            "episode_length": zero,
            "success": zero,
            "nonfinite": zero,
            "fell": zero,
            "dropped": zero,
            "terms": {"distance": zero},
        }
        return EnvState(
            data=self._data(obs), obs=obs, final_obs=obs, reward=zero, terminated=zero,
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
        fell = jnp.zeros((), bool)  # the toy's stand-in for a termination cause: action[0] above terminate_above
        if self.terminate_above is not None:
            fell = (action[0] > self.terminate_above) & ~nonfinite
        terminated = nonfinite | fell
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
            "fell": fell.astype(jnp.float32),
            "dropped": jnp.zeros(()),
            "terms": {"distance": distance},
        }
        return EnvState(
            data=self._data(obs, state.data), obs=obs, final_obs=next_obs, reward=reward,
            terminated=terminated.astype(jnp.float32), truncated=truncated.astype(jnp.float32),
            t=jnp.where(done, 0, t), episode_return=jnp.where(done, 0.0, episode_return),
            key=key, task=state.task, info=info,
        )
