"""Where this project departs from the paper or from the reference code, the other form, pinned next to ours.

The numpy oracles of tests/test_flowrl.py, test_snqf.py and test_losses.py transcribe THIS project's choices
(they would pass whatever the choice); the tests below write out the paper's or the reference code's form as
well, as the scripts' headers describe them, so that a reader sees which is which and how they relate:

    choice                     this project (default)                       the other form
    CFM per-sample reduction   sum over action dims (the paper's norm)      reference JAX code: mean (1/A of it)
    FlowRL's CFM weight        clip(lam exp(relu(g) - mean relu(g)),        paper (Eq. 2): lam relu(g); official
                                    1e-3, 1), per sample (reference JAX)      PyTorch: mean(w) times the batch-mean CFM
    flow endpoint              arctanh(clip(a, +-(1 - eps))) ("pretanh")   official code: the squashed a itself
    SNQF temperature           alpha std_batch(Qbar) (--alpha-relative)     the study's exp(Qbar / alpha), Q units
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flowrl  # noqa: E402
import snqf  # noqa: E402

OBS, ACT, B, H = 4, 3, 32, 16


@pytest.fixture(scope="module")
def setup():
    params = flowrl.init_params(jax.random.PRNGKey(0), flowrl.Args(hidden=H, expansion=2, critic_blocks=1,
                                                                    actor_blocks=1, value_blocks=1), OBS, ACT)
    rng = np.random.default_rng(0)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    action = f32(rng.uniform(-0.99, 0.99, (B, ACT)))
    batch = dict(obs=f32(rng.standard_normal((B, OBS))), action=action,
                 endpoint=np.asarray(flowrl.cfm_endpoint(action, "pretanh", 1e-6)),
                 a0=f32(np.clip(rng.standard_normal((B, ACT)), -1, 1)), t=f32(rng.uniform(0, 1, B)))
    return params, batch


def test_cfm_per_sample_is_the_sum_over_action_dims_the_reference_code_takes_the_mean(setup):
    p, b = setup
    ours = np.asarray(flowrl.cfm_per_sample(p["actor"], b["obs"], b["endpoint"], b["a0"], b["t"]))
    a_t = b["t"][:, None] * b["endpoint"] + (1 - b["t"][:, None]) * b["a0"]
    residual = np.asarray(flowrl.velocity(p["actor"], b["obs"], a_t, b["t"])) - (b["endpoint"] - b["a0"])
    reference = np.mean(residual**2, -1)  # the reference JAX code's per-sample loss: mean over action dims
    np.testing.assert_allclose(ours, np.sum(residual**2, -1), rtol=1e-5)  # ||v - u||^2, the paper's norm
    np.testing.assert_allclose(ours, ACT * reference, rtol=1e-5)  # A times the reference's (37x on the G1)
    assert not np.allclose(ours, reference, rtol=0.1)


def test_flowrl_weight_is_the_reference_codes_clipped_exponential_not_the_papers_lam_relu():
    rng = np.random.default_rng(1)
    q_pi = rng.standard_normal(B).astype(np.float32)
    q_beta = (q_pi + rng.normal(0.3, 1.0, B)).astype(np.float32)  # gaps of both signs
    lam = 0.1
    ours = np.asarray(flowrl.policy_weights(q_beta, q_pi, lam, 1e-3, 1.0))
    gap = np.maximum(q_beta - q_pi, 0.0)
    reference = np.clip(lam * np.exp(gap - gap.mean()), 1e-3, 1.0)  # the reference JAX code, per sample
    paper = lam * gap  # Eq. 2 with f = relu
    np.testing.assert_allclose(ours, reference, rtol=1e-5)
    assert not np.allclose(ours, paper, atol=1e-2)
    # How they relate: both are non-decreasing in the gap and flat where it is <= 0, where the paper's weight is 0
    # and ours is its floor lam exp(-mean relu(g)), clipped; neither weights a sample with a larger gap less.
    order = np.argsort(q_beta - q_pi)
    assert np.all(np.diff(ours[order]) >= -1e-7) and np.all(np.diff(paper[order]) >= 0)
    nonpositive = q_beta - q_pi <= 0
    assert nonpositive.sum() >= 3 and np.all(paper[nonpositive] == 0)
    np.testing.assert_allclose(ours[nonpositive], np.clip(lam * np.exp(-gap.mean()), 1e-3, 1.0), rtol=1e-5)


def test_flowrl_weights_each_sample_the_official_pytorch_code_weights_the_batch_mean(setup):
    """Official PyTorch: mean(w) * mean_batch(cfm), one scalar weight; ours: mean(w * cfm). They agree only where
    w is constant over the batch."""
    p, b = setup
    head = p["critic"]["head"]
    qbeta = {**p["critic"], "head": {**head, "w": 30.0 * head["w"]}}  # gaps of all sizes: weights across [1e-3, 1]
    args = flowrl.Args(lam=0.5, weight_min=1e-3, weight_max=1.0, flow_steps=1, cfm_target="pretanh", action_eps=1e-6)
    zeros = np.zeros(B, np.float32)
    loss, aux = flowrl.actor_loss(p["actor"], p["critic"], qbeta, flowrl.Batch(b["obs"], b["action"], zeros, b["obs"],
                                  zeros), b["a0"], b["a0"], b["t"], args)
    w, cfm = np.asarray(aux["weights"]), np.asarray(aux["cfm"])
    assert w.std() > 0.05
    q_pi = np.asarray(flowrl.q_values(p["critic"], b["obs"], flowrl.flow_action(p["actor"], b["obs"], b["a0"], 1)))
    q_term = -np.mean(q_pi.min(0))
    np.testing.assert_allclose(float(loss), q_term + np.mean(w * cfm), rtol=1e-5)  # ours: per sample
    official = q_term + np.mean(w) * np.mean(cfm)
    assert abs(float(loss) - official) > 1e-3 * abs(official)


def test_flow_endpoint_is_pretanh_the_official_code_regresses_the_squashed_action():
    assert flowrl.Args().cfm_target == snqf.Args().cfm_target == "pretanh"
    action = np.array([[-1.0, -0.9, -0.3, 0.0], [0.1, 0.6, 0.99, 1.0]], np.float32)
    ours = np.asarray(flowrl.cfm_endpoint(action, "pretanh", 1e-6))
    official = np.asarray(flowrl.cfm_endpoint(action, "squashed", 1e-6))
    np.testing.assert_array_equal(official, action)
    clipped = np.clip(action, np.float32(-1 + 1e-6), np.float32(1 - 1e-6))  # in float32, as the script
    np.testing.assert_allclose(ours, np.arctanh(clipped.astype(np.float64)), rtol=1e-5)
    # Near 0 they agree to first order (arctanh a = a + a^3 / 3 + ...); near the bounds ours grows to ~7.25.
    np.testing.assert_allclose(ours[np.abs(action) <= 0.3], action[np.abs(action) <= 0.3], atol=0.01)
    assert np.abs(ours).max() > 7.0
    # Why: the sampler applies tanh after the flow. A velocity field that transports a^0 exactly to the endpoint
    # (v = endpoint - a^0, constant in t) then samples tanh(endpoint): the buffer action itself for "pretanh",
    # tanh(a) != a for "squashed".
    a0 = np.zeros_like(action)
    for endpoint, sampled in ((ours, action), (official, np.tanh(action))):
        perfect = lambda _, x, e=endpoint: jnp.asarray(e - a0)  # noqa: E731
        out = flowrl.flow_action(None, np.zeros((2, 1), np.float32), a0, 2, apply_fn=perfect)
        np.testing.assert_allclose(np.asarray(out), sampled, atol=1e-5)
    assert not np.allclose(np.tanh(action), action, atol=0.05)


def test_snqf_temperature_is_relative_the_studys_is_in_q_units():
    assert snqf.Args().alpha_relative is True and snqf.Args().alpha == 1.0
    q = np.random.default_rng(2).normal(3.0, 2.5, B).astype(np.float32)
    alpha = 0.7

    def study(q, alpha):  # the study's exp(Qbar / alpha), self-normalised over the batch
        z = q.astype(np.float64) / alpha
        return len(q) * np.exp(z - z.max()) / np.exp(z - z.max()).sum()

    np.testing.assert_allclose(np.asarray(snqf.policy_weights(q, alpha, False)), study(q, alpha), rtol=1e-5)
    # Ours is the study's at alpha' = alpha std_batch(Qbar) (+1e-6): invariant to the scale of Q, the study's not.
    ours = np.asarray(snqf.policy_weights(q, alpha, True))
    np.testing.assert_allclose(ours, study(q, alpha * (q.std() + 1e-6)), rtol=1e-5)
    assert not np.allclose(ours, study(q, alpha), rtol=0.1)
    np.testing.assert_allclose(np.asarray(snqf.policy_weights(10 * q, alpha, True)), ours, rtol=1e-4)
    assert not np.allclose(np.asarray(snqf.policy_weights(10 * q, alpha, False)), study(q, alpha), rtol=0.1)
