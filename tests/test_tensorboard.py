"""TensorBoard event files and --track (Weights & Biases) of all four scripts: the event files come from
tensorboardX (no hand-written writer is left), TensorBoard's own reader reads them back as exactly metrics.csv's
values, and a resumed run's event file makes that reader drop the points a stopped process logged past the
checkpoint, as the CSV drops their rows; --track without wandb installed is refused in one line before anything is
compiled. The toy runs of tests/test_flowrl.py, test_sac.py and test_ppo.py check their event files against metrics.csv
too."""

import csv
import dataclasses
import importlib
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from event_files import assert_events_match_csv, event_files, read_events  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
OFF = dict(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256, learning_starts=16,
           hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=6, eval_every=16, checkpoint_every=10**6)


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_scripts_log_through_tensorboardx(name):
    text = (ROOT / f"{name}.py").read_text()
    assert "\nimport tensorboardX\n" in text and "tensorboardX.SummaryWriter(" in text
    for handmade in ("crc32c", "_varint", "struct.pack", "tfevents."):  # TFRecord framing, protobuf encoding
        assert handmade not in text, handmade
    assert "\nimport wandb" not in text and "tensorboard import" not in text  # wandb only under --track
    assert {"tensorboard", "track", "wandb_project_name"} <= set(importlib.import_module(name).RESUMABLE_CHANGES)


def rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_events_hold_the_csv_and_a_resume_drops_the_points_past_its_checkpoint(tmp_path, monkeypatch):
    """A run to step 24 (its checkpoint there), resumed to 48 (rows and points 32-48), then stopped before its last
    checkpoint (the one at 24 put back, as after a kill): resumed again from 24, it logs 32-48 anew, so the CSV
    drops the rows and TensorBoard's reader, from the new file's restart marker, the points of the stopped run."""
    import flowrl

    env = ToyBandit(episode_length=6)
    args = flowrl.Args(total_timesteps=24, **OFF)
    fns = flowrl.make_train(args, env)
    monkeypatch.chdir(tmp_path)
    assert flowrl.run(args, env, env, fns) == 0
    (run_dir,) = (tmp_path / "runs").iterdir()
    ckpt = run_dir / flowrl.CHECKPOINT_FILE
    shutil.copy(ckpt, tmp_path / "at_24")
    resumed = dataclasses.replace(args, total_timesteps=48, resume=str(ckpt))
    time.sleep(1.1)  # a new event file per process, named by the second it starts in
    assert flowrl.run(resumed, env, env, fns) == 0
    stopped = {(tag, step): wall for tag, step, wall, _ in read_events(run_dir)}
    assert [int(r["global_step"]) for r in rows(run_dir)] == [8, 16, 24, 32, 40, 48]
    assert_events_match_csv(run_dir, ["charts/episodic_return", "losses/qf_loss", "eval/episodic_return"])

    shutil.copy(tmp_path / "at_24", ckpt)  # the stopped run's checkpoint at 48 is lost
    time.sleep(1.1)
    assert flowrl.run(resumed, env, env, fns) == 0
    assert len(event_files(run_dir)) == 3
    csv_rows = rows(run_dir)
    assert [int(r["global_step"]) for r in csv_rows] == [8, 16, 24, 32, 40, 48]
    # Exactly the CSV's points, none twice: the stopped run's points past 24 are dropped, not read beside the new.
    n = assert_events_match_csv(run_dir, ["charts/episodic_return", "losses/qf_loss", "eval/episodic_return"])
    assert n > 10 * len(csv_rows)
    now = {(tag, step): wall for tag, step, wall, _ in read_events(run_dir)}
    assert now.keys() == stopped.keys()
    assert all((now[k] == stopped[k]) == (k[1] <= 24) for k in now)  # points past 24: the last run's (wall times)


@pytest.mark.parametrize("name", SCRIPTS)
def test_track_without_wandb_is_refused_before_compiling(name, monkeypatch, tmp_path):
    mod = importlib.import_module(name)
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` now raises ImportError
    monkeypatch.setattr(mod, "make_train", lambda *a, **k: pytest.fail("compiled despite --track without wandb"))
    monkeypatch.chdir(tmp_path)
    mod.validate_args(mod.Args())  # without --track wandb is never imported
    with pytest.raises(ValueError, match=r"^--track needs Weights & Biases, which is not installed: pip install wandb"):
        mod.run(mod.Args(track=True), ToyBandit())
    assert not (tmp_path / "runs").exists()


def test_cli_track_without_wandb_fails_in_one_line_before_building_the_env():
    code = ("import runpy, sys; sys.modules['wandb'] = None; sys.argv = ['flowrl.py', '--track']; "
            "runpy.run_path('flowrl.py', run_name='__main__')")
    t0 = time.time()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=cpu_env(),
                         timeout=120)
    assert out.returncode == 1 and time.time() - t0 < 60
    assert out.stderr.strip().splitlines()[-1] == ("flowrl.py: --track needs Weights & Biases, which is not "
                                                  "installed: pip install wandb (or leave out --track)")
    assert "Traceback" not in out.stderr
