"""RSNorm replayed over a training chunk of flowrl.py, snqf.py or sac.py (issue 42), as tests/test_ppo.py's rollout test
replays PPO's. The three scripts share make_train's collect and chunk, so one replay checks each, on the chunk its
own test file has compiled (tests/test_flowrl.py, test_snqf.py, test_sac.py).

What collect does at every step of a chunk: it merges the batch of raw observations the envs hold into RSNorm
(simba.rsnorm_update_finite: a batch holding a non-finite value is left out whole), takes the policy's actions on
that batch normalised with the statistics just updated, and writes the raw observations to the buffer, whose
buffer_add drops a row holding a non-finite value. The replay rebuilds each step's batch from the buffer rows the
chunk wrote (in order from the old ptr: the first step's finite rows, then num_envs rows a step), checks that they
are the envs' observations (the first step's are those the chunk started from; each later row is the previous
row's final_obs unless that env's episode ended), folds simba.rsnorm_update over them, and recomputes the first
step's actions from the chunk's key (the later steps act with parameters the chunk's updates moved)."""

import jax
import jax.numpy as jnp
import numpy as np

import simba

OFFSET, SCALE = 100.0, 50.0  # the first step's observations OFFSET + SCALE s: far from a fresh RSNorm's (0, 1)
TOL = dict(rtol=1e-5, atol=1e-5)


def seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def with_seed_axis(chunk):
    """A one-seed chunk (state -> (state, out)) on states with a leading seed axis of 1."""
    return lambda state: jax.tree.map(lambda x: x[None], chunk(seed(state, 0)))


def first_step_actions(mod, args, actor, obs, stats, key, action_size: int):
    """What collect takes at a chunk's first step from the observations `obs`: the policy on them normalised with
    `stats`, its noise drawn from the chunk's key as the chunk draws it (iteration: split, collect: split, noise)."""
    k_noise = jax.random.split(jax.random.split(key)[1])[1]
    x, shape = simba.rsnorm_apply(stats, jnp.asarray(obs), clip=args.obs_clip), (obs.shape[0], action_size)
    if mod.__name__ == "sac":
        noise = jax.random.normal(k_noise, shape)
        return np.asarray(mod.sample_action(actor, x, noise, (args.log_std_min, args.log_std_max),
                                            clip=args.log_std_clip)[0])
    return np.asarray(mod.flow_action(actor, x, mod.flow_noise(k_noise, shape), args.flow_steps))


def replay_seed(mod, args, env, before, after, i):
    """Seed i of a chunk from `before` to `after`: the buffer rows it wrote are the envs' observations, RSNorm's
    statistics are simba.rsnorm_update folded over them step by step (a step whose batch holds a non-finite value
    left out), and the first step's actions were computed with the statistics that step's batch gave. Returns
    (the first step's observations, the statistics before the chunk, after its first step, after it; the actions
    with given statistics) for the caller's checks."""
    b, a, n, steps = seed(before, i), seed(after, i), args.num_envs, args.steps_per_chunk
    assert int(b.step) >= int(b.warmup_until), "the chunk must act with the policy, after the warm-up"
    capacity = b.buffer.reward.shape[0] - 1
    start = np.asarray(b.env_state.obs)  # (num_envs, obs_size): what the chunk's first step sees
    finite = np.all(np.isfinite(start), -1)
    first = int(finite.sum())  # the first step's rows in the buffer; the later steps' are all finite here
    written = first + (steps - 1) * n
    assert int(a.buffer.ptr) == (int(b.buffer.ptr) + written) % capacity
    rows = (int(b.buffer.ptr) + np.arange(written)) % capacity
    obs, next_obs = (np.asarray(x)[rows] for x in (a.buffer.obs, a.buffer.next_obs))
    np.testing.assert_array_equal(obs[:first], start[finite])  # raw observations, in env order
    later, later_next = (x[first:].reshape(steps - 1, n, -1) for x in (obs, next_obs))
    # Step k >= 1's rows are the envs' observations: env j's is step k - 1's final_obs unless its episode ended
    # there (truncated at episode_length; an env that acted on a non-finite observation terminated at step 0).
    t0 = np.where(finite, np.asarray(b.env_state.t), env.episode_length - 1)
    continues = (t0 + np.arange(2, steps)[:, None]) % env.episode_length != 0  # after steps 1 .. steps - 2
    np.testing.assert_array_equal(np.all(later_next[:-1] == later[1:], -1), continues)

    norm = initial = seed(before.obs_norm, i)
    replayed = []
    for batch in [start, *later]:  # collect's order: one rsnorm_update per step, its whole batch
        norm = simba.rsnorm_update(norm, batch) if np.all(np.isfinite(batch)) else norm
        replayed.append(norm)
    for got, want in zip(a.obs_norm, norm, strict=True):
        np.testing.assert_allclose(got, want, **TOL)

    def act(stats):
        return first_step_actions(mod, args, b.learner.params["actor"], start, stats, b.key, env.action_size)[finite]
    np.testing.assert_allclose(np.asarray(a.buffer.action)[rows[:first]], act(replayed[0]), **TOL)
    return start, (initial, replayed[0], norm), act


def check_chunk(mod, args, env, chunk, state, nan_seeds=()):
    """One chunk of `chunk` (leading seed axis; args and env those of its make_train) from `state`, a state after the
    warm-up, with a fresh RSNorm and the first observations OFFSET + SCALE s, checked seed by seed with replay_seed.
    In the other seeds the first step's statistics are far from the fresh ones and from the chunk's last (the toy's
    later observations are U(-1, 1)): actions from either would be others. In `nan_seeds` env 0's first observation
    is NaN: the first step's batch is left out of RSNorm whole, so the other envs act on the fresh statistics, the
    buffer drops env 0's row and the later steps count. Returns (the state before, the state after, the chunk's
    (metrics, nonfinite))."""
    n, steps, seeds = args.num_envs, args.steps_per_chunk, state.step.shape[0]
    fresh = jax.tree.map(lambda x: jnp.stack([x] * seeds), simba.rsnorm_init(state.obs_norm.mean.shape[-1]))
    obs = OFFSET + SCALE * state.env_state.obs
    obs = obs.at[np.asarray(nan_seeds, int), 0].set(jnp.nan)
    before = state._replace(obs_norm=fresh, env_state=state.env_state._replace(obs=obs))
    after, out = chunk(before)
    assert not any(np.any(v) for v in out[1].values())
    np.testing.assert_array_equal(out[0]["charts/nonfinite_transitions"], np.isin(np.arange(seeds), nan_seeds))
    for i in range(seeds):
        _, (initial, first, last), act = replay_seed(mod, args, env, before, after, i)
        if i in nan_seeds:
            assert float(first.count) == float(initial.count)  # the first step's batch left out
            np.testing.assert_allclose(float(last.count), float(initial.count) + (steps - 1) * n, rtol=1e-6)
            continue
        np.testing.assert_allclose(float(last.count), float(initial.count) + steps * n, rtol=1e-6)
        assert 0.5 * OFFSET < float(first.mean[0]) < 1.5 * OFFSET and float(first.var[0]) > 10
        assert float(last.mean[0]) < 0.6 * float(first.mean[0])  # the later observations are U(-1, 1)
        for stale in (initial, last):  # actions from other statistics differ
            assert np.max(np.abs(act(stale) - act(first))) > 0.05
    return before, after, out
