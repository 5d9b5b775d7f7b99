"""Tests for tools/plot.py on synthetic metrics.csv files in the scripts' format: parsing (blanks, exact
numbers, resume), grouping, interpolation on the overlap grid, downsampling, the CLI's PNGs and errors."""

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import plot  # noqa: E402

TERMS = ["hand_tool_proximity_reward", "moving_wipe_reward", "stand_reward", "window_contact_reward"]
METRICS = sorted(["charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/fell_fraction",
                  "charts/dropped_fraction", "losses/qf_loss", "weights/ess"] + [f"reward_terms/{t}" for t in TERMS])
EVAL = ["eval/episodic_return", "eval/episodic_length", "eval/success_rate"]
HEADER = ["global_step", "wall_time"] + METRICS + EVAL
PNG = b"\x89PNG\r\n\x1a\n"


def fmt(v):  # as flowrl.py's _fmt: blank for non-finite, repr otherwise
    return "" if not math.isfinite(v) else repr(float(v))


def write_run(root, name, steps, slope=1.0, eval_every=4, t0=1765500000.0, header=True, start=0):
    """Rows at `steps`; eval columns on every eval_every-th row and the last; training return blank on odd rows."""
    d = Path(root) / name
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "metrics.csv", "a", newline="") as f:
        w = csv.writer(f)
        if header:
            w.writerow(HEADER)
        for i, s in enumerate(steps, start):
            evaluated = i % eval_every == eval_every - 1 or s == steps[-1]
            vals = {"charts/episodic_return": slope * s / 1000 if i % 2 == 0 else math.nan,
                    "charts/episodic_length": 100.0, "charts/SPS": math.nan if i == 0 else 5000.0,
                    "charts/fell_fraction": 0.25, "charts/dropped_fraction": 0.75,
                    "losses/qf_loss": 0.5, "weights/ess": 0.9, **{f"reward_terms/{t}": 0.1 * k for k, t in
                                                                  enumerate(TERMS)}}
            ev = [slope * s / 100, 1000.0, 0.0] if evaluated else [math.nan] * 3
            w.writerow([s, repr(t0 + 2.5 * i)] + [fmt(vals[m]) for m in METRICS] + [fmt(v) for v in ev])
    return d


def test_load_run_blanks_and_exact_numbers(tmp_path):
    d = write_run(tmp_path, "flowrl__3__1765500000", [1000, 2000, 3000, 4000], eval_every=2)
    run = plot.load_run(d)
    assert (run["exp_name"], run["seed"], run["run_name"]) == ("flowrl", 3, "flowrl__3__1765500000")
    np.testing.assert_array_equal(run["global_step"], [1000, 2000, 3000, 4000])
    assert run["wall_time"][1] == 1765500002.5
    assert np.isnan(run["charts/SPS"][0]) and run["charts/SPS"][1] == 5000.0
    assert np.isnan(run["charts/episodic_return"][[1, 3]]).all()
    np.testing.assert_array_equal(run["eval/episodic_return"], [np.nan, 20.0, np.nan, 40.0])
    assert run["reward_terms/stand_reward"][0] == 0.1 * 2  # exact round trip through repr
    assert set(HEADER) <= set(run)
    # the csv path itself and a downsampled copy named <run name>.csv read the same
    copy = tmp_path / "flowrl__3__1765500000.csv"
    copy.write_bytes((d / "metrics.csv").read_bytes())
    for path in (d / "metrics.csv", copy):
        other = plot.load_run(path)
        assert other["run_name"] == "flowrl__3__1765500000"
        np.testing.assert_array_equal(other["eval/episodic_return"], run["eval/episodic_return"])


def test_load_run_resume_appends_rows(tmp_path):
    # first process logs up to 5000 but checkpointed at 3000; the resumed one appends from 4000 without a header
    write_run(tmp_path, "sac__1__1", [1000, 2000, 3000, 4000, 5000])
    write_run(tmp_path, "sac__1__1", [4000, 5000, 6000], slope=2.0, header=False, start=5)
    run = plot.load_run(tmp_path / "sac__1__1")
    np.testing.assert_array_equal(run["global_step"], [1000, 2000, 3000, 4000, 5000, 6000])
    assert run["losses/qf_loss"].shape == (6,)
    assert run["eval/episodic_return"][-1] == 2.0 * 6000 / 100  # the resumed process's rows win
    assert run["wall_time"][3] == 1765500000.0 + 2.5 * 5


def test_group_runs():
    runs = [{"exp_name": e, "seed": s, "run_name": f"{e}__{s}__9"} for e, s in
            [("snqf", 2), ("flowrl", 3), ("flowrl", 1), ("my_exp", 7), ("flowrl", 2)]]
    groups = plot.group_runs(runs)
    assert list(groups) == ["flowrl", "my_exp", "snqf"]
    assert [r["seed"] for r in groups["flowrl"]] == [1, 2, 3]
    assert [r["seed"] for r in groups["snqf"]] == [2]
    assert plot.parse_run_name("my-exp__12__1765500000") == ("my-exp", 12)


def test_aggregate_two_linear_runs():
    # y = x on [0, 10] and y = 2x + 1 on [2, 12] (blank rows mixed in): overlap [2, 10]
    xs1, ys1 = [0, 2, 4, np.nan, 6, 8, 10], [0, 2, 4, 5, np.nan, 8, 10]
    xs2 = np.arange(2.0, 13.0)
    ys2 = 2 * xs2 + 1
    ys2[3] = np.nan
    grid, mean, lo, hi = plot.aggregate([xs1, xs2], [ys1, ys2], num_points=5)
    np.testing.assert_allclose(grid, [2, 4, 6, 8, 10])
    np.testing.assert_allclose(lo, [2, 4, 6, 8, 10])
    np.testing.assert_allclose(hi, [5, 9, 13, 17, 21])
    np.testing.assert_allclose(mean, [3.5, 6.5, 9.5, 12.5, 15.5])
    # one run: its own valid points; no valid point or no overlap: empty
    g, m, l, h = plot.aggregate([xs1], [ys1], 5)
    np.testing.assert_array_equal(g, [0, 2, 4, 8, 10])
    np.testing.assert_array_equal(m, l)
    assert plot.aggregate([[np.nan]], [[1.0]], 5)[0].size == 0
    assert plot.aggregate([[0, 1], [2, 3]], [[0, 1], [2, 3]], 5)[0].size == 0


def test_downsample():
    rows = [{"global_step": str(i), "charts/x": "1.0", "eval/episodic_return": "5.0" if i % 50 == 49 else ""}
            for i in range(1000)]
    kept = plot.downsample(rows, 100)
    steps = [int(r["global_step"]) for r in kept]
    assert len(kept) == 100 and steps == sorted(set(steps))
    assert steps[0] == 0 and steps[-1] == 999
    assert {s for s in steps if s % 50 == 49} == set(range(49, 1000, 50))
    assert np.diff(steps).max() <= 25  # the other rows are spread evenly
    assert plot.downsample(rows[:30], 100) == rows[:30]
    # more eval rows than max_rows: all of them are still kept
    many = plot.downsample([dict(r, **{"eval/episodic_return": "1"}) for r in rows[:50]], 10)
    assert len(many) == 50


def test_cli_pngs_and_downsample(tmp_path):
    pytest.importorskip("matplotlib")
    runs = tmp_path / "runs"
    steps = list(range(2000, 60001, 2000))
    for seed, slope in [(1, 1.0), (2, 1.5), (3, 0.5)]:
        write_run(runs, f"flowrl__{seed}__1765500000", steps, slope=slope)
    write_run(runs, "sac__1__1765500100", steps[:20], slope=2.0)
    out = tmp_path / "plots"
    assert plot.main([str(runs), "--out", str(out), "--reference", "--num-points", "50"]) == 0
    names = ["eval_return", "eval_return_wallclock", "eval_length", "success_rate", "reward_terms", "train_return",
             "train_length", "fell_fraction", "dropped_fraction"]
    for name in names:
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == PNG and len(data) > 1000, name

    small = tmp_path / "results"
    assert plot.main(["downsample", str(runs / "flowrl__1__1765500000"), str(runs / "sac__1__1765500100"),
                      "--out", str(small), "--max-rows", "12"]) == 0
    copy = plot.load_run(small / "flowrl__1__1765500000.csv")
    full = plot.load_run(runs / "flowrl__1__1765500000")
    assert copy["global_step"].size == 12 and copy["global_step"][-1] == 60000
    ev = np.isfinite(full["eval/episodic_return"])
    np.testing.assert_array_equal(copy["eval/episodic_return"][np.isfinite(copy["eval/episodic_return"])],
                                  full["eval/episodic_return"][ev])
    # the downsampled CSVs plot too (a glob of them)
    out2 = tmp_path / "plots2"
    assert plot.main([str(small / "*.csv"), "--out", str(out2)]) == 0
    assert (out2 / "eval_return.png").read_bytes()[:8] == PNG
    out3 = tmp_path / "plots3"
    assert plot.main([str(runs), "--out", str(out3), "--reference", "--num-points", "50", "--log-x"]) == 0
    assert (out3 / "eval_return.png").read_bytes() != (out / "eval_return.png").read_bytes()


def test_log_x_sets_only_the_step_axes():
    plt = pytest.importorskip("matplotlib.pyplot")
    fig, (a, b, c) = plt.subplots(1, 3)
    plot._style(a, "step", "y", log_x=True)
    plot._style(b, "minutes", "y", log_x=True)
    plot._style(c, "step", "y")
    assert (a.get_xscale(), b.get_xscale(), c.get_xscale()) == ("log", "linear", "linear")
    assert "log" in a.get_xlabel()
    plt.close(fig)


def test_missing_or_empty_input(tmp_path):
    missing = tmp_path / "no_such_run"
    with pytest.raises(SystemExit, match="no_such_run"):
        plot.main([str(missing), "--out", str(tmp_path / "o")])
    empty = tmp_path / "flowrl__1__1"
    empty.mkdir()
    (empty / "metrics.csv").write_text(",".join(HEADER) + "\n")
    with pytest.raises(SystemExit, match="no data rows"):
        plot.main([str(empty), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match=str(tmp_path / "nothing")):
        plot.main(["downsample", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")])
    # as a script: nonzero exit and the path on stderr
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "plot.py"), str(missing), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "no_such_run" in proc.stderr


def test_budget_picks_the_last_evaluation_inside_the_budget(tmp_path, capsys):
    # rows every 2.5 s at steps 1000, 2000, ...; evaluations on every 4th row (return = slope * step / 100)
    steps = list(range(1000, 20001, 1000))
    for seed, slope in [(1, 1.0), (2, 2.0)]:
        write_run(tmp_path, f"flowrl__{seed}__1765500000", steps, slope=slope)
    run = plot.load_run(tmp_path / "flowrl__1__1765500000")
    # evaluated rows: i = 3, 7, 11, 15, 19 at 7.5, 17.5, 27.5, 37.5, 47.5 s after the first row
    assert plot.at_budget(run, 30.0) == (27.5, 12000, 120.0, 0.0)
    assert plot.at_budget(run, 17.5) == (17.5, 8000, 80.0, 0.0)
    assert all(math.isnan(v) for v in plot.at_budget(run, 5.0))
    assert plot.main(["budget", str(tmp_path), "--seconds", "30"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("eval return at 30 s |") and len(lines) == 5
    assert lines[2] == "| flowrl__1__1765500000 | 1 | 5,000 | 28 | 12,000 | 120.0 |"
    assert lines[3] == "| flowrl__2__1765500000 | 2 | 5,000 | 28 | 12,000 | 240.0 |"
    assert lines[4] == "| **flowrl** (mean of 2) | | | | 12,000 | **180.0** |"
    # a run logged without wall_time, eval or SPS columns: blanks, not a KeyError
    bare = {"global_step": run["global_step"], "run_name": "bare__1__1765500000", "seed": 1}
    assert all(math.isnan(v) for v in plot.at_budget(bare, 30.0))
    row = plot.budget_table({"bare": [bare]}, 30.0).splitlines()[2]
    assert row == "| bare__1__1765500000 | 1 | nan | nan | nan | nan |"
    with pytest.raises(SystemExit):
        plot.main(["budget", str(tmp_path), "--seconds", "0"])
    assert "--seconds must be a positive number of seconds, got 0" in capsys.readouterr().err


def test_steps_picks_the_evaluation_nearest_each_step_within_5_percent(tmp_path, capsys):
    # evaluations (return = slope * step / 100) at rows 3, 7, 11, 15, 19: steps 4000, 8000, 12000, 16000, 20000
    steps = list(range(1000, 20001, 1000))
    write_run(tmp_path, "flowrl__1__1765500000", steps, slope=1.0)
    write_run(tmp_path, "flowrl__2__1765500000", steps[:10], slope=2.0)  # evaluated at 4000, 8000, 10000 (last)
    run = plot.load_run(tmp_path / "flowrl__1__1765500000")
    assert plot.at_step(run, 12000) == (12000, 120.0)
    assert plot.at_step(run, 12500) == (12000, 120.0)       # 500 from 12000: within 5 % of 12,500
    assert all(math.isnan(v) for v in plot.at_step(run, 14000))  # nearest are 2000 away: more than 5 %
    assert plot.main(["steps", str(tmp_path), "--at", "8000", "20000"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| run | seed | return at 8,000 | return at 20,000 |"
    assert lines[2] == "| flowrl__1__1765500000 | 1 | 80.0 | 200.0 |"
    assert lines[3] == "| flowrl__2__1765500000 | 2 | 160.0 |  |"  # seed 2 stopped at 10,000
    assert lines[4] == "| **flowrl** (mean) | | **120.0** (n=2) | **200.0** (n=1) |"
    with pytest.raises(SystemExit):
        plot.main(["steps", str(tmp_path), "--at", "-5"])
    assert "--at takes positive env step counts, got -5" in capsys.readouterr().err
