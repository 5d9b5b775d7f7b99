"""--time-limit in all four scripts: the loop stops after the chunk that crosses the limit, with a last
evaluation and checkpoint, says how to continue, and --resume then finishes the run as if uninterrupted
(same CSV steps)."""

import csv
import dataclasses
import importlib
import os
import time

import pytest

from toy_env import ToyBandit

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
OFF = dict(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256, learning_starts=16,
           total_timesteps=32)  # chunks of 8 env steps
SMALL = {"flowrl": OFF, "snqf": OFF, "sac": OFF,
         "ppo": dict(num_envs=4, num_steps=4, num_minibatches=2, update_epochs=1, total_timesteps=64)}  # chunks of 16


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("name", SCRIPTS)
def test_time_limit_stops_cleanly_and_resume_finishes(name, tmp_path, monkeypatch, capsys):
    mod = importlib.import_module(name)
    args = mod.Args(hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=6, eval_every=10_000,
                    checkpoint_every=10_000, time_limit=60.0, **SMALL[name])
    env = ToyBandit(episode_length=6)
    fns = mod.make_train(args, env)
    monkeypatch.chdir(tmp_path)
    # The limit counts from `started` (__main__ passes its start, before the env build): an hour ago here, so
    # 60 s are over after the first chunk although the toy run itself takes seconds.
    assert mod.run(args, env, env, fns, started=time.time() - 3600) == 0
    out = capsys.readouterr().out
    (run_dir,) = (tmp_path / "runs").iterdir()
    rows = read_rows(run_dir / "metrics.csv")
    chunk_steps = int(rows[0]["global_step"])
    # One chunk, then the stop: evaluated and checkpointed although neither cadence was due.
    assert len(rows) == 1 and 0 < chunk_steps < args.total_timesteps
    assert rows[0]["eval/episodic_return"] != "" and float(rows[0]["eval/episodic_length"]) > 0
    ckpt = run_dir / mod.CHECKPOINT_FILE
    assert mod.read_checkpoint(str(ckpt))["global_step"] == chunk_steps
    assert f"--time-limit of 60 s reached at global step {chunk_steps:,} of {args.total_timesteps:,}" in out
    assert f"continue with --resume {os.path.join('runs', run_dir.name, 'checkpoint.safetensors')}" in out

    # time_limit may change on resume; without a limit the run finishes.
    resumed = dataclasses.replace(args, time_limit=0.0, resume=str(ckpt))
    assert mod.run(resumed, env, env, fns) == 0
    steps = [int(r["global_step"]) for r in read_rows(run_dir / "metrics.csv")]
    assert steps == list(range(chunk_steps, args.total_timesteps + 1, chunk_steps))
    assert "--time-limit of" not in capsys.readouterr().out


@pytest.mark.parametrize("name", SCRIPTS)
def test_time_limit_is_validated(name):
    mod = importlib.import_module(name)
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"--time-limit must be finite seconds >= 0 \(0: none\)"):
            mod.validate_args(mod.Args(time_limit=bad))
