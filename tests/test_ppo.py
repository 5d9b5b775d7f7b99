"""Tests for ppo.py: GAE against a direct sum and hand-computed truncation/termination cases, the
Gaussian log-density and the losses against numpy transcriptions, argument checks, learning on the
toy bandit (two vmapped seeds through `train`), --target-kl's early stop, the Python loop on the toy env (CleanRL
metrics, checkpoints, an exact resume), the non-finite guard (the chunk undone, the quantities named, the run
stopped), a rollout and its update replayed in numpy from what the env saw, and a smoke run of the real script on the
G1 env (a resume reusing the compiled programs)."""

import csv
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import ppo  # noqa: E402
import simba  # noqa: E402
from event_files import assert_events_match_csv, event_files  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from g1_inprocess import cli_args, g1_envs_and_fns  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

CKPT = "checkpoint.safetensors"


def f64(x):
    return np.asarray(x, np.float64)


def _equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- GAE

def gae_direct(r, v, next_v, term, done, gamma, lam):
    """A_t = sum_k (gamma lam)^k delta_{t+k} over the rest of t's episode inside the rollout (plain loops)."""
    r, v, next_v, term, done = map(f64, (r, v, next_v, term, done))
    T = r.shape[0]
    delta = r + gamma * (1.0 - term) * next_v - v
    adv = np.zeros_like(v)
    for t in range(T):
        for j in np.ndindex(*v.shape[1:]):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                total += weight * delta[(k, *j)]
                if done[(k, *j)]:
                    break
                weight *= gamma * lam
            adv[(t, *j)] = total
    return adv, adv + v


def test_gae_matches_a_direct_sum_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, N = 17, 6
    r, v, next_v = (rng.standard_normal((T, N)).astype(np.float32) for _ in range(3))
    terminated = (rng.uniform(size=(T, N)) < 0.15).astype(np.float32)
    truncated = ((rng.uniform(size=(T, N)) < 0.2) & (terminated == 0)).astype(np.float32)
    done = np.maximum(terminated, truncated)
    assert terminated.sum() > 3 and truncated.sum() > 3
    for gamma, lam in [(0.99, 0.95), (0.9, 0.0), (0.8, 1.0)]:
        adv, ret = jax.jit(ppo.gae, static_argnums=(5, 6))(r, v, next_v, terminated, done, gamma, lam)
        want_adv, want_ret = gae_direct(r, v, next_v, terminated, done, gamma, lam)
        np.testing.assert_allclose(f64(adv), want_adv, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(f64(ret), want_ret, rtol=1e-5, atol=1e-5)


# One env, 4 steps, gamma 0.9, lambda 0.5: step 1 is truncated (V(final_obs) = 5 differs from the next
# episode's first value 30), step 3 terminates (its V(final_obs) = 50 must not enter).
HAND = dict(r=[1.0, 2.0, 3.0, 4.0], v=[10.0, 20.0, 30.0, 40.0], next_v=[20.0, 5.0, 40.0, 50.0],
            term=[0.0, 0.0, 0.0, 1.0], done=[0.0, 1.0, 0.0, 1.0])
#   delta_3 = 4 - 40                = -36       A_3 = -36
#   delta_2 = 3 + 0.9 * 40 - 30     =   9       A_2 = 9 + 0.45 * (-36)    = -7.2
#   delta_1 = 2 + 0.9 * 5 - 20      = -13.5     A_1 = -13.5               (the truncation cuts the trace)
#   delta_0 = 1 + 0.9 * 20 - 10     =   9       A_0 = 9 + 0.45 * (-13.5)  = 2.925
HAND_ADV = [2.925, -13.5, -7.2, -36.0]


def _hand_gae(**changes):
    x = {k: jnp.asarray(v, jnp.float32)[:, None] for k, v in {**HAND, **changes}.items()}
    adv, ret = ppo.gae(x["r"], x["v"], x["next_v"], x["term"], x["done"], 0.9, 0.5)
    return f64(adv[:, 0]), f64(ret[:, 0])


def test_gae_hand_computed_example():
    adv, ret = _hand_gae()
    np.testing.assert_allclose(adv, HAND_ADV, rtol=1e-6)
    np.testing.assert_allclose(ret, np.add(HAND_ADV, HAND["v"]), rtol=1e-6)


def test_gae_bootstraps_v_final_obs_at_a_truncation():
    adv, _ = _hand_gae(next_v=[20.0, 5.0 + 10.0, 40.0, 50.0])  # V(final_obs) of the truncated step + 10
    np.testing.assert_allclose(adv - HAND_ADV, [0.45 * 9.0, 9.0, 0.0, 0.0], rtol=1e-5, atol=1e-5)
    # ... and not the next episode's first value: V(s_2) moves A_2 only.
    adv, _ = _hand_gae(v=[10.0, 20.0, 30.0 + 10.0, 40.0])
    np.testing.assert_allclose(adv - HAND_ADV, [0.0, 0.0, -10.0, 0.0], atol=1e-5)
    # A truncation is not a termination: treating step 1 as terminated drops the 0.9 * 5 bootstrap.
    adv, _ = _hand_gae(term=[0.0, 1.0, 0.0, 1.0])
    np.testing.assert_allclose(adv - HAND_ADV, [-0.45 * 4.5, -4.5, 0.0, 0.0], rtol=1e-5, atol=1e-5)


def test_gae_ignores_v_final_obs_at_a_termination():
    for next_v3 in (-1e3, 0.0, 1e3):
        adv, ret = _hand_gae(next_v=[20.0, 5.0, 40.0, next_v3])
        np.testing.assert_allclose(adv, HAND_ADV, rtol=1e-6)
        np.testing.assert_allclose(ret[3], 4.0, rtol=1e-6)  # the return of a last step is its reward
    # Not done at the rollout's end: V(final_obs) = V(s_T) is the bootstrap.
    adv, _ = _hand_gae(term=[0.0, 0.0, 0.0, 0.0], done=[0.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(adv[3], 4.0 + 0.9 * 50.0 - 40.0, rtol=1e-6)


# ---------------------------------------------------------------- distribution and losses vs numpy

def test_gaussian_log_prob_and_entropy_match_numpy():
    from scipy.stats import norm

    rng = np.random.default_rng(1)
    mean, action = rng.standard_normal((2, 9, 4)).astype(np.float32)
    log_std = rng.uniform(-2, 1, 4).astype(np.float32)
    want = norm.logpdf(f64(action), f64(mean), np.exp(f64(log_std))).sum(-1)
    np.testing.assert_allclose(f64(ppo.gaussian_log_prob(mean, log_std, action)), want, rtol=1e-5, atol=1e-5)
    want_h = norm.entropy(0.0, np.exp(f64(log_std))).sum()
    np.testing.assert_allclose(float(ppo.gaussian_entropy(log_std)), want_h, rtol=1e-6)


def np_policy_loss(log_prob, old_log_prob, adv, clip):
    """CleanRL's ppo_continuous_action.py, in numpy."""
    log_ratio = f64(log_prob) - f64(old_log_prob)
    ratio = np.exp(log_ratio)
    pg1, pg2 = -f64(adv) * ratio, -f64(adv) * np.clip(ratio, 1 - clip, 1 + clip)
    return np.maximum(pg1, pg2).mean(), ((ratio - 1) - log_ratio).mean(), (np.abs(ratio - 1) > clip).mean()


def _loss_data(seed=2, n=257):
    rng = np.random.default_rng(seed)
    old = rng.standard_normal(n).astype(np.float32)
    new = (old + rng.normal(0, 0.3, n)).astype(np.float32)  # ratios from ~0.4 to ~2.5: both clips bind
    adv = rng.standard_normal(n).astype(np.float32)
    return new, old, adv


def test_policy_loss_matches_numpy_and_clips_the_gradient():
    new, old, adv = _loss_data()
    for clip in (0.1, 0.5, 0.2):
        got = ppo.policy_loss(new, old, adv, clip)
        want = np_policy_loss(new, old, adv, clip)
        np.testing.assert_allclose([float(g) for g in got], want, rtol=1e-5, atol=1e-7)
    assert 0.2 < want[2] < 0.8  # clipfrac at eps = 0.2: the test exercises clipped and unclipped samples
    # d loss / d log_prob = -A rho / n where the unclipped term is the max, 0 where the clip binds.
    clip = 0.2
    grad = f64(jax.grad(lambda lp: ppo.policy_loss(lp, old, adv, clip)[0])(new))
    ratio = np.exp(f64(new) - f64(old))
    active = ~(((adv > 0) & (ratio > 1 + clip)) | ((adv < 0) & (ratio < 1 - clip)))
    np.testing.assert_allclose(grad, np.where(active, -f64(adv) * ratio / len(adv), 0.0), rtol=1e-5, atol=1e-8)
    assert (~active).sum() > 10


@pytest.mark.parametrize("clip", [False, True])
def test_value_loss_matches_numpy(clip):
    rng = np.random.default_rng(3)
    n, eps = 301, 0.2
    old = rng.standard_normal(n).astype(np.float32)
    values = (old + rng.normal(0, 0.5, n)).astype(np.float32)
    returns = (old + rng.normal(0, 1.0, n)).astype(np.float32)
    unclipped = (f64(values) - f64(returns)) ** 2
    if clip:
        clipped = f64(old) + np.clip(f64(values) - f64(old), -eps, eps)
        want = 0.5 * np.maximum(unclipped, (clipped - f64(returns)) ** 2).mean()
        assert want > 0.5 * unclipped.mean() * 1.05  # the clip binds on part of the batch
    else:
        want = 0.5 * unclipped.mean()
    np.testing.assert_allclose(float(ppo.value_loss(values, old, returns, eps, clip)), want, rtol=1e-5)


def test_ppo_loss_at_the_rollout_policy():
    """At the parameters that collected the data: rho = 1, so approx_kl = clipfrac = 0 and L_pi = -mean(A_norm) = 0;
    L_V is 0.5 mean (V - R)^2 and the total is L_pi - ent_coef H + vf_coef L_V."""
    args = ppo.Args(hidden=16, expansion=2, actor_blocks=1, critic_blocks=1, ent_coef=0.01, init_log_std=-0.5)
    params = jax.jit(lambda k: ppo.init_params(k, args, 5, 3))(jax.random.PRNGKey(0))
    rng = np.random.default_rng(4)
    obs = rng.standard_normal((64, 5)).astype(np.float32)
    mean = simba.apply(params["actor"], obs)
    action = mean + 0.6 * rng.standard_normal((64, 3)).astype(np.float32)
    value = ppo.value_fn(params["critic"], obs)
    adv = rng.standard_normal(64).astype(np.float32) * 3 + 1
    batch = ppo.Batch(obs, action, ppo.gaussian_log_prob(mean, params["log_std"], action), value, adv,
                      adv + value + 0.1)
    loss, m = ppo.ppo_loss(params, batch, args)
    assert abs(float(m["losses/approx_kl"])) < 1e-7 and float(m["losses/clipfrac"]) == 0.0
    assert abs(float(m["losses/policy_loss"])) < 1e-6
    want_v = 0.5 * np.mean((f64(adv) + 0.1) ** 2)
    np.testing.assert_allclose(float(m["losses/value_loss"]), want_v, rtol=1e-5)
    np.testing.assert_allclose(float(m["losses/entropy"]), 3 * (-0.5 + 0.5 * np.log(2 * np.pi * np.e)), rtol=1e-6)
    np.testing.assert_allclose(float(loss), float(m["losses/policy_loss"]) - 0.01 * float(m["losses/entropy"])
                               + 0.5 * want_v, rtol=1e-5)
    # The actor's head starts small (mean ~ 0) and log_std at init_log_std.
    assert float(jnp.max(jnp.abs(mean))) < 0.1 and np.all(f64(params["log_std"]) == -0.5)


# ---------------------------------------------------------------- argument checks

@pytest.mark.parametrize("kwargs, flag", [
    (dict(num_envs=3, num_steps=5, num_minibatches=4), "--num-minibatches"),
    (dict(num_envs=4, num_steps=1, num_minibatches=4), "--norm-adv"),
    (dict(num_envs=0), "--num-envs"),
    (dict(num_steps=-1), "--num-steps"),
    (dict(update_epochs=0), "--update-epochs"),
    (dict(gamma=1.5), "--gamma"),
    (dict(gae_lambda=-0.1), "--gae-lambda"),
    (dict(clip_coef=0.0), "--clip-coef"),
    (dict(ent_coef=-0.01), "--ent-coef"),
    (dict(vf_coef=0.0), "--vf-coef"),
    (dict(max_grad_norm=float("inf")), "--max-grad-norm"),
    (dict(learning_rate=float("nan")), "--learning-rate"),
    (dict(network="mlp"), "--network"),
    (dict(eval_max_steps=-1), "--eval-max-steps"),
    (dict(init_log_std=float("nan")), "--init-log-std"),
])
def test_validate_args_names_the_field(kwargs, flag):
    with pytest.raises(ValueError, match=flag):
        ppo.validate_args(ppo.Args(**kwargs))


def test_validate_args_accepts_defaults_and_names_both_sizes():
    ppo.validate_args(ppo.Args())
    with pytest.raises(ValueError, match=r"^--network must be one of \('simba', 'plain'\), got 'mlp'$"):
        ppo.validate_args(ppo.Args(network="mlp"))
    with pytest.raises(ValueError, match=r"^--num-steps must be a positive integer, got 0$"):
        ppo.validate_args(ppo.Args(num_steps=0))
    with pytest.raises(ValueError, match=r"--norm-adv needs minibatches of >= 2 transitions; --num-minibatches 4 "
                                         r"leaves 1$"):
        ppo.validate_args(ppo.Args(num_envs=4, num_steps=1, num_minibatches=4))
    ppo.validate_args(ppo.Args(num_envs=4, num_steps=1, num_minibatches=4, norm_adv=False))
    with pytest.raises(ValueError, match=r"--num-envs \* --num-steps \(3 \* 5 = 15\)"):
        ppo.validate_args(ppo.Args(num_envs=3, num_steps=5, num_minibatches=4))


def test_script_rejects_bad_arguments_before_building_the_env():
    r = subprocess.run([sys.executable, str(ROOT / "ppo.py"), "--num-minibatches", "7"], capture_output=True,
                       text=True, timeout=120, env=cpu_env())
    assert r.returncode != 0 and "--num-minibatches" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------- the toy bandit

TOY = dict(num_seeds=2, num_envs=64, num_steps=8, num_minibatches=4, update_epochs=4, hidden=32,
           learning_rate=3e-3, gamma=0.5, total_timesteps=64 * 8 * 100, num_eval_envs=8, eval_every=64 * 8 * 40,
           checkpoint_every=64 * 8 * 50)


@pytest.fixture(scope="module")
def toy():
    env = ToyBandit()
    args = ppo.Args(**TOY)
    return dict(env=env, args=args, fns=ppo.make_train(args, env))


def _mse(params, obs_norm, n=2000):
    obs = jax.random.uniform(jax.random.PRNGKey(5), (n, 3), minval=-1, maxval=1)
    mean = simba.apply(params["actor"], simba.rsnorm_apply(obs_norm, obs))
    return float(jnp.mean(jnp.sum(jnp.square(mean - ToyBandit.optimal_action(obs)), -1)))


def test_toy_bandit_learns_the_optimal_action_with_vmapped_train(toy):
    """jax.vmap(train) over two seeds, 100 iterations of 512 steps: mu(s) -> 0.5 s[:2]."""
    t0 = time.time()
    state, metrics, nonfinite = jax.jit(jax.vmap(toy["fns"].train))(jax.random.split(jax.random.PRNGKey(0), 2))
    jax.block_until_ready(metrics)
    assert time.time() - t0 < 120  # compile included; about 30 s on an idle 2-core CPU
    assert toy["fns"].num_chunks == 100 and toy["fns"].warmup_steps == 0
    assert metrics["charts/episodic_return"].shape == (2, 100) and metrics["eval/episodic_return"].shape == (2,)
    assert nonfinite["losses/policy_loss"].shape == (2, 100) and not any(np.any(v) for v in nonfinite.values())
    init_state = jax.vmap(toy["fns"].init)(jax.random.split(jax.random.PRNGKey(0), 2))
    for i in range(2):
        seed = lambda tree: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        # The mean action starts near 0: MSE ~ E||0.5 s[:2]||^2 = 1/6.
        assert _mse(seed(init_state.learner.params), seed(init_state.obs_norm)) > 0.12
        mse = _mse(seed(state.learner.params), seed(state.obs_norm))
        assert mse < 0.02, f"seed {i}: mean-action MSE {mse:.4f}"
        assert float(metrics["eval/episodic_return"][i]) > 9.8  # 10 steps, reward <= 1; mu = 0 gives 9.17
    assert float(metrics["losses/approx_kl"][0, -1]) < 0.1 and float(metrics["charts/action_std"][0, -1]) < 0.5


def test_target_kl_stops_the_epochs_as_cleanrl(toy):
    """--target-kl: after an epoch whose last minibatch has approx_kl > target_kl the iteration's remaining epochs are
    skipped. A tiny target leaves exactly the learner of --update-epochs 1 (the first epoch's updates, then none),
    and logs one epoch; a huge one the learner of no early stop, with all four epochs logged."""
    small = dict(TOY, num_seeds=1, total_timesteps=64 * 8)

    def one_chunk(fns):
        state, (metrics, nonfinite) = jax.jit(fns.chunk)(fns.init(jax.random.PRNGKey(3)))
        assert not any(bool(v) for v in nonfinite.values())
        return jax.device_get(state.learner), jax.device_get(metrics)

    def close(a, b):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)

    env = toy["env"]
    stopped, m_stopped = one_chunk(ppo.make_train(ppo.Args(**small, target_kl=1e-12), env))
    one_epoch, m_one = one_chunk(ppo.make_train(ppo.Args(**{**small, "update_epochs": 1}), env))
    never, m_never = one_chunk(ppo.make_train(ppo.Args(**small, target_kl=1e9), env))
    full, m_full = one_chunk(toy["fns"])
    close(stopped, one_epoch)
    close(never, full)
    assert float(m_stopped["charts/update_epochs"]) == 1.0 and float(m_never["charts/update_epochs"]) == 4.0
    assert float(m_full["charts/update_epochs"]) == 4.0 and float(m_one["charts/update_epochs"]) == 1.0
    assert float(m_stopped["losses/approx_kl"]) > 1e-12  # the first epoch did move the policy
    # the early stop changes the result: four epochs move the learner further than one
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(full.params), jax.tree.leaves(stopped.params)))
    with pytest.raises(ValueError, match="--target-kl"):
        ppo.validate_args(ppo.Args(target_kl=0.0))
    with pytest.raises(ValueError, match="--target-kl"):
        ppo.validate_args(ppo.Args(target_kl=float("nan")))


def test_toy_run_logs_checkpoints_and_resumes_exactly(toy, tmp_path, monkeypatch):
    """ppo.run on the toy env: CleanRL metric names, eval/checkpoint cadence, and a resume from the checkpoint at
    50 iterations that reproduces an uninterrupted 60-iteration run bit for bit (both seeds); the TensorBoard
    event files of the resumed runs hold exactly their metrics.csv, and --no-tensorboard writes none."""
    monkeypatch.chdir(tmp_path)
    env, fns, it = toy["env"], toy["fns"], 64 * 8
    straight = ppo.Args(**{**TOY, "exp_name": "straight", "total_timesteps": 60 * it, "tensorboard": False})
    assert ppo.run(straight, env, fns=fns) == 0
    first = ppo.Args(**{**TOY, "exp_name": "split", "total_timesteps": 50 * it})
    assert ppo.run(first, env, fns=fns) == 0
    names = sorted(os.listdir("runs"))
    split = [n for n in names if n.startswith("split__")]
    assert len(names) == 4 and len(split) == 2
    rows = _read_csv(tmp_path / "runs" / split[0] / "metrics.csv")
    assert [int(r["global_step"]) for r in rows] == [i * it for i in range(1, 51)]
    for key in ["charts/episodic_return", "charts/episodic_length", "charts/SPS", "losses/value_loss",
                "losses/policy_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance", "eval/episodic_return", "eval/episodic_length", "eval/success_rate",
                "reward_terms/distance", "charts/nonfinite_env_steps", "charts/update_epochs"]:
        assert key in rows[0], key
    assert rows[0]["charts/SPS"] == "" and float(rows[-1]["charts/SPS"]) > 0
    assert [int(r["global_step"]) for r in rows if r["eval/episodic_return"]] == [40 * it, 50 * it]
    assert all(math.isfinite(float(rows[-1][k])) for k in ("losses/value_loss", "losses/policy_loss"))
    assert all(float(r["charts/update_epochs"]) == 4.0 and float(r["charts/nonfinite_env_steps"]) == 0 for r in rows)
    ckpt = tmp_path / "runs" / split[0] / CKPT
    assert ppo.read_checkpoint(str(ckpt))["global_step"] == 50 * it

    resumed = ppo.Args(**{**TOY, "exp_name": "split", "total_timesteps": 60 * it, "resume": str(ckpt)})
    assert ppo.run(resumed, env, fns=fns) == 0
    rows = _read_csv(tmp_path / "runs" / split[0] / "metrics.csv")
    assert [int(r["global_step"]) for r in rows] == [i * it for i in range(1, 61)]
    template = jax.eval_shape(jax.vmap(fns.init), jax.vmap(jax.random.PRNGKey)(jnp.arange(1, 3)))
    straight_dir = [n for n in names if n.startswith("straight__")][0]
    a = ppo.load_checkpoints(str(tmp_path / "runs" / straight_dir / CKPT), template)[0]
    b = ppo.load_checkpoints(str(ckpt), template)[0]
    _equal(a, b)
    for name in split:
        n = assert_events_match_csv(tmp_path / "runs" / name, ["charts/episodic_return", "losses/value_loss",
                                                              "losses/approx_kl", "eval/episodic_return"])
        assert n > 10 * 60
    assert [event_files(tmp_path / "runs" / name) for name in names if name.startswith("straight__")] == [[], []]
    # Resuming with a changed algorithmic argument is refused, naming it.
    with pytest.raises(ValueError, match="--clip-coef"):
        ppo.run(ppo.Args(**{**TOY, "clip_coef": 0.3, "resume": str(ckpt)}), env, fns=fns)


UPDATE_METRICS = {"losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                  "losses/loss", "losses/grad_norm"}


def test_nonfinite_update_is_undone_and_stops_the_run(toy, tmp_path, monkeypatch, capsys):
    """Seed 0 gets a NaN observation statistic, so its actions, values and losses are NaN: that seed's chunk is undone
    (its parameters and Adam state are those it started with) and the chunk names the quantities; seed 1 trains on
    and names nothing. ppo.run, resumed from a (finite) state whose seed-0 losses are NaN, stops after the chunk with
    exit code 1, names the quantities, the chunk's step and the seed, and writes no checkpoint."""
    monkeypatch.chdir(tmp_path)
    env, fns, args, it = toy["env"], toy["fns"], toy["args"], 64 * 8
    init, chunk, _ = ppo.batched(fns)
    clean = init(jax.vmap(jax.random.PRNGKey)(jnp.arange(1, 3)))
    state = clean._replace(obs_norm=clean.obs_norm._replace(mean=clean.obs_norm.mean.at[0, 1].set(jnp.nan)))
    new, (metrics, nonfinite) = chunk(state)
    assert set(nonfinite) == UPDATE_METRICS | {"params/actor", "params/log_std", "params/critic"}
    named = {k for k, v in nonfinite.items() if v[0]}
    assert {"losses/policy_loss", "losses/value_loss", "losses/loss"} <= named, named
    assert not any(bool(v[1]) for v in nonfinite.values())
    # every action of seed 0 is NaN, which the env flags (and ends the episode on); seed 1's are finite
    assert [float(x) for x in metrics["charts/nonfinite_env_steps"]] == [it, 0]
    assert np.isnan(metrics["losses/policy_loss"][0]) and np.isfinite(metrics["losses/policy_loss"][1])
    seed = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    _equal(seed(new.learner, 0), seed(state.learner, 0))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(new.learner.params))
    assert not np.array_equal(*(np.asarray(s.learner.params["log_std"][1]) for s in (new, state)))  # seed 1 trained
    assert [int(s) for s in new.step] == [8, 8]  # the envs kept stepping

    # A checkpoint holding a NaN is refused at load; this one is finite, but seed 0's log_std of -100 makes
    # exp(-log_std) overflow, so its log-probabilities and policy loss are NaN.
    log_std = clean.learner.params["log_std"].at[0].set(-100.0)
    finite = clean._replace(learner=clean.learner._replace(params={**clean.learner.params, "log_std": log_std}))
    names = ["poisoned__1__0", "poisoned__2__0"]
    paths = [tmp_path / "runs" / name / CKPT for name in names]
    for path in paths:
        path.parent.mkdir(parents=True)
    ppo.save_checkpoints([str(p) for p in paths], args, finite, names, 0)
    saved = [p.read_bytes() for p in paths]
    assert ppo.run(ppo.Args(**{**TOY, "resume": str(paths[0])}), env, fns=fns) == 1
    err = capsys.readouterr().err
    assert "non-finite" in err and "losses/policy_loss" in err and f"chunk ending at global step {it:,} (seed 1)" in err
    assert "(seed 2)" not in err and err.strip().endswith(f"Last good checkpoint: {paths[0]}")
    assert len(_read_csv(paths[0].parent / "metrics.csv")) == 1
    assert [p.read_bytes() for p in paths] == saved  # both seeds' checkpoints kept as they were


class Recording(ToyBandit):
    """ToyBandit whose state keeps, per env, what each of its first `steps` steps saw: the observation acted on, the
    action as given (before the env clips it), and the step's reward, flags and final_obs."""

    def __init__(self, steps, **kwargs):
        super().__init__(**kwargs)
        self.steps = steps

    def reset(self, key):
        state = super().reset(key)
        shapes = dict(obs=(3,), action=(2,), final_obs=(3,), reward=(), terminated=(), truncated=())
        log = {k: jnp.zeros((self.steps, *shape)) for k, shape in shapes.items()}
        return state._replace(data=(state.data, log, jnp.zeros((), jnp.int32)))

    def step(self, state, action):
        data, log, n = state.data
        new = super().step(state._replace(data=data), action)
        seen = dict(obs=state.obs, action=action, final_obs=new.final_obs, reward=new.reward,
                    terminated=new.terminated, truncated=new.truncated)
        return new._replace(data=(new.data, {k: log[k].at[n].set(v) for k, v in seen.items()}, n + 1))


def test_rollout_and_its_update_replayed_in_numpy():
    """One chunk of one iteration (16 envs x 6 steps, one epoch of one minibatch, --no-norm-reward --no-norm-adv) on a
    bandit that truncates after 3 steps and terminates when a[0] > 0.5, replayed from what the env saw: the flags
    follow the env's rules and the env got the unclipped samples; RSNorm was updated with every step's observations
    (the chunk's final statistics are the replay's); and the one update, at the parameters that collected the
    rollout, logs the replay's numbers: GAE over V(s_t) and V(final_obs_t) of the observations normalised by the
    statistics of their step, L_pi = -mean(A) and approx_kl = clipfrac = 0 (rho = 1: the stored log-probabilities are
    the policy's), L_V = 0.5 mean(A^2), the explained variance 1 - Var(A) / Var(R)."""
    T, N = 6, 16
    env = Recording(T, episode_length=3, terminate_above=0.5)
    args = ppo.Args(num_envs=N, num_steps=T, num_minibatches=1, update_epochs=1, norm_reward=False, norm_adv=False,
                    hidden=32, gamma=0.9, gae_lambda=0.8, total_timesteps=N * T)
    fns = ppo.make_train(args, env)
    state = jax.jit(fns.init)(jax.random.PRNGKey(3))
    new, (metrics, nonfinite) = jax.jit(fns.chunk)(state)
    log = {k: np.swapaxes(np.asarray(v), 0, 1) for k, v in new.env_state.data[1].items()}  # (T, N, ...)
    action, term, trunc = f64(log["action"]), f64(log["terminated"]), f64(log["truncated"])
    np.testing.assert_array_equal(term, (action[..., 0] > 0.5).astype(np.float64))
    since = np.zeros(N)
    for t in range(T):  # truncated exactly at an episode's third step unless it terminated there
        since += 1
        np.testing.assert_array_equal(trunc[t], ((since == 3) & (term[t] == 0)).astype(np.float64))
        since[(term[t] + trunc[t]) > 0] = 0
    assert term.sum() > 5 and trunc.sum() > 3 and np.abs(action).max() > 1
    critic, norm, values, next_values = state.learner.params["critic"], simba.rsnorm_init(3), [], []
    for t in range(T):
        norm = simba.rsnorm_update(norm, log["obs"][t])
        values.append(ppo.value_fn(critic, simba.rsnorm_apply(norm, log["obs"][t])))
        next_values.append(ppo.value_fn(critic, simba.rsnorm_apply(norm, log["final_obs"][t])))
    for got, want in zip(new.obs_norm, norm):
        np.testing.assert_allclose(f64(got), f64(want), rtol=1e-5, atol=1e-6)
    adv, ret = gae_direct(log["reward"], np.stack(values), np.stack(next_values), term, np.maximum(term, trunc),
                          0.9, 0.8)
    m = {k: float(v) for k, v in metrics.items()}
    assert abs(m["losses/approx_kl"]) < 1e-6 and m["losses/clipfrac"] == 0.0 and m["charts/update_epochs"] == 1.0
    np.testing.assert_allclose(m["losses/policy_loss"], -adv.mean(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m["losses/value_loss"], 0.5 * np.mean(adv ** 2), rtol=1e-4)
    np.testing.assert_allclose(m["losses/explained_variance"], 1 - adv.var() / ret.var(), rtol=1e-4)
    np.testing.assert_allclose(m["charts/episodes"], (term + trunc).sum())
    assert abs(adv.mean()) > 0.05 and not any(bool(v) for v in nonfinite.values()) and int(new.step) == T


# ---------------------------------------------------------------- the real script on the G1 env

SMOKE = ["--impl", "jax", "--num-envs", "2", "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1",
         "--hidden", "32", "--expansion", "1", "--actor-blocks", "1", "--critic-blocks", "1", "--num-eval-envs", "2",
         "--eval-max-steps", "4", "--checkpoint-every", "8"]


def test_g1_smoke_run_checkpoint_and_resume(tmp_path, monkeypatch, capsys):
    """ppo.run on the G1 env (2 iterations of 2 envs x 4 steps, the command line SMOKE), then a resume by one
    iteration from its checkpoint that reuses the compiled programs (one compile for both runs). The
    command-line path (tyro, the checks before the env build, a resume through a fresh process and the persistent
    compilation cache) is the same code in every script and runs on G1 in
    tests/test_flowrl.py::test_g1_smoke_run_and_resume."""
    monkeypatch.chdir(tmp_path)
    args = cli_args(ppo, SMOKE + ["--total-timesteps", "16"])
    env, eval_env, fns = g1_envs_and_fns(ppo, args)
    assert ppo.run(args, env, eval_env, fns=fns) == 0
    assert "done: 16 env steps" in capsys.readouterr().out
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("ppo__1__")
    rows = _read_csv(run_dir / "metrics.csv")
    assert [int(r["global_step"]) for r in rows] == [8, 16]
    last = rows[-1]
    assert last["eval/episodic_return"] != "" and last["reward_terms/window_contact_reward"] != ""
    assert all(math.isfinite(float(last[k])) for k in ("losses/value_loss", "losses/policy_loss", "losses/entropy",
                                                       "losses/approx_kl", "losses/clipfrac", "charts/SPS"))
    assert float(last["charts/update_epochs"]) == 1.0
    assert ppo.read_checkpoint(str(run_dir / CKPT))["global_step"] == 16

    resumed = cli_args(ppo, SMOKE + ["--total-timesteps", "24", "--resume", str(run_dir / CKPT)])
    assert ppo.run(resumed, env, eval_env, fns=fns) == 0
    assert "resumed" in (out := capsys.readouterr().out) and "at global step 16" in out
    assert [int(r["global_step"]) for r in _read_csv(run_dir / "metrics.csv")] == [8, 16, 24]
    assert ppo.read_checkpoint(str(run_dir / CKPT))["global_step"] == 24
