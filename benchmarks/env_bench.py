"""Env throughput table: compile time and steady env steps/s per MJX backend and batch size.

Each configuration runs in its own process (`python g1_window_env.py --bench ...`), so a slow or
failing one cannot take the others down and GPU memory is freed between them.

    python benchmarks/env_bench.py --impls warp jax --num-envs 1024 4096 8192 --out runs/env_bench.jsonl
"""

import dataclasses
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class Args:
    impls: tuple[str, ...] = ("warp", "jax")
    """MJX backends to measure."""
    num_envs: tuple[int, ...] = (1024, 4096, 8192)
    """Batch sizes to measure."""
    steps: int = 100
    """Timed env steps per env (after one compile-and-warm-up call of the same length)."""
    extra: str = ""
    """Extra flags passed to g1_window_env.py, as one string, e.g. --extra='--env.iterations 4'."""
    timeout: int = 420
    """Seconds allowed per configuration."""
    out: str = "runs/env_bench.jsonl"
    """Where to append one JSON line per configuration."""


def main(args: Args):
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for impl in args.impls:
        for n in args.num_envs:
            cmd = [sys.executable, str(ROOT / "g1_window_env.py"), "--bench", "--num-envs", str(n),
                   "--bench-steps", str(args.steps), "--env.impl", impl, *shlex.split(args.extra)]
            t0 = time.time()
            try:
                p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=os.environ)
                out = p.stdout + p.stderr
            except subprocess.TimeoutExpired:
                out = "timeout"
            r = re.search(r"reset compile ([\d.]+) s \(a forward pass would add ([\d.]+) s\)", out)
            m = re.search(r"\), compile ([\d.]+) s, first call ([\d.]+) s, ([\d,]+) env steps/s \(overflow (\d+)", out)
            row = dict(impl=impl, num_envs=n, extra=args.extra, wall_s=round(time.time() - t0, 1),
                       reset_compile_s=float(r.group(1)) if r else None,
                       forward_compile_s=float(r.group(2)) if r else None,
                       compile_s=float(m.group(1)) if m else None, first_call_s=float(m.group(2)) if m else None,
                       steps_per_s=int(m.group(3).replace(",", "")) if m else None,
                       overflow=int(m.group(4)) if m else None, error=None if m else out[-2000:])
            rows.append(row)
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    print("\n| impl | envs | extra | reset compile (s) | + a forward in reset (s) | compile (s) | first call (s) "
          "| env steps/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        sps = f"{r['steps_per_s']:,}" if r["steps_per_s"] else "failed"
        print(f"| {r['impl']} | {r['num_envs']} | {r['extra']} | {r['reset_compile_s']} | {r['forward_compile_s']} "
              f"| {r['compile_s']} | {r['first_call_s']} | {sps} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
