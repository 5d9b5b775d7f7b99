"""Do the training scripts run several seeds in one process on MJX's Warp backend, and does each seed then
log what it logs alone? For each script: `--num-seeds 2` (seeds 1 and 2), then `--seed 2` alone, both on the
G1 env with tiny settings, and the two CSVs of seed 2 compared row by row (timings aside):

    python benchmarks/warp_seeds_runs.py [--scripts flowrl snqf sac ppo] [--out /tmp/warp_seeds_runs] [--impl jax]

Needs warp-lang; runs on a GPU or on Warp's CPU backend (JAX_PLATFORMS=cpu; a few minutes per script there,
mostly compilation). Prints one line per script and exits 1 if a run fails or seed 2 differs by more than
--tol (relative) in any logged number. The two runs are not bit-identical: vmapping the networks over seeds
changes float rounding (1e-7), and the G1's contacts amplify that over steps; `--impl jax` measures the same
amplification without Warp, as a baseline. tests/test_shared_buffers.py checks the same logic in CI on a toy env.
"""
import argparse
import csv
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OFF = ["--num-envs", "2", "--hidden", "32", "--expansion", "1", "--batch-size", "16", "--learning-starts", "16",
       "--updates-per-step", "1", "--steps-per-chunk", "8", "--buffer-size", "512", "--num-eval-envs", "2",
       "--eval-max-steps", "8", "--eval-every", "32", "--checkpoint-every", "10000", "--total-timesteps", "48"]
PPO = ["--num-envs", "2", "--num-steps", "8", "--num-minibatches", "2", "--update-epochs", "1", "--hidden", "32",
       "--expansion", "1", "--num-eval-envs", "2", "--eval-max-steps", "8", "--eval-every", "32",
       "--checkpoint-every", "10000", "--total-timesteps", "48"]

p = argparse.ArgumentParser()
p.add_argument("--scripts", nargs="+", default=["flowrl", "snqf", "sac", "ppo"])
p.add_argument("--out", default="/tmp/warp_seeds_runs")
p.add_argument("--tol", type=float, default=1e-2)
p.add_argument("--impl", default="warp")
ns = p.parse_args()


def rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


failed = False
for name in ns.scripts:
    common = [sys.executable, str(ROOT / f"{name}.py"), "--impl", ns.impl] + (PPO if name == "ppo" else OFF)
    csvs, seconds = {}, {}
    for label, extra in (("two", ["--num-seeds", "2"]), ("alone", ["--seed", "2"])):
        cwd = Path(ns.out) / name / label
        cwd.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        done = subprocess.run(common + extra, cwd=cwd, capture_output=True, text=True)
        seconds[label] = time.time() - t0
        (cwd / "log.txt").write_text(done.stdout + done.stderr)
        if done.returncode != 0:
            print(f"{name}: --{label} run failed (exit {done.returncode}); log in {cwd / 'log.txt'}:\n"
                  + done.stderr[-1500:])
            failed = True
            break
        csvs[label] = rows(next(d for d in (cwd / "runs").iterdir() if d.name.split("__")[1] == "2"))
    if len(csvs) < 2:
        continue
    a, b = csvs["two"], csvs["alone"]
    worst, where = 0.0, ""
    for ra, rb in zip(a, b):
        for k in ra:
            if k in ("wall_time", "charts/SPS") or ra[k] == rb[k]:
                continue
            x, y = float(ra[k] or "nan"), float(rb[k] or "nan")
            if math.isnan(x) or math.isnan(y):  # blank (or NaN) in one run only: a mismatch, never a NaN to compare
                rel = 0.0 if math.isnan(x) and math.isnan(y) else math.inf
            else:
                rel = abs(x - y) / max(abs(y), 1e-6)
            if rel > worst:
                worst, where = rel, f"{k} at step {ra['global_step']}"
    ok = len(a) == len(b) and worst <= ns.tol
    failed |= not ok
    print(f"{name} ({ns.impl}): 2 seeds in one process {seconds['two']:.0f} s, seed 2 alone {seconds['alone']:.0f} s; "
          f"{len(a)} / {len(b)} rows; largest relative difference of seed 2 {worst:.2g}"
          + (f" ({where})" if where else "") + f"; {'PASS' if ok else 'FAIL'}", flush=True)
sys.exit(1 if failed else 0)
