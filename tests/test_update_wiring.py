"""FlowRL's and SNQF's `update` against a hand-written sequence of optimiser steps (as tests/test_sac.py does for
sac.py): on a fixed batch and fixed parameters, which networks move on a critic-only and on a policy step, the
order of the steps (V_beta* reads the Q_beta* TARGET, the actor reads the JUST-UPDATED critic and Q_beta*), the
Polyak convention (target <- 0.05 target + 0.95 online, on policy steps only), Q_beta* starting as a copy of the
critic, and the policy_frequency schedule of a whole chunk.

The losses themselves are the scripts' (tests/test_flowrl.py, test_snqf.py and test_losses.py compare them with
numpy); what is checked here is how `update` wires them. Every wiring choice comes with a partner assertion that
the plausible alternative (the old critic, the online Q_beta*, the other Polyak convention, ...) gives a
measurably different result on this batch, so that the comparison could fail."""

import functools
import importlib
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from fast_jit import fast_jit  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

OBS, ACT, B = 5, 3, 16
SMALL = dict(hidden=16, expansion=2, critic_blocks=1, actor_blocks=1, gamma=0.9, learning_rate=1e-3)
EXTRA = {"flowrl": dict(value_blocks=1), "snqf": dict()}
TOL = dict(rtol=1e-4, atol=1e-6)


def leaves_close(a, b, **kw):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **kw)


def leaves_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def max_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def differs(a, b, what):
    """The partner of a wiring assertion: the alternative is distinguishable at the tolerance used."""
    d = max_diff(a, b)
    assert d > 100 * TOL["atol"], f"{what}: the alternative differs by only {d:.2e}, the test could not tell"


def adam(tx, params, opt_state, grads):
    """One optimiser step, written out (not the scripts' adam_step)."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def manual(name, mod, args, tx, batch, learner, key):
    """The update written out step by step -> {"critic step": params after the critic-side steps, "policy step":
    params after the actor step, "targets": after Polyak}, and the same under deliberate departures (partners):
    "actor reads old critic", "actor reads old qbeta", "value reads online qbeta", "other polyak convention"."""
    k_next, k_pi, k_cfm, k_t = jax.random.split(key, 4)
    p, tp, opt = dict(learner.params), learner.target_params, dict(learner.opt_state)
    shape = batch.action.shape
    out = {}
    g = jax.grad(lambda c: mod.critic_loss(c, tp["critic"], p["actor"], batch, mod.flow_noise(k_next, shape),
                                           args)[0])(p["critic"])
    new = {**p}
    new["critic"], opt["critic"] = adam(tx, p["critic"], opt["critic"], g)
    if name == "flowrl":
        # Q_beta* towards r + gamma V_beta*(s') with V_beta* as it was; then V_beta* towards the Q_beta* TARGET.
        g = jax.grad(mod.qbeta_loss)(p["qbeta"], p["vbeta"], batch, args)
        new["qbeta"], opt["qbeta"] = adam(tx, p["qbeta"], opt["qbeta"], g)

        def value_step(qbeta):
            g = jax.grad(mod.value_loss)(p["vbeta"], qbeta, batch, args)
            return adam(tx, p["vbeta"], opt["vbeta"], g)[0]

        new["vbeta"] = value_step(tp["qbeta"])
        out["value reads online qbeta"] = value_step(new["qbeta"])
    out["critic step"] = dict(new)
    noises = (mod.flow_noise(k_pi, shape), mod.flow_noise(k_cfm, shape), jax.random.uniform(k_t, batch.reward.shape))

    def actor_step(critic, qbeta=None):
        if name == "flowrl":
            def loss(a):
                return mod.actor_loss(a, critic, qbeta, batch, *noises, args)[0]
        else:
            def loss(a):
                return mod.actor_loss(a, critic, batch, *noises, args)[0]
        return adam(tx, p["actor"], opt["actor"], jax.grad(loss)(p["actor"]))[0]

    new["actor"] = actor_step(new["critic"], new.get("qbeta"))
    out["actor reads old critic"] = actor_step(p["critic"], new.get("qbeta"))
    if name == "flowrl":
        out["actor reads old qbeta"] = actor_step(new["critic"], p["qbeta"])
    out["policy step"] = new

    def polyak(keep, online):
        return {n: jax.tree.map(lambda t, o: keep * t + online * o, tp[n], new[n]) for n in tp}

    out["targets"] = polyak(0.05, 0.95)
    out["other polyak convention"] = polyak(0.95, 0.05)
    return out


def fixed_batch(mod):
    """The fixed minibatch of B transitions every test here updates on."""
    rng = np.random.default_rng(0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return mod.Batch(f32(rng.standard_normal((B, OBS))), f32(rng.uniform(-0.99, 0.99, (B, ACT))),
                     f32(rng.standard_normal(B)), f32(rng.standard_normal((B, OBS))), f32(rng.integers(0, 2, B)))


def fresh_learner(mod, tx, params):
    """A Learner as the scripts' init builds it: targets equal to their networks, Adam's state fresh."""
    return mod.Learner(params, {n: params[n] for n in mod.TARGET_NETWORKS}, {n: tx.init(p) for n, p in params.items()})


@functools.cache
def setup(name):
    mod = importlib.import_module(name)
    args = mod.Args(**SMALL, **EXTRA[name])
    tx = optax.flatten(optax.adam(args.learning_rate))
    batch = fixed_batch(mod)
    init = fast_jit(lambda k: mod.init_params(k, args, OBS, ACT))
    learner = fresh_learner(mod, tx, init(jax.random.PRNGKey(0)))
    upd = fast_jit(functools.partial(mod.update, args, tx))
    # One update first, so that Adam's moments are non-zero (its first step is sign(g) lr, which would hide a
    # wrong gradient behind the right sign); then targets, and for FlowRL Q_beta*, that differ from their
    # online networks, so that reading the wrong one shows.
    learner = upd(learner, batch, jax.random.PRNGKey(11), jnp.bool_(True))[0]
    others = [init(jax.random.PRNGKey(k))["critic"] for k in (1, 2, 3)]
    params = dict(learner.params)
    if name == "flowrl":
        params["qbeta"] = others[0]
    targets = {n: others[1 + i] for i, n in enumerate(mod.TARGET_NETWORKS)}
    learner = learner._replace(params=params, target_params=targets)
    key = jax.random.PRNGKey(7)
    want = fast_jit(functools.partial(manual, name, mod, args, tx, batch))(learner, key)
    return mod, tx, batch, learner, upd, key, want


@pytest.mark.parametrize("name", ["flowrl", "snqf"])
def test_policy_step_is_the_hand_written_sequence(name):
    mod, tx, batch, learner, upd, key, want = setup(name)
    assert mod.Args().target_update_rate == 0.95  # the reference convention the manual sequence writes out
    out, metrics, policy_metrics = upd(learner, batch, key, jnp.bool_(True))
    for n in want["policy step"]:
        leaves_close(out.params[n], want["policy step"][n], **TOL)
    for n in want["targets"]:
        leaves_close(out.target_params[n], want["targets"][n], rtol=1e-5, atol=1e-7)
    assert sorted(out.target_params) == sorted(mod.TARGET_NETWORKS)
    assert all(float(v) != 0 for v in policy_metrics.values())  # the policy step ran
    for n in learner.params:  # every network moved
        differs(out.params[n], learner.params[n], f"{n} after a policy step")
    # Partners: each alternative wiring gives another result here.
    differs(want["actor reads old critic"], out.params["actor"], "actor on the critic before its step")
    differs(want["other polyak convention"], out.target_params, "Polyak target <- 0.95 target + 0.05 online")
    if name == "flowrl":
        differs(want["value reads online qbeta"], out.params["vbeta"], "V_beta* on the online Q_beta*")
        differs(want["actor reads old qbeta"], out.params["actor"], "actor's weights from the Q_beta* before its step")


@pytest.mark.parametrize("name", ["flowrl", "snqf"])
def test_critic_only_step_moves_only_the_critics(name):
    mod, tx, batch, learner, upd, key, want = setup(name)
    out, _, policy_metrics = upd(learner, batch, key, jnp.bool_(False))
    critics = ("critic", "qbeta", "vbeta") if name == "flowrl" else ("critic",)
    for n in learner.params:
        if n in critics:
            leaves_close(out.params[n], want["critic step"][n], **TOL)
            differs(out.params[n], learner.params[n], f"{n} on a critic-only step")
        else:
            leaves_equal(out.params[n], learner.params[n])
            leaves_equal(out.opt_state[n], learner.opt_state[n])
    leaves_equal(out.target_params, learner.target_params)  # no Polyak step without a policy step
    assert all(float(v) == 0 for v in policy_metrics.values())


# ---------------------------------------------------------------- the schedule over a chunk

SCHEDULE = dict(hidden=8, expansion=1, critic_blocks=1, actor_blocks=1, num_envs=4, batch_size=8, buffer_size=64,
                learning_starts=8, total_timesteps=64, num_eval_envs=1, updates_per_step=2, steps_per_chunk=4,
                policy_frequency=4)


@pytest.mark.parametrize("name", ["flowrl"])
def test_policy_frequency_schedule_of_a_chunk(name, monkeypatch):
    """Update number k of a chunk (k = i * updates_per_step + j at env step i) is a policy step iff
    k % policy_frequency == 0; the actor and the targets move on exactly those updates, the critic on all.
    Also, from the script's own `init`: Q_beta* starts as a copy of the critic, every target as its network.
    (snqf.py's learn and chunk are byte-identical to flowrl.py's: tests/test_snqf.py checks that, so
    one compile of this chunk, FlowRL's, covers both.)"""
    mod = importlib.import_module(name)
    calls = []
    real = mod.update

    def moved(a, b):
        return jnp.any(jnp.stack([jnp.any(x != y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))]))

    def recording(args, tx, learner, batch, key, do_policy):
        out = real(args, tx, learner, batch, key, do_policy)
        new = out[0]
        jax.debug.callback(lambda *v: calls.append(tuple(bool(x) for x in v)), do_policy,
                           moved(new.params["actor"], learner.params["actor"]),
                           moved(new.target_params, learner.target_params),
                           moved(new.params["critic"], learner.params["critic"]), ordered=True)
        return out

    monkeypatch.setattr(mod, "update", recording)
    args = mod.Args(**SCHEDULE, **EXTRA[name])
    fns = mod.make_train(args, ToyBandit())
    state = fast_jit(fns.init)(jax.random.PRNGKey(0))
    if name == "flowrl":  # the official code's hard_update(critic_buffer, critic)
        leaves_equal(state.learner.params["qbeta"], state.learner.params["critic"])
    for n in mod.TARGET_NETWORKS:
        leaves_equal(state.learner.target_params[n], state.learner.params[n])
    chunk = fast_jit(fns.chunk)
    for _ in range(2):  # the warm-up chunk (updates computed, then discarded) and a learning chunk
        state, _ = chunk(state)
    jax.effects_barrier()
    n = args.steps_per_chunk * args.updates_per_step
    expected = [k % args.policy_frequency == 0 for k in range(n)] * 2
    assert [c[0] for c in calls] == expected == [True, False, False, False] * 4
    assert [c[1] for c in calls] == expected  # the actor moves on policy updates only
    assert [c[2] for c in calls] == expected  # so do the targets
    assert all(c[3] for c in calls)  # the critic on every update


GUARD = dict(hidden=8, expansion=1, critic_blocks=1, actor_blocks=1, num_envs=4, batch_size=8, buffer_size=64,
             learning_starts=8, total_timesteps=64, num_eval_envs=1, updates_per_step=1, steps_per_chunk=1,
             policy_frequency=1)  # one update per chunk: the first chunk's is the warm-up's, the second learns


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac"])
def test_chunk_guard_undoes_a_chunk_that_ends_with_a_non_finite_parameter(name, monkeypatch):
    """The chunk's guard, once per chunk: an update whose losses are finite can still step a parameter to NaN; the
    chunk that ends so is undone as a whole (parameters, targets and Adam state back to the chunk's start) and names
    the network (params/actor) and no loss. In the warm-up, whose updates are undone anyway, nothing is named. The
    same chunk with the script's own update keeps its learner."""
    mod = importlib.import_module(name)
    args = mod.Args(**GUARD, **EXTRA.get(name, {}))
    env = ToyBandit()
    clean = mod.make_train(args, env)
    state = fast_jit(clean.init)(jax.random.PRNGKey(0))
    assert clean.warmup_steps == 2
    state, _ = fast_jit(clean.chunk)(state)
    kept, (_, nonfinite) = fast_jit(clean.chunk)(state)
    assert not any(bool(v) for v in nonfinite.values())
    differs(kept.learner.params, state.learner.params, "the learner after a learning chunk")

    real = mod.update

    def poisoning(args, tx, learner, batch, key, do_policy):  # the update, then a NaN in the actor; losses finite
        learner, metrics, policy_metrics = real(args, tx, learner, batch, key, do_policy)
        actor = jax.tree.map(lambda x: x.at[(0,) * x.ndim].set(jnp.nan), learner.params["actor"])
        return learner._replace(params={**learner.params, "actor": actor}), metrics, policy_metrics

    monkeypatch.setattr(mod, "update", poisoning)
    fns = mod.make_train(args, env)
    chunk = fast_jit(fns.chunk)
    state = fast_jit(fns.init)(jax.random.PRNGKey(0))
    state, (metrics, nonfinite) = chunk(state)  # the warm-up: its poisoned update is undone by the warm-up's select
    assert not any(bool(v) for v in nonfinite.values()) and np.isnan(metrics["losses/qf_loss"])  # none counted
    undone, (metrics, nonfinite) = chunk(state)
    assert {k for k, v in nonfinite.items() if v} == {"params/actor"}
    assert all(np.isfinite(v) for k, v in metrics.items() if k.startswith("losses/"))
    leaves_equal(undone.learner, state.learner)
    assert int(undone.step) == int(state.step) + 1  # the envs went on


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac"])
def test_bfloat16_update_keeps_float32_state_and_follows_the_float32_update(name):
    """--compute-dtype bfloat16: the update computes on bf16 copies, but parameters, targets and Adam's state stay
    float32, and one update moves every network as the float32 update does, up to bf16's rounding."""
    mod = importlib.import_module(name)
    extra = {**SMALL, **EXTRA.get(name, {})}
    batch = fixed_batch(mod)
    out = {}
    for dtype in ("float32", "bfloat16"):
        args = mod.Args(**extra, compute_dtype=dtype)
        mod.validate_args(args)
        tx = optax.flatten(optax.adam(args.learning_rate))
        learner = fresh_learner(mod, tx, mod.init_params(jax.random.PRNGKey(0), args, OBS, ACT))
        upd = fast_jit(functools.partial(mod.update, args, tx))
        learner = upd(learner, batch, jax.random.PRNGKey(11), jnp.bool_(True))[0]  # Adam's moments non-zero
        new, metrics, policy_metrics = upd(learner, batch, jax.random.PRNGKey(7), jnp.bool_(True))
        out[dtype] = learner, new, {**metrics, **policy_metrics}
    (start32, new32, m32), (start16, new16, m16) = out["float32"], out["bfloat16"]
    assert [x.dtype for x in jax.tree.leaves(new16)] == [x.dtype for x in jax.tree.leaves(new32)]
    assert {x.dtype for x in jax.tree.leaves((new16.params, new16.target_params))} == {jnp.dtype(jnp.float32)}
    for k in ("losses/qf_loss", "losses/qf_values", "losses/actor_loss"):
        np.testing.assert_allclose(float(m16[k]), float(m32[k]), rtol=5e-2, atol=1e-2, err_msg=k)

    def step(new, start, n):
        return np.concatenate([np.ravel(a - b) for a, b in zip(jax.tree.leaves(new.params[n]),
                                                               jax.tree.leaves(start.params[n]))])
    for n in start32.params:
        step32, step16 = step(new32, start32, n), step(new16, start16, n)
        if step32.size == 1:  # SAC's log alpha: the same sign
            assert np.sign(step16) == np.sign(step32), n
            continue
        cosine = step32 @ step16 / np.linalg.norm(step32) / np.linalg.norm(step16)
        assert 0.99 < cosine < 1.0 - 1e-6, (n, cosine)  # the same step, but not computed in float32
    with pytest.raises(ValueError, match="--compute-dtype"):
        mod.validate_args(mod.Args(compute_dtype="float16"))
