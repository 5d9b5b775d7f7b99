"""benchmarks/warp_preload.py (issue 42's Warp kernel build, lazy or beside the compile): bad modes are refused
before anything runs, and without warp-lang each mode's row names what is missing instead of a traceback."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "warp_preload.py"


def run(*argv):
    return subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("mode", ["preload", "preload:x", "warmstep:", "eager:4"])
def test_unknown_modes_are_refused(mode):
    done = run("--modes", "lazy", mode)
    assert done.returncode == 2 and f"unknown mode {mode!r}" in done.stderr and not done.stdout


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="warp-lang installed: the run would be real")
def test_without_warp_each_mode_reports_what_is_missing():
    done = run("--modes", "lazy", "preload:4", "warmstep:0", "--num-envs", "2", "--steps", "1")
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert done.returncode == 0 and [r["mode"] for r in rows] == ["lazy", "preload:4", "warmstep:0"]
    assert all("needs warp-lang" in r["error"] and "Traceback" not in r["error"] for r in rows), rows
