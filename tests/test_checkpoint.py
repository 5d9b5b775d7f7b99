"""Checkpoints (one safetensors file per seed, checkpoint.safetensors) of all four scripts: one identical
implementation; a file that is not a checkpoint, truncated or with a damaged header, with a tensor of another shape
or dtype, a missing or an unexpected tensor or a NaN, from another script or another step, an .npz of an older
version or a pickle crafted to run code, is refused with one line naming the problem, before anything is compiled
and without touching any file (nothing runs: the crafted pickle's marker file never appears); the same through the
command line, before the env is built; the CSV is cut back to the checkpoint on resume; and a run SIGKILLed between
checkpoints, or while writing them, resumes from the last whole set with no duplicate or missing CSV row."""

import csv
import importlib
import json
import pickle
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors
import safetensors.numpy

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from event_files import assert_events_match_csv, event_files  # noqa: E402
from subprocess_env import cpu_env  # noqa: E402
from toy_env import ToyBandit  # noqa: E402

SCRIPTS = ["flowrl", "snqf", "sac", "ppo"]
OFF = dict(num_envs=4, updates_per_step=1, batch_size=16, steps_per_chunk=2, buffer_size=256, learning_starts=16,
           hidden=16, expansion=1, num_eval_envs=2, eval_max_steps=6, eval_every=10_000)  # chunks of 8 env steps
SMALL = {"flowrl": OFF, "snqf": OFF, "sac": OFF,
         "ppo": dict(num_envs=4, num_steps=2, num_minibatches=2, update_epochs=1, hidden=16, expansion=1,
                     num_eval_envs=2, eval_max_steps=6, eval_every=10_000)}  # chunks of 8 env steps
HEAD = ".learner.params['actor']['head']['w']"  # a tensor every script's checkpoint holds
FILE = "checkpoint.safetensors"


def section(text: str) -> str:
    """The checkpoint code: from its section's comment line to the device helpers that follow it."""
    return text[text.index("# --- Checkpoints:"):text.index("\ndef num_devices(")]


def test_checkpoint_code_is_identical_in_the_four_scripts():
    texts = {name: section((ROOT / f"{name}.py").read_text()) for name in SCRIPTS}
    for name in SCRIPTS[1:]:
        assert texts[name] == texts["flowrl"], name
    for word in ("pickle", "np.load", "zipfile", "allow_pickle"):  # safetensors reads the files; nothing unpickles
        assert word not in texts["flowrl"].replace("a pickle", ""), word
    for name in SCRIPTS:
        source = (ROOT / f"{name}.py").read_text()
        assert "import pickle" not in source and "checkpoint.pkl\"" not in source, name
        assert importlib.import_module(name).CHECKPOINT_FILE == FILE, name


class Evil:
    """Unpickling this creates the file `marker` (what a shared file could do instead: anything)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


# ------------------------------------------------------------------------------------ bad files, refused

@pytest.fixture(scope="module", params=["flowrl", "ppo"])
def saved(request, tmp_path_factory):
    """A two-seed run directory of a checkpoint (random finite arrays on the script's template, step 24) and a
    metrics.csv with rows past it, written by the script's own save_checkpoints; nothing compiled."""
    mod = importlib.import_module(request.param)
    args = mod.Args(num_seeds=2, total_timesteps=64, checkpoint_every=24, **SMALL[request.param])
    env = ToyBandit(episode_length=6)
    fns = mod.make_train(args, env)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seed, args.seed + 2))
    template = jax.eval_shape(jax.vmap(fns.init), keys)
    rng = np.random.default_rng(0)
    state = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype) if jnp.issubdtype(s.dtype, jnp.floating)
                         else np.zeros(s.shape, s.dtype), template)
    root = tmp_path_factory.mktemp(f"saved_{request.param}")
    names = [f"{request.param}__{s}__0" for s in (1, 2)]
    paths = [root / "runs" / name / FILE for name in names]
    for path in paths:
        path.parent.mkdir(parents=True)
        (path.parent / "metrics.csv").write_text("global_step,x\r\n" + "".join(f"{8 * i},{i}\r\n" for i in range(1, 6)))
    mod.save_checkpoints([str(p) for p in paths], args, state, names, 24)
    return dict(mod=mod, args=args, env=env, fns=fns, template=template, state=state, root=root, names=names)


def read(path: Path):
    """(header, tensors) of a checkpoint, read with safetensors itself."""
    with safetensors.safe_open(str(path), "np") as f:
        return json.loads(f.metadata()["header"]), {name: f.get_tensor(name) for name in f.keys()}


def rewrite(mod, src: Path, dst: Path, change) -> None:
    """dst = src with change(header, tensors) applied."""
    header, tensors = read(src)
    change(header, tensors)
    safetensors.numpy.save_file(tensors, str(dst), metadata={"header": json.dumps(header)})


def set_shape(header, tensors):
    tensors[HEAD] = np.zeros((3, 3), np.float32)


def set_dtype(header, tensors):
    tensors[HEAD] = tensors[HEAD].astype(np.float64)


def nan(header, tensors):
    tensors[HEAD] = tensors[HEAD].copy()
    tensors[HEAD][0, 1] = np.nan


def sibling(path: Path) -> Path:
    """Seed 1's checkpoint beside seed 0's."""
    return path.parents[1] / path.parent.name.replace("__1__", "__2__") / FILE


def damage_the_header(path: Path) -> None:
    """One byte of the JSON header that safetensors reads first (after its 8-byte length) made invalid JSON."""
    data = bytearray(path.read_bytes())
    data[8] = ord("#")  # the header's opening brace
    path.write_bytes(bytes(data))


def unknown_dtype(path: Path) -> None:
    """The header of HEAD rewritten to a dtype that safetensors does not know (an 'object' array, say), the file's
    length unchanged."""
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    header[HEAD]["dtype"] = "O"
    text = json.dumps(header).encode()
    path.write_bytes(len(text).to_bytes(8, "little") + text + data[8 + n:])


# safetensors reads a file's first 8 bytes as its header's length: a zip's or a pickle's is far too large
OLD = (r"checkpoint.safetensors is not a checkpoint of {script} \(Error while deserializing header: header too large; "
       r"an .npz or .pkl of an older version is never opened\)$")
CASES = {
    # name: (make the bad file at `path` (seed 0's checkpoint; `good` its bytes), the error's pattern)
    "text file": (lambda m, path, good, tmp: path.write_text("global_step,wall_time\n8,1.0\n"),
                  r"checkpoint.safetensors is not a checkpoint of {script} \(Error while deserializing header"),
    "empty file": (lambda m, path, good, tmp: path.write_bytes(b""), r"not a checkpoint of {script}"),
    "truncated": (lambda m, path, good, tmp: path.write_bytes(good[:len(good) // 2]),
                  r"checkpoint.safetensors is not a checkpoint of {script} \(Error while deserializing header"),
    "header damaged": (lambda m, path, good, tmp: damage_the_header(path), r"is not a checkpoint of {script} \("),
    "a dtype safetensors does not know": (lambda m, path, good, tmp: unknown_dtype(path),
                                          r"is not a checkpoint of {script} \(Error while deserializing header"),
    "shape changed": (lambda m, path, good, tmp: rewrite(m, path, path, set_shape),
                      r"checkpoint.safetensors: {head} has shape \(3, 3\), but {script} with the checkpoint's args "
                      r"expects \(\d+, 2\)$"),
    "dtype changed": (lambda m, path, good, tmp: rewrite(m, path, path, set_dtype),
                      r"checkpoint.safetensors: {head} is float64, but {script} with the checkpoint's args expects "
                      r"float32$"),
    "tensor missing": (lambda m, path, good, tmp: rewrite(m, path, path, lambda h, t: t.pop(HEAD)),
                       r"checkpoint.safetensors: {head} has shape none \(absent\), but {script} with the checkpoint's "
                       r"args expects \(\d+, 2\)$"),
    "tensor unexpected": (lambda m, path, good, tmp: rewrite(m, path, path, lambda h, t: t.update(x=np.zeros(1))),
                          r"checkpoint.safetensors: x has shape \(1,\), but {script} with the checkpoint's args "
                          r"expects no such tensor$"),
    "a NaN": (lambda m, path, good, tmp: rewrite(m, path, path, nan),
              r"checkpoint.safetensors: {head} holds a non-finite value \(NaN or inf\), which a run never saves$"),
    "another format": (lambda m, path, good, tmp: rewrite(m, path, path,
                                                         lambda h, t: h.update(format="g1-checkpoint-9")),
                       r"is a checkpoint of '{script}' in format 'g1-checkpoint-9', not of '{script}' in "
                       r"'g1-checkpoint-3'$"),
    "run names that leave runs/": (lambda m, path, good, tmp: rewrite(
        m, path, path, lambda h, t: h.update(run_names=["../../elsewhere", "x"])),
        r"its header lacks or mistypes args, run_names \(directory names\), seed_index or global_step$"),
    "the other seed at another step": (lambda m, path, good, tmp: rewrite(m, sibling(path), sibling(path),
                                                                           lambda h, t: h.update(global_step=16)),
                                       r"__2__0/checkpoint.safetensors \(seed 1, global step 16\) is not of the run "
                                       r"and step of .*__1__0/checkpoint.safetensors \(global step 24\): other "
                                       r"global_step$"),
    "an old .npz checkpoint": (lambda m, path, good, tmp: np.savez(open(path, "wb"), x=np.zeros(3)), OLD),
    "an old pickled checkpoint": (lambda m, path, good, tmp: path.write_bytes(pickle.dumps(
        {"format": "g1-checkpoint-1", "script": f"{m.__name__}.py", "state": [np.zeros(3)]}, protocol=5)), OLD),
    "a pickle crafted to run code": (lambda m, path, good, tmp: path.write_bytes(
        pickle.dumps({"format": "g1-checkpoint-3", "state": Evil(tmp / "marker")}, protocol=5)), OLD),
}


def snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_checkpoint_is_refused_before_compiling_and_nothing_is_written(saved, case, tmp_path, monkeypatch):
    mod, script = saved["mod"], f"{saved['mod'].__name__}.py"
    shutil.copytree(saved["root"] / "runs", tmp_path / "runs")
    path = tmp_path / "runs" / saved["names"][0] / FILE
    make, pattern = CASES[case]
    marker = tmp_path / "marker"
    make(mod, path, path.read_bytes(), tmp_path)
    before = snapshot(tmp_path)
    monkeypatch.chdir(tmp_path)
    resumed = mod.dataclasses.replace(saved["args"], resume=str(path))
    with pytest.raises(mod.CheckpointError) as e:
        mod.run(resumed, saved["env"], saved["env"], saved["fns"])
    message = str(e.value)
    assert re.search(pattern.format(script=re.escape(script), head=re.escape(HEAD)), message), message
    assert "\n" not in message and str(path) in message
    assert snapshot(tmp_path) == before  # nothing written, renamed or truncated
    assert not marker.exists()  # nothing unpickled
    _, chunk, evaluate = mod.batched(saved["fns"], 1)  # what run() used: its cached functions, never called
    assert chunk._cache_size() == 0 and evaluate._cache_size() == 0  # refused before compiling
    if "crafted" in case:  # the file does run code when unpickled: the test is real
        pickle.loads(path.read_bytes())
        assert marker.exists()


def test_missing_file_and_another_scripts_checkpoint(saved, tmp_path):
    mod = saved["mod"]
    with pytest.raises(mod.CheckpointError, match=rf"nope/{FILE}: no such file$"):
        mod.load_checkpoints(str(tmp_path / "nope" / FILE), saved["template"])
    # Another script's checkpoint: the same format (the scripts share this code), its own "script" and args.
    path = tmp_path / "runs" / saved["names"][0] / FILE
    path.parent.mkdir(parents=True)
    other = "ppo.py" if mod.__name__ == "flowrl" else "flowrl.py"
    rewrite(mod, saved["root"] / "runs" / saved["names"][0] / FILE, path, lambda h, t: h.update(script=other))
    with pytest.raises(mod.CheckpointError, match=rf"is a checkpoint of '{other}' in format 'g1-checkpoint-3', not of "
                                                  rf"'{mod.__name__}.py' in 'g1-checkpoint-3'$"):
        mod.load_checkpoints(str(path), saved["template"])


def test_good_checkpoint_loads_exactly_and_opens_without_pickle(saved):
    mod = saved["mod"]
    path = saved["root"] / "runs" / saved["names"][0] / FILE
    state, header, has_buffer = mod.load_checkpoints(str(path), saved["template"], saved["args"])
    jax.tree.map(np.testing.assert_array_equal, state, saved["state"])
    assert header["global_step"] == 24 and header["run_names"] == saved["names"] and header["seed_index"] == 0
    assert has_buffer == (mod.__name__ != "ppo")
    assert not list(path.parent.glob("*.tmp"))
    header, tensors = read(path)  # safetensors reads it as any safetensors file: a JSON header and raw tensors
    assert header == mod.read_checkpoint(str(path)) and header["format"] == mod.CHECKPOINT_FORMAT == "g1-checkpoint-3"
    assert set(header) == {"format", "script", "args", "seed_index", "run_names", "global_step"}
    assert header["args"] == mod.dataclasses.asdict(saved["args"]) and header["script"] == f"{mod.__name__}.py"
    np.testing.assert_array_equal(tensors[HEAD], np.asarray(saved["state"].learner.params["actor"]["head"]["w"][0]))
    assert sorted(tensors) == sorted(name for name, _ in mod._named_leaves(saved["template"]))
    assert read(sibling(path))[0]["seed_index"] == 1
    # Changed args are refused with the fields named; allowed changes pass.
    with pytest.raises(mod.CheckpointError, match="--hidden"):
        mod.check_checkpoints(str(path), mod.dataclasses.replace(saved["args"], hidden=32))
    mod.check_checkpoints(str(path), mod.dataclasses.replace(saved["args"], total_timesteps=10**6))


def test_no_buffer_and_the_scratch_row(tmp_path):
    """--no-save-buffer leaves the buffer's arrays out (restored as zeros); a non-finite value in the buffer's
    scratch row (where rejected transitions go) or in the env state is accepted, elsewhere refused."""
    import flowrl
    args = flowrl.Args(save_buffer=False, **OFF)
    template = jax.eval_shape(jax.vmap(flowrl.make_train(args, ToyBandit()).init), jax.random.PRNGKey(0)[None])
    state = jax.tree.map(lambda s: np.ones(s.shape, s.dtype), template)
    state = state._replace(buffer=state.buffer._replace(obs=state.buffer.obs.copy()))
    state.buffer.obs[0, -1, 0] = np.nan  # seed 0, the scratch row
    path = tmp_path / "runs" / "a" / FILE
    path.parent.mkdir(parents=True)
    flowrl.save_checkpoints([str(path)], args, state, ["a"], 8)
    tensors = read(path)[1]
    assert not any(name.startswith(".buffer.") for name in tensors)
    assert any(name.startswith(".env_state.") for name in tensors)
    loaded, _, has_buffer = flowrl.load_checkpoints(str(path), template)
    assert not has_buffer and float(jnp.abs(loaded.buffer.obs).max()) == 0.0
    flowrl.save_checkpoints([str(path)], flowrl.dataclasses.replace(args, save_buffer=True), state, ["a"], 8)
    loaded, _, has_buffer = flowrl.load_checkpoints(str(path), template)
    assert has_buffer and np.isnan(loaded.buffer.obs[0, -1, 0]) and float(loaded.buffer.obs[0, 0, 0]) == 1.0
    assert flowrl._finite(".env_state.obs", np.array([np.inf]))
    assert not flowrl._finite(".buffer.obs", np.array([[np.nan], [0.0]]))  # a data row
    assert not flowrl._finite(".obs_norm.var", np.array([np.inf]))


def test_truncate_csv(tmp_path):
    import flowrl
    path = tmp_path / "metrics.csv"
    path.write_bytes(b"global_step,x\r\n8,1\r\n16,2\r\n24,3\r\n32,4\r\n40,5\r\n48")  # killed while writing a row
    assert flowrl.truncate_csv(str(path), 24) == 3
    assert path.read_bytes() == b"global_step,x\r\n8,1\r\n16,2\r\n24,3\r\n"
    assert flowrl.truncate_csv(str(path), 24) == 0 and flowrl.truncate_csv(str(tmp_path / "none.csv"), 0) == 0
    assert not list(tmp_path.glob("*.tmp"))


# ------------------------------------------------------------------------------------ the command line

def test_cli_refuses_bad_resume_in_one_line_before_building_the_env(tmp_path):
    crafted = tmp_path / FILE
    crafted.write_bytes(pickle.dumps(Evil(tmp_path / "marker"), protocol=5))
    for path, message in ((tmp_path / "missing" / FILE, "no such file"), (crafted, "is never opened")):
        out = subprocess.run([sys.executable, str(ROOT / "flowrl.py"), "--resume", str(path)], capture_output=True,
                             text=True, env=cpu_env(), timeout=300, cwd=tmp_path)
        lines = [line for line in out.stderr.splitlines() if line.strip() and "warp" not in line.lower()]
        assert out.returncode == 1 and len(lines) == 1 and lines[0].startswith(f"flowrl.py: {path}"), out.stderr
        assert message in lines[0] and "Traceback" not in out.stderr
        assert not (tmp_path / "runs").exists() and not (tmp_path / "marker").exists()


# ------------------------------------------------------------------------------------ kill and resume

DRIVER = textwrap.dedent("""
    import os, signal, sys
    sys.path[:0] = [{root!r}, {tests!r}]
    import importlib
    from toy_env import ToyBandit
    mod = importlib.import_module({name!r})
    args = mod.Args(**{kwargs!r})
    env = ToyBandit(episode_length=6)
    fns = mod.make_train(args, env)
    init, chunk, evaluate = mod.batched(fns)
    calls = [0]

    def dying_chunk(state):  # SIGKILL: no cleanup, no flush, as a killed job
        calls[0] += 1
        if {kill!r} == "chunk" and calls[0] == 6:
            os.kill(os.getpid(), signal.SIGKILL)
        return chunk(state)

    save_file = mod.safetensors.numpy.save_file

    def dying_save(tensors, path, metadata):
        save_file(tensors, path, metadata=metadata)
        header = mod.json.loads(metadata["header"])
        if {kill!r} == "save" and header["global_step"] == 48 and header["seed_index"] == 0:  # seed 1's not yet
            os.kill(os.getpid(), signal.SIGKILL)

    mod.batched = lambda fns, devices=1: (init, dying_chunk, evaluate)
    mod.safetensors.numpy.save_file = dying_save
    mod.run(args, env, env, fns)
""")


@pytest.mark.parametrize("name, kill", [("flowrl", "save"), ("ppo", "chunk")])
def test_killed_run_resumes_from_the_last_whole_checkpoint(name, kill, tmp_path, monkeypatch, capsys):
    """Chunks of 8 env steps, a checkpoint every 24, 64 in all. "chunk": SIGKILLed at the start of the 6th chunk,
    after rows 8-40 (checkpoint at 24). "save": SIGKILLed while writing the checkpoints at 48, after seed 0's
    temporary file (the set at 24 stays whole). The resumed run starts at 24 and the CSV ends with every step
    once: 8, 16, ..., 64, and so do the event files as TensorBoard reads them."""
    mod = importlib.import_module(name)
    kwargs = dict(num_seeds=2 if kill == "save" else 1, total_timesteps=64, checkpoint_every=24, **SMALL[name])
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER.format(root=str(ROOT), tests=str(ROOT / "tests"), name=name, kwargs=kwargs, kill=kill))
    out = subprocess.run([sys.executable, str(driver)], capture_output=True, text=True, env=cpu_env(),
                         timeout=600, cwd=tmp_path)
    assert out.returncode == -9, out.stdout + out.stderr  # SIGKILL
    run_dirs = sorted((tmp_path / "runs").iterdir())
    def rows(run_dir):
        with open(run_dir / "metrics.csv", newline="") as f:
            return [int(r["global_step"]) for r in csv.DictReader(f)]

    logged = [8, 16, 24, 32, 40, 48] if kill == "save" else [8, 16, 24, 32, 40]
    assert all(rows(d) == logged for d in run_dirs)
    ckpt = run_dirs[0] / FILE
    assert all(mod.read_checkpoint(str(d / FILE))["global_step"] == 24 for d in run_dirs)
    assert (run_dirs[0] / f"{FILE}.tmp").exists() == (kill == "save")
    assert not (run_dirs[-1] / f"{FILE}.tmp").exists()

    monkeypatch.chdir(tmp_path)
    args = mod.Args(**{**kwargs, "resume": str(ckpt)})
    assert mod.run(args, ToyBandit(episode_length=6), ToyBandit(episode_length=6)) == 0
    printed = capsys.readouterr().out
    assert "at global step 24" in printed and f"dropped {len(logged) - 3} row(s) past global step 24" in printed
    for d in run_dirs:
        assert rows(d) == list(range(8, 65, 8)), d  # no duplicate, no missing row
        # TensorBoard too: the resumed run's event file drops the killed process's points past 24
        assert len(event_files(d)) == 2 and assert_events_match_csv(d, ["charts/episodic_return", "eval/success_rate"])
        assert mod.read_checkpoint(str(d / FILE))["global_step"] == 64
        assert not (d / f"{FILE}.tmp").exists()
