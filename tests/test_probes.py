"""Probe environments (tests/probe_envs.py) trained with every script, asserting LEARNED VALUES: the toy bandit's
best action depends on neither gamma nor the next state, so a wrong bootstrap (target, termination mask,
final_obs, truncation) passes every learning test on it; these probes do not. Also the exact resume of flowrl.py,
snqf.py and sac.py on the mixed probe env (every probe at once), against an uninterrupted run.

Also each script's `evaluate` on an env that records what it is sent (probe_envs.EpisodesEnv): the
deterministic policy's actions, episodes of different lengths, successes and returns of first episodes only.

Per script, one compiled chunk (g1_window_env.batched) trains all six probes at once, one per vmapped seed,
for 8,000 env steps each (PPO 5,120); the resume test runs the same compiled chunk through the script's `run`.
(init and evaluate, which run briefly, are compiled at XLA's lowest optimisation level by tests/fast_jit.py; the
chunk is not: there the slower code, 2.5x, would cost more than the faster compile saves.) The critics are read
with the scripts' own functions (q_values, value_fn, simba.apply for V_beta*) on the trained parameters and on
observations normalised with the trained RSNorm state exactly as the scripts do (simba.rsnorm_apply, clip
obs_clip); the policies' actions are those their `evaluate` takes (a^0 = 0 through the flow, tanh(mean), mean).

SAC runs with a fixed, negligible temperature (--no-autotune --init-alpha 1e-4): its soft values then equal the
table's to within alpha |log pi| / (1 - gamma), about 1e-3; and with --target-update-rate 0.1 (its default, 0.005,
would need 20x the updates to propagate values through the targets). PPO's values are its V(s) under
--no-norm-reward (raw rewards) and --no-clip-vloss (value steps of any size).
"""

import csv
import dataclasses
import functools
import importlib
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import probe_envs as P  # noqa: E402
import simba  # noqa: E402
from fast_jit import fast_jit  # noqa: E402

GAMMA = 0.75  # values 1/(1-gamma) = 4; FINAL_OBS's 2.29 / 1.71 against 2.91 / 2.18 when bootstrapping the reset obs
OFF_POLICY = dict(num_envs=8, updates_per_step=2, batch_size=64, steps_per_chunk=50, buffer_size=4096,
                  learning_starts=256, total_timesteps=8000, hidden=32, expansion=1, critic_blocks=1, actor_blocks=1,
                  learning_rate=3e-3, gamma=GAMMA, num_eval_envs=4)
ARGS = {
    "flowrl": dict(OFF_POLICY, value_blocks=1),
    "snqf": OFF_POLICY,
    "sac": dict(OFF_POLICY, autotune=False, init_alpha=1e-4, target_update_rate=0.1),
    "ppo": dict(num_envs=16, num_steps=8, num_minibatches=4, update_epochs=4, hidden=32, expansion=1, critic_blocks=1,
                actor_blocks=1, learning_rate=3e-3, gamma=GAMMA, total_timesteps=16 * 8 * 40, norm_reward=False,
                clip_vloss=False, num_eval_envs=4),
}
SCRIPTS = list(ARGS)
N_PROBES = len(P.PROBES)
N_QUERY = 256


@functools.cache
def compiled(name):
    """The script's make_train on the mixed probe env and its batched (init, chunk, evaluate); init (seed by seed,
    as batched's) and evaluate compiled fast."""
    mod = importlib.import_module(name)
    args = mod.Args(**ARGS[name])
    env = P.ProbeEnv()
    fns = mod.make_train(args, env)
    _, chunk, evaluate = mod.batched(fns)
    init_one = fast_jit(fns.init)

    def init(keys):  # as batched's: seed by seed
        return jax.tree.map(lambda *x: jnp.stack(x), *[init_one(k) for k in keys])

    return mod, args, env, fns, (init, chunk, fast_jit(evaluate))


@functools.cache
def trained(name):
    """All six probes trained at once, probe k in seed k -> (final RunnerState with a leading probe axis, metrics)."""
    mod, args, env, fns, (init, chunk, _) = compiled(name)
    keys = jax.random.split(jax.random.PRNGKey(0), N_PROBES)
    state = init(keys)
    reset = jax.jit(jax.vmap(lambda k, p: jax.vmap(lambda kk: env.reset_probe(kk, p))(
        jax.random.split(jax.random.fold_in(k, 1), args.num_envs))))
    state = state._replace(env_state=reset(keys, jnp.arange(N_PROBES)))
    for _ in range(fns.num_chunks):
        state, (metrics, nonfinite) = chunk(state)
        assert not any(np.any(v) for v in nonfinite.values())
    return state, metrics


def probe_state(name, probe):
    state, _ = trained(name)
    return jax.tree.map(lambda x: x[probe], state)


def query_obs(probe, t):
    """N_QUERY observations of `probe` at episode step t."""
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(123), 10 * probe + t), N_QUERY)
    return jax.vmap(lambda k: P.observation(probe, t, k))(keys)


def normalized(args, state, obs):
    return simba.rsnorm_apply(state.obs_norm, obs, clip=args.obs_clip)  # as the scripts' `normalize`


def policy_action(name, mod, args, state, obs, clip=True):
    """The deterministic action each script's `evaluate` takes (PPO's: the mean, which the env clips)."""
    actor, nobs, zeros = state.learner.params["actor"], normalized(args, state, obs), jnp.zeros((obs.shape[0], 2))
    if name == "ppo":
        mean = simba.apply(actor, nobs)
        return jnp.clip(mean, -1.0, 1.0) if clip else mean
    if name == "sac":
        return mod.sample_action(actor, nobs, zeros, (args.log_std_min, args.log_std_max))[0]
    return mod.flow_action(actor, nobs, zeros, args.flow_steps)


def learned_values(name, mod, args, state, obs, action):
    """Network name -> (copies, N) values: each twin of Q (and for FlowRL of Q_beta*), V_beta*, PPO's V."""
    p, nobs = state.learner.params, normalized(args, state, obs)
    if name == "ppo":
        return {"V": mod.value_fn(p["critic"], nobs)[None]}
    out = {"Q": mod.q_values(p["critic"], nobs, action)}
    if name == "flowrl":
        out["Q_beta*"] = mod.q_values(p["qbeta"], nobs, action)
        out["V_beta*"] = simba.apply(p["vbeta"], nobs)[None, :, 0]
    return out


VISITED_STEPS = {P.TRUNCATION: (0, 1, 2), P.FINAL_OBS: (0, 1, 2), P.TWO_STEP: (0, 1)}


def check_values(values, truth, where, slack=1.0):
    """Mean error within 0.08 + 0.05 |truth| and RMS error within 0.15 + 0.05 |truth| (both times slack), |truth|
    the RMS of the true values. The deliberate bugs of the module docstring of probe_envs move the values by 0.5
    (FINAL_OBS, reset obs) to 3 (TRUNCATION, truncation as termination)."""
    scale = float(np.sqrt(np.mean(np.square(truth))))
    for net, v in values.items():
        for i, copy in enumerate(np.asarray(v)):
            err = copy - truth
            mean_tol, rms_tol = slack * (0.08 + 0.05 * scale), slack * (0.15 + 0.05 * scale)
            assert abs(err.mean()) < mean_tol and np.sqrt(np.mean(err**2)) < rms_tol, (
                f"{where}, {net}[{i}]: mean {copy.mean():.3f} (want {truth.mean():.3f}, tolerance {mean_tol:.3f}), "
                f"RMS error {np.sqrt(np.mean(err**2)):.3f} (tolerance {rms_tol:.3f})")


@pytest.mark.parametrize("probe", P.VALUE_PROBES, ids=[P.PROBES[p] for p in P.VALUE_PROBES])
@pytest.mark.parametrize("name", SCRIPTS)
def test_value_probe(name, probe):
    """Q (both twins; FlowRL also Q_beta* and V_beta*; PPO: V) at every episode step the probe visits, at the
    policy's own actions and at uniform-random ones, against the closed-form value of probe_envs's table."""
    mod, args, _, _, _ = compiled(name)
    state = probe_state(name, probe)
    for t in VISITED_STEPS.get(probe, (0,)):
        obs = query_obs(probe, t)
        random_action = jax.random.uniform(jax.random.PRNGKey(t), (N_QUERY, 2), minval=-1, maxval=1)
        for label, action in (("policy", policy_action(name, mod, args, state, obs)), ("random", random_action)):
            truth = np.asarray(P.true_values(probe, obs, action, GAMMA))
            values = learned_values(name, mod, args, state, obs, action)
            where = f"{name} {P.PROBES[probe]} t={t} ({label} actions)"
            check_values({k: v for k, v in values.items() if k in ("Q", "V")}, truth, where)
            # FlowRL's behaviour-optimal critics learn the same values (their rewards ignore the action), a link
            # further down the bootstrap chain Q_beta* <- V_beta* <- Q_beta*': twice the tolerance.
            check_values({k: v for k, v in values.items() if k not in ("Q", "V")}, truth, where, slack=2.0)


@pytest.mark.parametrize("name", SCRIPTS)
def test_action_probe(name):
    """ACTION_REWARD: the deterministic action goes to BEST_ACTION; the critic (off-policy scripts) values it at the
    reward's maximum, 1, and values the policy's actions at their rewards."""
    mod, args, _, _, _ = compiled(name)
    state = probe_state(name, P.ACTION_REWARD)
    obs = query_obs(P.ACTION_REWARD, 0)
    action = np.asarray(policy_action(name, mod, args, state, obs))
    best = np.asarray(P.BEST_ACTION)
    # (a policy that does not learn stays near 0, 0.4-0.5 away; one that minimises Q goes to the far corner)
    assert np.all(np.abs(action.mean(0) - best) < 0.15), f"{name}: mean action {action.mean(0)}, best {best}"
    worst = action[np.argmax(np.abs(action - best).max(1))]
    assert np.max(np.abs(action - best)) < 0.3, f"{name}: worst action {worst}"
    if name != "ppo":
        at_best = np.asarray(mod.q_values(state.learner.params["critic"], normalized(args, state, obs),
                                          jnp.broadcast_to(jnp.asarray(best), (N_QUERY, 2))))
        assert np.all(np.abs(at_best.mean(1) - 1.0) < 0.1), f"{name}: Q(s, best) {at_best.mean(1)}, want 1"
        check_values(learned_values(name, mod, args, state, obs, action),
                     np.asarray(P.true_values(P.ACTION_REWARD, obs, action, GAMMA)), f"{name} action_reward (policy)")


# ---------------------------------------------------------------- exact resume, through the scripts' `run`

def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def checkpoint_of(run_dir: Path) -> Path:
    (path,) = run_dir.glob("checkpoint.*")  # the file name's extension is the checkpoint code's business
    return path


def load_state(mod, fns, path):
    """(the stacked RunnerState of all seeds, whether the checkpoint held the buffer)."""
    template = jax.eval_shape(jax.vmap(fns.init), jax.vmap(jax.random.PRNGKey)(jnp.arange(N_PROBES)))
    state, _, has_buffer = mod.load_checkpoints(str(path), template)
    return state, has_buffer


UNTIMED = ("wall_time", "charts/SPS")


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac"])
def test_exact_resume(name, tmp_path, monkeypatch, capsys):
    """run to 1 chunk, then --resume to 2 == run to 2 chunks: every CSV column but wall_time and charts/SPS
    and the whole final state (parameters, Adam, targets, RSNorm, buffer, env states, keys) of all 6 seeds, bit
    for bit. EXACT ONLY WITH THE SAVED BUFFER: with --no-save-buffer the resumed run refills an empty buffer
    with learning_starts random-action steps (which count as env steps), so it continues on other data."""
    mod, args, env, fns, fast = compiled(name)
    monkeypatch.setattr(mod, "batched", lambda fns, devices=1: fast)  # run() on the compile the probes used
    monkeypatch.chdir(tmp_path)
    chunk = args.steps_per_chunk * args.num_envs
    base = dataclasses.replace(args, num_seeds=N_PROBES, eval_every=chunk, checkpoint_every=chunk)
    runs = {}
    for label, save_buffer in (("straight", True), ("split", True), ("nobuf", False)):
        first = dataclasses.replace(base, exp_name=label, save_buffer=save_buffer,
                                    total_timesteps=(2 if label == "straight" else 1) * chunk)
        assert mod.run(first, env, fns=fns) == 0
        dirs = sorted(tmp_path.glob(f"runs/{label}__*"), key=lambda d: int(d.name.split("__")[1]))
        assert len(dirs) == N_PROBES
        if label != "straight":
            capsys.readouterr()
            resumed = dataclasses.replace(first, total_timesteps=2 * chunk, resume=str(checkpoint_of(dirs[0])))
            assert mod.run(resumed, env, fns=fns) == 0
            refill = f"warm-up: uniform-random actions until global step {chunk + args.learning_starts:,}"
            assert (refill in capsys.readouterr().out) == (not save_buffer)
        runs[label] = dirs
    final, has_buffer = {}, {}
    for label, dirs in runs.items():
        final[label], has_buffer[label] = load_state(mod, fns, checkpoint_of(dirs[0]))
    assert has_buffer == {"straight": True, "split": True, "nobuf": False}
    straight = final["straight"]
    assert int(straight.step[0]) * args.num_envs == 2 * chunk

    # With the buffer: exact.
    for a, b in zip(runs["straight"], runs["split"]):
        rows_a, rows_b = read_rows(a / "metrics.csv"), read_rows(b / "metrics.csv")
        assert [int(r["global_step"]) for r in rows_a] == [chunk, 2 * chunk]
        assert [{k: v for k, v in r.items() if k not in UNTIMED} for r in rows_a] == \
            [{k: v for k, v in r.items() if k not in UNTIMED} for r in rows_b]
        assert rows_a[-1]["eval/episodic_return"] != "" and rows_a[-1]["losses/qf_loss"] != ""
    for x, y in zip(jax.tree.leaves(straight), jax.tree.leaves(final["split"]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    # Without it (refilled above): the same env steps, the first chunk equal, then other data and parameters.
    nobuf = final["nobuf"]
    assert int(nobuf.step[0]) == int(straight.step[0])
    rows_a, rows_n = read_rows(runs["straight"][0] / "metrics.csv"), read_rows(runs["nobuf"][0] / "metrics.csv")
    assert [r["global_step"] for r in rows_a] == [r["global_step"] for r in rows_n]
    assert rows_a[0] == {**rows_n[0], **{k: rows_a[0][k] for k in UNTIMED}}
    assert rows_a[1]["losses/qf_loss"] != rows_n[1]["losses/qf_loss"]
    assert not np.array_equal(np.asarray(jax.tree.leaves(nobuf.learner.params)[0]),
                              np.asarray(jax.tree.leaves(straight.learner.params)[0]))


# ---------------------------------------------------------------- evaluation, recorded

EVAL_HORIZON = 6


@pytest.mark.parametrize("name", SCRIPTS)
def test_evaluate_sends_the_deterministic_policy_and_counts_first_episodes(name):
    """The script's own `evaluate` (with a policy trained on ACTION_REWARD, so actions are far from 0) on 16
    EpisodesEnv envs, horizon 6: every action it sends is the deterministic policy's action at the observation
    sent with it; the episodes end at different steps; eval/episodic_return, _length and _success_rate are those
    of each env's FIRST episode (later ones are stepped, not counted), cut at the horizon, a cut episode counting
    as a success when its return reaches 650; the loop stops when the longest first episode (or the horizon)
    ends."""
    mod, args, env, _, _ = compiled(name)
    eval_env = P.EpisodesEnv()
    fns = mod.make_train(dataclasses.replace(args, num_eval_envs=16, eval_max_steps=EVAL_HORIZON), env, eval_env)
    state = probe_state(name, P.ACTION_REWARD)
    metrics = jax.device_get(fast_jit(fns.evaluate)(state, jax.random.PRNGKey(5)))
    jax.effects_barrier()
    records = eval_env.records
    obs, sent = np.stack([r["obs"] for r in records]), np.stack([r["action"] for r in records])
    want = np.asarray(policy_action(name, mod, args, state, jnp.asarray(obs), clip=False))
    np.testing.assert_allclose(sent, want, rtol=1e-5, atol=1e-6)
    assert np.abs(want - np.asarray(P.BEST_ACTION)).max() < 0.5 and np.abs(want).min() > 0.05

    envs = {}
    for r in records:
        envs.setdefault(r["env"], []).append(r)
    assert len(envs) == 16
    first = []  # (return, length, success, ended) of each env's first episode within the horizon
    for rs in envs.values():
        rs.sort(key=lambda r: r["k"])
        assert [r["k"] for r in rs] == list(range(len(rs)))
        ret, ended, success = 0.0, False, False
        for r in rs[:EVAL_HORIZON]:
            ret += r["reward"]
            if r["done"]:
                ended, success = True, r["success"]
                break
        length = min(rs[0]["length"], EVAL_HORIZON)
        first.append((ret, length, success if ended else ret >= 650, ended))
    ret, length, success, ended = (np.array(x) for x in zip(*first))
    # The test's own premises: lengths differ, successes and failures among ended and among cut episodes.
    assert len(set(length[ended])) >= 3 and ended.sum() >= 4 and (~ended).sum() >= 2
    assert success[ended].any() and not success[ended].all() and success[~ended].any() and not success[~ended].all()
    np.testing.assert_allclose(metrics["eval/episodic_return"], ret.mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["eval/episodic_length"], length.mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["eval/success_rate"], success.mean(), rtol=1e-6)
    steps = {len(rs) for rs in envs.values()}
    assert steps == {EVAL_HORIZON if (~ended).any() else length.max()}
