"""Learning curves (PNG) from the metrics.csv files that flowrl.py, snqf.py, sac.py and ppo.py write,
and small committable copies of those CSVs.

    python tools/plot.py runs/ --out plots/ --reference [--log-x]
    python tools/plot.py downsample runs/flowrl__1__1765500000 --out docs/results/ --max-rows 200
    python tools/plot.py budget runs/ --seconds 200
    python tools/plot.py steps runs/ --at 500000 1000000 2000000

Inputs (every command): run directories (runs/<exp_name>__<seed>__<unix time>/), metrics.csv paths,
downsampled CSVs named <exp_name>__<seed>__<unix time>.csv, shell globs, or a parent directory
(runs/, docs/results/) meaning every run below it. A first argument `downsample`, `budget` or `steps`
selects that command; anything else plots.

Plot: runs are grouped by exp_name (the run name's part before the first "__"). It writes
    eval_return.png            eval/episodic_return vs env steps
    eval_return_wallclock.png  eval/episodic_return vs minutes since the run's first CSV row
    eval_length.png            eval/episodic_length vs env steps
    success_rate.png           eval/success_rate vs env steps
    reward_terms.png           one panel per reward_terms/* column (training) vs env steps
    train_return.png           charts/episodic_return (training) vs env steps
    train_length.png           charts/episodic_length (training) vs env steps
    fell_fraction.png          charts/fell_fraction: training episodes that ended by the pelvis falling
    dropped_fraction.png       charts/dropped_fraction: training episodes that ended by the tool dropping
Each curve is the mean over the group's seeds; the shaded band is the min-max over seeds. Seeds log
at different steps (and blank cells mean "no value this row"), so each seed's non-blank points are
linearly interpolated onto a common grid of --num-points points spanning only the overlap of the
seeds' ranges (the latest first point to the earliest last point); nothing is extrapolated, so a
group's curve ends where its shortest seed ends. A group of one seed is drawn at its own points.
The wall-clock axis does the same on per-run elapsed time (it starts at the first row, i.e. after
the first chunk and its compilation, and includes any downtime before a resume). A resumed run
restarts from its checkpoint step: rows of the dead process past that step are dropped, so every
run's global_step increases strictly. --reference adds the source study's reported returns
(docs/TASK.md) as grey dashed lines.

Downsample: writes <out>/<run name>.csv with the same header, keeping every evaluation row, the
first and last rows, and evenly spaced other rows up to --max-rows in all (more only if there are
more evaluation rows than that). The plot command reads these like any metrics.csv.

Budget: a Markdown table of each run's last evaluation within --seconds of its first CSV row (the same
clock as eval_return_wallclock.png: it starts after the first chunk and its compilation, so runs whose
compiles or kernel caches differ compare on training time alone; it includes any downtime before a
resume), with the env steps reached by then and the run's steady env steps/s, one row per run and one
per group (mean over its seeds).

Steps: a Markdown table of each run's evaluation return at given env steps (--at): the evaluation
nearest to each, if one lies within 5 % of it (evaluations land on whole chunks, e.g. 1,024,000 for 1M),
else blank; one row per run and one per group (mean over the seeds that have a value, and how many).
"""

import argparse
import csv
import glob
import math
import os
import sys
from pathlib import Path

import numpy as np

FIGURES = [  # file name, column, x axis, title
    ("eval_return", "eval/episodic_return", "step", "evaluation return"),
    ("eval_return_wallclock", "eval/episodic_return", "minutes", "evaluation return"),
    ("eval_length", "eval/episodic_length", "step", "evaluation episode length"),
    ("success_rate", "eval/success_rate", "step", "evaluation success rate"),
    ("train_return", "charts/episodic_return", "step", "training episodic return"),
    ("train_length", "charts/episodic_length", "step", "training episode length"),
    ("fell_fraction", "charts/fell_fraction", "step", "training episodes that ended with the pelvis below 0.58 m"),
    ("dropped_fraction", "charts/dropped_fraction", "step", "training episodes that ended with the tool below 0.58 m"),
]
FRACTIONS = ("eval/success_rate", "charts/fell_fraction", "charts/dropped_fraction")  # plotted on [0, 1]
# The source study's g1-window-v0 returns (docs/TASK.md): label, value or (low, high).
REFERENCE = [
    ("PPO ~20 at 20M", 20.0),
    ("SNQF peak ~38", 38.0),
    ("SAC peak 60-75", (60.0, 75.0)),
    ("FlowRL ~70 at 2M", 70.0),
]
SPREAD = "mean over seeds, shaded: min-max over seeds"


def parse_run_name(name: str):
    """'<exp_name>__<seed>__<unix time>' -> (exp_name, seed); seed is None if the name has no int seed."""
    parts = name.split("__")
    seed = int(parts[1]) if len(parts) > 1 and parts[1].lstrip("-").isdigit() else None
    return parts[0], seed


def _csv_and_name(path):
    path = Path(path)
    csv_path = path / "metrics.csv" if path.is_dir() else path
    # runs/<name>/metrics.csv, or a downsampled copy <name>.csv
    name = csv_path.parent.name if csv_path.name == "metrics.csv" else csv_path.stem
    return csv_path, name


def _float(cell: str) -> float:
    try:
        return float(cell) if cell else math.nan
    except ValueError:  # e.g. a last line cut short by a crash
        return math.nan


def read_rows(path):
    """(header, rows as dicts) of a metrics.csv, as csv.DictReader gives them."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = [row for row in reader if any(row.values())]
        return reader.fieldnames, rows


def load_run(path) -> dict:
    """A run directory or CSV -> {column: float array (NaN where blank), "exp_name", "seed", "run_name", "path"}.

    Rows are kept in file order, except that rows a resumed run re-logs replace the dead process's rows
    at or after the resume step, so global_step increases strictly."""
    csv_path, name = _csv_and_name(path)
    if not csv_path.is_file():
        raise ValueError(f"no metrics.csv at {csv_path}")
    header, rows = read_rows(csv_path)
    if not header or not rows:
        raise ValueError(f"{csv_path} has no data rows")
    if "global_step" not in header:
        raise ValueError(f"{csv_path} has no global_step column (header: {header[:4]}...)")
    table = np.array([[_float(row.get(col) or "") for col in header] for row in rows], dtype=np.float64)
    table = table[np.isfinite(table[:, header.index("global_step")])]
    steps = table[:, header.index("global_step")]
    # Keep a row only if every later row is at a larger step: a resume from an earlier checkpoint
    # (or a duplicated step) supersedes what the previous process logged from that step on.
    later_min = np.append(np.minimum.accumulate(steps[::-1])[::-1][1:], np.inf)
    table = table[steps < later_min]
    exp_name, seed = parse_run_name(name)
    run = {col: table[:, j] for j, col in enumerate(header)}
    run.update(exp_name=exp_name, seed=seed, run_name=name, path=str(csv_path))
    return run


def group_runs(runs) -> dict:
    """{exp_name: [runs sorted by seed, then run name]}, groups sorted by name."""
    groups = {}
    for run in runs:
        groups.setdefault(run["exp_name"], []).append(run)
    key = lambda r: (r["seed"] is None, r["seed"] if r["seed"] is not None else 0, r["run_name"])  # noqa: E731
    return {name: sorted(groups[name], key=key) for name in sorted(groups)}


def aggregate(xs_list, ys_list, num_points: int = 200):
    """Mean and min/max over runs on a common grid -> (grid, mean, lo, hi).

    Each run's points with a NaN x or y are dropped; the rest are linearly interpolated onto
    num_points evenly spaced x values covering the overlap of the runs' x ranges. Runs without any
    valid point are ignored; a single run is returned at its own points; no overlap gives empty arrays."""
    curves = []
    for xs, ys in zip(xs_list, ys_list):
        xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
        ok = np.isfinite(xs) & np.isfinite(ys)
        if ok.any():
            order = np.argsort(xs[ok], kind="stable")
            curves.append((xs[ok][order], ys[ok][order]))
    if not curves:
        return (np.empty(0),) * 4
    if len(curves) == 1:
        x, y = curves[0]
        return x, y, y, y
    start, end = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
    if start > end:
        return (np.empty(0),) * 4
    grid = np.linspace(start, end, num_points) if end > start else np.array([start])
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, values.mean(0), values.min(0), values.max(0)


def downsample(rows, max_rows: int):
    """Every evaluation row (a non-blank eval/* cell), the first and last rows, and evenly spaced other
    rows, max_rows in all (or all the evaluation rows plus the first and last, if that is more)."""
    if len(rows) <= max_rows:
        return list(rows)
    must = {0, len(rows) - 1}
    must.update(i for i, row in enumerate(rows) if any(v for k, v in row.items() if k and k.startswith("eval/")))
    others = np.array([i for i in range(len(rows)) if i not in must], dtype=np.int64)
    budget = max_rows - len(must)
    if budget > 0:  # budget < len(others) here, so the rounded linspace picks distinct rows
        must.update(others[np.unique(np.round(np.linspace(0, len(others) - 1, budget)).astype(np.int64))].tolist())
    return [rows[i] for i in sorted(must)]


def at_budget(run, seconds: float):
    """(seconds since the first row, global_step, eval return, eval success rate) of the run's last
    evaluation at most `seconds` after its first CSV row; NaNs if there is none by then."""
    blank = np.full_like(run["global_step"], math.nan)
    wall_time = run.get("wall_time", blank)
    elapsed = wall_time - wall_time[0]
    returns, success = run.get("eval/episodic_return", blank), run.get("eval/success_rate", blank)
    ok = np.isfinite(returns) & (elapsed <= seconds)
    if not ok.any():
        return (math.nan,) * 4
    i = np.flatnonzero(ok)[-1]
    return elapsed[i], run["global_step"][i], returns[i], success[i]


def budget_table(groups, seconds: float) -> str:
    """Markdown: per run its steady env steps/s (last charts/SPS) and at_budget; per group of several, the means."""
    lines = ["| run | seed | env steps/s | evaluated at (s after first row) | env steps | "
             f"eval return at {seconds:g} s |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, runs in groups.items():
        results = [at_budget(run, seconds) for run in runs]
        for run, (t, step, ret, _) in zip(runs, results):
            sps = run.get("charts/SPS", np.array([]))
            sps = sps[np.isfinite(sps)]
            lines.append(f"| {run['run_name']} | {run['seed']} | {sps[-1] if sps.size else math.nan:,.0f} | {t:.0f} "
                         f"| {step:,.0f} | {ret:.1f} |")
        if len(runs) > 1:
            step, ret = (np.nanmean([r[k] for r in results]) for k in (1, 2))
            lines.append(f"| **{name}** (mean of {len(runs)}) | | | | {step:,.0f} | **{ret:.1f}** |")
    return "\n".join(lines)


def at_step(run, step: float, tolerance: float = 0.05):
    """(global_step, eval return) of the run's evaluation nearest to `step`, if within tolerance * step; else NaNs."""
    returns = run.get("eval/episodic_return", np.full_like(run["global_step"], math.nan))
    ok = np.isfinite(returns)
    if not ok.any():
        return math.nan, math.nan
    steps, values = run["global_step"][ok], returns[ok]
    i = int(np.argmin(np.abs(steps - step)))
    return (steps[i], values[i]) if abs(steps[i] - step) <= tolerance * step else (math.nan, math.nan)


def steps_table(groups, at) -> str:
    """Markdown: per run the eval return at each of the env steps `at` (at_step); per group of several, the mean
    over the seeds that reached it."""
    lines = ["| run | seed | " + " | ".join(f"return at {s:,.0f}" for s in at) + " |",
             "| --- | ---: |" + " ---: |" * len(at)]
    for name, runs in groups.items():
        results = [[at_step(run, s)[1] for s in at] for run in runs]
        for run, values in zip(runs, results):
            cells = " | ".join("" if math.isnan(v) else f"{v:.1f}" for v in values)
            lines.append(f"| {run['run_name']} | {run['seed']} | {cells} |")
        if len(runs) > 1:
            cells = []
            for values in zip(*results):
                have = [v for v in values if not math.isnan(v)]
                cells.append(f"**{np.mean(have):.1f}** (n={len(have)})" if have else "")
            lines.append(f"| **{name}** (mean) | | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def collect(inputs):
    """Expand run dirs, CSV paths, globs and parent dirs into metrics CSV paths (deduplicated, in order)."""
    found = []
    for arg in inputs:
        hits = []
        for match in sorted(glob.glob(arg)) or [arg]:
            p = Path(match)
            if p.is_file():
                hits.append(p)
            elif (p / "metrics.csv").is_file():
                hits.append(p / "metrics.csv")
            elif p.is_dir():  # a parent: every run below it, and downsampled copies in it
                hits += sorted(p.rglob("metrics.csv"))
                hits += sorted(q for q in p.glob("*.csv") if "__" in q.stem)
        if not hits:
            raise SystemExit(f"plot.py: no metrics.csv found at {arg!r}")
        found += hits
    seen, unique = set(), []
    for p in found:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise SystemExit("tools/plot.py needs matplotlib: pip install -e '.[plot]'") from None
    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _x(run, axis):
    if axis == "minutes":
        wall = run["wall_time"]
        return (wall - wall[0]) / 60.0
    return run["global_step"]


def _curves(ax, groups, column, axis, colors, num_points):
    """Draw every group's mean and min-max band of `column`; returns whether anything was drawn."""
    drawn = False
    for name, runs in groups.items():
        pairs = [(_x(r, axis), r[column]) for r in runs if column in r and np.isfinite(r[column]).any()]
        if not pairs:
            continue
        grid, mean, lo, hi = aggregate(*zip(*pairs), num_points)
        if grid.size == 0:
            print(f"plot.py: {name}: the seeds' {column} ranges do not overlap; skipped", file=sys.stderr)
            continue
        ax.plot(grid, mean, color=colors[name], lw=1.5, label=f"{name} (n={len(pairs)})")
        if len(pairs) > 1:
            ax.fill_between(grid, lo, hi, color=colors[name], alpha=0.2, lw=0)
        drawn = True
    return drawn


def _style(ax, axis, ylabel, log_x=False):
    from matplotlib.ticker import EngFormatter

    if axis == "step":
        ax.set_xlabel("env steps (log scale)" if log_x else "env steps")
        if log_x:  # PPO's 20M next to the off-policy methods' 2M
            ax.set_xscale("log")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 1.5M rather than 1.5e6
    else:
        ax.set_xlabel("wall-clock minutes since the run's first row")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _reference(ax):
    # x in axes fraction, y in data: labels stay at the plot's edges whatever the x range.
    trans = ax.get_yaxis_transform()
    for label, value in REFERENCE:
        if isinstance(value, tuple):
            ax.axhspan(*value, color="grey", alpha=0.1, lw=0)
            ax.text(0.01, value[1], f"source: {label}", transform=trans, fontsize=7, color="dimgrey", va="bottom")
        else:
            ax.axhline(value, color="grey", ls="--", lw=1)
            ax.text(0.99, value, f"source: {label}", transform=trans, fontsize=7, color="dimgrey", ha="right",
                    va="bottom")


def plot(groups, out, num_points=200, reference=False, log_x=False):
    """Write the figures into `out`; returns the paths written. log_x: env-step axes in log scale."""
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cmap = plt.get_cmap("tab10")
    colors = {name: cmap(i % 10) for i, name in enumerate(groups)}
    written = []
    for fname, column, axis, title in FIGURES:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        if _curves(ax, groups, column, axis, colors, num_points):
            if column in FRACTIONS:
                ax.set_ylim(-0.03, 1.03)
            if reference and column.endswith("episodic_return"):
                _reference(ax)
            _style(ax, axis, column, log_x)
            ax.set_title(f"{title} ({SPREAD})", fontsize=9)
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(out / f"{fname}.png", dpi=120)
            written.append(out / f"{fname}.png")
        else:
            print(f"plot.py: no {column} values in any run; {fname}.png not written", file=sys.stderr)
        plt.close(fig)

    terms = sorted({k for runs in groups.values() for r in runs for k in r if k.startswith("reward_terms/")})
    if terms:
        ncols = min(4, len(terms))
        nrows = math.ceil(len(terms) / ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(4 * ncols, 3 * nrows), squeeze=False)
        for ax, term in zip(axes.flat, terms):
            _curves(ax, groups, term, "step", colors, num_points)
            _style(ax, "step", "", log_x)
            ax.set_title(term.removeprefix("reward_terms/"), fontsize=9)
        for ax in axes.flat[len(terms):]:
            ax.set_visible(False)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper right", fontsize=8)
        fig.suptitle(f"reward terms, training, mean per chunk ({SPREAD})", fontsize=10)
        fig.tight_layout(rect=(0, 0, 1, 0.96))
        fig.savefig(out / "reward_terms.png", dpi=100)
        written.append(out / "reward_terms.png")
        plt.close(fig)
    else:
        print("plot.py: no reward_terms/* columns in any run; reward_terms.png not written", file=sys.stderr)
    return written


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["downsample"]:
        parser = argparse.ArgumentParser(prog="plot.py downsample", description="Small copies of metrics.csv files.")
        parser.add_argument("inputs", nargs="+", help="run dirs, metrics.csv paths, globs or a parent dir")
        parser.add_argument("--out", required=True, help="directory for <run name>.csv")
        parser.add_argument("--max-rows", type=int, default=200, help="rows per CSV (every eval row is kept)")
        args = parser.parse_args(argv[1:])
        os.makedirs(args.out, exist_ok=True)
        for csv_path in collect(args.inputs):
            csv_path, name = _csv_and_name(csv_path)
            header, rows = read_rows(csv_path)
            if not header or not rows:
                raise SystemExit(f"plot.py: {csv_path} has no data rows")
            kept = downsample(rows, args.max_rows)
            dest = os.path.join(args.out, f"{name}.csv")
            with open(dest, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
                writer.writeheader()
                writer.writerows(kept)
            print(f"{dest}: {len(kept)} of {len(rows)} rows")
        return 0

    if argv[:1] == ["budget"]:
        parser = argparse.ArgumentParser(prog="plot.py budget",
                                         description="Evaluation return at a training-time budget (Markdown table).")
        parser.add_argument("inputs", nargs="+",
                            help="run dirs, metrics.csv paths, downsampled CSVs, globs or a parent dir")
        parser.add_argument("--seconds", type=float, required=True,
                            help="budget in seconds after each run's first CSV row")
        args = parser.parse_args(argv[1:])
        if not (math.isfinite(args.seconds) and args.seconds > 0):
            parser.error(f"--seconds must be a positive number of seconds, got {args.seconds:g}")
        print(budget_table(group_runs(_load_all(args.inputs)), args.seconds))
        return 0

    if argv[:1] == ["steps"]:
        parser = argparse.ArgumentParser(prog="plot.py steps",
                                         description="Evaluation return at given env steps (Markdown table).")
        parser.add_argument("inputs", nargs="+",
                            help="run dirs, metrics.csv paths, downsampled CSVs, globs or a parent dir")
        parser.add_argument("--at", type=float, nargs="+", required=True, help="env steps, e.g. 500000 1000000")
        args = parser.parse_args(argv[1:])
        bad = [s for s in args.at if not (math.isfinite(s) and s > 0)]
        if bad:
            parser.error(f"--at takes positive env step counts, got {bad[0]:g}")
        print(steps_table(group_runs(_load_all(args.inputs)), args.at))
        return 0

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog="`plot.py downsample -h`, `plot.py budget -h` and `plot.py steps -h` "
                                            "for the other commands.")
    parser.add_argument("inputs", nargs="+",
                        help="run dirs, metrics.csv paths, downsampled CSVs, globs or a parent dir")
    parser.add_argument("--out", default="plots", help="directory for the PNG files")
    parser.add_argument("--num-points", type=int, default=200,
                        help="points of the common grid the seeds are interpolated on")
    parser.add_argument("--reference", action="store_true", help="draw the source study's reported returns")
    parser.add_argument("--log-x", action="store_true",
                        help="env-step axes in log scale (e.g. PPO's 20M next to 2M off-policy runs)")
    args = parser.parse_args(argv)
    groups = group_runs(_load_all(args.inputs))
    print("runs: " + ", ".join(f"{name} (n={len(rs)})" for name, rs in groups.items()))
    for path in plot(groups, args.out, args.num_points, args.reference, args.log_x):
        print(f"wrote {path}")
    return 0


def _load_all(inputs):
    runs, names = [], set()
    for path in collect(inputs):
        try:
            run = load_run(path)
        except ValueError as e:
            raise SystemExit(f"plot.py: {e}") from None
        if run["run_name"] in names:  # e.g. a run dir and its downsampled copy both given
            print(f"plot.py: {run['run_name']} given twice; using the first, not {path}", file=sys.stderr)
            continue
        names.add(run["run_name"])
        runs.append(run)
    return runs


if __name__ == "__main__":
    sys.exit(main())
