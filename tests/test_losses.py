"""FlowRL's and SNQF's policy objectives side by side, on identical parameters and batches: the shared
Q-maximisation term, the weighted CFM terms and when they coincide, the behaviour of each weighting,
stop-gradients, numpy transcriptions, and the networks each method trains."""

import importlib.util
import inspect
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import flowrl  # noqa: E402
import simba  # noqa: E402
import snqf  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

OBS, ACT, B, H, LAM = 4, 2, 8, 16, 0.1


@pytest.fixture(scope="module")
def setup():
    args = flowrl.Args(hidden=H, expansion=2)
    params = flowrl.init_params(jax.random.PRNGKey(0), args, OBS, ACT)
    params["qbeta"] = simba.init_ensemble(jax.random.PRNGKey(1), 2, OBS + ACT, 1, hidden=H, num_blocks=3, expansion=2)
    rng = np.random.default_rng(0)
    f32 = lambda x: np.asarray(x, np.float32)
    action = f32(rng.uniform(-0.99, 0.99, (B, ACT)))
    batch = dict(obs=f32(rng.standard_normal((B, OBS))), action=action,
                 endpoint=np.asarray(flowrl.cfm_endpoint(action, "pretanh", 1e-6)),
                 a0_pi=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)),
                 a0_cfm=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)), t=f32(rng.uniform(0, 1, B)))
    return params, batch


def as_batch(mod, b):
    """The actor losses read obs and action; the rest of the Batch is filler."""
    zeros = np.zeros(len(b["obs"]), np.float32)
    return mod.Batch(b["obs"], b["action"], zeros, b["obs"], zeros)


def flowrl_loss(p, b, actor=None, critic=None, qbeta=None, lam=LAM):
    args = flowrl.Args(lam=lam, weight_min=1e-3, weight_max=1.0, flow_steps=1, cfm_target="pretanh", action_eps=1e-6)
    np.testing.assert_array_equal(flowrl.cfm_endpoint(b["action"], args.cfm_target, args.action_eps), b["endpoint"])
    return flowrl.actor_loss(p["actor"] if actor is None else actor, p["critic"] if critic is None else critic,
                             p["qbeta"] if qbeta is None else qbeta, as_batch(flowrl, b), b["a0_pi"], b["a0_cfm"],
                             b["t"], args)


def snqf_loss(p, b, actor=None, critic=None, alpha=1.0, relative=True, lam=LAM):
    args = snqf.Args(lam=lam, alpha=alpha, alpha_relative=relative, flow_steps=1, cfm_target="pretanh",
                     action_eps=1e-6)
    return snqf.actor_loss(p["actor"] if actor is None else actor, p["critic"] if critic is None else critic,
                           as_batch(snqf, b), b["a0_pi"], b["a0_cfm"], b["t"], args)


def q_term(p, b, critic=None):
    critic = p["critic"] if critic is None else critic
    action = flowrl.flow_action(p["actor"], b["obs"], b["a0_pi"], 1)
    return -jnp.mean(jnp.min(flowrl.q_values(critic, b["obs"], action), 0))


def constant_head(twins, value):
    """Twin critics whose output is `value` everywhere (zero head weights)."""
    head = {"w": jnp.zeros_like(twins["head"]["w"]), "b": jnp.full_like(twins["head"]["b"], value)}
    return {**twins, "head": head}


SHARED = ["q_values", "velocity", "flow_action", "flow_noise", "cfm_endpoint", "cfm_interpolation", "cfm_per_sample",
          "critic_loss", "weight_stats", "buffer_init", "buffer_add", "buffer_sample"]


def shared_outputs(mod, p, b):
    """Every SHARED function of `mod` called on the same inputs: name -> output."""
    rng = np.random.default_rng(5)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    target = simba.init_ensemble(jax.random.PRNGKey(2), 2, OBS + ACT, 1, hidden=H, num_blocks=3, expansion=2)
    reward, next_obs, done = f32(rng.standard_normal(B)), f32(rng.standard_normal((B, OBS))), f32(rng.integers(0, 2, B))
    edge = f32([[-1.0, -0.999], [0.0, 0.5], [0.999, 1.0]])  # cfm_endpoint's clip binds at the bounds
    buffer = mod.buffer_init(6, OBS, ACT)
    obs_bad = b["obs"].copy()
    obs_bad[1, 0] = np.nan  # one row for the scratch row
    buffer, dropped = mod.buffer_add(buffer, obs_bad, b["action"], reward, next_obs, done)
    return {
        "q_values": mod.q_values(p["critic"], b["obs"], b["action"]),
        "velocity": mod.velocity(p["actor"], b["obs"], b["action"], b["t"]),
        "flow_action": mod.flow_action(p["actor"], b["obs"], b["a0_pi"], 2),
        "flow_noise": mod.flow_noise(jax.random.PRNGKey(4), (256, ACT)),  # N(0, 1): values beyond +-1 and +-2
        "cfm_endpoint": (mod.cfm_endpoint(edge, "pretanh", 1e-6), mod.cfm_endpoint(edge, "squashed", 1e-6)),
        "cfm_interpolation": mod.cfm_interpolation(b["endpoint"], b["a0_cfm"], b["t"]),
        "cfm_per_sample": mod.cfm_per_sample(p["actor"], b["obs"], b["endpoint"], b["a0_cfm"], b["t"]),
        "critic_loss": mod.critic_loss(p["critic"], target, p["actor"], mod.Batch(b["obs"], b["action"], reward,
                                       next_obs, done), b["a0_pi"], mod.Args(gamma=0.9, flow_steps=1)),
        # (target twins that differ: min and max differ too)
        "weight_stats": mod.weight_stats(jnp.asarray(f32(rng.uniform(0, 2, B)))),
        "buffer_init": mod.buffer_init(3, OBS, ACT),
        "buffer_add": (buffer, dropped),
        "buffer_sample": mod.buffer_sample(buffer, jax.random.PRNGKey(6), 16),
    }


def shared_differences(a, b, p, batch):
    """Names of the SHARED functions whose source text (constants and names included, unlike __code__.co_code)
    or whose outputs on the same inputs differ between modules a and b."""
    diffs = [f"{n} (source)" for n in SHARED if inspect.getsource(getattr(a, n)) != inspect.getsource(getattr(b, n))]
    out_a, out_b = shared_outputs(a, p, batch), shared_outputs(b, p, batch)
    assert sorted(out_a) == sorted(SHARED)
    for n in SHARED:
        la, lb = jax.tree.leaves(out_a[n]), jax.tree.leaves(out_b[n])
        if len(la) != len(lb) or not all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
                                         for x, y in zip(la, lb)):
            diffs.append(f"{n} (output)")
    return sorted(diffs)


def test_shared_building_blocks_are_the_same_functions(setup):
    assert shared_differences(flowrl, snqf, *setup) == []


def test_the_shared_check_catches_a_copy_with_other_constants_and_names(setup, tmp_path):
    """The copy of snqf.py the old check (bytecode only) let through: flow_noise clipping at 2, critic_loss taking
    the max over the target twins."""
    source = (ROOT / "snqf.py").read_text()
    changes = [("jnp.clip(jax.random.normal(key, shape), -1.0, 1.0)",
                "jnp.clip(jax.random.normal(key, shape), -2.0, 2.0)"),
               ("next_q = jnp.min(q_values(target_critic_params", "next_q = jnp.max(q_values(target_critic_params")]
    for old, new in changes:
        assert source.count(old) == 1, old
        source = source.replace(old, new)
    path = tmp_path / "snqf_changed.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("snqf_changed", path)
    changed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(changed)
    for n in ("flow_noise", "critic_loss"):  # what the old check compared: equal, a constant and a name differ
        assert getattr(flowrl, n).__code__.co_code == getattr(changed, n).__code__.co_code
    assert shared_differences(flowrl, changed, *setup) == [
        "critic_loss (output)", "critic_loss (source)", "flow_noise (output)", "flow_noise (source)"]


def test_q_maximisation_terms_are_identical(setup):
    p, b = setup
    f_loss, f_aux = flowrl_loss(p, b)
    s_loss, s_aux = snqf_loss(p, b)
    np.testing.assert_allclose(f_aux["cfm"], s_aux["cfm"], rtol=1e-6)  # same CFM per sample
    f_q = f_loss - jnp.mean(f_aux["weights"] * f_aux["cfm"])
    s_q = s_loss - LAM * jnp.mean(s_aux["weights"] * s_aux["cfm"])
    np.testing.assert_allclose(f_q, q_term(p, b), rtol=1e-5)
    np.testing.assert_allclose(s_q, q_term(p, b), rtol=1e-5)


def test_weighted_cfm_terms_agree_when_weights_are_equal(setup):
    p, b = setup
    # Constant Q and Q_beta*: every FlowRL gap is the same (weight lambda), every SNQF weight is 1.
    same = {**p, "critic": constant_head(p["critic"], 2.0), "qbeta": constant_head(p["qbeta"], 3.0)}
    f_loss, f_aux = flowrl_loss(same, b)
    s_loss, s_aux = snqf_loss(same, b)
    np.testing.assert_allclose(f_aux["weights"], LAM, rtol=1e-6)
    np.testing.assert_allclose(s_aux["weights"], 1.0, rtol=1e-6)
    unweighted = LAM * np.mean(f_aux["cfm"])
    np.testing.assert_allclose(f_loss, -2.0 + unweighted, rtol=1e-5)
    np.testing.assert_allclose(s_loss, -2.0 + unweighted, rtol=1e-5)
    np.testing.assert_allclose(f_loss, s_loss, rtol=1e-6)


def test_snqf_weights_shift_invariance_and_temperature_limits():
    q = jnp.array([0.3, -1.0, 2.5, 0.0, 1.7, -0.4])
    for relative in (True, False):
        np.testing.assert_allclose(snqf.policy_weights(q + 100.0, 1.0, relative),
                                   snqf.policy_weights(q, 1.0, relative), rtol=1e-4)
        np.testing.assert_allclose(snqf.policy_weights(q, 1e6, relative), np.ones(6), atol=1e-4)  # -> uniform
        w = np.asarray(snqf.policy_weights(q, 1e-3, relative))  # -> all mass on the best buffer action
        np.testing.assert_allclose(w[2], 6.0, rtol=1e-5)
        assert np.all(np.delete(w, 2) < 1e-5)
    ess = lambda w: float(flowrl.weight_stats(w)["weights/ess"])
    assert ess(snqf.policy_weights(q, 10.0, True)) > ess(snqf.policy_weights(q, 1.0, True)) > \
        ess(snqf.policy_weights(q, 0.1, True))


def test_flowrl_weight_floor_is_what_the_formula_gives():
    q_pi = jnp.zeros(5)
    q_beta = jnp.array([-2.0, 0.0, 1.0, 4.0, 0.5])
    gap = np.maximum(np.asarray(q_beta), 0.0)
    w = np.asarray(flowrl.policy_weights(q_beta, q_pi, 0.1, 1e-3, 1.0))
    # Samples with gap <= 0 have relu 0: weight lambda exp(-mean relu(gap)), clipped; that is the batch minimum.
    floor = np.clip(0.1 * np.exp(-gap.mean()), 1e-3, 1.0)
    np.testing.assert_allclose(w[:2], floor, rtol=1e-6)
    np.testing.assert_allclose(w.min(), floor, rtol=1e-6)
    np.testing.assert_allclose(w, np.clip(0.1 * np.exp(gap - gap.mean()), 1e-3, 1.0), rtol=1e-6)
    # With a tiny lambda the clip's floor 1e-3 binds for all but large gaps.
    w = np.asarray(flowrl.policy_weights(q_beta, q_pi, 1e-5, 1e-3, 1.0))
    np.testing.assert_array_equal(w[:3], np.float32(1e-3))
    # Unlike SNQF's, FlowRL's weights do not sum to B: they are bounded by [1e-3, 1].
    assert w.mean() < 1.0


def test_no_gradient_into_critics_through_the_weights(setup):
    p, b = setup
    g_ref = jax.grad(lambda c: q_term(p, b, critic=c))(p["critic"])
    g_f = jax.grad(lambda c: flowrl_loss(p, b, critic=c)[0])(p["critic"])
    g_s = jax.grad(lambda c: snqf_loss(p, b, critic=c)[0])(p["critic"])  # SNQF's weights read this critic
    for ref, f, s in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_f), jax.tree.leaves(g_s)):
        np.testing.assert_allclose(f, ref, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(s, ref, rtol=1e-6, atol=1e-9)
    g_qbeta = jax.grad(lambda q: flowrl_loss(p, b, qbeta=q)[0])(p["qbeta"])
    assert all(np.all(np.asarray(g) == 0) for g in jax.tree.leaves(g_qbeta))


def test_numpy_transcriptions_of_both_losses(setup):
    p, b = setup
    obs, action, end, a0, t = b["obs"], b["action"], b["endpoint"], b["a0_cfm"], b["t"]

    def q_np(params, a):
        return np.asarray(simba.apply_ensemble(params, np.concatenate([obs, a], -1)))[..., 0].min(0)

    def v_np(a, tt):
        return np.asarray(simba.apply(p["actor"], np.concatenate([obs, a, tt[:, None]], -1)))

    half = np.full(B, 0.5, np.float32)
    a_pi = np.tanh(b["a0_pi"] + v_np(b["a0_pi"] + 0.5 * v_np(b["a0_pi"], 0 * half), half))
    q_pi = q_np(p["critic"], a_pi)
    a_t = t[:, None] * end + (1 - t[:, None]) * a0
    cfm = np.sum((v_np(a_t, t) - (end - a0)) ** 2, -1)
    gap = np.maximum(q_np(p["qbeta"], action) - q_pi, 0)
    w_flowrl = np.clip(LAM * np.exp(gap - gap.mean()), 1e-3, 1.0)
    q_bar = q_np(p["critic"], action)
    for alpha, relative in ((1.0, True), (0.05, False)):
        z = q_bar / (alpha * (q_bar.std() + 1e-6) if relative else alpha)
        w_snqf = B * np.exp(z - z.max()) / np.exp(z - z.max()).sum()
        np.testing.assert_allclose(snqf_loss(p, b, alpha=alpha, relative=relative)[0],
                                   -q_pi.mean() + LAM * np.mean(w_snqf * cfm), rtol=1e-5)
    np.testing.assert_allclose(flowrl_loss(p, b)[0], -q_pi.mean() + np.mean(w_flowrl * cfm), rtol=1e-5)


def test_five_networks_against_three():
    env = ToyBandit()
    kw = dict(hidden=H, expansion=2, num_envs=2, batch_size=8, learning_starts=8, buffer_size=64,
              total_timesteps=64, steps_per_chunk=2, updates_per_step=1, num_eval_envs=1)
    f_state = jax.eval_shape(flowrl.make_train(flowrl.Args(**kw), env).init, jax.random.PRNGKey(0))
    s_state = jax.eval_shape(snqf.make_train(snqf.Args(**kw), env).init, jax.random.PRNGKey(0))
    f, s = f_state.learner, s_state.learner
    assert sorted(f.params) == ["actor", "critic", "qbeta", "vbeta"] and sorted(f.target_params) == ["critic", "qbeta"]
    assert sorted(s.params) == ["actor", "critic"] and sorted(s.target_params) == ["critic"]
    # docs/ALGORITHMS.md's count: policy, Q, Q target, Q_beta*, V_beta* (five) against policy, Q, Q target (three).
    # (FlowRL also keeps a target of Q_beta*, as the reference code; twins are one stacked tree each.)
    count = lambda learner: len(learner.params) + ("critic" in learner.target_params)
    assert (count(f), count(s)) == (5, 3)
    n = simba.num_params
    assert n(f.params["actor"]) == n(s.params["actor"]) and n(f.params["critic"]) == n(s.params["critic"])
    assert n(f.params["qbeta"]) == n(f.params["critic"])  # Q_beta* mirrors the critic
    extra = n(f.params["qbeta"]) + n(f.params["vbeta"])
    assert n(f.params) == n(s.params) + extra
    assert n(f.target_params) == n(s.target_params) + n(f.params["qbeta"])
    assert n(f.opt_state) > n(s.opt_state)  # one Adam state per trained network
    print(f"parameters: FlowRL {n(f.params):,} trained + {n(f.target_params):,} target; "
          f"SNQF {n(s.params):,} trained + {n(s.target_params):,} target")
