"""Tests for tools/render.py: the GL backend choice, a 3-step zero-action rollout drawn at 64x48 (one compiled
step function shared by every test), the GIF writer, the command line's glue, load_policy on a tiny flowrl.py
checkpoint written by flowrl.save_checkpoints, each script's deterministic action, load_policy's errors, and
policy files (--export-policy): small, the same actions as their checkpoint, checked shapes; a ppo.py checkpoint and
its policy file likewise; no pickle is ever read (a crafted one that would create a marker file is refused, and the
marker never appears)."""

import ctypes.util
import json
import os
import pickle
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors
import safetensors.numpy

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import render  # noqa: E402  (sets MUJOCO_GL when unset)

PIL = pytest.importorskip("PIL")
from PIL import Image  # noqa: E402

import flowrl  # noqa: E402
import ppo  # noqa: E402
import sac  # noqa: E402
import simba  # noqa: E402
import snqf  # noqa: E402

STEPS, W, H = 3, 64, 48


def zero_policy(obs):
    return jnp.zeros(obs.shape[:-1] + (render.ACTION_SIZE,))


# ------------------------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def env():
    return render.make_env()


@pytest.fixture(scope="module")
def gl(env):
    """Skip the drawing tests where the machine has no headless OpenGL at all (neither OSMesa nor an EGL vendor
    library); fail where one is installed but no context can be made (a real problem)."""
    try:
        render.make_renderer(env.mj_model, H, W).close()
    except render.RenderBackendError as e:
        if os.environ.get("G1_REQUIRE_RENDER") or any(
                ctypes.util.find_library(name) for name in ("OSMesa", "EGL_mesa", "EGL_nvidia")):
            raise
        pytest.skip(f"no headless OpenGL library: {e}")


@pytest.fixture(scope="module")
def rollout(env, gl):
    """3 zero-action steps at 64x48: compiles the step function (the cost of this module)."""
    return render.render_frames(env, zero_policy, STEPS, W, H, jax.random.PRNGKey(0))


# ------------------------------------------------------------------------------------------------ backend

def test_choose_gl_backend(monkeypatch):
    assert os.environ["MUJOCO_GL"]  # set at import when it was unset
    monkeypatch.setenv("MUJOCO_GL", " OSMesa ")
    assert render.choose_gl_backend() == "osmesa"
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert render.choose_gl_backend() == "glfw"
    monkeypatch.delenv("MUJOCO_GL")
    assert render.choose_gl_backend() in ("egl", "osmesa")
    real_find = ctypes.util.find_library
    for gpu, osmesa, want in ((True, True, "egl"), (False, True, "osmesa"), (False, False, "egl")):
        monkeypatch.setattr(render, "_nvidia_gpu_visible", lambda gpu=gpu: gpu)
        monkeypatch.setattr(ctypes.util, "find_library",
                            lambda name, osmesa=osmesa: ("libOSMesa.so.8" if osmesa else None) if name == "OSMesa"
                            else real_find(name))
        assert render.choose_gl_backend() == want, (gpu, osmesa)


def test_renderer_error_names_backend_and_install(env, monkeypatch):
    def broken(*args, **kwargs):
        raise AttributeError("'NoneType' object has no attribute 'glGetError'")

    monkeypatch.setattr(render.mujoco, "Renderer", broken)
    monkeypatch.setattr(render, "_use_backend", lambda backend: None)  # keep mujoco's real context class
    for backend, package in (("osmesa", "libosmesa6"), ("egl", "libegl1")):
        monkeypatch.setenv("MUJOCO_GL", backend)
        with pytest.raises(render.RenderBackendError, match=f"MUJOCO_GL='{backend}'.*{package}"):
            render.make_renderer(env.mj_model, H, W)


# ------------------------------------------------------------------------------------------------ rollout

def test_render_frames(rollout):
    frames, episode_return, length = rollout
    assert frames.dtype == np.uint8 and frames.shape == (STEPS + 1, H, W, 3)
    assert length == STEPS and np.isfinite(episode_return) and episode_return > 0
    for f in frames:  # a scene, not a blank image: many colours, some spread
        assert len(np.unique(f.reshape(-1, 3), axis=0)) > 20 and f.std() > 10
    moved = [not np.array_equal(a, b) for a, b in zip(frames[:-1], frames[1:])]
    assert any(moved), "the robot did not move between frames"


def test_render_frames_every_and_cameras(env, rollout):
    frames, _, length = render.render_frames(env, zero_policy, STEPS, W, H, jax.random.PRNGKey(0), every=2)
    assert length == STEPS and frames.shape == (3, H, W, 3)  # first state, step 2, last step
    np.testing.assert_array_equal(frames[0], rollout[0][0])  # same seed, same start
    free, _, _ = render.render_frames(env, zero_policy, 1, W, H, jax.random.PRNGKey(0), camera="free")
    assert free.shape == (2, H, W, 3) and not np.array_equal(free[0], rollout[0][0])
    with pytest.raises(ValueError, match="no camera 'nope'.*'side'"):
        render.render_frames(env, zero_policy, 1, W, H, jax.random.PRNGKey(0), camera="nope")


# ------------------------------------------------------------------------------------------------ video files

def test_write_gif(tmp_path, rollout):
    frames = np.zeros((5, H, W, 3), np.uint8)
    for i in range(5):
        frames[i, :, : (i + 1) * 10] = (200, 40 * i, 30)
    path = tmp_path / "x.gif"
    render.write_video(path, frames, fps=25)
    assert path.read_bytes()[:4] == b"GIF8"
    with Image.open(path) as im:
        assert im.n_frames == 5 and im.size == (W, H) and im.info["duration"] == 40
        im.seek(4)
        assert np.abs(np.asarray(im.convert("RGB"), int) - frames[4]).max() <= 8
    render.write_gif(tmp_path / "rollout.gif", rollout[0], fps=50)
    with Image.open(tmp_path / "rollout.gif") as im:  # Pillow merges identical consecutive frames
        assert 1 < im.n_frames <= len(rollout[0])


def test_mp4_needs_imageio(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    with pytest.raises(ValueError, match="imageio"):
        render.write_video(tmp_path / "x.mp4", np.zeros((2, H, W, 3), np.uint8), fps=25)


def test_command_line(tmp_path, env, rollout, monkeypatch, capsys):
    """main() end to end, with the module's env and zero policy (no new compile)."""
    monkeypatch.setattr(render, "make_env", lambda: env)
    monkeypatch.setattr(render, "random_policy", lambda script, seed: (flowrl.Args(), zero_policy))
    out = tmp_path / "cli.gif"
    argv = ["--random-policy", "flowrl", "--out", str(out), "--steps", "2", "--width", str(W), "--height",
            str(H), "--fps", "50", "--fast-reset"]
    assert render.main(argv) == 0
    assert "episode return" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.size == (W, H) and im.info["duration"] == 20
    with pytest.raises(SystemExit):
        render.parse_args([])  # neither a checkpoint nor --random-policy
    assert render.main([str(tmp_path / "missing.npz")]) == 1


# ------------------------------------------------------------------------------------------------ policies

TINY = dict(hidden=16, expansion=2, actor_blocks=1, critic_blocks=1)


@pytest.fixture(scope="module")
def tiny_checkpoint(env, tmp_path_factory):
    """A flowrl.py checkpoint written by flowrl.save_checkpoints from a RunnerState of a tiny config: the template
    from eval_shape of make_train(args, env).init (nothing compiled; render caches it for load_policy), zeros,
    real parameters and a non-trivial normaliser."""
    args = flowrl.Args(num_envs=2, buffer_size=8, batch_size=4, value_blocks=1, save_buffer=False, **TINY)
    template = render.train_state_template(flowrl, args, env)
    state = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template)
    params = flowrl.init_params(jax.random.PRNGKey(1), args, env.observation_size, env.action_size)
    obs_norm = simba.RSNormState(mean=jnp.full(env.observation_size, 0.1), var=jnp.full(env.observation_size, 4.0),
                                 count=jnp.float32(100.0))
    state = state._replace(learner=state.learner._replace(params=params), obs_norm=obs_norm)
    path = tmp_path_factory.mktemp("run") / "checkpoint.safetensors"
    flowrl.save_checkpoints([str(path)], args, jax.tree.map(lambda x: np.asarray(x)[None], state), ["run"], 0)
    return path, params, obs_norm


def test_load_policy(env, tiny_checkpoint):
    path, params, obs_norm = tiny_checkpoint
    args, policy = render.load_policy(path, env)
    assert isinstance(args, flowrl.Args) and args.hidden == 16 and args.resume is None
    obs = jax.random.normal(jax.random.PRNGKey(2), (env.observation_size,))
    action = np.asarray(policy(obs))
    want = flowrl.flow_action(params["actor"], simba.rsnorm_apply(obs_norm, obs, clip=args.obs_clip),
                              jnp.zeros(env.action_size), args.flow_steps)
    assert action.shape == (env.action_size,) and np.all(np.abs(action) <= 1)
    np.testing.assert_allclose(action, want, rtol=1e-5, atol=1e-6)
    assert np.abs(action).max() > 1e-3


def test_deterministic_actions_of_every_script():
    """Each script's evaluate action: flow from a^0 = 0 (flowrl, snqf), tanh of the mean (sac), the mean (ppo)."""
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(3), (2, render.OBS_SIZE))
    norm = simba.RSNormState(jnp.full(render.OBS_SIZE, 0.5), jnp.full(render.OBS_SIZE, 2.0), jnp.float32(10.0))
    obs_n = simba.rsnorm_apply(norm, obs, clip=10.0)
    for mod in (flowrl, snqf, sac, ppo):
        args = mod.Args(**TINY)
        actor = mod.init_params(jax.random.PRNGKey(4), args, render.OBS_SIZE, render.ACTION_SIZE)["actor"]
        got = np.asarray(render.make_policy(mod, args, actor, norm)(obs))
        if mod in (flowrl, snqf):
            want = mod.flow_action(actor, obs_n, jnp.zeros((2, render.ACTION_SIZE)), args.flow_steps)
        elif mod is sac:
            want = jnp.tanh(sac.gaussian_params(actor, obs_n, (args.log_std_min, args.log_std_max))[0])
        else:
            want = simba.apply(actor, obs_n)
        assert got.shape == (2, render.ACTION_SIZE), mod.__name__
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=mod.__name__)


class Evil:
    """Unpickling this creates the file `marker`."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def read(path):
    """(header, tensors) of a checkpoint or a policy file, read with safetensors itself (no pickle inside)."""
    with safetensors.safe_open(str(path), "np") as f:
        return json.loads(f.metadata()["header"]), {name: f.get_tensor(name) for name in f.keys()}


def rewrite(src, dst, change=None, **header_changes):
    """dst = src with change(tensors) applied and header fields replaced (None: removed)."""
    header, tensors = read(src)
    header = {k: v for k, v in {**header, **header_changes}.items() if v is not None}
    if change:
        change(tensors)
    safetensors.numpy.save_file(tensors, str(dst), metadata={"header": json.dumps(header)})
    return dst


HEAD = ".learner.params['actor']['head']['w']"


def test_formats_agree_with_the_scripts():
    for mod in (flowrl, snqf, sac, ppo):
        assert render.CHECKPOINT_FORMAT == mod.CHECKPOINT_FORMAT == "g1-checkpoint-3", mod.__name__


def test_load_policy_errors(tmp_path, env, tiny_checkpoint):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"junk.safetensors is not a checkpoint of flowrl.py.*, or is truncated or "
                                         r"damaged \(SafetensorError"):
        render.load_policy(junk, env)
    marker = tmp_path / "marker"
    for name, obj in (("old.pkl", {"script": "flowrl.py", "args": {}, "state": []}), ("evil.npz", Evil(marker))):
        (tmp_path / name).write_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))
        with pytest.raises(ValueError, match=rf"{name} is a pickle or an .npz .*render.py does not read it"):
            render.load_policy(tmp_path / name, env)
    assert not marker.exists()
    np.savez(tmp_path / "plain.npz", weights=np.zeros(3))  # a policy file of an older version: an .npz
    with pytest.raises(ValueError, match="plain.npz is a pickle or an .npz"):
        render.load_policy(tmp_path / "plain.npz", env)
    safetensors.numpy.save_file({"weights": np.zeros(3)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ValueError, match="plain.safetensors is not a checkpoint.*a safetensors file without a header"):
        render.load_policy(tmp_path / "plain.safetensors", env)
    with pytest.raises(ValueError, match="'dqn.py'"):
        render.load_policy(rewrite(tiny_checkpoint[0], tmp_path / "other.safetensors", script="dqn.py"), env)
    short = rewrite(tiny_checkpoint[0], tmp_path / "short.safetensors", lambda a: a.pop(HEAD))
    with pytest.raises(ValueError, match=rf"short.safetensors does not hold the tensors flowrl.py with its args has "
                                         rf"\(missing: {re.escape(HEAD)}"):
        render.load_policy(short, env)

    def nan(arrays):
        arrays[HEAD] = arrays[HEAD].copy()
        arrays[HEAD][0, 0] = np.nan
    with pytest.raises(ValueError, match=rf"nan.safetensors: {re.escape(HEAD)} holds a non-finite value"):
        render.load_policy(rewrite(tiny_checkpoint[0], tmp_path / "nan.safetensors", nan), env)


# ------------------------------------------------------------------------------------------------ policy files

@pytest.fixture(scope="module")
def tiny_policy(env, tiny_checkpoint, tmp_path_factory):
    """The policy file of tiny_checkpoint (export_policy; the template is cached, nothing compiled)."""
    path = tmp_path_factory.mktemp("share") / "policy.safetensors"
    written = render.export_policy(tiny_checkpoint[0], path, env)
    return path, written


def test_export_policy(env, tiny_checkpoint, tiny_policy):
    ckpt, params, obs_norm = tiny_checkpoint
    path, written = tiny_policy
    assert path.stat().st_size * 20 < ckpt.stat().st_size, (path.stat().st_size, ckpt.stat().st_size)
    assert not Path(f"{path}.tmp").exists()
    header, arrays = read(path)
    saved, _ = read(ckpt)
    assert header["format"] == "g1-policy-3" and header["script"] == "flowrl.py" and header == written
    assert set(header) == {"format", "script", "args", "global_step", "run_name"}
    assert header["args"] == saved["args"] and header["global_step"] == 0 and header["run_name"] == "run"
    actor = {render.ACTOR + jax.tree_util.keystr(k): np.asarray(x)
             for k, x in jax.tree_util.tree_flatten_with_path(params["actor"])[0]}
    assert set(arrays) == set(actor) | {".obs_norm.mean", ".obs_norm.var", ".obs_norm.count"}
    for name, x in actor.items():
        np.testing.assert_array_equal(arrays[name], x)
    np.testing.assert_array_equal(arrays[".obs_norm.var"], obs_norm.var)
    # The policy file acts exactly as its checkpoint: same arrays, same dtypes, one compiled program for both.
    args, from_file = render.load_policy(path, env)
    _, from_ckpt = render.load_policy(ckpt, env)
    assert isinstance(args, flowrl.Args) and args.hidden == 16 and args.resume is None
    act = jax.jit(lambda policy_fn, obs: policy_fn(obs))
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(5), (4, env.observation_size))
    got, want = np.asarray(act(from_file, obs)), np.asarray(act(from_ckpt, obs))
    assert got.shape == (4, env.action_size) and np.abs(want).max() > 1e-3
    np.testing.assert_allclose(got, want, rtol=0, atol=0)


@pytest.fixture(scope="module")
def ppo_checkpoint(env, tmp_path_factory):
    """A ppo.py checkpoint written by ppo.save_checkpoints at step 16 from a RunnerState of a tiny config: zeros but
    for real parameters and a non-trivial normaliser (nothing compiled)."""
    args = ppo.Args(num_envs=2, num_steps=2, num_minibatches=1, **TINY)
    state = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), render.train_state_template(ppo, args, env))
    params = ppo.init_params(jax.random.PRNGKey(6), args, env.observation_size, env.action_size)
    obs_norm = simba.RSNormState(mean=jnp.full(env.observation_size, -0.2), var=jnp.full(env.observation_size, 0.25),
                                 count=jnp.float32(50.0))
    state = state._replace(learner=state.learner._replace(params=params), obs_norm=obs_norm)
    path = tmp_path_factory.mktemp("ppo_run") / "checkpoint.safetensors"
    ppo.save_checkpoints([str(path)], args, jax.tree.map(lambda x: np.asarray(x)[None], state), ["ppo__1__0"], 16)
    return path, params, obs_norm


def test_ppo_checkpoint_and_its_policy_file(env, ppo_checkpoint, tmp_path):
    """A ppo.py checkpoint renders the Gaussian mean mu(s) of its actor on the normalised observation (unclipped: the
    env clips it), as ppo.py evaluates; its policy file holds the actor and the normaliser only (not log_std, the
    critic or the optimiser) and acts exactly as the checkpoint."""
    path, params, obs_norm = ppo_checkpoint
    args, policy = render.load_policy(path, env)
    assert isinstance(args, ppo.Args) and args.hidden == 16 and args.num_steps == 2 and args.resume is None
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(7), (4, env.observation_size))
    want = np.asarray(simba.apply(params["actor"], simba.rsnorm_apply(obs_norm, obs, clip=args.obs_clip)))
    got = np.asarray(policy(obs))
    assert got.shape == (4, env.action_size) and np.abs(want).max() > 1e-4
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    out = tmp_path / "ppo_policy.safetensors"
    header = render.export_policy(path, out, env)
    assert (header["script"], header["global_step"], header["run_name"]) == ("ppo.py", 16, "ppo__1__0")
    _, tensors = read(out)
    assert {k for k in tensors if not k.startswith(render.ACTOR)} == {".obs_norm.mean", ".obs_norm.var",
                                                                       ".obs_norm.count"}
    np.testing.assert_array_equal(tensors[HEAD], np.asarray(params["actor"]["head"]["w"]))
    _, from_file = render.load_policy(out, env)
    np.testing.assert_array_equal(np.asarray(from_file(obs)), got)


def test_export_policy_errors(tmp_path, env, tiny_checkpoint, tiny_policy):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.safetensors is not a checkpoint"):
        render.export_policy(junk, tmp_path / "out.safetensors", env)
    marker = tmp_path / "marker"
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(Evil(marker)))
    with pytest.raises(ValueError, match="evil.pkl is a pickle"):
        render.export_policy(tmp_path / "evil.pkl", tmp_path / "out.safetensors", env)
    assert not marker.exists()
    with pytest.raises(ValueError, match="is a policy file already"):
        render.export_policy(tiny_policy[0], tmp_path / "out.safetensors", env)
    with pytest.raises(ValueError, match="is the checkpoint itself"):
        render.export_policy(tiny_checkpoint[0], tiny_checkpoint[0], env)
    assert not (tmp_path / "out.safetensors").exists()


def test_policy_file_errors(tmp_path, env, tiny_policy):
    def load(change=None, **header_changes):
        return render.load_policy(rewrite(tiny_policy[0], tmp_path / "bad.safetensors", change, **header_changes), env)

    def put(name, value):
        return lambda arrays: arrays.__setitem__(name, value)

    with pytest.raises(ValueError, match=rf"bad.safetensors: {re.escape(HEAD)} has shape \(3, 3\), but flowrl.py"):
        load(put(HEAD, np.zeros((3, 3), np.float32)))
    with pytest.raises(ValueError, match=r"bad.safetensors: .obs_norm.mean has shape \(5,\)"):
        load(put(".obs_norm.mean", np.zeros(5, np.float32)))
    with pytest.raises(ValueError, match=r"bad.safetensors: .obs_norm.mean is float64, but flowrl.py"):
        load(put(".obs_norm.mean", np.zeros(render.OBS_SIZE, np.float64)))
    with pytest.raises(ValueError, match=r"bad.safetensors: .obs_norm.var holds a non-finite value"):
        load(put(".obs_norm.var", np.full(render.OBS_SIZE, np.inf, np.float32)))
    with pytest.raises(ValueError, match=r"does not hold the tensors flowrl.py with its args has \(missing: "
                                         r".learner.params\['actor'\]\['proj'\]\['b'\]"):
        load(lambda a: a.pop(".learner.params['actor']['proj']['b']"))
    with pytest.raises(ValueError, match=r"unexpected: extra"):
        load(put("extra", np.zeros(1)))
    with pytest.raises(ValueError, match="policy file without its 'args'"):
        load(args=None)
    with pytest.raises(ValueError, match="'dqn.py'"):
        load(script="dqn.py")
    with pytest.raises(ValueError, match=r"format 'g1-policy-1'; render.py reads"):
        load(format="g1-policy-1")


def test_command_line_export(tmp_path, env, tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.setattr(render, "make_env", lambda: env)
    out = tmp_path / "cli_policy.safetensors"
    assert render.main(["--export-policy", str(out), str(tiny_checkpoint[0])]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and " MB)" in printed and "flowrl.py" in printed and "global step 0" in printed
    assert read(out)[0]["format"] == "g1-policy-3"
    assert render.main(["--export-policy", str(out), str(tmp_path / "missing.safetensors")]) == 1
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(Evil(tmp_path / "marker")))
    assert render.main([str(tmp_path / "evil.pkl")]) == 1  # refused before the env is built
    assert "is a pickle" in capsys.readouterr().err and not (tmp_path / "marker").exists()
    with pytest.raises(SystemExit):
        render.parse_args(["--export-policy", str(out), "--random-policy", "flowrl"])
    assert render._exporting(["--export-policy", "x"]) and render._exporting(["--export-policy=x"])
    assert render._exporting(["ckpt.npz", "--exp", "x"]) and not render._exporting(["--out", "x", "--", "-x"])
