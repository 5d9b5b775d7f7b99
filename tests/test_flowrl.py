"""Tests for flowrl.py: losses vs numpy transcriptions of Eqs. 2-4, the flow sampler, stop-gradients,
argument checks, the replay buffer's non-finite guard, learning on the toy bandit through the real
Python loop (CSV, checkpoint, resume), RSNorm replayed over a chunk, the update guard and the loop's
non-finite stop, vmapped seeds, and a smoke run of the real script on the G1 env (fresh compile, then
resume from the cache)."""

import csv
import importlib.machinery
import math
import os
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import flowrl  # noqa: E402
import rsnorm_replay  # noqa: E402
import simba  # noqa: E402
from event_files import assert_events_match_csv, event_files  # noqa: E402
from subprocess_env import FAST_COMPILE, cpu_env  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

OBS, ACT, B, H = 4, 2, 8, 16  # the small shapes every loss test shares
NET_ARGS = flowrl.Args(hidden=H, expansion=2)
RANDOM_POLICY_MSE = 2 * (1 / 3 + 1 / 12)  # E||a - 0.5 s[:2]||^2 for a, s ~ U(-1, 1)


# ------------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def nets():
    """Small random networks (Q_beta* and the targets differ from the critic) and a fixed batch."""
    params = flowrl.init_params(jax.random.PRNGKey(0), NET_ARGS, OBS, ACT)
    twins = lambda k: simba.init_ensemble(jax.random.PRNGKey(k), 2, OBS + ACT, 1, hidden=H, num_blocks=3, expansion=2)
    params["qbeta"] = twins(1)
    target = {"critic": twins(2), "qbeta": twins(3)}
    rng = np.random.default_rng(0)
    f32 = lambda x: np.asarray(x, np.float32)
    batch = dict(
        obs=f32(rng.standard_normal((B, OBS))), action=f32(rng.uniform(-0.99, 0.99, (B, ACT))),
        reward=f32(rng.standard_normal(B)), next_obs=f32(rng.standard_normal((B, OBS))),
        terminated=f32(rng.integers(0, 2, B)), a0_next=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)),
        a0_pi=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)),
        a0_cfm=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)), t=f32(rng.uniform(0, 1, B)))
    return params, target, batch


def q_np(params, obs, action):
    return np.asarray(simba.apply_ensemble(params, np.concatenate([obs, action], -1)))[..., 0]


def v_np(actor, obs, a, t):
    t = np.broadcast_to(np.asarray(t, np.float32), (obs.shape[0],))[:, None]
    return np.asarray(simba.apply(actor, np.concatenate([obs, a, t], -1)))


def flow_np(actor, obs, a0, steps=1):
    a, dt = a0, 1.0 / steps
    for k in range(steps):
        a_mid = a + 0.5 * dt * v_np(actor, obs, a, k * dt)
        a = a + dt * v_np(actor, obs, a_mid, k * dt + 0.5 * dt)
    return np.tanh(a)


def weights_np(q_beta, q_pi, lam, lo=1e-3, hi=1.0):
    gap = np.maximum(q_beta - q_pi, 0.0)
    return np.clip(lam * np.exp(gap - gap.mean()), lo, hi)


def actor_loss_np(params, batch, lam):
    obs, action, a0, t = batch["obs"], batch["action"], batch["a0_cfm"], batch["t"]
    q_pi = q_np(params["critic"], obs, flow_np(params["actor"], obs, batch["a0_pi"])).min(0)
    w = weights_np(q_np(params["qbeta"], obs, action).min(0), q_pi, lam)
    a = np.arctanh(np.clip(action, -1 + 1e-6, 1 - 1e-6))
    a_t = t[:, None] * a + (1 - t[:, None]) * a0
    cfm = np.sum((v_np(params["actor"], obs, a_t, t) - (a - a0)) ** 2, -1)
    return np.mean(-q_pi) + np.mean(w * cfm), cfm, w


def as_batch(b) -> flowrl.Batch:
    return flowrl.Batch(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])


def actor_loss_jax(params, batch, lam, actor=None, critic=None, qbeta=None):
    args = flowrl.Args(lam=lam, weight_min=1e-3, weight_max=1.0, flow_steps=1, cfm_target="pretanh", action_eps=1e-6)
    return flowrl.actor_loss(
        params["actor"] if actor is None else actor, params["critic"] if critic is None else critic,
        params["qbeta"] if qbeta is None else qbeta, as_batch(batch), batch["a0_pi"], batch["a0_cfm"], batch["t"],
        args)


# ------------------------------------------------------------------------------------ CFM and the flow sampler

def test_cfm_interpolation_and_target():
    a, a0 = np.array([[0.5, -2.0]], np.float32), np.array([[-1.0, 1.0]], np.float32)
    for t in (0.0, 0.25, 1.0):
        a_t, target_velocity = flowrl.cfm_interpolation(a, a0, np.array([t], np.float32))
        np.testing.assert_allclose(a_t, t * a + (1 - t) * a0, rtol=1e-6)
        np.testing.assert_allclose(target_velocity, a - a0)
    # The flow endpoint of a stored squashed action: arctanh, finite at the bounds; "squashed" keeps it.
    action = np.array([[-1.0, -0.5, 0.0, 0.7, 1.0]], np.float32)
    end = np.asarray(flowrl.cfm_endpoint(action, "pretanh", 1e-6))
    assert np.all(np.isfinite(end)) and np.abs(end).max() < 8.0
    np.testing.assert_allclose(np.tanh(end), action, atol=1e-6)
    np.testing.assert_array_equal(flowrl.cfm_endpoint(action, "squashed", 1e-6), action)


def test_flow_sampler_midpoint_calls_and_range(nets):
    params, _, batch = nets
    obs, a0 = batch["obs"], batch["a0_pi"]
    for steps in (1, 2, 3):
        calls = []

        def counting_apply(p, x):
            calls.append(x.shape)
            return simba.apply(p, x)

        sample = jax.jit(lambda p, o, a: flowrl.flow_action(p, o, a, steps, apply_fn=counting_apply))
        out = sample(params["actor"], obs, a0)
        out = sample(params["actor"], obs, a0)  # cached: traced once
        assert len(calls) == 2 * steps, (steps, len(calls))
        np.testing.assert_allclose(out, flow_np(params["actor"], obs, a0, steps), rtol=2e-5, atol=2e-6)
    # Output in [-1, 1] even for a huge velocity field.
    big = jax.tree.map(lambda x: 100.0 * x, params["actor"])
    out = np.asarray(flowrl.flow_action(big, obs, a0, 1))
    assert np.all(np.abs(out) <= 1.0) and np.all(np.isfinite(out))
    noise = np.asarray(flowrl.flow_noise(jax.random.PRNGKey(0), (1000, ACT)))
    assert noise.min() == -1.0 and noise.max() == 1.0


# ------------------------------------------------------------------------------------ losses vs numpy

def test_critic_loss_matches_numpy(nets):
    params, target, b = nets
    loss, q_mean = flowrl.critic_loss(params["critic"], target["critic"], params["actor"], as_batch(b), b["a0_next"],
                                      flowrl.Args(gamma=0.99, flow_steps=1))
    next_q = q_np(target["critic"], b["next_obs"], flow_np(params["actor"], b["next_obs"], b["a0_next"])).min(0)
    y = b["reward"] + 0.99 * (1 - b["terminated"]) * next_q
    q = q_np(params["critic"], b["obs"], b["action"])
    np.testing.assert_allclose(loss, ((q - y) ** 2).mean(1).sum(), rtol=1e-5)
    np.testing.assert_allclose(q_mean, q.mean(), rtol=1e-5, atol=1e-7)


def test_qbeta_loss_matches_numpy(nets):
    params, _, b = nets
    loss = flowrl.qbeta_loss(params["qbeta"], params["vbeta"], as_batch(b), flowrl.Args(gamma=0.9))
    v_next = np.asarray(simba.apply(params["vbeta"], b["next_obs"]))[:, 0]
    y = b["reward"] + 0.9 * (1 - b["terminated"]) * v_next
    q = q_np(params["qbeta"], b["obs"], b["action"])
    np.testing.assert_allclose(loss, ((q - y) ** 2).mean(1).sum(), rtol=1e-5)


def test_value_loss_matches_numpy(nets):
    params, target, b = nets
    for tau in (0.9, 0.5, 0.1):
        loss = flowrl.value_loss(params["vbeta"], target["qbeta"], as_batch(b), flowrl.Args(expectile=tau))
        v = np.asarray(simba.apply(params["vbeta"], b["obs"]))[:, 0]
        residual = q_np(target["qbeta"], b["obs"], b["action"]).min(0) - v
        np.testing.assert_allclose(loss, np.mean(np.abs(tau - (residual < 0)) * residual ** 2), rtol=1e-5)


def test_expectile_loss_asymmetry():
    residual = np.array([2.0, -2.0, 0.5, -0.5, 0.0], np.float32)
    loss = np.asarray(flowrl.expectile_loss(residual, 0.9))
    np.testing.assert_allclose(loss, [0.9 * 4, 0.1 * 4, 0.9 * 0.25, 0.1 * 0.25, 0.0], rtol=1e-6)
    np.testing.assert_allclose(loss[0] / loss[1], 9.0, rtol=1e-5)  # positive residuals weigh 9x at tau 0.9
    np.testing.assert_allclose(flowrl.expectile_loss(residual, 0.5), 0.5 * residual ** 2)  # tau 0.5: half the MSE


def test_policy_weights_formula():
    q_pi = np.zeros(6, np.float32)
    q_beta = np.array([-3.0, 0.0, 0.5, 2.0, 5.0, 9.0], np.float32)
    for lam in (0.1, 1e-4, 1.0):
        w = np.asarray(flowrl.policy_weights(q_beta, q_pi, lam, 1e-3, 1.0))
        np.testing.assert_allclose(w, weights_np(q_beta, q_pi, lam), rtol=1e-5)
        assert np.all((w >= 1e-3) & (w <= 1.0))
    # gap <= 0 gives relu 0: those samples share the batch's smallest weight, lambda exp(-mean relu(gap)) clipped.
    w = np.asarray(flowrl.policy_weights(q_beta, q_pi, 0.1, 1e-3, 1.0))
    gap_mean = np.maximum(q_beta, 0).mean()
    np.testing.assert_allclose(w[:2], np.clip(0.1 * np.exp(-gap_mean), 1e-3, 1.0), rtol=1e-5)
    assert w[:2].max() == w.min()
    assert w[-1] == 1.0  # large gaps are clipped at 1


def test_actor_loss_matches_numpy(nets):
    params, _, b = nets
    for lam in (0.1, 3.0):
        (loss, aux) = actor_loss_jax(params, b, lam)
        expected, cfm, w = actor_loss_np(params, b, lam)
        np.testing.assert_allclose(loss, expected, rtol=1e-5)
        np.testing.assert_allclose(aux["cfm"], cfm, rtol=1e-5)
        np.testing.assert_allclose(aux["weights"], w, rtol=1e-5)
    stats = flowrl.weight_stats(jnp.array([1.0, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose([stats["weights/mean"], stats["weights/max"], stats["weights/ess"]], [0.5, 1.0, 0.5])


def test_actor_loss_gradients_stop_at_the_weights(nets):
    params, _, b = nets
    loss_of = lambda critic, qbeta: actor_loss_jax(params, b, 0.1, critic=critic, qbeta=qbeta)[0]
    g_critic, g_qbeta = jax.grad(loss_of, argnums=(0, 1))(params["critic"], params["qbeta"])
    # No gradient into Q_beta* at all.
    assert all(np.all(np.asarray(g) == 0) for g in jax.tree.leaves(g_qbeta))
    # The critic's gradient is exactly that of mean(-q_pi): nothing flows through the weights.
    q_term = lambda critic: -jnp.mean(jnp.min(flowrl.q_values(
        critic, b["obs"], flowrl.flow_action(params["actor"], b["obs"], b["a0_pi"], 1)), 0))
    for g, g_ref in zip(jax.tree.leaves(g_critic), jax.tree.leaves(jax.grad(q_term)(params["critic"]))):
        np.testing.assert_allclose(g, g_ref, rtol=1e-6, atol=1e-9)
    assert any(np.any(np.asarray(g) != 0) for g in jax.tree.leaves(g_critic))
    # The actor gets gradient from both terms.
    g_actor = jax.grad(lambda a: actor_loss_jax(params, b, 0.1, actor=a)[0])(params["actor"])
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(g_actor))


# ------------------------------------------------------------------------------------ arguments

@pytest.mark.parametrize("overrides, flag", [
    (dict(num_envs=0), "--num-envs"),
    (dict(num_envs=-4), "--num-envs"),
    (dict(num_seeds=0), "--num-seeds"),
    (dict(num_eval_envs=0), "--num-eval-envs"),
    (dict(batch_size=2_000_000), "--batch-size"),
    (dict(total_timesteps=1000), "--total-timesteps"),
    (dict(learning_starts=100), "--learning-starts"),
    (dict(learning_rate=0.0), "--learning-rate"),
    (dict(learning_rate=-3e-4), "--learning-rate"),
    (dict(learning_rate=float("nan")), "--learning-rate"),
    (dict(network="resnet"), "--network"),
    (dict(gamma=1.5), "--gamma"),
    (dict(target_update_rate=0.0), "--target-update-rate"),
    (dict(expectile=1.0), "--expectile"),
    (dict(cfm_target="raw"), "--cfm-target"),
    (dict(updates_per_step=1, steps_per_chunk=25), "--steps-per-chunk"),
    (dict(updates_per_step=0), "--updates-per-step"),
    (dict(flow_steps=0), "--flow-steps"),
    (dict(value_blocks=0), "--value-blocks"),
])
def test_validate_args_rejects(overrides, flag):
    with pytest.raises(ValueError, match=flag):
        flowrl.validate_args(flowrl.Args(**overrides))


def test_validate_args_accepts_defaults_and_reference_setup():
    flowrl.validate_args(flowrl.Args())
    flowrl.validate_args(flowrl.Args(num_envs=1, updates_per_step=1, batch_size=256))


def test_cli_rejects_bad_args_before_building_envs():
    out = subprocess.run([sys.executable, str(ROOT / "flowrl.py"), "--num-envs", "0"], capture_output=True,
                         text=True, env=cpu_env(), timeout=120)
    assert out.returncode != 0 and "--num-envs must be a positive integer" in out.stderr


def test_resume_rejects_changed_args():
    saved = flowrl.dataclasses.asdict(flowrl.Args())
    flowrl.check_resume_args(flowrl.Args(total_timesteps=10**7, resume="x"), saved)  # allowed changes
    with pytest.raises(ValueError, match="--batch-size"):
        flowrl.check_resume_args(flowrl.Args(batch_size=512), saved)


def test_resume_rejects_another_scripts_args():
    import sac
    with pytest.raises(ValueError, match="--init-alpha .*now 'absent'"):  # a SAC field FlowRL lacks
        flowrl.check_resume_args(flowrl.Args(), flowrl.dataclasses.asdict(sac.Args()))
    with pytest.raises(ValueError, match=r"--expectile \(checkpoint 'absent', now 0.9\)"):  # one SAC lacks
        flowrl.check_resume_args(flowrl.Args(), flowrl.dataclasses.asdict(sac.Args(exp_name="flowrl")))
    older = {k: v for k, v in flowrl.dataclasses.asdict(flowrl.Args()).items() if k != "num_devices"}
    flowrl.check_resume_args(flowrl.Args(num_devices=0), older)  # a resumable field may be absent


# ------------------------------------------------------------------------------------ replay buffer

def test_buffer_drops_nonfinite_rows_and_wraps():
    buf = flowrl.buffer_init(5, 2, 1)
    row = lambda v, n: np.full((n, 2), v, np.float32)
    obs = row(1.0, 3)
    obs[1, 0] = np.nan
    buf, dropped = flowrl.buffer_add(buf, obs, np.zeros((3, 1)), np.array([1.0, 2.0, 3.0]), row(0.0, 3), np.zeros(3))
    assert int(dropped) == 1 and int(buf.ptr) == 2 and int(buf.size) == 2
    np.testing.assert_array_equal(buf.reward[:3], [1.0, 3.0, 0.0])  # the NaN row went to the scratch row
    assert np.isnan(buf.obs[5, 0])  # scratch row (index capacity)
    action = np.zeros((4, 1), np.float32)
    action[2, 0] = np.inf
    reward = np.array([4.0, 5.0, 6.0, np.nan], np.float32)
    buf, dropped = flowrl.buffer_add(buf, row(2.0, 4), action, reward, row(0.0, 4), np.zeros(4))
    assert int(dropped) == 2 and int(buf.ptr) == 4 and int(buf.size) == 4
    buf, dropped = flowrl.buffer_add(buf, row(3.0, 3), np.zeros((3, 1)), np.array([7.0, 8.0, 9.0]), row(0.0, 3),
                                     np.ones(3))
    assert int(dropped) == 0 and int(buf.ptr) == 2 and int(buf.size) == 5  # wrapped around
    np.testing.assert_array_equal(buf.reward[:5], [8.0, 9.0, 4.0, 5.0, 7.0])
    np.testing.assert_array_equal(buf.terminated[:5], [1.0, 1.0, 0.0, 0.0, 1.0])
    samples = flowrl.buffer_sample(buf, jax.random.PRNGKey(0), 64)
    assert all(np.all(np.isfinite(x)) for x in samples)


# ------------------------------------------------------------------------------------ the toy bandit, end to end

TOY = dict(num_envs=16, updates_per_step=4, batch_size=128, steps_per_chunk=25, buffer_size=20_000,
           learning_starts=256, total_timesteps=4000, hidden=64, num_eval_envs=8, eval_every=2000,
           checkpoint_every=2000, gamma=0.5, learning_rate=1e-3)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """One real training run on the toy bandit through flowrl.run (its compiled functions are reused)."""
    cwd = os.getcwd()
    root = tmp_path_factory.mktemp("toy")
    os.chdir(root)
    try:
        args = flowrl.Args(**TOY)
        env = ToyBandit()
        fns = flowrl.make_train(args, env)
        rc = flowrl.run(args, env, env, fns)
    finally:
        os.chdir(cwd)
    (run_dir,) = (root / "runs").iterdir()
    return dict(root=root, run_dir=run_dir, args=args, env=env, fns=fns, rc=rc)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def load_state(toy, path):
    template = jax.eval_shape(jax.vmap(toy["fns"].init), jax.random.PRNGKey(0)[None])
    return flowrl.load_checkpoints(str(path), template)[0]


def deterministic_mse(state, n=2000):
    actor = jax.tree.map(lambda x: x[0], state.learner.params["actor"])
    obs_norm = jax.tree.map(lambda x: x[0], state.obs_norm)
    obs = jax.random.uniform(jax.random.PRNGKey(42), (n, 3), minval=-1.0, maxval=1.0)
    action = flowrl.flow_action(actor, simba.rsnorm_apply(obs_norm, obs), jnp.zeros((n, 2)), 1)
    return float(jnp.mean(jnp.sum((action - ToyBandit.optimal_action(obs)) ** 2, -1)))


CKPT = "checkpoint.safetensors"


def test_toy_learns_and_logs(toy):
    assert toy["rc"] == 0
    rows = read_csv(toy["run_dir"] / "metrics.csv")
    for name in ["global_step", "wall_time", "charts/episodic_return", "charts/episodic_length", "charts/SPS",
                 "losses/qf_loss", "losses/actor_loss", "losses/cfm_loss", "losses/qbeta_loss", "losses/value_loss",
                 "losses/qf_values", "weights/mean", "weights/max", "weights/ess", "reward_terms/distance",
                 "eval/episodic_return", "eval/episodic_length", "eval/success_rate", "charts/nonfinite_transitions"]:
        assert name in rows[0], name
    steps = [int(r["global_step"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] >= TOY["total_timesteps"]
    assert rows[0]["charts/SPS"] == "" and float(rows[-1]["charts/SPS"]) > 0  # first chunk (compile) not timed
    for r in rows:
        for k, v in r.items():
            if v != "":
                assert math.isfinite(float(v)), (k, v)
    assert sum(r["eval/episodic_return"] != "" for r in rows) == 2  # at 2000 and at the end
    assert float(rows[-1]["eval/episodic_length"]) == ToyBandit().episode_length
    # (0 < ESS <= 1 holds for any weights.) On the bandit Q_beta* tracks the critic, the gaps g are ~0 and the
    # weights sit at their floor lambda exp(-mean relu(g)) ~ lambda: lambda is inside the clip, at most 1.
    learning = [r for r in rows if r["weights/mean"] != ""]
    assert len(learning) >= len(rows) - 1
    for r in learning[len(learning) // 2:]:
        assert abs(float(r["weights/mean"]) - toy["args"].lam) < 0.01 * toy["args"].lam, r["weights/mean"]
    assert all(float(r["weights/max"]) <= toy["args"].weight_max for r in learning)
    state = load_state(toy, toy["run_dir"] / CKPT)
    mse = deterministic_mse(state)
    print(f"toy deterministic-action MSE {mse:.4f} (random policy {RANDOM_POLICY_MSE:.3f})")
    assert mse < 0.05, mse
    assert float(rows[-1]["eval/episodic_return"]) > 9.5  # 10 steps, reward 1 - ||a - a*||^2 / 2


def test_toy_resume_appends(toy):
    run_dir, args = toy["run_dir"], toy["args"]
    before = read_csv(run_dir / "metrics.csv")
    ckpt = run_dir / CKPT
    saved_step = flowrl.read_checkpoint(str(ckpt))["global_step"]
    resumed = flowrl.dataclasses.replace(args, total_timesteps=saved_step + 800, resume=str(ckpt))
    cwd = os.getcwd()
    os.chdir(toy["root"])
    try:
        assert flowrl.run(resumed, toy["env"], toy["env"], toy["fns"]) == 0
    finally:
        os.chdir(cwd)
    after = read_csv(run_dir / "metrics.csv")
    assert len(after) == len(before) + 2 and list(after[0]) == list(before[0])
    assert [int(r["global_step"]) for r in after[len(before):]] == [saved_step + 400, saved_step + 800]
    assert flowrl.read_checkpoint(str(ckpt))["global_step"] == saved_step + 800


def test_toy_event_files_hold_the_csv(toy):
    """TensorBoard reads the run's event files (one more after test_toy_resume_appends) as exactly metrics.csv."""
    n = assert_events_match_csv(toy["run_dir"], ["charts/episodic_return", "charts/SPS", "losses/qf_loss",
                                                 "losses/qbeta_loss", "weights/ess", "eval/episodic_return"])
    assert n > 10 * len(read_csv(toy["run_dir"] / "metrics.csv"))


def test_toy_resume_with_no_tensorboard_and_track(toy, tmp_path, monkeypatch):
    """A copy of the toy run resumed with --no-tensorboard --track and a stand-in wandb module: no event file,
    one W&B run named after the run, in its directory, with the args as config, logging the CSV's new rows."""
    run_dir = tmp_path / "runs" / toy["run_dir"].name
    shutil.copytree(toy["run_dir"], run_dir, ignore=shutil.ignore_patterns("events.out.tfevents.*"))
    before = read_csv(run_dir / "metrics.csv")
    runs = []

    class Run:
        def __init__(self, **kwargs):
            self.kwargs, self.logged, self.finished = kwargs, [], False
            runs.append(self)

        def log(self, data, step):
            self.logged.append((step, dict(data)))

        def finish(self):
            self.finished = True

    wandb = types.ModuleType("wandb")  # a module with a spec, which validate_args' find_spec looks for
    wandb.__spec__, wandb.init = importlib.machinery.ModuleSpec("wandb", None), Run
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    monkeypatch.chdir(tmp_path)
    saved_step = flowrl.read_checkpoint(str(run_dir / CKPT))["global_step"]
    args = flowrl.dataclasses.replace(toy["args"], total_timesteps=saved_step + 800, tensorboard=False, track=True,
                                      resume=str(run_dir / CKPT))
    assert flowrl.run(args, toy["env"], toy["env"], toy["fns"]) == 0
    assert event_files(run_dir) == []
    rows = read_csv(run_dir / "metrics.csv")[len(before):]
    assert [int(r["global_step"]) for r in rows] == [saved_step + 400, saved_step + 800]
    (run,) = runs
    assert run.kwargs == dict(project="flowrl-g1", name=run_dir.name, config=flowrl.dataclasses.asdict(args),
                              dir=str(run_dir), reinit="create_new")
    assert run.finished
    assert run.logged == [(int(r["global_step"]), {k: float(v) for k, v in r.items()
                                                   if k not in ("global_step", "wall_time") and v != ""})
                          for r in rows]
    assert "losses/qf_loss" in run.logged[0][1] and "eval/episodic_return" in run.logged[-1][1]


def test_update_guard_undoes_the_chunk_and_names_the_losses(toy):
    """A buffer of NaN rewards: every update's TD losses are NaN, so the chunk's learner goes back to its start and
    the chunk names them (and the networks they poisoned); the envs, the buffer and the key went on. The same state
    with finite rewards names nothing and learns."""
    state = load_state(toy, toy["run_dir"] / CKPT)
    poisoned = state._replace(buffer=state.buffer._replace(reward=jnp.full_like(state.buffer.reward, jnp.nan)))
    _, chunk, _ = flowrl.batched(toy["fns"], 1)
    new, (metrics, nonfinite) = chunk(poisoned)
    for a, b in zip(jax.tree.leaves(poisoned.learner), jax.tree.leaves(new.learner), strict=True):
        np.testing.assert_array_equal(a, b)
    named = {k for k, v in nonfinite.items() if v[0]}
    assert {"losses/qf_loss", "losses/qbeta_loss", "params/critic", "params/qbeta"} <= named, named
    assert set(nonfinite) == set(k for k in metrics if k.startswith(("losses/", "weights/"))) | {
        f"params/{k}" for k in state.learner.params}
    assert np.isnan(metrics["losses/qf_loss"][0])
    assert int(new.step[0]) == int(state.step[0]) + TOY["steps_per_chunk"]  # the envs kept stepping
    assert not np.array_equal(new.key, poisoned.key) and int(new.buffer.ptr[0]) != int(poisoned.buffer.ptr[0])
    clean, (metrics, nonfinite) = chunk(state)
    assert not any(bool(v[0]) for v in nonfinite.values()) and np.isfinite(metrics["losses/qf_loss"][0])
    assert not np.array_equal(clean.learner.params["actor"]["head"]["w"], state.learner.params["actor"]["head"]["w"])


def test_nonfinite_observations_are_counted_and_kept_out(toy):
    """Training envs whose observations are NaN at the chunk's start: their transitions are rejected by the buffer
    (charts/nonfinite_transitions) and left out of RSNorm; the actions taken from them are NaN, which the env flags
    (charts/nonfinite_env_steps) and ends the episode on. The updates, on the buffer's finite rows, stay finite."""
    state = load_state(toy, toy["run_dir"] / CKPT)
    state = state._replace(env_state=state.env_state._replace(obs=jnp.full_like(state.env_state.obs, jnp.nan)))
    _, chunk, _ = flowrl.batched(toy["fns"], 1)
    new, (metrics, nonfinite) = chunk(state)
    n, steps = TOY["num_envs"], TOY["steps_per_chunk"]
    assert float(metrics["charts/nonfinite_transitions"][0]) == n
    assert float(metrics["charts/nonfinite_env_steps"][0]) == n
    assert int(new.buffer.size[0]) == min(int(state.buffer.size[0]) + (steps - 1) * n, TOY["buffer_size"])
    np.testing.assert_allclose(float(new.obs_norm.count[0]), float(state.obs_norm.count[0]) + (steps - 1) * n)
    assert np.all(np.isfinite(new.obs_norm.mean)) and not any(bool(v[0]) for v in nonfinite.values())
    rsnorm_replay.replay_seed(flowrl, toy["args"], toy["env"], state, new, 0)  # the later steps' batches, in order


def test_chunk_replays_rsnorm_and_acts_on_the_updated_statistics(toy):
    """Issue 42: a chunk from the toy run's checkpoint with a fresh RSNorm and first observations 100 + 50 s, replayed
    step by step from the buffer rows it wrote (tests/rsnorm_replay.py, the replay of snqf.py's and sac.py's chunks
    too): the statistics are simba.rsnorm_update folded over each step's observations, and the first step's
    actions are the policy's on its observations normalised with the statistics that step's batch gave, not with
    the chunk's first or last ones. (The replay of a chunk whose first batch is NaN: the test above.)"""
    _, chunk, _ = flowrl.batched(toy["fns"], 1)
    rsnorm_replay.check_chunk(flowrl, toy["args"], toy["env"], chunk, load_state(toy, toy["run_dir"] / CKPT))


def test_nonfinite_stops_the_loop_and_keeps_the_checkpoint(toy, capsys):
    payload = flowrl.read_checkpoint(str(toy["run_dir"] / CKPT))
    state = load_state(toy, toy["run_dir"] / CKPT)
    # The largest finite reward: a checkpoint holding a NaN is refused, but the TD errors of this one overflow.
    reward = jnp.full_like(state.buffer.reward, np.finfo(np.float32).max)
    state = state._replace(buffer=state.buffer._replace(reward=reward))
    name = "poisoned__1__0"
    ckpt = toy["root"] / "runs" / name / CKPT
    ckpt.parent.mkdir()
    flowrl.save_checkpoints([str(ckpt)], toy["args"], state, [name], payload["global_step"])
    original = ckpt.read_bytes()
    args = flowrl.dataclasses.replace(toy["args"], total_timesteps=payload["global_step"] + 800, resume=str(ckpt))
    cwd = os.getcwd()
    os.chdir(toy["root"])
    try:
        rc = flowrl.run(args, toy["env"], toy["env"], toy["fns"])
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert rc == 1
    assert "non-finite" in err and "losses/qf_loss" in err and "(seed 1)" in err
    chunk_end = payload["global_step"] + TOY["steps_per_chunk"] * TOY["num_envs"]
    assert f"in the chunk ending at global step {chunk_end:,}" in err
    assert err.strip().endswith(f"Last good checkpoint: {ckpt}")
    assert ckpt.read_bytes() == original  # the last good checkpoint is kept


def test_vmap_train_two_seeds():
    args = flowrl.Args(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256,
                       learning_starts=16, total_timesteps=48, hidden=16, expansion=1, num_eval_envs=2,
                       eval_max_steps=5)
    fns = flowrl.make_train(args, ToyBandit())
    assert fns.warmup_steps == 4 and fns.num_chunks == 6
    state, metrics, nonfinite = jax.jit(jax.vmap(fns.train))(jax.random.split(jax.random.PRNGKey(0), 2))
    assert metrics["losses/qf_loss"].shape == (2, 6) and metrics["eval/episodic_return"].shape == (2,)
    assert np.all(np.isnan(metrics["losses/qf_loss"][:, 0])) and np.all(np.isfinite(metrics["losses/qf_loss"][:, 1:]))
    assert np.all(np.asarray(state.step) == 12)
    actor = state.learner.params["actor"]["head"]["w"]
    assert not np.allclose(actor[0], actor[1])  # the seeds differ
    assert np.all(np.isfinite(metrics["losses/actor_loss"][:, 2:]))
    assert nonfinite["losses/qf_loss"].shape == (2, 6) and not any(np.any(v) for v in nonfinite.values())


# ------------------------------------------------------------------------------------ the real script on G1

def test_g1_smoke_run_and_resume(tmp_path):
    """python flowrl.py on the G1 env (CPU, tiny settings, one seed), then --resume to more steps. (Several seeds
    in one process run on the toy envs: tests/test_sharding.py, tests/test_shared_buffers.py; with impl='jax' the
    G1 env has no field that vmap leaves unmapped. A second seed here doubles the tracing of the evaluation, a
    while_loop batched over the seeds: 26 s instead of 11 s on 2 cores, in each of the two runs.)

    The resumed process must take its big compiled programs (init, chunk, evaluate) from the persistent
    compilation cache; both runs compile at XLA's lowest CPU optimisation level (subprocess_env.FAST_COMPILE).
    This is the G1 run of the command-line path that every script shares; sac.py's and ppo.py's G1 smoke tests
    run and resume in-process on one compile."""
    pytest.importorskip("mujoco.mjx")
    env = cpu_env(FAST_COMPILE, cache=tmp_path / "jax_cache")
    common = ["--num-envs", "2", "--num-seeds", "1", "--hidden", "32", "--expansion", "1", "--batch-size", "16",
              "--learning-starts", "16", "--updates-per-step", "1", "--steps-per-chunk", "8", "--buffer-size", "512",
              "--num-eval-envs", "2", "--eval-max-steps", "8", "--eval-every", "10000", "--checkpoint-every", "10000",
              "--impl", "jax"]
    script = [sys.executable, str(ROOT / "flowrl.py")]
    first = subprocess.run(script + common + ["--total-timesteps", "48"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "parameters: actor" in first.stdout
    # After the first row, one line of where the start-up went (run's docstring; docs/ALGORITHMS.md 7).
    startup = (r"\nstart-up: first row after \d+ s \(imports \d+ s, args \d+ s, env \d+ s, init \d+ s, compile \d+ s, "
               r"first chunk \d+ s; (\d+) programs from the compile cache\)\n")
    assert re.search(startup, first.stdout), first.stdout
    # and one of each program compiled up to it, with its parts (g1_window_env.compile_report)
    compiled_here = (r"\nstart-up compiles: init \d+ s \(trace \d+ s, lower \d+ s, XLA \d+ s\), "
                     r"chunk \d+ s \(trace \d+ s, lower \d+ s, XLA \d+ s\)[^\n]*\n")
    assert re.search(compiled_here, first.stdout), first.stdout
    # and, at the first evaluation, its program's compile (it first runs there, not in the start-up)
    first_eval = r"\nfirst evaluation after \d+ s: evaluate \d+ s \(trace \d+ s, lower \d+ s, {} \d+ s\)"
    assert re.search(first_eval.format("XLA"), first.stdout), first.stdout
    run_dirs = sorted((tmp_path / "runs").iterdir())
    assert [d.name.split("__")[:2] for d in run_dirs] == [["flowrl", "1"]]
    rows = {d: read_csv(d / "metrics.csv") for d in run_dirs}
    for d, r in rows.items():
        assert (d / CKPT).exists()
        assert [int(x["global_step"]) for x in r] == [16, 32, 48]  # the first chunk is all warm-up
        assert r[-1]["losses/qf_loss"] != ""
        header = list(r[0])
        for name in ["losses/qf_loss", "losses/actor_loss", "losses/qbeta_loss", "losses/value_loss",
                     "weights/ess", "eval/episodic_return", "eval/success_rate", "charts/nonfinite_transitions",
                     "reward_terms/window_contact_reward", "reward_terms/stand_reward"]:
            assert name in header, name
        for x in r:
            for k, v in x.items():
                if v != "":
                    assert math.isfinite(float(v)), (k, v)
        assert r[-1]["eval/episodic_return"] != ""

    def big_programs():  # the MJX-stepping programs (init, chunk, evaluate); eager ops leave small entries
        return {p.name for p in (tmp_path / "jax_cache").iterdir() if p.stat().st_size > 500_000}

    compiled = big_programs()
    assert len(compiled) >= 3, compiled
    second = subprocess.run(script + common + ["--total-timesteps", "80", "--resume",
                                               str(run_dirs[0] / CKPT)],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert sorted((tmp_path / "runs").iterdir()) == run_dirs  # same run dirs, appended
    for d in run_dirs:
        assert [int(x["global_step"]) for x in read_csv(d / "metrics.csv")] == [16, 32, 48, 64, 80]
        assert flowrl.read_checkpoint(str(d / CKPT))["global_step"] == 80
    assert big_programs() == compiled  # the resumed process compiled nothing new: all from the persistent cache
    assert int(re.search(startup, second.stdout)[1]) >= 1, second.stdout  # the chunk's program at least
    from_cache = r"\nstart-up compiles: chunk \d+ s \(trace \d+ s, lower \d+ s, from the cache \d+ s\)"
    assert re.search(from_cache, second.stdout), second.stdout  # no init: the checkpoint's state is loaded
    assert re.search(first_eval.format("from the cache"), second.stdout), second.stdout
