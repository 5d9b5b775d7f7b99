"""benchmarks/collect.sh, which device calls use to bring a background run's logs and CSVs back: it copies as it
goes, so a call killed before its end (its time limit, the device time running out) still returns the files."""

import os
import signal
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_collect_copies_periodically_and_at_the_end(tmp_path):
    src, dest, run = tmp_path / "lb", tmp_path / "out", tmp_path / "runs" / "lb_flowrl__1__7"
    for d in (src, dest, run):
        d.mkdir(parents=True)
    (src / "flowrl_1.log").write_text("step 1\n")
    (src / "gpu.csv").write_text("t,mem\n")
    (run / "metrics.csv").write_text("global_step\n1024\n")
    fake = tmp_path / "concurrent_runs.sh"  # what collect.sh waits for (pgrep -f concurrent_runs.sh)
    fake.write_text("sleep 60\n")
    running = subprocess.Popen(["bash", str(fake)], start_new_session=True)
    collect = ["bash", str(ROOT / "benchmarks" / "collect.sh"), str(src), str(dest)]
    try:
        killed = subprocess.run(["timeout", "4", *collect, "600", "1"], cwd=tmp_path, capture_output=True, text=True)
        assert killed.returncode == 124  # cut off while the run goes on: its periodic copies are there
        assert (dest / "flowrl_1.log").read_text() == "step 1\n"
        assert (dest / "lb_flowrl__1__7.csv").read_text() == "global_step\n1024\n"
        assert (dest / "gpu.csv").exists()
        (run / "metrics.csv").write_text("global_step\n1024\n2048\n")
        done = subprocess.run([*collect, "1", "1"], cwd=tmp_path, capture_output=True, text=True)
        assert done.returncode == 0 and done.stdout.splitlines()[-1] == "still running", done.stdout
        assert (dest / "lb_flowrl__1__7.csv").read_text().endswith("2048\n")  # this call's copy
    finally:
        os.killpg(running.pid, signal.SIGKILL)
        running.wait()
    done = subprocess.run([*collect, "600"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.stdout.splitlines()[-1] == "finished", done.stdout  # returns at once once the run has ended
