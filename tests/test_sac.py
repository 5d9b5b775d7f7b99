"""Tests for sac.py: tanh-Gaussian log-density, losses vs numpy, one update's wiring, argument checks,
the replay buffer's and the chunk's non-finite guards, RSNorm replayed over a chunk, learning on the toy bandit
(with CSV, TensorBoard, checkpoints, resume and two vmapped seeds), and a smoke run of the real script on the G1
env (fresh compile + resume)."""

import csv
import functools
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import safetensors

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import rsnorm_replay  # noqa: E402
import sac  # noqa: E402
import simba  # noqa: E402
from event_files import assert_events_match_csv, event_files  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from g1_inprocess import cli_args, g1_envs_and_fns  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

OBS, ACT, B = 5, 3, 7  # the small shapes every loss test shares
BOUNDS = (-5.0, 2.0)
BOUNDS_ARGS = sac.Args(log_std_min=BOUNDS[0], log_std_max=BOUNDS[1])  # what the actor loss reads of args
SMALL = dict(hidden=16, expansion=2, critic_blocks=1, actor_blocks=1)
CKPT = sac.CHECKPOINT_FILE  # checkpoint.safetensors


def f64(x):
    return np.asarray(x, np.float64)


# ---------------------------------------------------------------- numpy transcriptions

def np_gaussian(raw):
    """Mean and bounded log_std from the actor's raw output (..., 2A)."""
    raw = f64(raw)
    mean, o = raw[..., :ACT], raw[..., ACT:]
    lo, hi = BOUNDS
    return mean, lo + 0.5 * (hi - lo) * (np.tanh(o) + 1.0)


def np_log_cosh(u):
    return np.logaddexp(u, -u) - np.log(2.0)


def np_log_prob(mean, log_std, u):
    """Gaussian log-density minus sum log(1 - tanh(u)^2) = -2 log cosh(u) (exact for any u)."""
    z = (u - mean) / np.exp(log_std)
    log_normal = -0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.sum(log_normal + 2.0 * np_log_cosh(u), -1)


def np_sample(actor, obs, noise):
    mean, log_std = np_gaussian(simba.apply(actor, jnp.asarray(obs, jnp.float32)))
    u = mean + np.exp(log_std) * f64(noise)
    return np.tanh(u), np_log_prob(mean, log_std, u)


def np_q(critic, obs, action):
    x = jnp.asarray(np.concatenate([f64(obs), f64(action)], -1), jnp.float32)
    return f64(simba.apply_ensemble(critic, x))[..., 0]  # (2, B)


def as_batch(b) -> sac.Batch:
    return sac.Batch(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])


@pytest.fixture(scope="module")
def nets():
    args = sac.Args(**SMALL, init_alpha=0.3)
    make = jax.jit(lambda key: sac.init_params(key, args, OBS, ACT))
    params, target = make(jax.random.PRNGKey(0)), make(jax.random.PRNGKey(1))["critic"]  # target != online
    rng = np.random.default_rng(0)
    batch = dict(
        obs=rng.standard_normal((B, OBS)).astype(np.float32),
        action=rng.uniform(-1, 1, (B, ACT)).astype(np.float32),
        reward=rng.standard_normal(B).astype(np.float32),
        next_obs=rng.standard_normal((B, OBS)).astype(np.float32),
        terminated=np.array([0, 1, 0, 0, 1, 0, 0], np.float32),
        noise=rng.standard_normal((B, ACT)).astype(np.float32),
    )
    return args, params, target, batch


# ---------------------------------------------------------------- tanh-Gaussian log-probability

def test_tanh_gaussian_log_prob_matches_direct_computation():
    rng = np.random.default_rng(1)
    mean = rng.standard_normal((64, ACT))
    log_std = rng.uniform(-2, 1, (64, ACT))
    u = mean + np.exp(log_std) * rng.standard_normal((64, ACT))
    got = f64(jax.jit(sac.tanh_gaussian_log_prob)(*(jnp.asarray(x, jnp.float32) for x in (mean, log_std, u))))
    # The literal formula (Gaussian log-density minus sum log(1 - tanh(u)^2)), fine at moderate |u|.
    z = (u - mean) / np.exp(log_std)
    direct = np.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2), -1)
    np.testing.assert_allclose(got, direct, rtol=1e-5, atol=1e-4)


def test_tanh_gaussian_log_prob_is_exact_and_finite_at_large_u():
    u = np.array([[-100.0, -30.0, -9.0], [0.0, 12.0, 40.0], [60.0, 5.0, -20.0]])
    mean, log_std = u - 0.5, np.full_like(u, -1.0)  # a sample half a std-ish away from the mean
    fn = jax.jit(jax.value_and_grad(lambda m, s, x: jnp.sum(sac.tanh_gaussian_log_prob(m, s, x)), argnums=(0, 1, 2)))
    val, grads = fn(*(jnp.asarray(x, jnp.float32) for x in (mean, log_std, u)))
    got = f64(jax.jit(sac.tanh_gaussian_log_prob)(*(jnp.asarray(x, jnp.float32) for x in (mean, log_std, u))))
    np.testing.assert_allclose(got, np_log_prob(mean, log_std, u), rtol=1e-5)
    assert np.isfinite(float(val)) and all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    # The naive float32 formula underflows to log(0) there; the stable one does not.
    with np.errstate(divide="ignore"):
        naive = np.log(1 - np.tanh(np.float32(40.0)) ** 2)
    assert np.isneginf(naive)
    # d/du of the log-det term is -2 tanh(u) -> -+2 at large |u|: d log pi / du = -z/std + 2 tanh(u).
    z = (u - mean) / np.exp(log_std)
    np.testing.assert_allclose(np.asarray(grads[2]), -z / np.exp(log_std) + 2 * np.tanh(u), rtol=1e-5, atol=1e-4)


def test_tanh_gaussian_density_integrates_to_one_and_matches_samples():
    """Change of variables in 1-D: exp(log pi(a)) on a in (-1, 1) integrates to 1 and gives the moments of
    tanh(u), u ~ N(mean, std^2), estimated by Monte Carlo."""
    grid = np.linspace(-1, 1, 400_001)[1:-1]
    u = np.arctanh(grid)
    n = 200_000
    for mean, log_std in [(0.3, np.log(0.5)), (-1.2, np.log(1.5)), (2.0, np.log(0.2))]:
        lp = f64(sac.tanh_gaussian_log_prob(jnp.full((u.size, 1), mean), jnp.full((u.size, 1), log_std),
                                            jnp.asarray(u[:, None], jnp.float32)))
        density = np.exp(lp)
        da = grid[1] - grid[0]
        assert abs(np.sum(density) * da - 1.0) < 2e-3
        samples = np.tanh(mean + np.exp(log_std) * np.random.default_rng(2).standard_normal(n))
        for k in (1, 2):
            np.testing.assert_allclose(np.sum(grid**k * density) * da, np.mean(samples**k), atol=6e-3)


def test_sample_action_bounds_and_deterministic_mode(nets):
    args, params, _, batch = nets
    mean, log_std = sac.gaussian_params(params["actor"], batch["obs"], BOUNDS)
    action, log_pi = sac.sample_action(params["actor"], batch["obs"], np.zeros((B, ACT), np.float32), BOUNDS)
    np.testing.assert_allclose(np.asarray(action), np.tanh(np.asarray(mean)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(log_pi), np_log_prob(f64(mean), f64(log_std), f64(mean)), rtol=1e-5)
    # Extreme raw outputs stay inside the log_std bounds.
    loud = jax.tree.map(lambda x: 1e3 * x, params["actor"])
    _, log_std = sac.gaussian_params(loud, batch["obs"], BOUNDS)
    assert np.all(np.asarray(log_std) >= BOUNDS[0]) and np.all(np.asarray(log_std) <= BOUNDS[1])


# ---------------------------------------------------------------- losses vs numpy

def test_critic_loss_matches_numpy(nets):
    args, params, target, b = nets
    alpha, gamma = 0.3, 0.9
    loss_args = sac.Args(gamma=gamma, log_std_min=BOUNDS[0], log_std_max=BOUNDS[1])
    fn = jax.jit(lambda *x: jax.value_and_grad(sac.critic_loss, argnums=(0, 1, 2, 3), has_aux=True)(*x, loss_args))
    (loss, mean_q), grads = fn(params["critic"], target, params["actor"], jnp.float32(alpha), as_batch(b),
                               b["noise"])
    next_a, next_lp = np_sample(params["actor"], b["next_obs"], b["noise"])
    soft_v = np.min(np_q(target, b["next_obs"], next_a), 0) - alpha * next_lp
    y = f64(b["reward"]) + gamma * (1 - f64(b["terminated"])) * soft_v
    q = np_q(params["critic"], b["obs"], b["action"])
    np.testing.assert_allclose(float(loss), np.sum(np.mean((q - y) ** 2, -1)), rtol=1e-4)
    np.testing.assert_allclose(float(mean_q), np.mean(q), rtol=1e-5, atol=1e-6)
    # The target is gradient-stopped: no gradient into the target critic, the actor or alpha.
    assert any(np.any(np.asarray(g) != 0) for g in jax.tree.leaves(grads[0]))
    for g in [*jax.tree.leaves(grads[1]), *jax.tree.leaves(grads[2]), grads[3]]:
        assert np.all(np.asarray(g) == 0)


def test_critic_target_ignores_the_next_state_at_termination(nets):
    """With every transition terminated, y = r whatever the next state, actor or target critic."""
    args, params, target, b = nets
    ones = np.ones(B, np.float32)
    batch = sac.Batch(b["obs"], b["action"], b["reward"], 1e3 * b["next_obs"], ones)
    loss, _ = sac.critic_loss(params["critic"], target, params["actor"], 0.3, batch, b["noise"],
                              sac.Args(gamma=0.99, log_std_min=BOUNDS[0], log_std_max=BOUNDS[1]))
    q = np_q(params["critic"], b["obs"], b["action"])
    np.testing.assert_allclose(float(loss), np.sum(np.mean((q - f64(b["reward"])) ** 2, -1)), rtol=1e-4)


def test_actor_loss_matches_numpy(nets):
    args, params, _, b = nets
    alpha = 0.3
    fn = jax.jit(lambda *x: jax.value_and_grad(sac.actor_loss, has_aux=True)(*x, BOUNDS_ARGS))
    (loss, log_pi), grads = fn(params["actor"], params["critic"], jnp.float32(alpha), as_batch(b), b["noise"])
    a, lp = np_sample(params["actor"], b["obs"], b["noise"])
    q_pi = np.min(np_q(params["critic"], b["obs"], a), 0)
    np.testing.assert_allclose(float(loss), np.mean(alpha * lp - q_pi), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(log_pi), lp, rtol=1e-4, atol=1e-4)
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves) and any(np.any(np.asarray(g) != 0) for g in leaves)


def test_actor_gradient_is_the_reparameterised_one(nets):
    """d loss / d actor params by autodiff equals a central finite difference along a random direction."""
    args, params, _, b = nets
    loss = jax.jit(lambda p: sac.actor_loss(p, params["critic"], 0.3, as_batch(b), b["noise"], BOUNDS_ARGS)[0])
    grad = jax.jit(jax.grad(lambda p: sac.actor_loss(p, params["critic"], 0.3, as_batch(b), b["noise"],
                                                     BOUNDS_ARGS)[0]))
    direction = jax.tree.map(lambda x: jnp.asarray(np.random.default_rng(3).standard_normal(x.shape), x.dtype),
                             params["actor"])
    eps = 1e-3
    shift = lambda s: jax.tree.map(lambda x, d: x + s * eps * d, params["actor"], direction)  # noqa: E731
    fd = (float(loss(shift(1.0))) - float(loss(shift(-1.0)))) / (2 * eps)
    ad = sum(float(jnp.vdot(g, d)) for g, d in zip(jax.tree.leaves(grad(params["actor"])), jax.tree.leaves(direction)))
    np.testing.assert_allclose(ad, fd, rtol=2e-2, atol=1e-3)


def test_alpha_loss_matches_numpy_and_moves_alpha_the_right_way():
    log_pi = np.array([1.0, -2.0, 0.5, 3.0], np.float32)
    for log_alpha, target_entropy in [(0.0, -3.0), (np.log(0.2), -1.0), (1.0, -5.0)]:
        fn = jax.value_and_grad(sac.alpha_loss, argnums=(0, 1))
        loss, (g_alpha, g_logpi) = fn({"log_alpha": jnp.float32(log_alpha)}, jnp.asarray(log_pi), target_entropy)
        alpha = np.exp(log_alpha)
        np.testing.assert_allclose(float(loss), np.mean(-alpha * (log_pi + target_entropy)), rtol=1e-5)
        np.testing.assert_allclose(float(g_alpha["log_alpha"]), -alpha * np.mean(log_pi + target_entropy), rtol=1e-5)
        assert np.all(np.asarray(g_logpi) == 0)  # log pi is gradient-stopped
    # Entropy -mean(log_pi) below the target -> gradient descent raises alpha; above -> lowers it.
    grad = lambda lp, h: float(jax.grad(sac.alpha_loss)({"log_alpha": jnp.float32(0.0)}, lp, h)["log_alpha"])  # noqa
    assert grad(jnp.full(4, 2.0), -1.0) < 0 < grad(jnp.full(4, -2.0), -1.0)


# ---------------------------------------------------------------- one update

@pytest.fixture(scope="module")
def update_setup(nets):
    _, _, _, b = nets
    batch = as_batch(b)
    tx = optax.flatten(optax.adam(1e-3))

    @functools.cache
    def learner_for(network, init_alpha):
        args = sac.Args(**SMALL, network=network, init_alpha=init_alpha)

        @jax.jit
        def make():
            params = sac.init_params(jax.random.PRNGKey(0), args, OBS, ACT)
            target = {"critic": sac.init_params(jax.random.PRNGKey(1), args, OBS, ACT)["critic"]}
            return sac.Learner(params, target, {name: tx.init(p) for name, p in params.items()})
        return make()

    return batch, tx, learner_for


def _close(a, b, **kw):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), **kw), a, b)


def _equal(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


def test_update_wiring_matches_a_manual_sac_step(update_setup, network="simba"):
    """critic step (alpha = exp(log_alpha) before the update) -> actor step on the new critic -> alpha step
    on the actor step's log pi -> Polyak target <- (1 - rate) target + rate online."""
    batch, tx, learner_for = update_setup
    args = sac.Args(**SMALL, network=network, init_alpha=0.5, gamma=0.9, target_update_rate=0.3)
    learner, key = learner_for(network, 0.5), jax.random.PRNGKey(7)
    upd = jax.jit(functools.partial(sac.update, args, tx))
    new, metrics, pm = upd(learner, batch, key, jnp.bool_(True))

    @jax.jit
    def manual_step(learner, key):
        k_next, k_pi = jax.random.split(key)
        p = learner.params
        alpha = jnp.exp(p["alpha"]["log_alpha"])
        shape = batch.action.shape
        loss_args = sac.Args(gamma=0.9, log_std_min=BOUNDS[0], log_std_max=BOUNDS[1])
        (qf, _), g = jax.value_and_grad(sac.critic_loss, has_aux=True)(
            p["critic"], learner.target_params["critic"], p["actor"], alpha, batch, jax.random.normal(k_next, shape),
            loss_args)
        after_critic = sac.adam_step(tx, learner, "critic", g)
        (al, log_pi), g = jax.value_and_grad(sac.actor_loss, has_aux=True)(
            p["actor"], after_critic.params["critic"], alpha, batch, jax.random.normal(k_pi, shape), loss_args)
        manual = sac.adam_step(tx, after_critic, "actor", g)
        alpha_l, g = jax.value_and_grad(sac.alpha_loss)(p["alpha"], log_pi, -float(ACT))
        return after_critic, sac.adam_step(tx, manual, "alpha", g), qf, al, alpha_l, log_pi, alpha

    after_critic, manual, qf, al, alpha_l, log_pi, alpha = manual_step(learner, key)
    alpha = float(alpha)
    _close(new.params, manual.params, rtol=1e-4, atol=1e-6)
    _close(new.target_params["critic"], jax.tree.map(lambda t, o: 0.7 * t + 0.3 * o, learner.target_params["critic"],
                                                     new.params["critic"]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(metrics["losses/qf_loss"]), float(qf), rtol=1e-4)
    np.testing.assert_allclose(float(pm["losses/actor_loss"]), float(al), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(pm["losses/alpha_loss"]), float(alpha_l), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(pm["losses/alpha"]), alpha, rtol=1e-6)
    np.testing.assert_allclose(float(pm["losses/entropy"]), -float(jnp.mean(log_pi)), rtol=1e-4, atol=1e-6)

    # No policy step: only the critic moves; policy metrics are zeros.
    skipped, _, pm0 = upd(learner, batch, key, jnp.bool_(False))
    for name in ("actor", "alpha"):
        _equal(skipped.params[name], learner.params[name])
    _equal(skipped.target_params, learner.target_params)
    _close(skipped.params["critic"], after_critic.params["critic"], rtol=1e-4, atol=1e-6)
    assert all(float(v) == 0 for v in pm0.values())


def test_plain_network_family(nets):
    """--network plain: FlowRL's original stacks (5-layer critic, 3-layer actor) with SAC's heads."""
    _, _, _, b = nets
    args = sac.Args(hidden=16, network="plain")
    params = jax.jit(lambda k: sac.init_params(k, args, OBS, ACT))(jax.random.PRNGKey(0))
    assert len(params["actor"]["layers"]) == 3 and params["actor"]["layers"][-1]["w"].shape == (16, 2 * ACT)
    assert len(params["critic"]["layers"]) == 5 and params["critic"]["layers"][0]["w"].shape == (2, OBS + ACT, 16)
    loss, log_pi = sac.actor_loss(params["actor"], params["critic"], 0.3, as_batch(b), b["noise"], BOUNDS_ARGS)
    a, lp = np_sample(params["actor"], b["obs"], b["noise"])
    np.testing.assert_allclose(np.asarray(log_pi), lp, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(float(loss), np.mean(0.3 * lp - np.min(np_q(params["critic"], b["obs"], a), 0)),
                               rtol=1e-4, atol=1e-5)


def test_no_autotune_keeps_alpha(update_setup):
    batch, tx, learner_for = update_setup
    args = sac.Args(**SMALL, init_alpha=0.5, autotune=False)
    learner = learner_for("simba", 0.5)
    upd = jax.jit(functools.partial(sac.update, args, tx))
    new, _, pm = upd(learner, batch, jax.random.PRNGKey(0), jnp.bool_(True))
    _equal(new.params["alpha"], learner.params["alpha"])
    np.testing.assert_allclose(float(pm["losses/alpha"]), 0.5, rtol=1e-6)


# ---------------------------------------------------------------- argument checks

BAD_ARGS = [
    (dict(num_envs=0), "--num-envs"),
    (dict(hidden=1.5), "--hidden"),
    (dict(updates_per_step=-1), "--updates-per-step"),
    (dict(learning_rate=float("nan")), "--learning-rate"),
    (dict(gamma=1.5), "--gamma"),
    (dict(target_update_rate=0.0), "--target-update-rate"),
    (dict(network="resnet"), "--network"),
    (dict(obs_clip=0.0), "--obs-clip"),
    (dict(log_std_min=2.0, log_std_max=-5.0), "--log-std-min"),
    (dict(log_std_max=float("inf")), "--log-std-max"),
    (dict(init_alpha=0.0), "--init-alpha"),
    (dict(target_entropy=float("nan")), "--target-entropy"),
    (dict(batch_size=2048, buffer_size=1024, learning_starts=4096), "--batch-size"),
    (dict(num_envs=4096, buffer_size=2048), "--num-envs"),
    (dict(learning_starts=100), "--learning-starts"),
    (dict(total_timesteps=1000), "--total-timesteps"),
    (dict(policy_frequency=3), "--policy-frequency"),
    (dict(eval_max_steps=-1), "--eval-max-steps"),
]


@pytest.mark.parametrize("kwargs,flag", BAD_ARGS)
def test_validate_args_names_the_field(kwargs, flag):
    with pytest.raises(ValueError, match=flag):
        sac.validate_args(sac.Args(**kwargs))


def test_validate_args_accepts_defaults_and_the_single_env_setup():
    sac.validate_args(sac.Args())
    sac.validate_args(sac.Args(num_envs=1, updates_per_step=1, batch_size=256, policy_frequency=2))


def test_script_rejects_bad_arguments_before_building_the_env():
    r = subprocess.run([sys.executable, str(ROOT / "sac.py"), "--gamma", "2"], capture_output=True, text=True,
                       env=cpu_env(), timeout=120)
    assert r.returncode != 0 and "sac.py: --gamma must lie in [0, 1]" in r.stderr


# ---------------------------------------------------------------- buffer and non-finite guards

def test_buffer_drops_nonfinite_rows_and_wraps():
    buf = sac.buffer_init(4, 2, 1)
    obs = np.array([[0, 0], [1, 1], [np.nan, 2], [3, 3]], np.float32)
    action, reward = np.zeros((4, 1), np.float32), np.array([0, 1, 2, np.inf], np.float32)
    buf, dropped = sac.buffer_add(buf, obs, action, reward, obs + 10, np.zeros(4, np.float32))
    assert int(dropped) == 2 and int(buf.size) == 2 and int(buf.ptr) == 2
    np.testing.assert_array_equal(np.asarray(buf.reward[:2]), [0, 1])
    buf, dropped = sac.buffer_add(buf, obs[:2] + 5, action[:2], reward[:2] + 5, obs[:2], np.ones(2, np.float32))
    buf, dropped = sac.buffer_add(buf, obs[:2] + 7, action[:2], reward[:2] + 7, obs[:2], np.ones(2, np.float32))
    assert int(buf.size) == 4 and int(buf.ptr) == 2 and int(dropped) == 0
    np.testing.assert_array_equal(np.asarray(buf.reward[:4]), [7, 8, 5, 6])
    assert np.all(np.isfinite(np.asarray(buf.obs[:4])))


# ---------------------------------------------------------------- toy bandit: learning, logging, resume

TOY = dict(num_seeds=2, num_envs=8, updates_per_step=2, batch_size=64, steps_per_chunk=50, buffer_size=4096,
           learning_starts=256, total_timesteps=8000, hidden=32, expansion=1, learning_rate=3e-3, gamma=0.5,
           num_eval_envs=8, eval_every=4000, eval_max_steps=10, checkpoint_every=4000)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Two seeds trained with sac.run on the bandit (shared compiled functions), then resumed by 2 chunks."""
    env = ToyBandit()
    args = sac.Args(**TOY)
    fns = sac.make_train(args, env)
    cwd = os.getcwd()
    workdir = tmp_path_factory.mktemp("toy")
    os.chdir(workdir)
    try:
        code = sac.run(args, env, fns=fns)
        names = sorted(os.listdir("runs"))
        rows_before = _read_csv(workdir / "runs" / names[0] / "metrics.csv")
        payload = sac.read_checkpoint(str(workdir / "runs" / names[0] / CKPT))
        resumed = sac.Args(**{**TOY, "total_timesteps": 8000 + 2 * 50 * 8,
                              "resume": str(workdir / "runs" / names[0] / CKPT)})
        code_resume = sac.run(resumed, env, fns=fns)
    finally:
        os.chdir(cwd)
    return dict(env=env, args=args, fns=fns, dir=workdir / "runs", names=names, code=code,
                rows_before=rows_before, payload=payload, code_resume=code_resume)


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _stacked_state(toy, path):
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    template = jax.eval_shape(jax.vmap(toy["fns"].init), keys)
    return sac.load_checkpoints(str(path), template)[0]


def test_toy_bandit_learns_the_optimal_action(toy):
    assert toy["code"] == 0
    state = _stacked_state(toy, toy["dir"] / toy["names"][0] / CKPT)
    obs = jax.random.uniform(jax.random.PRNGKey(5), (2000, 3), minval=-1, maxval=1)
    target = ToyBandit.optimal_action(obs)
    for i in range(2):
        actor, norm = (jax.tree.map(lambda x: x[i], t) for t in (state.learner.params["actor"], state.obs_norm))
        action = sac.sample_action(actor, simba.rsnorm_apply(norm, obs), jnp.zeros((2000, 2)), BOUNDS)[0]
        mse = float(jnp.mean(jnp.sum(jnp.square(action - target), -1)))
        # Uniform-random actions give 2 (1/3 + 1/12) = 0.83; the zero action 1/6.
        assert mse < 0.03, f"seed {i}: deterministic-action MSE {mse:.4f}"


def test_toy_run_logs_cleanrl_metrics(toy):
    rows = toy["rows_before"]
    assert [int(r["global_step"]) for r in rows] == list(range(400, 8001, 400))  # warm-up inside the first chunk
    for key in ["global_step", "charts/episodic_return", "charts/episodic_length", "charts/SPS", "losses/qf_loss",
                "losses/qf_values", "losses/actor_loss", "losses/alpha_loss", "losses/alpha", "losses/entropy",
                "reward_terms/distance", "charts/nonfinite_transitions", "eval/episodic_return", "eval/success_rate"]:
        assert key in rows[0], key
    last = rows[-1]
    assert float(last["eval/episodic_return"]) > 9.5  # 10 steps, reward <= 1
    assert float(last["losses/alpha"]) < 1.0 and float(last["charts/nonfinite_transitions"]) == 0
    assert [i for i, r in enumerate(rows) if r["eval/episodic_return"] != ""] == [9, 19]  # at 4000 and 8000
    assert rows[0]["charts/SPS"] == "" and float(rows[-1]["charts/SPS"]) > 0  # SPS excludes the compile chunk
    # Two vmapped seeds, two run directories, different data.
    other = _read_csv(toy["dir"] / toy["names"][1] / "metrics.csv")
    assert len(toy["names"]) == 2 and len(other) == len(rows) + 2  # (the resume appended 2 rows to both)
    assert other[3]["losses/qf_loss"] != rows[3]["losses/qf_loss"]


def test_toy_checkpoint_and_resume(toy):
    payload = toy["payload"]
    assert payload["global_step"] == 8000 and payload["script"] == "sac.py"
    with safetensors.safe_open(str(toy["dir"] / toy["names"][0] / CKPT), "np") as f:  # --save-buffer: the buffer
        assert ".buffer.reward" in f.keys() and f.get_slice(".buffer.reward").get_shape() == [TOY["buffer_size"] + 1]
    assert payload["args"]["target_update_rate"] == 0.005 and toy["code_resume"] == 0
    rows = _read_csv(toy["dir"] / toy["names"][0] / "metrics.csv")
    assert len(rows) == len(toy["rows_before"]) + 2
    steps = [int(r["global_step"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] == payload["global_step"] + 800
    assert sac.read_checkpoint(str(toy["dir"] / toy["names"][1] / CKPT))["global_step"] == steps[-1]
    for name in toy["names"]:  # each process's event file (the run's, the resume's) read back as exactly the CSV
        assert len(event_files(toy["dir"] / name)) == 2
        assert_events_match_csv(toy["dir"] / name, ["losses/alpha", "losses/entropy", "eval/episodic_return"])
    # Resuming with a changed algorithmic argument is refused, naming it.
    bad = sac.Args(**{**TOY, "gamma": 0.9, "resume": str(toy["dir"] / toy["names"][0] / CKPT)})
    with pytest.raises(ValueError, match="--gamma"):
        sac.run(bad, toy["env"], fns=toy["fns"])


def test_chunk_replays_rsnorm_and_acts_on_the_updated_statistics(toy):
    """Issues 41 and 42: a chunk from a trained state with a fresh RSNorm and first observations 100 + 50 s, replayed
    step by step from the buffer rows it wrote (tests/rsnorm_replay.py, the replay of flowrl.py's and snqf.py's
    chunks too): in each seed the statistics are simba.rsnorm_update folded over each step's observations (a frozen
    normaliser would keep the fresh one), and the first step's actions are the policy's on its observations
    normalised with the statistics that step's batch gave, not with the chunk's first or last ones (all clipped to
    +10 with the fresh ones: another action). Seed 1's env 0 starts on a NaN observation: that seed leaves its first
    batch out of RSNorm whole and acts on the fresh statistics; seed 0's, in the same vmapped chunk, is unaffected."""
    _, chunk, _ = sac.batched(toy["fns"], 1)
    state = _stacked_state(toy, toy["dir"] / toy["names"][0] / CKPT)
    rsnorm_replay.check_chunk(sac, toy["args"], toy["env"], chunk, state, nan_seeds=(1,))


def test_nonfinite_update_undoes_the_chunk_of_that_seed_only(toy):
    """NaN target critics in seed 0 (after the warm-up): its TD losses are NaN, so its chunk is undone (the learner,
    Adam's state included, back to the chunk's start) and the chunk names the losses and the networks they reached;
    seed 1, in the same vmapped chunk, names nothing and learns. Both seeds' envs and buffers went on."""
    _, chunk, _ = sac.batched(toy["fns"], 1)
    state = _stacked_state(toy, toy["dir"] / toy["names"][0] / CKPT)
    nan_targets = jax.tree.map(lambda x: x.at[0].set(jnp.nan), state.learner.target_params)  # seed 0 only
    state = state._replace(learner=state.learner._replace(target_params=nan_targets))
    new, (metrics, nonfinite) = chunk(state)
    named = [{k for k, v in nonfinite.items() if v[i]} for i in range(2)]
    assert {"losses/qf_loss", "losses/qf_values", "losses/actor_loss", "params/critic", "params/actor"} <= named[0]
    assert named[1] == set()
    assert set(nonfinite) == {k for k in metrics if k.startswith("losses/")} | {"params/actor", "params/critic",
                                                                                "params/alpha"}
    assert np.isnan(metrics["losses/qf_loss"][0]) and np.isfinite(metrics["losses/qf_loss"][1])
    _equal(rsnorm_replay.seed(new.learner, 0), rsnorm_replay.seed(state.learner, 0))
    actor = [x.learner.params["actor"]["head"]["w"][1] for x in (new, state)]
    assert not np.array_equal(*actor)
    counts = [int(x.learner.opt_state["critic"][0].count[1]) for x in (new, state)]  # Adam's step count, seed 1
    assert counts[0] == counts[1] + TOY["steps_per_chunk"] * TOY["updates_per_step"]
    np.testing.assert_array_equal(new.step, state.step + TOY["steps_per_chunk"])
    np.testing.assert_array_equal(new.buffer.size, state.buffer.size)  # full: 4096 rows
    assert not np.array_equal(new.buffer.ptr, state.buffer.ptr)


def test_nonfinite_stops_the_loop_and_keeps_the_checkpoint(toy, capsys):
    payload = sac.read_checkpoint(str(toy["dir"] / toy["names"][0] / CKPT))
    state = _stacked_state(toy, toy["dir"] / toy["names"][0] / CKPT)
    # The largest finite reward: a checkpoint holding a NaN is refused, but the TD errors of this one overflow.
    reward = jnp.full_like(state.buffer.reward, np.finfo(np.float32).max)
    state = state._replace(buffer=state.buffer._replace(reward=reward))
    root = toy["dir"].parent / "poisoned"
    paths = [root / "runs" / name / CKPT for name in payload["run_names"]]  # both seeds, poisoned
    for path in paths:
        path.parent.mkdir(parents=True)
    sac.save_checkpoints([str(p) for p in paths], toy["args"], state, payload["run_names"], payload["global_step"])
    ckpt = paths[0]
    before = ckpt.read_bytes()
    args = sac.Args(**{**TOY, "total_timesteps": payload["global_step"] + 800, "resume": str(ckpt)})
    cwd = os.getcwd()
    os.chdir(root)
    try:
        rc = sac.run(args, toy["env"], fns=toy["fns"])
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert rc == 1 and "non-finite" in err and "losses/qf_loss" in err
    chunk_end = payload["global_step"] + TOY["steps_per_chunk"] * TOY["num_envs"]
    lines = [line for line in err.strip().splitlines() if line.startswith("error: non-finite")]
    assert len(lines) == 2 and "(seed 1)" in lines[0] and "(seed 2)" in lines[1]  # both seeds were poisoned
    assert all(f"in the chunk ending at global step {chunk_end:,}" in line for line in lines)
    assert all(line.endswith(f"Last good checkpoint: {ckpt}") for line in lines)
    assert ckpt.read_bytes() == before  # the last good checkpoint is kept
    rows = _read_csv(paths[0].parent / "metrics.csv")  # the undone chunk's row is logged, its losses blank (NaN)
    assert [int(r["global_step"]) for r in rows] == [chunk_end] and rows[0]["losses/qf_loss"] == ""


def test_toy_buffer_bootstraps_through_truncation():
    """Warm-up on a bandit whose episodes truncate after 3 steps and terminate when a[0] > 0.5: the buffer's
    terminated flag is exactly the termination rule (truncations keep terminated = 0), rewards line up, and
    next_obs is the env's final_obs (the observation the transition reached), not the observation the env
    continues from after its auto-reset: replaying the stored actions through the env shows both."""
    env = ToyBandit(episode_length=3, terminate_above=0.5)
    args = sac.Args(**{**TOY, "num_seeds": 1, "learning_starts": 64, "total_timesteps": 64, "steps_per_chunk": 8,
                       "hidden": 8, "critic_blocks": 1, "actor_blocks": 1, "updates_per_step": 1, "batch_size": 16})
    fns = sac.make_train(args, env)
    assert fns.warmup_steps == 8 and fns.num_chunks == 1  # the one chunk is the warm-up
    start, state = jax.jit(lambda k: (fns.init(k).env_state, fns.chunk(fns.init(k))[0]))(jax.random.PRNGKey(0))
    # The updates of the first 7 batched steps are undone; the 8th step's (the buffer then holds learning_starts
    # transitions) is kept: one Adam step of every network.
    counts = {name: [int(x) for x in jax.tree.leaves(s) if jnp.issubdtype(x.dtype, jnp.integer)]
              for name, s in state.learner.opt_state.items()}
    assert counts and all(c == [1] for c in counts.values()), counts
    buf, n = state.buffer, 64
    action, obs = np.asarray(buf.action[:n]), np.asarray(buf.obs[:n])
    np.testing.assert_array_equal(np.asarray(buf.terminated[:n]), (action[:, 0] > 0.5).astype(np.float32))
    reward = 1 - 0.5 * np.sum((action - 0.5 * obs[:, :2]) ** 2, -1)
    np.testing.assert_allclose(np.asarray(buf.reward[:n]), reward, rtol=1e-5, atol=1e-6)
    # Row 8 k + j is env j's transition at batched step k.
    step = jax.jit(jax.vmap(env.step))
    env_state, ends = start, {"truncated": 0, "terminated": 0}
    for k in range(8):
        rows = slice(8 * k, 8 * k + 8)
        np.testing.assert_array_equal(obs[rows], np.asarray(env_state.obs))
        env_state = step(env_state, action[rows])
        final_obs, next_obs = np.asarray(env_state.final_obs), np.asarray(buf.next_obs[rows])
        np.testing.assert_array_equal(next_obs, final_obs)
        done = (np.asarray(env_state.truncated) + np.asarray(env_state.terminated)) > 0
        # where an episode ended, the env continues from a reset observation, which the buffer must not hold
        assert not np.any(np.all(np.isclose(next_obs[done], np.asarray(env_state.obs)[done]), -1))
        for name in ends:
            ends[name] += int(np.sum(np.asarray(getattr(env_state, name))))
    assert ends["truncated"] >= 5 and ends["terminated"] >= 5, ends


# ---------------------------------------------------------------- the real script on the G1 env

SMOKE = ["--num-envs", "2", "--num-seeds", "1", "--hidden", "32", "--expansion", "1", "--batch-size", "16",
         "--learning-starts", "16", "--updates-per-step", "1", "--steps-per-chunk", "8", "--buffer-size", "512",
         "--num-eval-envs", "2", "--eval-max-steps", "8", "--eval-every", "10000", "--checkpoint-every", "10000",
         "--impl", "jax"]  # flowrl's smoke settings


def test_g1_smoke_run_checkpoint_and_resume(tmp_path, monkeypatch, capsys):
    """sac.run on the G1 env (CPU, tiny settings, the command line SMOKE), then a resume to more steps from its
    checkpoint that reuses the compiled programs (one compile for both runs, as the issue on CI's time asked).
    The command-line path itself (tyro, the checks before the env build, a resume through a fresh process and
    the persistent compilation cache) is the same code in every script and runs on G1 in
    tests/test_flowrl.py::test_g1_smoke_run_and_resume."""
    monkeypatch.chdir(tmp_path)
    args = cli_args(sac, SMOKE + ["--total-timesteps", "48"])
    env, eval_env, fns = g1_envs_and_fns(sac, args)
    assert sac.run(args, env, eval_env, fns=fns) == 0
    out = capsys.readouterr().out
    assert "parameters: actor" in out and "alpha 1," in out
    run_dirs = sorted((tmp_path / "runs").iterdir())
    assert [d.name.split("__")[:2] for d in run_dirs] == [["sac", "1"]]
    for d in run_dirs:
        rows = _read_csv(d / "metrics.csv")
        assert [int(r["global_step"]) for r in rows] == [16, 32, 48]  # warm-up: the first chunk
        assert rows[-1]["losses/qf_loss"] != "" and rows[-1]["losses/alpha"] != ""
        for name in ["losses/qf_loss", "losses/qf_values", "losses/actor_loss", "losses/alpha_loss", "losses/alpha",
                     "losses/entropy", "eval/episodic_return", "eval/success_rate", "charts/nonfinite_transitions",
                     "reward_terms/window_contact_reward", "reward_terms/stand_reward"]:
            assert name in rows[0], name
        for r in rows:
            assert all(math.isfinite(float(v)) for v in r.values() if v != ""), r
        assert rows[-1]["eval/episodic_return"] != ""
        assert sac.read_checkpoint(str(d / CKPT))["global_step"] == 48

    resumed = cli_args(sac, SMOKE + ["--total-timesteps", "80", "--resume", str(run_dirs[0] / CKPT)])
    assert sac.run(resumed, env, eval_env, fns=fns) == 0
    assert "resumed" in (out := capsys.readouterr().out) and "at global step 48" in out
    assert sorted((tmp_path / "runs").iterdir()) == run_dirs  # same run dirs, appended
    for d in run_dirs:
        rows = _read_csv(d / "metrics.csv")
        assert [int(r["global_step"]) for r in rows] == [16, 32, 48, 64, 80]
        assert rows[-1]["eval/episodic_return"] != "" and math.isfinite(float(rows[-1]["losses/qf_loss"]))
        assert sac.read_checkpoint(str(d / CKPT))["global_step"] == 80
