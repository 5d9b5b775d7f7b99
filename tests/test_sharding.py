"""--num-devices: the seed axis split over several devices (jax.shard_map over a "seeds" mesh); --num-seeds must be
a multiple of it (one seed's envs are not split over devices).

XLA fixes the number of CPU devices when JAX starts, so the check runs in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=4: for each script, the toy environment trained with
4 seeds on 4 devices must give the same metrics, parameters and evaluation as the same 4 seeds on one
device, every device must hold exactly one seed's slice of every array, and the whole `run` loop must
write the same CSV rows (timings aside) either way.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from subprocess_env import FAST_COMPILE, cpu_env  # noqa: E402

CHILD = r'''
import csv, dataclasses, importlib, json, os, sys
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]
import jax, jax.numpy as jnp, numpy as np
from toy_env import ToyBandit

assert jax.local_device_count() == 4, jax.devices()
SMALL = {"off": dict(num_envs=4, updates_per_step=2, batch_size=16, steps_per_chunk=4, buffer_size=512,
                     learning_starts=16, total_timesteps=96, eval_every=48, checkpoint_every=48),
         "ppo": dict(num_envs=4, num_steps=4, num_minibatches=2, update_epochs=1, total_timesteps=96,
                     eval_every=48, checkpoint_every=48)}
out = {}


def params_of(state):
    return state.learner.params if hasattr(state, "learner") else state.params


def one_vs_four(mod, fns, args, keys):
    """3 chunks and an evaluation on 1 and on 4 devices -> (largest differences, 4-device state, its chunk)."""
    res = {}
    for devices in (1, 4):
        init, chunk, evaluate = mod.batched(fns, devices)
        state = init(keys)
        for _ in range(3):
            state, (metrics, nonfinite) = chunk(state)
            assert not any(np.any(v) for v in nonfinite.values())
        ev = evaluate(state, keys)
        res[devices] = (jax.device_get(jax.tree.leaves(params_of(state))), jax.device_get(metrics),
                        jax.device_get(ev), state, chunk)
    (p1, m1, e1, _, _), (p4, m4, e4, state4, chunk4) = res[1], res[4]
    errors = dict(
        param_err=max(float(np.max(np.abs(a - b))) for a, b in zip(p1, p4)),
        metric_err=max(float(np.nanmax(np.abs(np.asarray(m1[k]) - np.asarray(m4[k]))))
                       if np.isfinite(m1[k]).any() else 0.0 for k in m1),
        eval_err=max(float(np.max(np.abs(e1[k] - e4[k]))) for k in e1))
    return errors, state4, chunk4


for name in NAMES:
    mod = importlib.import_module(name)
    args = mod.Args(num_seeds=4, hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=12,
                    **SMALL["ppo" if name == "ppo" else "off"])
    env = ToyBandit(episode_length=6)
    fns = mod.make_train(args, env)
    errors, state, _ = one_vs_four(mod, fns, args, jax.vmap(jax.random.PRNGKey)(jnp.arange(4)))
    leaf = jax.tree.leaves(params_of(state))[0]
    shards4 = [(str(s.device), s.data.shape) for s in leaf.addressable_shards]
    split4 = all(len({str(s.device) for s in x.addressable_shards}) == 4
                 and all(s.data.shape[0] == 1 for s in x.addressable_shards) for x in jax.tree.leaves(state))
    # run(): the whole loop, 1 device against 4, same CSV rows but for timings.
    rows = {}
    for devices in (1, 4):
        os.chdir(os.path.join(TMP, f"{name}_{devices}"))
        assert mod.run(dataclasses.replace(args, num_devices=devices), env, fns=fns) == 0
        files = sorted(os.listdir("runs"))
        rows[devices] = [list(csv.DictReader(open(os.path.join("runs", f, "metrics.csv")))) for f in files]
    csv_err = 0.0
    for a_run, b_run in zip(rows[1], rows[4]):
        assert len(a_run) == len(b_run)
        for a, b in zip(a_run, b_run):
            for k in a:
                if k in ("wall_time", "charts/SPS") or a[k] == b[k]:
                    continue
                csv_err = max(csv_err, abs(float(a[k]) - float(b[k])))
    out[name] = dict(**errors, csv_err=csv_err, shards=shards4, shape=list(leaf.shape), all_leaves_split=split4,
                     runs=[len(r) for r in rows[4]])
for seeds in (3, 1):
    try:
        mod.validate_args(mod.Args(num_seeds=seeds, num_devices=4))
        out[f"multiple_error_{seeds}"] = None
    except ValueError as e:
        out[f"multiple_error_{seeds}"] = str(e)
print("RESULT " + json.dumps(out))
'''


SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sharding")
    names = SCRIPTS
    for name in names:
        for devices in (1, 4):
            (tmp / f"{name}_{devices}").mkdir()
    code = f"ROOT = {str(ROOT)!r}\nTMP = {str(tmp)!r}\nNAMES = {names!r}\n" + CHILD
    env = cpu_env("--xla_force_host_platform_device_count=4", FAST_COMPILE)  # compile-bound
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=1200)
    assert out.returncode == 0, out.stderr[-4000:]
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac", "ppo"])
def test_sharded_seeds_match_one_device(sharded, name):
    r = sharded[name]
    # The same programs per seed on other devices: equal up to float reassociation across the two compilations.
    assert r["param_err"] < 1e-5, r
    assert r["metric_err"] < 1e-4, r
    assert r["eval_err"] < 1e-5, r
    assert r["csv_err"] < 1e-4, r
    assert r["runs"] == [6, 6, 6, 6], r  # 96 env steps in chunks of 16, one CSV per seed


@pytest.mark.parametrize("name", ["flowrl", "snqf", "sac", "ppo"])
def test_each_device_holds_one_seed(sharded, name):
    r = sharded[name]
    assert r["all_leaves_split"]  # every array of the state (buffer, env state, optimiser, ...) is split
    devices = {d for d, _ in r["shards"]}
    assert len(devices) == 4, r["shards"]
    for _, shape in r["shards"]:
        assert shape[0] == 1 and list(shape[1:]) == r["shape"][1:], (shape, r["shape"])


def test_num_devices_is_validated(sharded):
    assert "--num-seeds (3) must be a multiple of the number of devices (4)" in sharded["multiple_error_3"]
    assert "--num-seeds (1) must be a multiple of the number of devices (4)" in sharded["multiple_error_1"]
    import flowrl
    with pytest.raises(ValueError, match="--num-devices must lie in"):
        flowrl.validate_args(flowrl.Args(num_devices=64))
    with pytest.raises(ValueError, match="--num-devices must lie in"):
        flowrl.validate_args(flowrl.Args(num_devices=-1))
