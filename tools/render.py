r"""Render one evaluation episode of a trained policy on g1-window-v0 as a GIF (or MP4).

    python tools/render.py runs/<run>/checkpoint.safetensors --out rollout.gif [--steps 300] \
        [--width 480 --height 360] [--camera side|free|NAME] [--fps 25] [--seed 0]
    python tools/render.py --export-policy policy.safetensors runs/<run>/checkpoint.safetensors  # the actor alone
    python tools/render.py policy.safetensors --out rollout.gif                  # renders as the checkpoint

`--random-policy flowrl|snqf|sac|ppo` (instead of a checkpoint) renders freshly initialised parameters of that
script (seeded by --seed), for demos and for checking the renderer without a trained run.

The checkpoint is one seed's `checkpoint.safetensors` (its siblings of other seeds are not read) written by
flowrl.py, snqf.py, sac.py or ppo.py: a safetensors file of tensors named by their key path in the script's
RunnerState, with a JSON header in its metadata (see the scripts' save_checkpoints), never a pickle. Its "script"
names the module to import (one of the four); its "args" rebuild that script's Args; the parameters and the
observation normaliser are the first two fields (`learner`, `obs_norm`) of the script's RunnerState, whose
structure comes from `jax.eval_shape` of the script's own `make_train(args, env).init` (nothing is compiled for
that). The action is the deterministic one of each
script's `evaluate`, always (whatever --eval-deterministic the run used): flowrl/snqf integrate the flow from
a^0 = 0, sac takes tanh of the Gaussian mean, ppo the Gaussian mean.

Policy files: a checkpoint is 0.4-1.6 GB at the defaults (critics, optimiser states, replay buffer, env state;
docs/BENCHMARKS.md 6); `--export-policy POLICY CHECKPOINT` writes (atomically) what rendering needs, about 4.4 MB
at width 256 (flowrl, snqf and ppo defaults), 17 MB at 512 (sac's), and exits without rendering (it needs no
OpenGL: MUJOCO_GL=disable unless MUJOCO_GL is set). It is a safetensors file of the checkpoint's
`.learner.params['actor']...` and `.obs_norm...` tensors, under the checkpoint's names, with the JSON header
{"format": "g1-policy-3", "script", "args", "global_step", "run_name"} in its metadata. load_policy and the
command line take a policy file wherever they take a checkpoint. Either is read with safetensors, never unpickled
(a pickle or an .npz, e.g. a checkpoint or policy file of an older version, is refused unread: unpickling runs any
code a file carries), and its tensors are checked against the script's RunnerState template (names, shapes, dtypes,
finite values) before anything is compiled; a policy file's actions are exactly those of its checkpoint.

Rollout: the MJX env (`g1_window_env.G1WindowEnv`, impl "jax", one env) starts from `env.reset` (jitted; with
--fast-reset through the step function's auto-reset instead, one compiled program fewer) and is stepped by one
jitted function (policy + `env.step`) until the episode terminates or is truncated, or --steps steps have passed;
the episode return and length are printed. C MuJoCo only draws: after each step the state's qpos/qvel are copied into an
`mujoco.MjData` of the env's MjModel, `mj_forward` places the bodies and `mujoco.Renderer` draws a frame.
Frames are taken every round(50 / fps) control steps (the env runs at 50 Hz), so the video plays in real time
(--fps 50: every step); the first and the last state are always drawn.

Renderer backend (MUJOCO_GL), chosen before mujoco is imported unless MUJOCO_GL is already set: "egl" when an
NVIDIA GPU is visible, else "osmesa" when libOSMesa is installed, else "egl" (Mesa's EGL renders on the CPU with
llvmpipe; Debian/Ubuntu: apt-get install libegl1 libegl-mesa0). If no OpenGL context can be made, the error
says which backend was tried and what to install.
"""

from __future__ import annotations

import argparse
import ctypes.util
import dataclasses
import functools
import gc
import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SCRIPTS = ("flowrl.py", "snqf.py", "sac.py", "ppo.py")
CHECKPOINT_FORMAT = "g1-checkpoint-3"  # the scripts' CHECKPOINT_FORMAT (tests/test_render.py checks they agree)
POLICY_FORMAT = "g1-policy-3"  # a policy file of --export-policy (g1-policy-2: an .npz; g1-policy-1: a pickle)
ACTOR, NORM = ".learner.params['actor']", ".obs_norm"  # name prefixes of the tensors a policy needs
WHAT = "a checkpoint of flowrl.py, snqf.py, sac.py or ppo.py nor a policy file of tools/render.py --export-policy"
HEADLESS_BACKENDS = ("egl", "osmesa")


def _nvidia_gpu_visible() -> bool:
    if os.path.exists("/dev/nvidia0"):
        return True
    if shutil.which("nvidia-smi") is None:
        return False
    try:
        return subprocess.run(["nvidia-smi", "-L"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def choose_gl_backend() -> str:
    """MUJOCO_GL to render with: an existing MUJOCO_GL as is (lower-cased, as mujoco reads it); else "egl"
    with an NVIDIA GPU, "osmesa" when libOSMesa is loadable, otherwise "egl" (Mesa's EGL renders on the CPU)."""
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if current:
        return current
    if _nvidia_gpu_visible():
        return "egl"
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    return "egl"


INSTALL_HINTS = {
    "egl": "Mesa's EGL for CPU rendering (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1) or, with an "
           "NVIDIA GPU, the driver's EGL (libEGL_nvidia); or install libosmesa6 and set MUJOCO_GL=osmesa",
    "osmesa": "OSMesa (Debian/Ubuntu: apt-get install libosmesa6), or set MUJOCO_GL=egl with Mesa's EGL "
              "(apt-get install libegl1 libegl-mesa0)",
}


class RenderBackendError(RuntimeError):
    """No OpenGL context could be created for mujoco.Renderer."""


def backend_error(backend: str, failure: str) -> RenderBackendError:
    hint = INSTALL_HINTS.get(backend, "a display for GLFW, or set MUJOCO_GL=egl (Mesa's EGL: apt-get install "
                                      "libegl1 libegl-mesa0) or MUJOCO_GL=osmesa (apt-get install libosmesa6)")
    return RenderBackendError(f"could not create an OpenGL context for mujoco.Renderer with MUJOCO_GL={backend!r} "
                              f"({failure}). Install {hint}.")


def _exporting(argv) -> bool:
    """--export-policy, or an abbreviation of it that argparse accepts, is among the command-line arguments."""
    return any(len(opt) > 2 and "--export-policy".startswith(opt) for opt in (a.split("=")[0] for a in argv))


# Before mujoco is imported (g1_window_env and the scripts import it), which reads MUJOCO_GL once. Exporting a
# policy draws nothing, so it needs no OpenGL library at all.
if __name__ == "__main__" and _exporting(sys.argv[1:]):
    os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MUJOCO_GL", choose_gl_backend())
try:
    import mujoco
except Exception as e:  # e.g. MUJOCO_GL=osmesa without libOSMesa fails inside PyOpenGL with an AttributeError
    _error = backend_error(os.environ["MUJOCO_GL"], f"import mujoco failed: {type(e).__name__}: {e}")
    if __name__ == "__main__":
        sys.exit(f"render.py: {_error}")
    raise _error from e

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import safetensors.numpy  # noqa: E402

import simba  # noqa: E402
from g1_window_env import ACTION_SIZE, FRAME_SKIP, OBS_SIZE, EnvConfig, G1WindowEnv  # noqa: E402


# ----------------------------------------------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------------------------------------------
def _use_backend(backend: str) -> None:
    """If mujoco was imported before MUJOCO_GL was set (by another module of the same process, e.g. a test
    session), it picked GLFW, which needs a display; switch its context class to the headless backend chosen."""
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:
        return
    if backend not in HEADLESS_BACKENDS or getattr(gl_context, "_MUJOCO_GL", None) != "":
        return  # mujoco already uses what MUJOCO_GL said when it was imported
    gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
    gl_context._MUJOCO_GL = backend


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """mujoco.Renderer with the backend of MUJOCO_GL; a RenderBackendError that says what to install if no OpenGL
    context can be made. Enlarges the model's offscreen buffer when the image is bigger. Close it when done."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or "glfw"
    if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
    failure = None
    try:
        _use_backend(backend)
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # noqa: BLE001 - every backend fails differently (EGLError, AttributeError, FatalError)
        failure = f"{type(e).__name__}: {e}"
    # The half-built Renderer's __del__ raises too; collect it quietly before raising the clear error.
    hook, sys.unraisablehook = sys.unraisablehook, lambda _: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook
    raise backend_error(backend, failure)


def _camera(model: mujoco.MjModel, name: str):
    """A fixed camera of the model by name, or a free camera following the pelvis for "free"."""
    if name == "free":
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, cam)
        cam.distance, cam.azimuth, cam.elevation = 3.2, 45.0, -15.0  # from behind-left of the robot
        return cam
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise ValueError(f"the model has no camera {name!r}; use one of {names + ['free']}")
    return name


# ----------------------------------------------------------------------------------------------------------------
# Rollout
# ----------------------------------------------------------------------------------------------------------------
def make_env() -> G1WindowEnv:
    return G1WindowEnv(EnvConfig(impl="jax"), num_envs=1)


@functools.cache
def _step_fn(env):
    """One compiled program per env: action = policy(obs), then env.step (policies are jax.tree_util.Partial
    pytrees, so parameters are arguments, not constants, and one policy function compiles once)."""
    return jax.jit(lambda policy, state: env.step(state, policy(state.obs)))


@functools.cache
def _reset_fn(env):
    return jax.jit(env.reset)


@functools.cache
def _state_shape(env):
    return jax.eval_shape(env.reset, jax.random.PRNGKey(0))


def _first_state(env, key, policy, step, exact_reset: bool):
    """The episode's first state. exact_reset: jax.jit(env.reset)(key), as the scripts' evaluate starts (one more
    compiled program: tens of seconds on CPU). Otherwise env.reset through the compiled step: a placeholder state
    at t = episode_length - 1 is truncated by `step`, which auto-resets it from the same key split as env.reset.
    That episode starts as training's auto-reset episodes do: same obs, head position and key as env.reset, but
    its data is not forwarded yet (the first mj_step does that; quaternions in qpos are not normalised until
    then), so the trajectory differs from env.reset's by float rounding (about 1e-4 in obs after a step)."""
    if exact_reset:
        return _reset_fn(env)(key)
    placeholder = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), _state_shape(env))
    placeholder = placeholder._replace(key=key, t=jnp.asarray(env.episode_length - 1, jnp.int32))
    state = step(policy, placeholder)
    if int(state.t) != 0:
        raise RuntimeError("the env did not auto-reset the placeholder state")
    return state


def render_frames(env, policy_fn, steps: int, width: int, height: int, key, camera: str = "side",
                  every: int = 1, exact_reset: bool = False):
    """Run one episode of at most `steps` steps with action = policy_fn(obs) and draw it.

    Returns (frames, episode_return, length): frames is a uint8 (T, height, width, 3) array of the first state,
    every `every`-th step's state and the last state (T = length + 1 for every = 1). policy_fn maps a (107,)
    observation to a (37,) action in [-1, 1]: a plain JAX function or a jax.tree_util.Partial holding parameters
    (as load_policy returns). camera: a camera name of the model or "free". exact_reset: start from
    jax.jit(env.reset)(key) instead of an auto-reset through the step function (see _first_state)."""
    if steps < 1 or every < 1:
        raise ValueError(f"steps and every must be >= 1, got {steps} and {every}")
    if not isinstance(policy_fn, jax.tree_util.Partial):
        policy_fn = jax.tree_util.Partial(policy_fn)
    model, nq = env.mj_model, env.mj_model.nq
    cam = _camera(model, camera)
    step = _step_fn(env)
    data = mujoco.MjData(model)
    renderer = make_renderer(model, height, width)
    frames = []

    def draw(obs):  # obs = concat(qpos, qvel)
        data.qpos[:], data.qvel[:] = obs[:nq], obs[nq:]
        mujoco.mj_forward(model, data)
        if isinstance(cam, mujoco.MjvCamera):
            cam.lookat[:] = (data.qpos[0], data.qpos[1], 0.9)
        renderer.update_scene(data, camera=cam)
        frames.append(np.array(renderer.render(), np.uint8))

    try:
        state = _first_state(env, key, policy_fn, step, exact_reset)
        draw(np.asarray(state.obs))
        episode_return, length = 0.0, 0
        for i in range(steps):
            state = step(policy_fn, state)
            length += 1
            done = bool(state.terminated > 0) or bool(state.truncated > 0)
            # final_obs is the state the step reached, before an auto-reset replaced data and obs.
            episode_return = float(state.info["episode_return"] if done else state.episode_return)
            if (i + 1) % every == 0 or done or i == steps - 1:
                if float(state.info["nonfinite"]) > 0:
                    print(f"warning: non-finite physics or action at step {length}; the episode ends there",
                          file=sys.stderr)
                else:
                    draw(np.asarray(state.final_obs))
            if done:
                break
    finally:
        renderer.close()
    return np.stack(frames), episode_return, length


# ----------------------------------------------------------------------------------------------------------------
# Policies
# ----------------------------------------------------------------------------------------------------------------
def _script_module(script):
    if script not in SCRIPTS:
        raise ValueError(f"the checkpoint was written by {script!r}, which tools/render.py does not know "
                         f"(known: {', '.join(SCRIPTS)})")
    return importlib.import_module(Path(script).stem)


def make_policy(mod, args, actor_params, obs_norm, action_size: int = ACTION_SIZE):
    """The deterministic evaluation action of `mod` (flowrl, snqf, sac or ppo) as a jax.tree_util.Partial
    obs -> action; observations are normalised as the scripts do (simba.rsnorm_apply with args.obs_clip)."""
    name = mod.__name__
    if name in ("flowrl", "snqf"):  # flowrl.py / snqf.py make_train.evaluate with eval_deterministic: a^0 = 0
        def action(actor, norm, obs):
            a0 = jnp.zeros(obs.shape[:-1] + (action_size,))
            return mod.flow_action(actor, simba.rsnorm_apply(norm, obs, clip=args.obs_clip), a0, args.flow_steps)
    elif name == "sac":  # sac.py make_train.evaluate with eval_deterministic: noise = 0, i.e. tanh(mean)
        def action(actor, norm, obs):
            noise = jnp.zeros(obs.shape[:-1] + (action_size,))
            return mod.sample_action(actor, simba.rsnorm_apply(norm, obs, clip=args.obs_clip), noise,
                                     (args.log_std_min, args.log_std_max), clip=args.log_std_clip)[0]
    elif name == "ppo":  # ppo.py make_train.evaluate with eval_deterministic: the mean (the env clips to [-1, 1])
        def action(actor, norm, obs):
            return simba.apply(actor, simba.rsnorm_apply(norm, obs, clip=args.obs_clip))
    else:
        raise ValueError(f"no evaluation action known for script {name!r} (known: {', '.join(SCRIPTS)})")
    return jax.tree_util.Partial(action, actor_params, obs_norm)


def _script_args(mod, saved: dict):
    fields = {f.name for f in dataclasses.fields(mod.Args)}
    unknown = sorted(set(saved) - fields)
    if unknown:
        print(f"warning: ignoring checkpoint args {mod.__name__}.py does not have: {', '.join(unknown)}",
              file=sys.stderr)
    return mod.Args(**{**{k: v for k, v in saved.items() if k in fields}, "resume": None})


def _read_header(path) -> dict:
    """The JSON header of a checkpoint or a policy file (safetensors files, see export_policy), read without pickle;
    the rest is checked by policy_parts (a checkpoint's header by its script's read_checkpoint)."""
    with open(path, "rb") as f:  # FileNotFoundError and other OSErrors: main() reports them
        magic = f.read(2)
    if magic[:1] == b"\x80" or magic == b"PK":
        raise ValueError(f"{path} is a pickle or an .npz (a checkpoint or policy file of an older version?): "
                         "unpickling can run any code the file carries, so render.py does not read it; use a "
                         "checkpoint.safetensors or a policy file exported from one")
    try:
        with safetensors.safe_open(str(path), "np") as f:
            header = json.loads((f.metadata() or {})["header"])
    except KeyError:
        raise ValueError(f"{path} is not {WHAT} (a safetensors file without a header)") from None
    except Exception as e:  # noqa: BLE001 - safetensors' and JSON's errors alike mean: not a readable header
        raise ValueError(f"{path} is not {WHAT}, or is truncated or damaged ({type(e).__name__}: {e})") from None
    if not isinstance(header, dict) or header.get("format") not in (CHECKPOINT_FORMAT, POLICY_FORMAT):
        raise ValueError(f"{path} is not {WHAT} (format {header.get('format') if isinstance(header, dict) else None!r}; "
                         f"render.py reads {CHECKPOINT_FORMAT!r} and {POLICY_FORMAT!r})")
    return header


_TEMPLATES = {}


def train_state_template(mod, args, env):
    """jax.eval_shape of the script's make_train(args, env).init: the RunnerState's structure and shapes (traced,
    not compiled; cached, as tracing the env's reset takes seconds)."""
    key = (mod.__name__, repr(args), env)
    if key not in _TEMPLATES:
        _TEMPLATES[key] = jax.eval_shape(mod.make_train(args, env).init, jax.random.PRNGKey(0))
    return _TEMPLATES[key]


def _policy_arrays(path, env, header: dict):
    """(mod, args, names, arrays, treedef) of a checkpoint or a policy file whose header was read (_read_header):
    the actor's and the normaliser's tensors by name, as in the checkpoint (".learner.params['actor']...",
    ".obs_norm.mean", ...), checked against the script's RunnerState template: names and shapes before any tensor is
    read, then dtypes and finite values. `treedef` rebuilds (actor params, RSNormState) from the arrays in the order
    of `names`."""
    mod = _script_module(header.get("script"))
    if header["format"] == POLICY_FORMAT:
        if not isinstance(header.get("args"), dict):
            raise ValueError(f"{path} is a {POLICY_FORMAT} policy file without its 'args'")
    else:
        header = mod.read_checkpoint(str(path))  # the script's own checks of its header
    args = _script_args(mod, header["args"])
    env = make_env() if env is None else env
    template = train_state_template(mod, args, env)
    if type(template)._fields[:2] != ("learner", "obs_norm"):
        raise ValueError(f"{mod.__name__}.RunnerState no longer starts with (learner, obs_norm); update tools/render.py")
    head = (template.learner.params["actor"], template.obs_norm)
    keystr = jax.tree_util.keystr
    want = [(ACTOR + keystr(k), s) for k, s in jax.tree_util.tree_flatten_with_path(head[0])[0]]
    want += [(NORM + keystr(k), s) for k, s in jax.tree_util.tree_flatten_with_path(head[1])[0]]
    with safetensors.safe_open(str(path), "np") as f:
        listed = set(f.keys())
        missing = [name for name, _ in want if name not in listed]
        unexpected = sorted(listed - {name for name, _ in want}) if header["format"] == POLICY_FORMAT else []
        if missing or unexpected:
            raise ValueError(f"{path} does not hold the tensors {mod.__name__}.py with its args has (missing: "
                             f"{', '.join(missing[:3]) or 'none'}; unexpected: {', '.join(unexpected[:3]) or 'none'})")
        for name, s in want:
            shape = tuple(f.get_slice(name).get_shape())
            if shape != tuple(s.shape):
                raise ValueError(f"{path}: {name} has shape {shape}, but {mod.__name__}.py with its args expects "
                                 f"{tuple(s.shape)}")
        arrays = [f.get_tensor(name) for name, _ in want]
    for (name, s), x in zip(want, arrays):
        if x.dtype != s.dtype:
            raise ValueError(f"{path}: {name} is {x.dtype}, but {mod.__name__}.py with its args expects {s.dtype}")
        if not mod._finite(name, x):
            raise ValueError(f"{path}: {name} holds a non-finite value (NaN or inf)")
    return mod, args, [name for name, _ in want], arrays, jax.tree.structure(head)


def policy_parts(path, env: G1WindowEnv | None = None, header: dict | None = None):
    """(mod, args, actor_params, obs_norm) of a checkpoint or a policy file: the script's module, its Args,
    learner.params["actor"] and the observation normaliser (a simba.RSNormState), as jax arrays, after checking
    the file's arrays against the script's RunnerState template (names, shapes, dtypes, finite values). `env`
    (built if None) only gives the template's shapes; `header`: the file's header when already read."""
    header = _read_header(path) if header is None else header
    mod, args, _, arrays, treedef = _policy_arrays(path, env, header)
    actor, obs_norm = jax.tree.unflatten(treedef, [jnp.asarray(x) for x in arrays])
    return mod, args, actor, obs_norm


def load_policy(path, env: G1WindowEnv | None = None):
    """(args, policy_fn) of a checkpoint or a policy file (export_policy): the script's Args and its
    deterministic evaluation policy (see make_policy). `env` (built if None) only gives the RunnerState template's
    shapes."""
    mod, args, actor, obs_norm = policy_parts(path, env)
    return args, make_policy(mod, args, actor, obs_norm)


def export_policy(checkpoint_path, out_path, env: G1WindowEnv | None = None) -> dict:
    """Write the policy file of a checkpoint to out_path (atomically: a .tmp file, fsynced, then os.replace) and
    return its header: {"format": "g1-policy-3", "script", "args", "global_step", "run_name"}. The file is a
    safetensors file of the checkpoint's actor and normaliser tensors, under their checkpoint names, with that
    header as JSON in its metadata (no pickle). Renders nothing."""
    header = _read_header(checkpoint_path)
    if header["format"] == POLICY_FORMAT:
        raise ValueError(f"{checkpoint_path} is a policy file already ({POLICY_FORMAT}); --export-policy takes a "
                         "checkpoint.safetensors")
    if os.path.exists(out_path) and os.path.samefile(checkpoint_path, out_path):
        raise ValueError(f"{out_path} is the checkpoint itself; write the policy file elsewhere")
    mod, _, names, arrays, _ = _policy_arrays(checkpoint_path, env, header)
    header = mod.read_checkpoint(str(checkpoint_path))
    policy = {"format": POLICY_FORMAT, "script": header["script"], "args": header["args"],
              "global_step": header["global_step"], "run_name": header["run_names"][header["seed_index"]]}
    tmp = f"{out_path}.tmp"
    try:
        safetensors.numpy.save_file(dict(zip(names, arrays)), tmp, metadata={"header": json.dumps(policy)})
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return policy


def random_policy(script: str, seed: int = 0):
    """(args, policy_fn) with freshly initialised parameters of `script` (default Args, the script's init_params)
    and a fresh normaliser."""
    script = script if script.endswith(".py") else f"{script}.py"
    mod = _script_module(script)
    args = mod.Args()
    params = mod.init_params(jax.random.fold_in(jax.random.PRNGKey(seed), 1), args, OBS_SIZE, ACTION_SIZE)
    return args, make_policy(mod, args, params["actor"], simba.rsnorm_init(OBS_SIZE))


# ----------------------------------------------------------------------------------------------------------------
# Video files
# ----------------------------------------------------------------------------------------------------------------
def write_gif(path, frames, fps: float) -> None:
    """An endlessly looping GIF (Pillow). Pillow merges identical consecutive frames into one longer frame."""
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=max(10, round(1000 / fps)), loop=0)


def write_video(path, frames, fps: float) -> None:
    """.gif through Pillow; .mp4 (or another movie format) through imageio when it is installed."""
    if str(path).lower().endswith(".gif"):
        return write_gif(path, frames, fps)
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ValueError(f"writing {path} needs imageio (pip install imageio imageio-ffmpeg); "
                         "or write a .gif") from None
    imageio.mimwrite(path, list(frames), fps=fps)


# ----------------------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="examples:\n" + __doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", nargs="?", help="runs/<run>/checkpoint.safetensors of flowrl.py, snqf.py, sac.py or "
                   "ppo.py, or a policy file written by --export-policy")
    p.add_argument("--export-policy", metavar="POLICY", help="write the checkpoint's actor and observation "
                   "normaliser to the file POLICY (about 4 MB at width 256, 17 MB at 512; render it as a checkpoint) "
                   "and exit without rendering; the other options are ignored")
    p.add_argument("--random-policy", metavar="SCRIPT", help="render fresh parameters of SCRIPT (flowrl, snqf, sac, "
                   "ppo) instead of a checkpoint")
    p.add_argument("--out", default="rollout.gif", help="output file: .gif (Pillow) or .mp4 (needs imageio)")
    p.add_argument("--steps", type=int, default=300, help="at most this many env steps (50 per second)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--camera", default="side", help="a camera of the model ('side', 'cam_default') or 'free'")
    p.add_argument("--fps", type=float, default=25.0, help="playback frame rate; frames are taken every "
                   "round(50 / fps) steps so that the video plays in real time")
    p.add_argument("--fast-reset", action="store_true", help="start the episode through the step function's "
                   "auto-reset instead of env.reset: one compiled program fewer (about 25 s less on CPU), the same "
                   "initial state up to float rounding")
    p.add_argument("--seed", type=int, default=0, help="seed of the episode's initial state (and of --random-policy)")
    ns = p.parse_args(argv)
    if (ns.checkpoint is None) == (ns.random_policy is None):
        p.error("give either a checkpoint or --random-policy SCRIPT")
    if ns.export_policy and ns.random_policy:
        p.error("--export-policy exports a checkpoint, not --random-policy")
    if ns.steps < 1 or ns.width < 1 or ns.height < 1 or ns.fps <= 0:
        p.error("--steps, --width, --height and --fps must be positive")
    return ns


def main(argv=None) -> int:
    ns = parse_args(argv)
    try:
        if ns.checkpoint:
            _read_header(ns.checkpoint)  # a file that is none of ours fails here, before the env is built
        env = make_env()
        if ns.export_policy:
            policy = export_policy(ns.checkpoint, ns.export_policy, env)
            run = f", run {policy['run_name']}" if policy["run_name"] else ""
            step = f"{policy['global_step']:,}" if isinstance(policy["global_step"], int) else "unknown"
            print(f"wrote {ns.export_policy} ({os.path.getsize(ns.export_policy) / 1e6:.3g} MB): the actor and "
                  f"observation normaliser of {policy['script']}, global step {step}{run}")
            return 0
        if ns.checkpoint:
            args, policy = load_policy(ns.checkpoint, env)
            what = f"{ns.checkpoint} ({type(args).__module__}.py)"
        else:
            args, policy = random_policy(ns.random_policy, ns.seed)
            what = f"fresh {type(args).__module__}.py parameters (seed {ns.seed})"
        control_hz = 1.0 / (env.mj_model.opt.timestep * FRAME_SKIP)
        every = max(1, round(control_hz / ns.fps))
        print(f"rendering {what} with MUJOCO_GL={os.environ.get('MUJOCO_GL')}, up to {ns.steps} steps", flush=True)
        frames, ret, length = render_frames(env, policy, ns.steps, ns.width, ns.height,
                                            jax.random.PRNGKey(ns.seed), camera=ns.camera, every=every,
                                            exact_reset=not ns.fast_reset)
        write_video(ns.out, frames, ns.fps)
    except (ValueError, OSError, RenderBackendError) as e:
        print(f"render.py: {e}", file=sys.stderr)
        return 1
    ended = "episode ended" if length < ns.steps else "the --steps limit"
    print(f"episode return {ret:.2f}, length {length} steps ({ended}); wrote {len(frames)} frames "
          f"of {frames.shape[2]}x{frames.shape[1]} to {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
