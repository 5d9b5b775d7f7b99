"""TensorBoard event files and --track (Weights & Biases) of all four scripts: one identical, dependency-free
writer (TFRecord framing, CRC-32C, hand-encoded Event protobufs) whose files TensorBoard's own reader decodes,
values, steps and restarts included; --track without wandb installed refused in one line before anything is
compiled. The toy runs of tests/test_flowrl.py and tests/test_ppo.py check the files against metrics.csv."""

import importlib
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import flowrl  # noqa: E402
from event_files import read_events  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]


def between(text: str, start: str, end: str) -> str:
    i = text.index(start)
    return text[i:text.index(end, i)]


def test_writer_and_logging_are_identical_in_the_four_scripts():
    texts = {name: (ROOT / f"{name}.py").read_text() for name in SCRIPTS}
    writer = {name: between(t, "# TensorBoard event files", "# The Python loop") for name, t in texts.items()}
    logging = {name: between(t, "    csv_paths = [", "        last_return = np.where(") for name, t in texts.items()}
    assert "def write_events(" in writer["flowrl"] and "if args.tensorboard:" in logging["flowrl"]
    for name in SCRIPTS[1:]:
        assert writer[name] == writer["flowrl"], name
        assert logging[name] == logging["flowrl"], name
        assert {"tensorboard", "track", "wandb_project_name"} <= set(importlib.import_module(name).RESUMABLE_CHANGES)
    for name, text in texts.items():  # wandb is imported only under --track, never at the top
        assert "\nimport wandb" not in text and "tensorboard import" not in text, name


def test_crc32c_known_answers():
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import crc32c as reference

    assert flowrl.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    assert flowrl.crc32c(b"") == 0 and flowrl.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4
    rng = random.Random(0)
    for n in (1, 7, 64, 1000):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert flowrl.crc32c(data) == reference(data), n


def test_events_decode_with_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    path = tmp_path / "events.out.tfevents.1.host"
    flowrl.write_events(str(path), 16, 100.25, {"losses/qf_loss": 0.1, "charts/SPS": float("nan"),
                                                "eval/success_rate": float("inf"), "big": 1e39, "neg": -2.5})
    flowrl.write_events(str(path), 2**40, 101.5, {"losses/qf_loss": 3.0})
    events = list(EventFileLoader(str(path)).Load())  # checks every CRC
    assert [e.WhichOneof("what") for e in events] == ["file_version", "session_log", "summary", "summary"]
    assert events[0].file_version == "brain.Event:2" and events[0].wall_time == 100.25
    assert events[1].session_log.status == events[1].session_log.START and events[1].step == 1
    assert [e.step for e in events[2:]] == [16, 2**40] and [e.wall_time for e in events[2:]] == [100.25, 101.5]
    assert [v.tag for v in events[2].summary.value] == ["losses/qf_loss", "neg"]  # NaN, inf, beyond float32: left out
    assert sorted(read_events(tmp_path)) == [("losses/qf_loss", 16, 100.25, float(np.float32(0.1))),
                                             ("losses/qf_loss", 2**40, 101.5, 3.0), ("neg", 16, 100.25, -2.5)]
    raw = path.read_bytes()
    path.write_bytes(raw[:-5] + bytes([raw[-5] ^ 1]) + raw[-4:])  # one bit of the last record's data
    assert len(list(EventFileLoader(str(path)).Load())) == 3  # its data CRC fails: the reader stops before it


def test_a_resumed_runs_file_supersedes_the_points_past_its_checkpoint(tmp_path):
    """A process logged steps 10..50 and stopped; resumed from its checkpoint at 30, a new file (started at 30)
    logs 40..60: TensorBoard shows 10..30 from the first file, 40..60 from the second, as metrics.csv keeps them."""
    from tensorboard.backend.event_processing import plugin_event_accumulator

    first, second = tmp_path / "events.out.tfevents.1700000000.h", tmp_path / "events.out.tfevents.1700000100.h"
    for step in (10, 20, 30, 40, 50):
        flowrl.write_events(str(first), step, step, {"a": step, **({"eval/b": -step} if step % 20 == 10 else {})})
    for step in (40, 50, 60):
        flowrl.write_events(str(second), step, step, {"a": step + 0.5, **({"eval/b": -step} if step == 50 else {})},
                            start_step=30)
    expected = [("a", 10, 10, 10.0), ("a", 20, 20, 20.0), ("a", 30, 30, 30.0), ("a", 40, 40, 40.5),
                ("a", 50, 50, 50.5), ("a", 60, 60, 60.5), ("eval/b", 10, 10, -10.0), ("eval/b", 30, 30, -30.0),
                ("eval/b", 50, 50, -50.0)]
    assert sorted(read_events(tmp_path)) == expected
    acc = plugin_event_accumulator.EventAccumulator(str(tmp_path))  # the reader of TensorBoard's legacy server
    acc.Reload()
    assert [(e.step, e.tensor_proto.float_val[0]) for e in acc.Tensors("a")] == [(s, v) for _, s, _, v in expected[:6]]
    assert [e.step for e in acc.Tensors("eval/b")] == [10, 30, 50]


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
