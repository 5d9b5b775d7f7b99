"""HumanoidBench's g1-window-v0 on MuJoCo MJX (work in progress: interface only)."""

from typing import Any, NamedTuple

import jax

OBS_SIZE = 107
ACTION_SIZE = 37
EPISODE_LENGTH = 1000
SUCCESS_RETURN = 650.0


class EnvState(NamedTuple):
    """One environment's state; batch with jax.vmap. Every field is a JAX array or pytree."""

    data: Any
    """Simulator state (mujoco.mjx.Data for the G1; any pytree for other envs)."""
    obs: jax.Array
    """(obs_size,) observation the agent acts on next (after an auto-reset, the new episode's first)."""
    final_obs: jax.Array
    """(obs_size,) observation the last transition reached, before any auto-reset: the replay buffer's next_obs."""
    reward: jax.Array
    """() reward of the last transition."""
    terminated: jax.Array
    """() 1.0 if the last transition ended in a terminal state: do not bootstrap."""
    truncated: jax.Array
    """() 1.0 if the last transition hit the time limit without terminating: bootstrap from final_obs."""
    t: jax.Array
    """() int32 steps taken in the current episode (0 right after a reset)."""
    episode_return: jax.Array
    """() running return of the current episode (0 right after a reset)."""
    key: jax.Array
    """PRNG key for the next auto-reset."""
    task: jax.Array
    """Per-episode task constants (the head's initial position for the G1)."""
    info: dict
    """Diagnostics of the last transition: 'episode_return' and 'episode_length' of the episode that
    just ended (valid where terminated or truncated), 'success' (1.0 where it ended with return >= 650),
    'nonfinite' (1.0 where a non-finite action or physics state forced a termination and reset), and
    'terms', a dict of the reward's terms."""
