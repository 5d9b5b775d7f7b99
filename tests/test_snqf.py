"""Tests for snqf.py: the diff against flowrl.py is only the algorithmic change, the SNQF weights and loss,
argument checks, RSNorm over a chunk (replayed), and learning on the toy bandit through the real Python loop (CSV
and checkpoint)."""

import csv
import difflib
import math
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import rsnorm_replay  # noqa: E402
import snqf  # noqa: E402
import simba  # noqa: E402
from fast_jit import fast_jit  # noqa: E402
from layout import FENCE  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

# `diff flowrl.py snqf.py` may change at most this many lines ('<' plus '>'). The algorithmic change
# touches, on the FlowRL side: the algorithm box and the method's description in the header (~22 lines),
# 5 Args fields (5), the Q_beta*/V_beta* networks (4), the Q_beta*/V/expectile/gap-weight losses (~28),
# their 6 lines in `update` and, below the fence, their checks in validate_args (2); on the SNQF side the same
# places, shorter (~40). That was 123 lines when this was written, 122 after the re-layout of issue 21, 116 after
# the one-line Args help and shorter headers of issue 41; the bound leaves room for small wording edits, while
# any drift of the shared ~650 lines (buffer, chunk, the infrastructure below the fence) fails it, as does the
# section check below.
MAX_CHANGED_LINES = 140


def changed_lines(a: Path, b: Path) -> list:
    if shutil.which("diff"):
        out = subprocess.run(["diff", str(a), str(b)], capture_output=True, text=True).stdout
        return [line for line in out.splitlines() if line[:1] in "<>"]
    diff = difflib.ndiff(a.read_text().splitlines(), b.read_text().splitlines())
    return [line for line in diff if line[:1] in "-+"]


def test_diff_against_flowrl_is_only_the_algorithm():
    lines = changed_lines(ROOT / "flowrl.py", ROOT / "snqf.py")
    print(f"diff flowrl.py snqf.py: {len(lines)} changed lines")
    assert len(lines) <= MAX_CHANGED_LINES, "\n".join(lines)
    # The imports, the shared Args fields, the flow and critic functions, and everything from the replay buffer to
    # the end, bar the update's Q_beta*/V block, the actor_loss call's arguments and the method's own argument
    # checks, are byte-identical.
    flowrl, ours = (ROOT / "flowrl.py").read_text(), (ROOT / "snqf.py").read_text()
    sections = [("\nimport csv", "    lam: float"), ("    learning_rate: float", "\nTARGET_NETWORKS = "),
                ("\ndef q_values(", "\ndef weight_stats("), ("\ndef weight_stats(", "\n\n\n# --- "),
                ("# --- Replay buffer", '    metrics = {"losses/qf_loss"'),
                ('        learner = adam_step(tx, learner, "actor"', FENCE),
                (FENCE, "\ndef validate_args("), ("\ndef _flag(", "\nif __name__")]
    for start, end in sections:
        section = lambda text: text[text.index(start):text.index(end, text.index(start))]
        assert section(flowrl) == section(ours), start
    assert flowrl[flowrl.index("\nif __name__"):] == ours[ours.index("\nif __name__"):]
    # validate_args: the same checks up to and including --lam's; after it, only the method's own.
    common = lambda text: text[text.index("\ndef validate_args("):text.index('"--lam must be')]
    assert common(flowrl) == common(ours)
    own = ours[ours.index('"--lam must be'):ours.index("\ndef _flag(")].split("\n", 1)[1]
    assert own.count("_need(") == 1 and own.strip().startswith("_need(0 < args.alpha < math.inf"), own


def test_weights_are_a_softmax_with_mean_one():
    q = np.array([0.0, 1.0, 2.0, 5.0], np.float32)
    for relative, alpha in ((False, 2.0), (True, 0.7)):
        w = np.asarray(snqf.policy_weights(q, alpha, relative))
        scale = alpha * (q.std() + 1e-6) if relative else alpha
        expected = len(q) * np.exp(q / scale) / np.exp(q / scale).sum()
        np.testing.assert_allclose(w, expected, rtol=1e-5)
        np.testing.assert_allclose(w.mean(), 1.0, rtol=1e-6)
    # Relative alpha: invariant to rescaling Q as well as to shifting it.
    np.testing.assert_allclose(snqf.policy_weights(10 * q, 1.0, True), snqf.policy_weights(q, 1.0, True), rtol=1e-4)
    # Equal Q: uniform weights, no division by a zero std.
    np.testing.assert_allclose(snqf.policy_weights(np.full(5, 3.0, np.float32), 1.0, True), np.ones(5), rtol=1e-6)


def test_snqf_actor_loss_matches_numpy():
    args = snqf.Args(hidden=16, expansion=2)
    params = snqf.init_params(jax.random.PRNGKey(0), args, 4, 2)
    assert sorted(params) == ["actor", "critic"] and snqf.TARGET_NETWORKS == ("critic",)
    rng = np.random.default_rng(1)
    f32 = lambda x: np.asarray(x, np.float32)
    obs, action = f32(rng.standard_normal((8, 4))), f32(rng.uniform(-0.99, 0.99, (8, 2)))
    a0_pi, a0_cfm = f32(np.clip(rng.standard_normal((8, 2)), -1, 1)), f32(np.clip(rng.standard_normal((8, 2)), -1, 1))
    t = f32(rng.uniform(0, 1, 8))
    zeros = np.zeros(8, np.float32)
    batch = snqf.Batch(obs, action, zeros, obs, zeros)
    args = snqf.Args(lam=0.1, alpha=1.0, alpha_relative=True, flow_steps=1, cfm_target="pretanh", action_eps=1e-6)
    loss, aux = snqf.actor_loss(params["actor"], params["critic"], batch, a0_pi, a0_cfm, t, args)

    def q_np(a):
        return np.asarray(simba.apply_ensemble(params["critic"], np.concatenate([obs, a], -1)))[..., 0].min(0)

    def v_np(a, tt):
        return np.asarray(simba.apply(params["actor"], np.concatenate([obs, a, tt[:, None]], -1)))

    half = np.full(8, 0.5, np.float32)
    a_pi = np.tanh(a0_pi + v_np(a0_pi + 0.5 * v_np(a0_pi, 0 * half), half))
    q_bar = q_np(action)
    z = q_bar / (q_bar.std() + 1e-6)
    w = 8 * np.exp(z - z.max()) / np.exp(z - z.max()).sum()
    a = np.arctanh(np.clip(action, -1 + 1e-6, 1 - 1e-6))
    a_t = t[:, None] * a + (1 - t[:, None]) * a0_cfm
    cfm = np.sum((v_np(a_t, t) - (a - a0_cfm)) ** 2, -1)
    np.testing.assert_allclose(loss, -q_np(a_pi).mean() + 0.1 * np.mean(w * cfm), rtol=1e-5)
    np.testing.assert_allclose(aux["weights"], w, rtol=1e-4)


@pytest.mark.parametrize("overrides, flag", [
    (dict(alpha=0.0), "--alpha"), (dict(alpha=float("inf")), "--alpha"), (dict(lam=-1.0), "--lam"),
    (dict(batch_size=2_000_000), "--batch-size"), (dict(num_envs=0), "--num-envs"),
    (dict(learning_starts=10), "--learning-starts"),
])
def test_validate_args_rejects(overrides, flag):
    with pytest.raises(ValueError, match=flag):
        snqf.validate_args(snqf.Args(**overrides))


def test_validate_defaults_and_cli():
    snqf.validate_args(snqf.Args())
    snqf.validate_args(snqf.Args(num_envs=1, updates_per_step=1, batch_size=256))
    assert not hasattr(snqf.Args(), "expectile")
    env = cpu_env()
    out = subprocess.run([sys.executable, str(ROOT / "snqf.py"), "--alpha", "-1"], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode != 0 and "--alpha must be a positive finite number" in out.stderr
    out = subprocess.run([sys.executable, str(ROOT / "snqf.py"), "--help"], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 0 and "--alpha-relative" in out.stdout and "--expectile" not in out.stdout


@pytest.fixture(scope="module")
def small():
    """A small snqf.py on the toy bandit: its compiled chunk and the state after two chunks (the warm-up's, then one
    that updates)."""
    args = snqf.Args(num_envs=4, updates_per_step=2, batch_size=16, steps_per_chunk=4, buffer_size=512,
                     learning_starts=16, hidden=16, expansion=1)
    env = ToyBandit()
    fns = snqf.make_train(args, env)
    state = fast_jit(fns.init)(jax.random.PRNGKey(3))
    chunk = fast_jit(fns.chunk)
    for _ in range(2):
        state, (metrics, nonfinite) = chunk(state)
        assert not any(bool(v) for v in nonfinite.values())
    return dict(args=args, env=env, chunk=chunk, state=state, metrics=metrics)


def test_chunk_updates_rsnorm_over_the_observations_it_collects(small):
    """Issue 41's gap: a chunk that kept state.obs_norm as it was would pass the learning tests (the toy's observations
    are of unit scale). After two chunks (the warm-up's, then one that updates), the RSNorm state is the merge of the
    prior (count 1e-4, mean 0, var 1) with every observation collected, which the buffer holds in order, in float64
    numpy; and is that of simba.rsnorm_update applied batched step by batched step."""
    args, state, metrics = small["args"], small["state"], small["metrics"]
    assert np.isfinite(metrics["losses/qf_loss"])  # the second chunk updated
    n = 2 * args.steps_per_chunk * args.num_envs
    assert int(state.buffer.size) == n
    obs = np.asarray(state.buffer.obs[:n], np.float64)
    eps, mean, var = 1e-4, obs.mean(0), obs.var(0)
    want_mean = n * mean / (n + eps)
    want_var = (eps + n * var + np.square(mean) * eps * n / (n + eps)) / (n + eps)
    np.testing.assert_allclose(float(state.obs_norm.count), n + eps, rtol=1e-6)
    np.testing.assert_allclose(state.obs_norm.mean, want_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state.obs_norm.var, want_var, rtol=1e-5)
    assert np.all(np.abs(want_var - 1.0) > 0.2)  # U(-1, 1) observations: var 1/3, far from the prior's 1
    norm = simba.rsnorm_init(obs.shape[1])
    for k in range(0, n, args.num_envs):
        norm = simba.rsnorm_update(norm, state.buffer.obs[k:k + args.num_envs])
    for a, b in zip(norm, state.obs_norm, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_chunk_replays_rsnorm_and_acts_on_the_updated_statistics(small):
    """Issue 42: two chunks from the state after the warm-up, each with a fresh RSNorm and first observations
    100 + 50 s, replayed step by step from the buffer rows they wrote (tests/rsnorm_replay.py, the replay of
    flowrl.py's and sac.py's chunks too): the statistics are simba.rsnorm_update folded over each step's
    observations, and the first step's actions are the policy's on its observations normalised with the statistics
    that step's batch gave, not with the chunk's first or last ones. In the second chunk env 0 starts on a NaN
    observation: the first batch is left out of RSNorm whole, the other envs act on the fresh statistics, and the
    later steps count."""
    chunk = rsnorm_replay.with_seed_axis(small["chunk"])
    state = jax.tree.map(lambda x: x[None], small["state"])
    _, state, _ = rsnorm_replay.check_chunk(snqf, small["args"], small["env"], chunk, state)
    rsnorm_replay.check_chunk(snqf, small["args"], small["env"], chunk, state, nan_seeds=(0,))


TOY = dict(num_envs=16, updates_per_step=4, batch_size=128, steps_per_chunk=25, buffer_size=20_000,
           learning_starts=256, total_timesteps=4000, hidden=64, num_eval_envs=8, eval_every=2000,
           checkpoint_every=2000, gamma=0.5, learning_rate=1e-3)


def test_snqf_learns_toy_bandit(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = snqf.Args(**TOY)
    env = ToyBandit()
    fns = snqf.make_train(args, env)
    assert snqf.run(args, env, env, fns) == 0
    (run_dir,) = (tmp_path / "runs").iterdir()
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert "losses/qbeta_loss" not in rows[0] and "weights/ess" in rows[0]
    for r in rows:
        for k, v in r.items():
            if v != "":
                assert math.isfinite(float(v)), (k, v)
    np.testing.assert_allclose(float(rows[-1]["weights/mean"]), 1.0, rtol=1e-4)  # self-normalised: always true,
    # so also: the weights are not uniform (ESS well below 1, the best buffer action weighted > 1.2x the mean) and
    # not collapsed onto a few samples (ESS 0.5-0.9 here; a Gaussian Qbar would give exp(-1) = 0.37 at alpha 1).
    for r in rows[1:]:
        assert 0.3 < float(r["weights/ess"]) < 0.95 and float(r["weights/max"]) > 1.2, r
    template = jax.eval_shape(jax.vmap(fns.init), jax.random.PRNGKey(0)[None])
    state = snqf.load_checkpoints(str(run_dir / "checkpoint.safetensors"), template)[0]
    actor = jax.tree.map(lambda x: x[0], state.learner.params["actor"])
    obs_norm = jax.tree.map(lambda x: x[0], state.obs_norm)
    obs = jax.random.uniform(jax.random.PRNGKey(42), (2000, 3), minval=-1.0, maxval=1.0)
    action = snqf.flow_action(actor, simba.rsnorm_apply(obs_norm, obs), jnp.zeros((2000, 2)), 1)
    mse = float(jnp.mean(jnp.sum((action - ToyBandit.optimal_action(obs)) ** 2, -1)))
    print(f"SNQF toy deterministic-action MSE {mse:.4f} (random policy 0.833)")
    assert mse < 0.05, mse
