"""The training chunk's episode metrics (g1_window_env's `episode_stats` per batched env step, `episode_metrics` per
chunk; every script logs them) against a numpy count over a hand-made sequence of env steps: returns and lengths of
the episodes that ended, their number, the fraction that ended by each termination cause, the env steps flagged
non-finite, and the reward terms' means."""

import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from g1_window_env import TERMINATION_CAUSES, episode_metrics, episode_stats  # noqa: E402

T, B = 5, 16  # batched env steps in the chunk, envs


class Step(NamedTuple):  # the fields of an EnvState that episode_stats reads
    terminated: jax.Array
    truncated: jax.Array
    info: dict


def hand_made_steps(rng):
    terminated = rng.random((T, B)) < 0.3
    truncated = ~terminated & (rng.random((T, B)) < 0.1)
    fell = terminated & (rng.random((T, B)) < 0.5)
    dropped = terminated & ((rng.random((T, B)) < 0.5) | ~fell)  # every termination has a cause, some both
    info = dict(episode_return=rng.normal(size=(T, B)), episode_length=rng.integers(1, 50, (T, B)).astype(float),
                fell=fell.astype(float), dropped=dropped.astype(float), nonfinite=(rng.random((T, B)) < 0.2) * 1.0,
                # where no episode ended, the flags and stats hold values the metrics must ignore
                terms={"stand_reward": rng.random((T, B))})
    info["fell"][~terminated & (rng.random((T, B)) < 0.5)] = 1.0
    return terminated, truncated, info


def test_episode_metrics_count_episodes_and_their_termination_causes():
    terminated, truncated, info = hand_made_steps(np.random.default_rng(0))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    steps = Step(f32(terminated), f32(truncated), jax.tree.map(f32, info))
    stats = jax.vmap(episode_stats)(steps)  # stacked over the chunk's batched steps, as the scan stacks them
    metrics = jax.tree.map(float, jax.jit(episode_metrics)(stats))
    done = terminated | truncated
    n = done.sum()
    fell_where_done = (info["fell"] > 0) & done
    expected = {
        "charts/episodic_return": info["episode_return"][done].mean(),
        "charts/episodic_length": info["episode_length"][done].mean(),
        "charts/episodes": n,
        "charts/fell_fraction": fell_where_done.sum() / n,
        "charts/dropped_fraction": ((info["dropped"] > 0) & done).sum() / n,
        "charts/nonfinite_env_steps": (info["nonfinite"] > 0).sum(),
        "reward_terms/stand_reward": info["terms"]["stand_reward"].mean(),
    }
    assert set(metrics) == set(expected)
    for name, value in expected.items():
        np.testing.assert_allclose(metrics[name], value, rtol=1e-5, err_msg=name)
    # the hand-made chunk covers every case the counts must tell apart
    assert 0 < fell_where_done.sum() < terminated.sum() and truncated.sum() > 0
    assert ((info["fell"] > 0) & ~done).any(), "a stale flag where no episode ended, which must not count"
    assert 0 < expected["charts/nonfinite_env_steps"] < T * B
    assert [f"charts/{c}_fraction" for c in TERMINATION_CAUSES] == ["charts/fell_fraction", "charts/dropped_fraction"]


def test_chunk_without_ended_episodes_logs_blank_episode_metrics():
    steps = Step(jnp.zeros((T, B)), jnp.zeros((T, B)),
                 dict(episode_return=jnp.ones((T, B)), episode_length=jnp.ones((T, B)), fell=jnp.ones((T, B)),
                      dropped=jnp.ones((T, B)), nonfinite=jnp.zeros((T, B)),
                      terms={"stand_reward": jnp.ones((T, B))}))
    metrics = episode_metrics(jax.vmap(episode_stats)(steps))
    for name in ("charts/episodic_return", "charts/episodic_length", "charts/fell_fraction", "charts/dropped_fraction"):
        assert np.isnan(float(metrics[name])), name
    assert float(metrics["charts/episodes"]) == 0 and float(metrics["reward_terms/stand_reward"]) == 1
