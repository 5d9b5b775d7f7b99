"""Probe environments (as bsuite's and rejax's): tiny JAX envs whose values are known in closed form, with the
interface of tests/toy_env.py and g1_window_env.EnvState (reset/step, obs, final_obs, reward, terminated,
truncated, t, episode_return, key, task, info).

One class, `ProbeEnv`, holds every probe; the probe an episode plays is `EnvState.task` (an integer code), set
by `reset_probe(key, probe)` and kept through auto-resets, so that one compiled training program of a script
trains all probes at once, one probe per vmapped "seed" (tests/test_probes.py). `reset(key)` (what the scripts'
`init` calls) starts probe `probe`, or, with probe=None, one drawn at random per env: a mixed env with
terminations, truncations and one-step episodes, which tests/test_probes.py's exact-resume test runs.

Observations have OBS_SIZE = 4 entries: 2 features that carry the probe's state, then 2 of uniform noise that
carries nothing (so no entry is constant, which RSNorm would blow up, and the critic must learn to ignore some).
Actions have 2 entries; only ACTION_REWARD looks at them. gamma is the learner's; values below are in its terms.

    probe          episode                                         value the learner must find
    ONE_STEP       r = 1, terminated after 1 step                  Q = 1
    TRUNCATION     r = 1, truncated after T steps, never           Q = 1 / (1 - gamma) at every step
                   terminated; feature 0 encodes the time step     (truncation treated as termination:
                   (-1, 0, +1 at t = 0, 1, >= 2)                    Q(t = 2) = 1, Q(t = 1) = 1 + gamma, ...)
    FINAL_OBS      two states A (feature 0 = +1, r = 1) and        Q(A) = 1 / (1 - gamma^2),
                   B (-1, r = 0) alternating A, B, A; truncated    Q(B) = gamma / (1 - gamma^2)
                   after T = 3 steps, so the last transition's     (bootstrapping from the reset obs A:
                   final_obs is B while the reset obs is A         Q(A) = 1 / (1 - gamma (1 + gamma) / 2))
    TWO_STEP       s0 (feature 0 = -1, r = 0) -> s1 (+1, r = 1)    Q(s0) = gamma, Q(s1) = 1
                   -> terminated; the terminal final_obs looks     (no termination mask: Q(s1) =
                   like s0                                          1 / (1 - gamma^2))
    OBS_REWARD     r = feature 0 of the obs, U(-1, 1); terminated  Q(s) = r(s) = feature 0
                   after 1 step
    ACTION_REWARD  r = 1 - ||a - BEST_ACTION||^2 / 2 (a clipped    the policy's deterministic action ->
                   to [-1, 1]); terminated after 1 step             BEST_ACTION; Q(s, a) = r(a)

With a constant reward (TRUNCATION) every state has the same value, so no choice of observation can make
bootstrapping from the reset obs instead of final_obs change a value; FINAL_OBS, whose values differ by
state, is the probe for that.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from g1_window_env import EnvState

OBS_SIZE, ACTION_SIZE, T = 4, 2, 3
ONE_STEP, TRUNCATION, FINAL_OBS, TWO_STEP, OBS_REWARD, ACTION_REWARD = range(6)
PROBES = ("one_step", "truncation", "final_obs", "two_step", "obs_reward", "action_reward")
VALUE_PROBES = (ONE_STEP, TRUNCATION, FINAL_OBS, TWO_STEP, OBS_REWARD)  # action-independent rewards
BEST_ACTION = (0.5, -0.4)


def time_code(t):
    """Feature 0 of TRUNCATION at episode step t: -1, 0, +1 for t = 0, 1, >= 2 (the truncation's final_obs,
    t = T, looks like the last step's obs, so the critic need not extrapolate to it)."""
    return 2.0 * jnp.minimum(t, T - 1) / (T - 1) - 1.0


def features(probe, t, key):
    """The 2 state features of `probe` at episode step t (t = 0: a reset; TWO_STEP's t = 2 is its terminal
    final_obs, which looks like s0)."""
    u = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
    sign = lambda positive: jnp.where(positive, 1.0, -1.0)  # noqa: E731
    f0 = jnp.select([probe == TRUNCATION, probe == FINAL_OBS, probe == TWO_STEP],
                    [time_code(t), sign(t % 2 == 0), sign(t == 1)], u[0])
    return jnp.stack([f0, u[1]])


def observation(probe, t, key):
    k_features, k_noise = jax.random.split(key)
    return jnp.concatenate([features(probe, t, k_features),
                            jax.random.uniform(k_noise, (2,), minval=-1.0, maxval=1.0)])


def true_values(probe, obs, action, gamma):
    """The closed-form Q(obs, action) of `probe` (obs (..., 4), action (..., 2))."""
    f0 = obs[..., 0]
    a_term = 1.0 - 0.5 * jnp.sum(jnp.square(jnp.clip(action, -1, 1) - jnp.asarray(BEST_ACTION)), -1)
    return {
        ONE_STEP: jnp.ones_like(f0),
        TRUNCATION: jnp.full_like(f0, 1.0 / (1.0 - gamma)),
        FINAL_OBS: jnp.where(f0 > 0, 1.0, gamma) / (1.0 - gamma**2),
        TWO_STEP: jnp.where(f0 > 0, 1.0, gamma),
        OBS_REWARD: f0,
        ACTION_REWARD: a_term,
    }[probe]


class ProbeData(NamedTuple):
    probe: jax.Array  # () int32, the same as EnvState.task (kept here too for the eye; the env reads task)


class ProbeEnv:
    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    episode_length = T  # TRUNCATION's and FINAL_OBS's time limit; the scripts' evaluation horizon
    reward_terms = ("probe",)

    def __init__(self, probe: int | None = None):
        self.probe = probe

    def reset(self, key: jax.Array) -> EnvState:
        if self.probe is not None:
            return self.reset_probe(key, self.probe)
        key, sub = jax.random.split(key)
        return self.reset_probe(key, jax.random.randint(sub, (), 0, len(PROBES)))

    def reset_probe(self, key: jax.Array, probe) -> EnvState:
        probe = jnp.asarray(probe, jnp.int32)
        key, sub = jax.random.split(key)
        obs = observation(probe, 0, sub)
        zero = jnp.zeros(())
        info = {"episode_return": zero, "episode_length": zero, "success": zero, "nonfinite": zero,
                "fell": zero, "dropped": zero, "terms": {"probe": zero}}
        return EnvState(data=ProbeData(probe), obs=obs, final_obs=obs, reward=zero, terminated=zero, truncated=zero,
                        t=jnp.zeros((), jnp.int32), episode_return=zero, key=key, task=probe, info=info)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        probe, t = state.task, state.t
        nonfinite = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(nonfinite, 0.0, jnp.clip(action, -1.0, 1.0))
        f0 = state.obs[0]
        a_reward = 1.0 - 0.5 * jnp.sum(jnp.square(action - jnp.asarray(BEST_ACTION)))
        reward = jnp.select([probe == FINAL_OBS, probe == TWO_STEP, probe == OBS_REWARD, probe == ACTION_REWARD],
                            [(f0 > 0).astype(jnp.float32), (f0 > 0).astype(jnp.float32), f0, a_reward], 1.0)
        reward = jnp.where(nonfinite, 0.0, reward)
        t1 = t + 1
        one_step = (probe == ONE_STEP) | (probe == OBS_REWARD) | (probe == ACTION_REWARD)
        terminated = one_step | ((probe == TWO_STEP) & (t1 >= 2)) | nonfinite
        truncated = (t1 >= T) & ~terminated
        done = terminated | truncated
        key, k_next, k_reset = jax.random.split(state.key, 3)
        final_obs = observation(probe, t1, k_next)
        obs = jnp.where(done, observation(probe, 0, k_reset), final_obs)
        episode_return = state.episode_return + reward
        info = {"episode_return": episode_return, "episode_length": t1.astype(jnp.float32), "success": jnp.zeros(()),
                "nonfinite": nonfinite.astype(jnp.float32), "fell": jnp.zeros(()), "dropped": jnp.zeros(()),
                "terms": {"probe": reward}}
        return EnvState(data=state.data, obs=obs, final_obs=final_obs, reward=reward,
                        terminated=terminated.astype(jnp.float32), truncated=truncated.astype(jnp.float32),
                        t=jnp.where(done, 0, t1), episode_return=jnp.where(done, 0.0, episode_return), key=key,
                        task=probe, info=info)


class EvalData(NamedTuple):
    steps: jax.Array  # () int32 steps since the env's first reset (auto-resets included)


class EpisodesEnv:
    """An evaluation env whose episodes end at different steps, some successfully, and which records on the host
    every action it is sent. At each reset an episode draws its length L in 1..8 and a reward scale, 1 or 700 per
    step; it terminates after L steps, successfully (info['success'] = 1) when L is odd. The evaluation horizon
    (the scripts' --eval-max-steps) may cut long episodes first: those count as successes by the scripts' rule
    for unfinished episodes, return >= g1_window_env.SUCCESS_RETURN (650), i.e. when their scale is 700.
    Observations are uniform noise with ProbeEnv's shape, so a policy trained there acts here.

    `records` gets one dict per env step: env (an id drawn at the first reset and kept), k (steps since then),
    t, obs, action (as sent, before any clipping), reward, done, success, length L and scale."""

    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    episode_length = 8
    reward_terms = ("probe",)

    def __init__(self):
        self.records = []

    def _record(self, env, k, t, obs, action, reward, done, success, length, scale):
        self.records.append(dict(env=float(env), k=int(k), t=int(t), obs=obs, action=action, reward=float(reward),
                                 done=bool(done), success=bool(success), length=int(length), scale=float(scale)))

    def _episode(self, key, env_id):
        k_obs, k_len, k_scale = jax.random.split(key, 3)
        length = jax.random.randint(k_len, (), 1, 9).astype(jnp.float32)
        scale = jnp.where(jax.random.bernoulli(k_scale), 700.0, 1.0)
        return jax.random.uniform(k_obs, (OBS_SIZE,), minval=-1.0, maxval=1.0), jnp.stack([length, scale, env_id])

    def reset(self, key):
        key, k_id, k_episode = jax.random.split(key, 3)
        obs, task = self._episode(k_episode, jax.random.uniform(k_id))
        zero = jnp.zeros(())
        info = {"episode_return": zero, "episode_length": zero, "success": zero, "nonfinite": zero,
                "fell": zero, "dropped": zero, "terms": {"probe": zero}}
        return EnvState(data=EvalData(jnp.zeros((), jnp.int32)), obs=obs, final_obs=obs, reward=zero, terminated=zero,
                        truncated=zero, t=jnp.zeros((), jnp.int32), episode_return=zero, key=key, task=task, info=info)

    def step(self, state, action):
        length, scale, env_id = state.task[0], state.task[1], state.task[2]
        t1 = state.t + 1
        reward = scale
        done = t1 >= length
        success = done & (length.astype(jnp.int32) % 2 == 1)
        jax.debug.callback(self._record, env_id, state.data.steps, state.t, state.obs, action, reward, done, success,
                           length, scale)
        key, k_episode = jax.random.split(state.key)
        new_obs, new_task = self._episode(k_episode, env_id)
        next_obs = jax.random.uniform(jax.random.fold_in(k_episode, 1), (OBS_SIZE,), minval=-1.0, maxval=1.0)
        episode_return = state.episode_return + reward
        info = {"episode_return": episode_return, "episode_length": t1.astype(jnp.float32),
                "success": success.astype(jnp.float32), "nonfinite": jnp.zeros(()), "fell": jnp.zeros(()),
                "dropped": jnp.zeros(()), "terms": {"probe": reward}}
        return EnvState(data=EvalData(state.data.steps + 1), obs=jnp.where(done, new_obs, next_obs), final_obs=next_obs,
                        reward=reward, terminated=done.astype(jnp.float32), truncated=jnp.zeros(()),
                        t=jnp.where(done, 0, t1), episode_return=jnp.where(done, 0.0, episode_return), key=key,
                        task=jnp.where(done, new_task, state.task), info=info)
