"""Does MJX's Warp backend give the same physics under two nested jax.vmap axes (seeds x envs) as under
one flat env axis? The training scripts vmap the env over envs and, with --num-seeds K, over seeds too.
mujoco.mjx.warp flattens nested batch axes into one before calling its kernels (mjx/warp/ffi.py,
marshal_custom_vmap); this checks it end to end on g1-window-v0 (reset, 20 random-action steps with
auto-resets) on a GPU with warp-lang installed:

    python benchmarks/warp_seeds_check.py [--seeds 2] [--envs 32] [--steps 20] [--impl warp|jax]

Prints, per step, the largest difference of observations, rewards and done flags between two flat runs (Warp's
run-to-run noise) and between the flat and the nested run; exits 1 when the nested run differs at the first step,
or later by more than ten times the flat runs' own difference, or ends other episodes.
"""
import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from g1_window_env import EnvConfig, G1WindowEnv  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--seeds", type=int, default=2)
p.add_argument("--envs", type=int, default=32)
p.add_argument("--steps", type=int, default=20)
p.add_argument("--impl", default="warp", help="jax: the same check on the pure-JAX backend (CPU too)")
ns = p.parse_args()
S, E = ns.seeds, ns.envs
env = G1WindowEnv(EnvConfig(impl=ns.impl), num_envs=S * E)
keys = jax.random.split(jax.random.PRNGKey(0), S * E)
actions = jax.random.uniform(jax.random.PRNGKey(1), (ns.steps, S * E, env.action_size), minval=-1, maxval=1)


def rollout(step, state, actions):
    def body(s, a):
        s = step(s, a)
        return s, (s.obs, s.reward, s.terminated + 2 * s.truncated)
    return jax.lax.scan(body, state, actions)[1]


def per_step(a, b):  # max over envs of |a - b| per step, for obs, reward and done
    return [np.max(np.abs(x - y).reshape(ns.steps, -1), axis=1) for x, y in zip(a, b)]


flat_fn = jax.jit(lambda k, a: rollout(jax.vmap(env.step), jax.vmap(env.reset)(k), a))
t0 = time.time()
flat = jax.device_get(flat_fn(keys, actions))
t1 = time.time()
nest_step = jax.vmap(jax.vmap(env.step))
nested = jax.jit(lambda k, a: rollout(nest_step, jax.vmap(jax.vmap(env.reset))(k), a))(
    keys.reshape(S, E, -1), actions.reshape(ns.steps, S, E, -1))
nested = jax.tree.map(lambda x: x.reshape((ns.steps, S * E) + x.shape[3:]), jax.device_get(nested))
t2 = time.time()
flat_again = jax.device_get(flat_fn(keys, actions))  # Warp's atomics may make two identical runs differ
base, diff = per_step(flat, flat_again), per_step(flat, nested)
for name, b, d in zip(("obs", "reward", "done"), base, diff):
    print(f"{name:6s} max |flat - flat| per step: {np.array2string(b, precision=1)}")
    print(f"{name:6s} max |flat - nested| per step: {np.array2string(d, precision=1)}")
# Nested must match flat on the first step, and never drift further than flat drifts from itself.
ok = diff[0][0] < 1e-3 and bool(np.all(diff[0] <= 10 * base[0] + 1e-3)) and bool(np.all(diff[2] <= base[2]))
print(f"{jax.devices()[0].device_kind}: seeds={S} envs={E} steps={ns.steps}; flat {t1 - t0:.1f} s, nested "
      f"{t2 - t1:.1f} s (compile included); {'PASS' if ok else 'FAIL'}")
sys.exit(0 if ok else 1)
