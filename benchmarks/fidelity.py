"""Fidelity of fast solver settings against HumanoidBench's (Newton, 100 iterations, 50 line-search
iterations, eulerdamp) in C MuJoCo on the project's model.

For each setting: zero-action and uniform-random-action episodes (the env's termination and
reset noise, the same seeds and actions for every setting), mean and std of return and length;
the state divergence from the reference setting over the first env steps; and, with termination
off, 100-step random rollouts in which the robot falls onto the floor (where contacts and the
solver matter): mean reward per step and the deepest contact penetration.

    python benchmarks/fidelity.py --episodes 100
"""

import dataclasses
import multiprocessing as mp
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import mujoco
import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import g1_window_env as E  # noqa: E402

SETTINGS = {
    "reference (newton 100/50, eulerdamp)": E.EnvConfig.reference(),
    "newton 1/4": E.EnvConfig(iterations=1, ls_iterations=4),
    "newton 2/4 (default)": E.EnvConfig(iterations=2, ls_iterations=4),
    "newton 2/4, eulerdamp": E.EnvConfig(iterations=2, ls_iterations=4, eulerdamp=True),
    "newton 4/8": E.EnvConfig(iterations=4, ls_iterations=8),
}


@dataclasses.dataclass
class Args:
    episodes: int = 100
    """Episodes per setting and action kind."""
    horizon: int = 100
    """Env steps of the no-termination rollouts."""
    divergence_steps: tuple[int, ...] = (1, 2, 5, 10)
    """Env steps after reset at which the divergence from the reference setting is reported."""


class _Data(NamedTuple):
    site_xpos: np.ndarray
    xpos: np.ndarray
    xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    sensordata: np.ndarray
    actuator_force: np.ndarray


_reward_fn = jax.jit(lambda ids, size, data, head: E.compute_reward(ids, size, data, head)[0], static_argnums=0)


def _reward(m, d, ids, head_pos0):
    data = _Data(d.site_xpos, d.xpos, d.xmat.reshape(-1, 3, 3), d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3),
                 d.sensordata, d.actuator_force)
    return float(_reward_fn(ids, m.geom_size, data, head_pos0))


def rollout(job):
    """One episode: returns (return, length, qpos trajectory, min contact dist)."""
    name, seed, kind, terminate, horizon = job
    m = E.load_model(SETTINGS[name])
    ids = E.task_ids(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    d.qpos[:] = m.key_qpos[0] + rng.uniform(-E.RESET_NOISE, E.RESET_NOISE, m.nq)
    mujoco.mj_forward(m, d)
    head_pos0 = d.site("head").xpos.copy()
    lo, hi = m.actuator_ctrlrange.T
    ret, qpos, min_dist = 0.0, [], 0.0
    for t in range(horizon):
        a = np.zeros(m.nu) if kind == "zero" else rng.uniform(-1, 1, m.nu)
        d.ctrl[:] = lo + (a + 1) / 2 * (hi - lo)
        for _ in range(E.FRAME_SKIP):
            mujoco.mj_step(m, d)
            if d.ncon:
                min_dist = min(min_dist, float(d.contact.dist[: d.ncon].min()))
        ret += _reward(m, d, ids, head_pos0)
        qpos.append(d.qpos.copy())
        if terminate and (d.qpos[2] < E.TERMINATION_HEIGHT or d.xpos[ids.tool, 2] < E.TERMINATION_HEIGHT):
            break
    return ret, t + 1, np.array(qpos), min_dist


def main(args: Args):
    names = list(SETTINGS)
    ref = names[0]
    results = {}
    with mp.get_context("spawn").Pool(max(1, mp.cpu_count())) as pool:
        for name in names:
            for kind in ("zero", "random"):
                jobs = [(name, s, kind, True, E.EPISODE_LENGTH) for s in range(args.episodes)]
                results[name, kind] = pool.map(rollout, jobs)
            jobs = [(name, s, "random", False, args.horizon) for s in range(args.episodes)]
            results[name, "free"] = pool.map(rollout, jobs)
    print("| setting | zero: return | zero: length | random: return | random: length | "
          + " | ".join(f"max abs qpos diff @{k}" for k in args.divergence_steps)
          + " | no-termination reward/step | deepest penetration (mm) |")
    print("|---" * (7 + len(args.divergence_steps)) + "|")
    for name in names:
        row = [name]
        for kind in ("zero", "random"):
            r = np.array([x[0] for x in results[name, kind]])
            n = np.array([x[1] for x in results[name, kind]])
            row += [f"{r.mean():.3f} ± {r.std():.3f}", f"{n.mean():.2f} ± {n.std():.2f}"]
        for k in args.divergence_steps:
            diffs = [np.abs(a[2][k - 1] - b[2][k - 1]).max()
                     for a, b in zip(results[name, "free"], results[ref, "free"])]
            row.append(f"{np.mean(diffs):.2e}")
        free = results[name, "free"]
        row.append(f"{np.mean([x[0] / x[1] for x in free]):.4f}")
        row.append(f"{-1000 * min(x[3] for x in free):.2f}")
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main(tyro.cli(Args))
