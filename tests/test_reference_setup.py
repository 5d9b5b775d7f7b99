"""The study's setup, flag by flag: the README's reference commands parse to the reference codes' values on every
point where this project's defaults differ, and the flags behind them do what the reference codes do (CFM
reduction over action dims, 20 % of each minibatch from the newest transitions, raw observations)."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flowrl  # noqa: E402
import simba  # noqa: E402
import sac  # noqa: E402
import snqf  # noqa: E402

# The reference values, from the reference codes (the study's JAX FlowRL, KshitijBhat/humanoid-bench
# jaxrl_m/examples/mujoco/flowrl.py and run_flowrl.py; the official FlowRL, bytedance/FlowRL; HumanoidBench's
# SAC, jaxrl_m/examples/mujoco/sac.py). docs/ALGORITHMS.md lists them with their sources.
FLOW_REFERENCE = dict(
    num_envs=1, updates_per_step=1, batch_size=256,        # one env, one update of batch 256 per env step
    network="plain", hidden=512,                           # LayerNorm MLPs of width 512
    cfm_reduction="mean", cfm_target="squashed",           # mean over action dims of ||v - (a - a0)||^2, a squashed
    recent_fraction=0.2, recent_window=2048,               # sample_flowrl_batch / Replaybuffer.sample
    obs_norm=False, eval_deterministic=False,              # raw observations; evaluation samples a^0
    learning_rate=3e-4, gamma=0.99, policy_frequency=2, target_update_rate=0.95, learning_starts=5000,
    buffer_size=1_000_000, flow_steps=1, lam=0.1,
)
REFERENCE = {
    "flowrl": (flowrl, {**FLOW_REFERENCE, "expectile": 0.9, "weight_min": 1e-3, "weight_max": 1.0}),
    "snqf": (snqf, FLOW_REFERENCE),
    # run_sac.py: batch_size 64, start_steps 1e4; sac.py: hidden_dims (256, 256) ReLU MLPs without layer norm,
    # log_std clipped to [-10, 2], target entropy -|A| / 2, temperature 1
    "sac": (sac, dict(num_envs=1, updates_per_step=1, batch_size=64, target_entropy=-37 / 2, init_alpha=1.0,
                      network="mlp", hidden=256, log_std_min=-10.0, log_std_max=2.0, log_std_clip=True,
                      obs_norm=False, learning_rate=3e-4, gamma=0.99, policy_frequency=1,
                      target_update_rate=0.005, learning_starts=10_000, buffer_size=1_000_000)),
}


def readme_command(script: str) -> list:
    """The README's one line `python <script> ...  # the study's setup`, as argv after the script name."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines()
             if re.match(rf"python {script}\.py .*# the study's setup", line)]
    assert len(lines) == 1, f"README needs exactly one '# the study's setup' command for {script}.py, has {lines}"
    return shlex.split(lines[0].split("#")[0])[2:]


@pytest.mark.parametrize("script", sorted(REFERENCE))
def test_readme_reference_command_is_the_reference(script):
    mod, reference = REFERENCE[script]
    args = tyro.cli(mod.Args, args=readme_command(script))
    mod.validate_args(args)
    wrong = {k: (getattr(args, k), v) for k, v in reference.items() if getattr(args, k) != v}
    assert not wrong, f"{script}: (parsed, reference) {wrong}"
    # Each of these points is a choice where the project's defaults differ: the command must carry it.
    defaults = mod.Args()
    assert {k for k, v in reference.items() if getattr(defaults, k) != v} <= set(
        re.sub("^no_", "", a[2:].replace("-", "_")) for a in readme_command(script) if a.startswith("--"))


@pytest.mark.parametrize("mod", [flowrl, snqf])
def test_cfm_reduction_mean_is_the_reference_codes_per_dim_mean(mod):
    """reduction "mean" is the reference codes' jnp.mean((v - (a - a0))**2, axis=-1); "sum" the paper's norm,
    action_dim times larger."""
    obs_size, act = 3, 5
    params = mod.init_params(jax.random.PRNGKey(0), mod.Args(hidden=8, expansion=1), obs_size, act)
    rng = np.random.default_rng(1)
    obs, a = rng.standard_normal((6, obs_size)), np.tanh(rng.standard_normal((6, act)))
    a0, t = np.clip(rng.standard_normal((6, act)), -1, 1), rng.uniform(size=6)
    v = np.asarray(mod.velocity(params["actor"], obs, t[:, None] * a + (1 - t[:, None]) * a0, t))
    reference = np.mean((v - (a - a0)) ** 2, axis=-1)
    np.testing.assert_allclose(mod.cfm_per_sample(params["actor"], obs, a, a0, t, "mean"), reference, rtol=1e-5)
    np.testing.assert_allclose(mod.cfm_per_sample(params["actor"], obs, a, a0, t, "sum"), act * reference, rtol=1e-5)
    np.testing.assert_allclose(mod.cfm_per_sample(params["actor"], obs, a, a0, t), act * reference, rtol=1e-5)


@pytest.mark.parametrize("mod", [flowrl, snqf, sac])
def test_recent_fraction_draws_from_the_newest_rows(mod):
    capacity, batch = 10, 1000
    buffer = mod.buffer_init(capacity, 1, 1)

    def add(buffer, values):
        x = jnp.asarray(values, jnp.float32)[:, None]
        return mod.buffer_add(buffer, x, jnp.zeros_like(x), x[:, 0], x, jnp.zeros(len(values)))[0]

    buffer = add(buffer, range(7))  # rows 0..6 hold 0..6
    obs = np.asarray(mod.buffer_sample(buffer, jax.random.PRNGKey(0), batch, 0.3, 3)[0][:, 0])
    assert set(obs[:700]) == set(range(7)) and set(obs[700:]) == {4, 5, 6}
    buffer = add(buffer, range(7, 14))  # wraps: 10..13 overwrite rows 0..3, ptr = 4
    obs = np.asarray(mod.buffer_sample(buffer, jax.random.PRNGKey(1), batch, 0.3, 3)[0][:, 0])
    assert set(obs[:700]) == set(range(4, 14)) and set(obs[700:]) == {11, 12, 13}
    # a window wider than the filled rows draws from all of them; fraction 0 is uniform (the default)
    assert set(np.asarray(mod.buffer_sample(add(mod.buffer_init(capacity, 1, 1), range(3)), jax.random.PRNGKey(2),
                                            batch, 0.5, 2048)[0][500:, 0])) == {0, 1, 2}
    uniform = mod.buffer_sample(buffer, jax.random.PRNGKey(3), batch)[0]
    np.testing.assert_array_equal(uniform, mod.buffer_sample(buffer, jax.random.PRNGKey(3), batch, 0.0, 3)[0])
    assert set(np.asarray(uniform[:, 0])) == set(range(4, 14))
    # The split is the reference's: int(0.8 * 256) = 204 uniform rows first, then 256 - 204 = 52 from the window.
    buffer = add(mod.buffer_init(100, 1, 1), range(100))
    obs = np.stack([np.asarray(mod.buffer_sample(buffer, jax.random.PRNGKey(k), 256, 0.2, 3)[0][:, 0])
                    for k in range(20)])
    assert np.isin(obs[:, 204:], [97, 98, 99]).all() and not np.isin(obs[:, 203], [97, 98, 99]).all()
    assert (~np.isin(obs[:, :204], [97, 98, 99])).mean() > 0.9  # uniform over 100 rows, 3 of them the window
    obs = np.asarray(mod.buffer_sample(buffer, jax.random.PRNGKey(0), 10, 0.9, 3)[0][:, 0])
    assert np.isin(obs[1:], [97, 98, 99]).all()  # 9 of 10 from the window, although (1 - 0.9) * 10 < 1 in floats


@pytest.mark.parametrize("mod", [flowrl, snqf, sac])
def test_new_flags_are_validated(mod):
    cases = [(dict(recent_fraction=1.5), "--recent-fraction"), (dict(recent_window=0), "--recent-window")]
    if mod is not sac:
        cases.append((dict(cfm_reduction="max"), "--cfm-reduction"))
    for overrides, flag in cases:
        with pytest.raises(ValueError, match=flag):
            mod.validate_args(mod.Args(**overrides))


def readme_cpu_demo(script: str) -> list:
    """The README's 2-core CPU run for `script` (flowrl.py's line, which names snqf.py and sac.py as taking the same
    flags, or ppo.py's own), as argv after the script name."""
    text = (ROOT / "README.md").read_text()
    block = text[text.index("on a 2-core CPU"):].split("```")[1].splitlines()[1:]
    own = [line for line in block if line.startswith(f"python {script}.py ")]
    shared = [line for line in block if line.startswith("python flowrl.py ") and f"{script}.py" in line.split("#")[-1]]
    assert len(own + shared) == 1, (script, block)
    return shlex.split((own + shared)[0].split("#")[0])[2:]


@pytest.mark.parametrize("script", ["flowrl", "snqf", "sac", "ppo"])
def test_cpu_demo_parses_and_validates(script):
    """The README's 2-core CPU run is one that each script's own command line accepts, and a small one."""
    mod = __import__(script)
    args = tyro.cli(mod.Args, args=readme_cpu_demo(script))
    mod.validate_args(args)
    assert args.num_envs == 16 and args.hidden == 64 and args.total_timesteps <= 30_000


def test_sac_log_std_clip_is_jaxrl_m_policy():
    """--log-std-clip: log_std = clip(o, lo, hi) of the head's second half (jaxrl_m's Policy, log_std_min -10),
    the default the smooth lo + (hi - lo) (tanh(o) + 1) / 2; the log-density is the tanh-squashed Gaussian's
    either way (distrax Tanh bijector), checked against numpy."""
    args = tyro.cli(sac.Args, args=readme_command("sac"))
    obs_size, act = 4, 3
    actor = sac.init_params(jax.random.PRNGKey(0), sac.Args(network="mlp", hidden=8), obs_size, act)["actor"]
    assert set(actor) == {"layers"} and len(actor["layers"]) == 3  # Dense, ReLU, Dense, ReLU, Dense
    # A head scaled so that log_std spans both bounds.
    actor["layers"][-1]["w"] = 40.0 * actor["layers"][-1]["w"]
    obs = np.random.default_rng(0).standard_normal((64, obs_size)).astype(np.float32)
    out = np.asarray(simba.apply(actor, obs), np.float64)
    mean, o = out[:, :act], out[:, act:]
    assert (o < -10).any() and (o > 2).any()
    m, log_std = sac.gaussian_params(actor, obs, (args.log_std_min, args.log_std_max), clip=True)
    np.testing.assert_allclose(m, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(log_std, np.clip(o, -10, 2), rtol=1e-5, atol=1e-5)
    _, smooth = sac.gaussian_params(actor, obs, (-10.0, 2.0))
    np.testing.assert_allclose(smooth, -10 + 6 * (np.tanh(o) + 1), rtol=1e-5, atol=1e-5)
    noise = np.random.default_rng(1).standard_normal((64, act)).astype(np.float32)
    a, log_pi = sac.sample_action(actor, obs, noise, (-10.0, 2.0), clip=True)
    ls = np.clip(o, -10, 2)
    x = mean + np.exp(ls) * noise
    ref = np.sum(-0.5 * noise**2 - ls - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(x) ** 2 + 1e-30), -1)
    np.testing.assert_allclose(a, np.tanh(x), rtol=1e-5, atol=1e-6)
    keep = np.all(np.abs(x) < 5, -1)  # where 1 - tanh^2 is representable in float64 without cancellation
    np.testing.assert_allclose(np.asarray(log_pi)[keep], ref[keep], rtol=1e-4, atol=1e-3)


def large_batch_dry_run(scripts: str, **env) -> subprocess.CompletedProcess:
    """benchmarks/large_batch.sh SCRIPTS in its DRY_RUN mode: the commands it would run, one line each, on stdout."""
    return subprocess.run(["bash", str(ROOT / "benchmarks" / "large_batch.sh"), "/tmp/unused", "1600", scripts],
                          env={"PATH": "/usr/bin:/bin", "DRY_RUN": "1", **env}, capture_output=True, text=True)


def large_batch_lines(scripts: str, **env) -> list:
    done = large_batch_dry_run(scripts, **env)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def parse_command(line: str):
    """(module, Args) of one printed command line `script.py FLAGS...`, parsed as the script's tyro CLI would."""
    script, *argv = shlex.split(line)
    mod = REFERENCE[script.removesuffix(".py")][0]
    return mod, tyro.cli(mod.Args, args=argv)


def large_batch_commands(scripts: str) -> dict:
    """The same commands parsed and validated (impl 'jax': Warp is not installed here), {exp_name: (module, Args)}."""
    commands = {}
    for line in large_batch_lines(scripts):
        mod, args = parse_command(line)
        mod.validate_args(args)
        commands[args.exp_name] = (mod, args)
    return commands


def test_large_batch_run_is_the_reference_bar_the_sampling():
    """Issue 20's large-batch run (docs/BENCHMARKS.md 4.21): the reference choices on every point but the sampling,
    256 sampled uses per transition as in the study, and each variant changes only what its name says."""
    runs = large_batch_commands("flowrl sac snqf flowrl:u64 sac:u32 snqf:lr1e3 sac:u128 snqf:u256 flowrl:u64+f32 "
                                "flowrl:e128")
    assert sorted(runs) == ["lb_flowrl", "lb_flowrl_e128", "lb_flowrl_u64", "lb_flowrl_u64_f32", "lb_sac",
                            "lb_sac_u128", "lb_sac_u32", "lb_snqf", "lb_snqf_lr1e3", "lb_snqf_u256"]
    sampling = {"num_envs", "updates_per_step", "batch_size", "learning_starts", "eval_deterministic"}
    for name in ("lb_flowrl", "lb_snqf"):
        mod, args = runs[name]
        reference = REFERENCE[name.removeprefix("lb_")][1]
        assert {k: getattr(args, k) for k in reference if k not in sampling} == {
            k: v for k, v in reference.items() if k not in sampling}
    _, args = runs["lb_sac"]
    assert (args.network, args.hidden, args.recent_fraction, args.obs_norm, args.target_entropy, args.init_alpha) == (
        "plain", 512, 0.2, False, -18.5, 0.01)
    steps = {"updates_per_step", "batch_size"}
    expected_changes = {"lb_flowrl_u64": steps, "lb_sac_u32": steps, "lb_sac_u128": steps, "lb_snqf_u256": steps,
                        "lb_snqf_lr1e3": {"learning_rate"}, "lb_flowrl_u64_f32": steps | {"compute_dtype"},
                        "lb_flowrl_e128": steps | {"num_envs"}}
    for name, (mod, args) in runs.items():
        assert (args.impl, args.num_seeds) == ("jax", 2)
        assert args.num_envs == (128 if name.endswith("_e128") else 1024), name
        assert args.compute_dtype == ("float32" if name.endswith("_f32") else "bfloat16"), name
        uses = args.updates_per_step * args.batch_size / args.num_envs  # sampled uses of each transition
        assert uses == 256, (name, uses)
        base = runs[name.split("_")[0] + "_" + name.split("_")[1]][1]
        changed = {k for k in vars(args) if getattr(args, k) != getattr(base, k)} - {"exp_name"}
        assert changed == expected_changes.get(name, set()), (name, changed)
    assert (runs["lb_flowrl_u64_f32"][1].updates_per_step, runs["lb_flowrl_e128"][1].updates_per_step) == (64, 8)
    assert all("--impl warp " in line for line in large_batch_lines("flowrl sac", IMPL="warp"))
    assert all(" --num-seeds 3 " in line for line in large_batch_lines("flowrl sac:u64", SEEDS="3"))


def test_readme_best_measured_command_is_the_measured_run():
    """The README's `# the best measured so far` line trains what BENCHMARKS 4.26 measured, large_batch.sh's
    flowrl:u64, on every field but those of the run itself (seeds, length, evaluation and checkpoint schedule)."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if "# the best measured so far" in line]
    assert len(lines) == 1, lines
    _, readme = parse_command(lines[0].split("#")[0].removeprefix("python "))
    _, measured = large_batch_commands("flowrl:u64")["lb_flowrl_u64"]
    flowrl.validate_args(readme)
    run_fields = {"exp_name", "num_seeds", "impl", "total_timesteps", "eval_every", "checkpoint_every", "save_buffer",
                  "time_limit"}
    differ = {k for k in vars(readme) if getattr(readme, k) != getattr(measured, k)}
    assert differ <= run_fields, {k: (getattr(readme, k), getattr(measured, k)) for k in differ - run_fields}


def test_large_batch_rejects_unknown_names():
    for scripts, message in (("ppo", "unknown script 'ppo'"), ("sac:u7", "unknown variant 'u7'"),
                             ("flowrl:u64+x", "unknown variant 'x'")):
        done = large_batch_dry_run(scripts)
        assert done.returncode == 2 and message in done.stderr, (scripts, done)


def test_study_setup_resumes_each_run_from_its_newest_checkpoint(tmp_path):
    """benchmarks/study_setup.sh ... resume: each of its three runs continues from the newest checkpoint of its seed 1
    (the scripts' CHECKPOINT_FILE) and a run with none starts afresh; without "resume" none resumes."""
    for name, stamp in (("study_flowrl_1env", 5), ("study_flowrl_1env", 9), ("study_sac_16env", 7)):
        ckpt = tmp_path / "runs" / f"{name}__1__{stamp}" / flowrl.CHECKPOINT_FILE
        ckpt.parent.mkdir(parents=True)
        ckpt.write_bytes(b"")
        os.utime(ckpt, (stamp, stamp))  # the newest by modification time, as `ls -t` orders

    def dry_run(*extra, **env):
        return subprocess.run(["bash", str(ROOT / "benchmarks" / "study_setup.sh"), "/tmp/unused", "600", "2", *extra],
                              env={"PATH": "/usr/bin:/bin", "DRY_RUN": "1", **env}, cwd=tmp_path,
                              capture_output=True, text=True)

    def lines(*extra, **env):
        done = dry_run(*extra, **env)
        assert done.returncode == 0, done.stderr
        return done.stdout.splitlines()

    resumed = {parse_command(line)[1].exp_name: line for line in lines("resume")}
    assert resumed["study_flowrl_1env"].endswith(f" --resume runs/study_flowrl_1env__1__9/{flowrl.CHECKPOINT_FILE}")
    assert resumed["study_sac_16env"].endswith(f" --resume runs/study_sac_16env__1__7/{flowrl.CHECKPOINT_FILE}")
    assert "--resume" not in resumed["study_flowrl_16env"]
    assert not any("--resume" in line for line in lines())
    for line in resumed.values():  # and every command parses and validates
        mod, args = parse_command(line)
        mod.validate_args(args)
    # RUNS keeps only the runs it names (by --exp-name), resumed as before; a name of no run is refused
    runs = "study_sac_16env study_flowrl_16env"
    assert lines("resume", RUNS=runs) == [resumed["study_flowrl_16env"], resumed["study_sac_16env"]]
    done = dry_run(RUNS="study_flowrl_16env study_flowrl")
    assert done.returncode == 2 and "no run named 'study_flowrl'" in done.stderr, done.stderr
    # EXTRA's flags come after each run's own, so they win (tyro: the last of a repeated flag)
    extra = lines(RUNS=runs, EXTRA="--no-save-buffer --checkpoint-every 512000")
    assert len(extra) == 2
    for line in extra:
        parsed = parse_command(line)[1]
        assert (parsed.save_buffer, parsed.checkpoint_every, parsed.num_envs) == (False, 512000, 16)
