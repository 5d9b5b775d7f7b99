"""HumanoidBench's `g1-window-v0` on MuJoCo MJX: a functional, jit/vmap-friendly environment.

A Unitree G1 (23 body joints, two 7-joint three-finger hands: 37 torque motors) stands in front
of a window and should wipe it with a free-floating tool. Semantics follow HumanoidBench
(docs/TASK.md); the model is `assets/g1_window.xml` (primitives instead of
meshes, contacts masked to what the task needs: see `assets/README.md`).

    obs     = concat(qpos, qvel)                                   (55 + 52 = 107 floats)
    action  in [-1, 1]^37, ctrl = lo + (action + 1) / 2 * (hi - lo) per motor ctrlrange
    step    = 10 MuJoCo steps of 2 ms (50 Hz control)
    reward  = 0.5 * manipulation + 0.5 * window_contact_filter * window_contact_reward
    manipulation = 0.2 * standing * upright * small_control * head_window_distance
                 + 0.4 * moving_wipe + 0.4 * hand_tool_proximity
    terminated if pelvis z < 0.58 or tool z < 0.58; truncated at 1000 steps; success: return >= 650

Like HumanoidBench, the reward reads `mjData` as `mj_step` leaves it: positions, sensors and
contacts from the step's last forward pass, observations from the integrated state.

`tolerance` is a JAX port of `dm_control.utils.rewards.tolerance`. The window-contact filter
("any active contact between `window_pane_collision` and `window_wipe_collision`") is computed
as an exact box-box overlap test (separating axis theorem) on the two geoms' poses, which is what
MuJoCo's box-box collision reports as a contact at zero margin; it reads the same for MJX's
`jax` and `warp` backends, whose contact buffers are laid out differently. The tests compare it
with C MuJoCo's contact list.

    env = G1WindowEnv(EnvConfig(), num_envs=1024)
    state = jax.vmap(env.reset)(jax.random.split(key, 1024))
    state = jax.jit(jax.vmap(env.step))(state, actions)   # auto-resets finished envs

What the training scripts log of it: `episode_stats` of each batched step and `episode_metrics` of a chunk's
(returns, lengths, termination causes, non-finite steps, reward terms), and `evaluate_policy` (EVAL_KEYS).

Command line: `python g1_window_env.py` runs a uniform-random-action baseline (100 parallel
episodes); `python g1_window_env.py --bench --num-envs 8192` measures env steps per second.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

OBS_SIZE = 107
ACTION_SIZE = 37
EPISODE_LENGTH = 1000
SUCCESS_RETURN = 650.0
FRAME_SKIP = 10
TERMINATION_HEIGHT = 0.58
TERMINATION_CAUSES = ("fell", "dropped")  # info keys: the pelvis, the tool below TERMINATION_HEIGHT
RESET_NOISE = 0.01
MODEL_PATH = Path(__file__).resolve().parent / "assets" / "g1_window.xml"

# HumanoidBench's G1 constants: stand height 1.28 m (margin = height / 4); window plane x = 0.92.
STAND_HEIGHT = 1.28
REWARD_TERMS = (
    "standing", "upright", "stand_reward", "small_control", "head_window_distance",
    "moving_wipe_reward", "hand_tool_proximity_reward", "window_contact_reward",
    "window_contact_filter", "manipulation", "per_timestep_reward",
)


# ----------------------------------------------------------------------------------------------
# dm_control's tolerance, in JAX
# ----------------------------------------------------------------------------------------------
def _sigmoid(x, value_at_1: float, sigmoid: str):
    """dm_control.utils.rewards._sigmoids: 1 at x = 0, `value_at_1` at |x| = 1."""
    if sigmoid in ("cosine", "linear", "quadratic"):
        if not 0 <= value_at_1 < 1:
            raise ValueError(f"value_at_margin must be in [0, 1) for {sigmoid}, got {value_at_1}")
    elif not 0 < value_at_1 < 1:
        raise ValueError(f"value_at_margin must be in (0, 1) for {sigmoid}, got {value_at_1}")
    if sigmoid == "gaussian":
        scale = np.sqrt(-2 * np.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if sigmoid == "hyperbolic":
        return 1 / jnp.cosh(x * np.arccosh(1 / value_at_1))
    if sigmoid == "long_tail":
        return 1 / ((x * np.sqrt(1 / value_at_1 - 1)) ** 2 + 1)
    if sigmoid == "reciprocal":
        return 1 / (jnp.abs(x) * (1 / value_at_1 - 1) + 1)
    if sigmoid == "cosine":
        sx = x * np.arccos(2 * value_at_1 - 1) / np.pi
        return jnp.where(jnp.abs(sx) < 1, (1 + jnp.cos(np.pi * sx)) / 2, 0.0)
    if sigmoid == "linear":
        sx = x * (1 - value_at_1)
        return jnp.where(jnp.abs(sx) < 1, 1 - sx, 0.0)
    if sigmoid == "quadratic":
        sx = x * np.sqrt(1 - value_at_1)
        return jnp.where(jnp.abs(sx) < 1, 1 - sx**2, 0.0)
    if sigmoid == "tanh_squared":
        return 1 - jnp.tanh(x * np.arctanh(np.sqrt(1 - value_at_1))) ** 2
    raise ValueError(f"Unknown sigmoid type {sigmoid!r}.")


def tolerance(x, bounds=(0.0, 0.0), margin=0.0, sigmoid="gaussian", value_at_margin=0.1):
    """1 inside `bounds`, falling off with `sigmoid` to `value_at_margin` at distance `margin`."""
    lower, upper = bounds
    if lower > upper:
        raise ValueError("Lower bound must be <= upper bound.")
    if margin < 0:
        raise ValueError("`margin` must be non-negative.")
    x = jnp.asarray(x, jnp.float32)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0)
    # Outside the bounds exactly one branch is finite; inside, `in_bounds` wins.
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    d = jnp.where(in_bounds, 0.0, d)
    return jnp.where(in_bounds, 1.0, _sigmoid(d, value_at_margin, sigmoid))


# ----------------------------------------------------------------------------------------------
# Reward
# ----------------------------------------------------------------------------------------------
class TaskIds(NamedTuple):
    """Indices the reward and termination read, resolved by name from an MjModel."""

    head: int
    left_hand: int
    right_hand: int
    wipe_sites: tuple
    torso: int
    tool: int
    pane: int
    wiper: int
    tool_linvel_adr: int


def task_ids(m: mujoco.MjModel) -> TaskIds:
    def _id(kind, name):
        i = mujoco.mj_name2id(m, kind, name)
        if i < 0:
            raise ValueError(f"The model has no {kind.name[4:].lower()} named {name!r}.")
        return i

    site, body, geom = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM
    pane, wiper = _id(geom, "window_pane_collision"), _id(geom, "window_wipe_collision")
    for g in (pane, wiper):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            raise ValueError(f"Geom {mujoco.mj_id2name(m, geom, g)!r} must be a box for the contact test.")
    sensor = _id(mujoco.mjtObj.mjOBJ_SENSOR, "window_wiping_tool_subtreelinvel")
    return TaskIds(
        head=_id(site, "head"), left_hand=_id(site, "left_hand"), right_hand=_id(site, "right_hand"),
        wipe_sites=tuple(_id(site, f"wipe_contact_site_{c}") for c in "abcde"),
        torso=_id(body, "torso_link"), tool=_id(body, "window_wiping_tool"),
        pane=pane, wiper=wiper, tool_linvel_adr=int(m.sensor_adr[sensor]),
    )


def boxes_overlap(pos_a, mat_a, size_a, pos_b, mat_b, size_b, eps: float = 1e-6):
    """Exact overlap test of two oriented boxes (separating axis theorem, 15 axes).

    mat_* are 3x3 rotation matrices whose columns are the box axes; size_* are half-extents.
    Boxes that only touch (zero penetration) do not overlap, as MuJoCo reports no contact then.
    """
    ra, rb = mat_a.T, mat_b.T  # rows are axes
    cross = jnp.cross(ra[:, None, :], rb[None, :, :]).reshape(9, 3)
    norm = jnp.linalg.norm(cross, axis=-1, keepdims=True)
    usable = norm[:, 0] > eps  # parallel edges give no new axis
    cross = cross / jnp.maximum(norm, eps)
    axes = jnp.concatenate([ra, rb, cross])
    usable = jnp.concatenate([jnp.ones(6, bool), usable])
    dist = jnp.abs(axes @ (pos_b - pos_a))
    radius = jnp.abs(axes @ ra.T) @ size_a + jnp.abs(axes @ rb.T) @ size_b
    separated = usable & (dist >= radius)
    return ~jnp.any(separated)


def compute_reward(ids: TaskIds, geom_size, data, head_pos0):
    """(reward, terms) of one env, from MJX data after `mj_step` and the episode's head_pos0."""
    head = data.site_xpos[ids.head]
    standing = tolerance(head[2], bounds=(STAND_HEIGHT, float("inf")), margin=STAND_HEIGHT / 4)
    upright = tolerance(data.xmat[ids.torso, 2, 2], bounds=(0.9, float("inf")), sigmoid="linear",
                        margin=1.9, value_at_margin=0)
    stand_reward = standing * upright
    small_control = tolerance(data.actuator_force, margin=10, value_at_margin=0, sigmoid="quadratic")
    small_control = (4 + jnp.mean(small_control)) / 5
    head_window_distance = tolerance(jnp.linalg.norm(head - head_pos0), bounds=(0.4, 0.4), margin=0.1)
    tool_vz = data.sensordata[ids.tool_linvel_adr + 2]
    moving_wipe_reward = tolerance(jnp.abs(tool_vz), bounds=(0.5, 0.5), margin=0.5)
    tool_pos = data.xpos[ids.tool]
    hand_dist = jnp.stack([jnp.linalg.norm(data.site_xpos[h] - tool_pos) for h in (ids.left_hand, ids.right_hand)])
    hand_tool_proximity_reward = jnp.min(tolerance(hand_dist, bounds=(0, 0.2), margin=0.5))
    wipe_x = data.site_xpos[jnp.array(ids.wipe_sites), 0]
    window_contact_reward = jnp.min(tolerance(wipe_x, bounds=(0.92, 0.92), margin=0.4, sigmoid="linear"))
    window_contact_filter = boxes_overlap(
        data.geom_xpos[ids.pane], data.geom_xmat[ids.pane], geom_size[ids.pane],
        data.geom_xpos[ids.wiper], data.geom_xmat[ids.wiper], geom_size[ids.wiper],
    ).astype(jnp.float32)
    manipulation = (0.2 * stand_reward * small_control * head_window_distance
                    + 0.4 * moving_wipe_reward + 0.4 * hand_tool_proximity_reward)
    reward = 0.5 * manipulation + 0.5 * window_contact_filter * window_contact_reward
    terms = dict(
        standing=standing, upright=upright, stand_reward=stand_reward, small_control=small_control,
        head_window_distance=head_window_distance, moving_wipe_reward=moving_wipe_reward,
        hand_tool_proximity_reward=hand_tool_proximity_reward,
        window_contact_reward=window_contact_reward, window_contact_filter=window_contact_filter,
        manipulation=manipulation, per_timestep_reward=reward,
    )
    return reward, terms


def termination_causes(ids: TaskIds, data):
    """(fell, dropped): the pelvis, and the tool, below 0.58 m; HumanoidBench's window task terminates on either."""
    return data.qpos[2] < TERMINATION_HEIGHT, data.xpos[ids.tool, 2] < TERMINATION_HEIGHT


# ----------------------------------------------------------------------------------------------
# Environment
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Simulator settings. The defaults are the fast settings chosen in docs/BENCHMARKS.md."""

    impl: str = "auto"
    """MJX backend: 'jax', 'warp' (MuJoCo Warp, GPU only) or 'auto' (warp on a GPU when installed)."""
    solver: str = "newton"
    """Constraint solver: 'newton' or 'cg'. HumanoidBench uses Newton."""
    iterations: int = 2
    """Solver iterations (HumanoidBench: 100)."""
    ls_iterations: int = 4
    """Line-search iterations (HumanoidBench: 50)."""
    eulerdamp: bool = False
    """Implicit joint damping in the Euler integrator (HumanoidBench: enabled)."""
    contacts_per_env: int = 0
    """Warp contact buffer per env (naconmax = num_envs * this); 0 derives it from the model."""
    constraints_per_env: int = 0
    """Warp constraint rows per env (njmax); 0 derives it from the model."""
    model_path: str = str(MODEL_PATH)
    """MJCF file; any model that keeps the reference's names works."""
    disable: tuple[str, ...] = ()
    """MuJoCo features to switch off for ablations, by mjtDisableBit name, e.g. ('contact', 'frictionloss')."""

    @staticmethod
    def reference() -> "EnvConfig":
        """HumanoidBench's solver settings: Newton, 100 iterations, 50 line-search, eulerdamp."""
        return EnvConfig(solver="newton", iterations=100, ls_iterations=50, eulerdamp=True)


def warp_device(device: jax.Device | None = None) -> str:
    """Warp's name for a JAX device (by default the first): 'cuda:<id>' on a GPU, else 'cpu'."""
    device = device or jax.devices()[0]
    return f"cuda:{device.id}" if device.platform == "gpu" else "cpu"


def resolve_impl(impl: str) -> str:
    if impl not in ("auto", "jax", "warp"):
        raise ValueError(f"impl must be 'auto', 'jax' or 'warp', got {impl!r}.")
    if impl != "auto":
        return impl
    try:
        import warp  # noqa: F401
    except ImportError:
        return "jax"
    return "warp" if jax.default_backend() == "gpu" else "jax"


def load_model(config: EnvConfig) -> mujoco.MjModel:
    """The MjModel with `config`'s solver settings applied (C MuJoCo and MJX share it)."""
    if config.solver not in ("newton", "cg"):
        raise ValueError(f"solver must be 'newton' or 'cg', got {config.solver!r}.")
    if config.iterations < 1 or config.ls_iterations < 1:
        raise ValueError("iterations and ls_iterations must be >= 1.")
    m = mujoco.MjModel.from_xml_path(str(config.model_path))
    m.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON if config.solver == "newton" else mujoco.mjtSolver.mjSOL_CG
    for name in config.disable:
        bit = getattr(mujoco.mjtDisableBit, f"mjDSBL_{name.upper()}", None)
        if bit is None:
            raise ValueError(f"Unknown MuJoCo disable flag {name!r} (see mujoco.mjtDisableBit).")
        m.opt.disableflags |= int(bit)
    m.opt.iterations = config.iterations
    m.opt.ls_iterations = config.ls_iterations
    if config.eulerdamp:
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    else:
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    return m


class EnvState(NamedTuple):
    """One environment's state; batch with jax.vmap. Every field is a JAX array or pytree."""

    data: Any
    """Simulator state (mujoco.mjx.Data for the G1; any pytree for other envs)."""
    obs: jax.Array
    """(obs_size,) observation the agent acts on next (after an auto-reset, the new episode's first)."""
    final_obs: jax.Array
    """(obs_size,) observation the last transition reached, before any auto-reset: the replay buffer's next_obs."""
    reward: jax.Array
    """() reward of the last transition."""
    terminated: jax.Array
    """() 1.0 if the last transition ended in a terminal state: do not bootstrap."""
    truncated: jax.Array
    """() 1.0 if the last transition hit the time limit without terminating: bootstrap from final_obs."""
    t: jax.Array
    """() int32 steps taken in the current episode (0 right after a reset)."""
    episode_return: jax.Array
    """() running return of the current episode (0 right after a reset)."""
    key: jax.Array
    """PRNG key for the next auto-reset."""
    task: jax.Array
    """Per-episode task constants (the head's initial position for the G1)."""
    info: dict
    """Diagnostics of the last transition: 'episode_return' and 'episode_length' of the episode that
    just ended (valid where terminated or truncated), 'success' (1.0 where it ended with return >= 650),
    'nonfinite' (1.0 where a non-finite action or physics state forced a termination and reset),
    'overflow' (1.0 where Warp's contact or constraint buffer was full: contacts may have been
    dropped), 'fell' and 'dropped' (1.0 where the transition terminated with the pelvis, or the tool, below
    0.58 m; both can hold, neither where it was non-finite) and 'terms', a dict of the reward's terms."""


class G1WindowEnv:
    """g1-window-v0. `reset` and `step` act on one env; use jax.vmap for batches.

    num_envs: how many envs will be stepped together (all seeds included); it sizes Warp's
    contact and constraint buffers and is ignored by the jax backend.
    """

    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    episode_length = EPISODE_LENGTH
    reward_terms = REWARD_TERMS

    def __init__(self, config: EnvConfig | None = None, num_envs: int = 1):
        config = config or EnvConfig()
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        self.config = config
        self.impl = resolve_impl(config.impl)
        self.num_envs = num_envs
        self.mj_model = load_model(config)
        m = self.mj_model
        if (m.nq + m.nv, m.nu) != (OBS_SIZE, ACTION_SIZE):
            raise ValueError(f"Model has nq+nv={m.nq + m.nv}, nu={m.nu}; expected {OBS_SIZE}, {ACTION_SIZE}.")
        key_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "qpos0")
        if key_id < 0:
            raise ValueError("The model has no keyframe named 'qpos0'.")
        self.ids = task_ids(m)
        self.qpos0 = jnp.asarray(m.key_qpos[key_id], jnp.float32)
        self.ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
        self.ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)
        self.geom_size = jnp.asarray(m.geom_size, jnp.float32)
        # The jax backend's static contact and constraint counts bound what one env can produce.
        self._mx_jax = mjx.put_model(m, impl="jax")
        self._dx_jax = mjx.make_data(m, impl="jax")
        self.max_contacts = max(int(self._dx_jax._impl.ncon), 1)
        self.max_constraints = max(int(self._dx_jax._impl.nefc), 1)
        if self.impl == "jax":
            self.mx, self._template = self._mx_jax, self._dx_jax
            self.naconmax = self.njmax = None
        else:
            self.naconmax = num_envs * (config.contacts_per_env or self.max_contacts)
            self.njmax = config.constraints_per_env or self.max_constraints
            self.mx = mjx.put_model(m, impl="warp")
            self._template = mjx.make_data(m, impl="warp", naconmax=self.naconmax, njmax=self.njmax)

    # -- pieces ------------------------------------------------------------------------------
    def _initial(self, key):
        """Reset data (not yet forwarded), observation and head_pos0 of a new episode."""
        noise = jax.random.uniform(key, (self.mj_model.nq,), minval=-RESET_NOISE, maxval=RESET_NOISE)
        qpos = self.qpos0 + noise
        qvel = jnp.zeros(self.mj_model.nv, jnp.float32)
        data = self._template.replace(qpos=qpos, qvel=qvel)
        # head_pos0 from pure-JAX kinematics: identical for both backends, cheaper than a forward.
        head_pos0 = mjx.kinematics(self._mx_jax, self._dx_jax.replace(qpos=qpos)).site_xpos[self.ids.head]
        return data, jnp.concatenate([qpos, qvel]), head_pos0

    def _info(self, episode_return=0.0, episode_length=0.0, success=0.0, nonfinite=0.0,
              overflow=0.0, fell=0.0, dropped=0.0, terms=None):
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        terms = terms or {k: 0.0 for k in REWARD_TERMS}
        return dict(episode_return=f(episode_return), episode_length=f(episode_length), success=f(success),
                    nonfinite=f(nonfinite), overflow=f(overflow), fell=f(fell), dropped=f(dropped),
                    terms={k: f(v) for k, v in terms.items()})

    def _overflow(self, data):
        if self.impl != "warp":
            return jnp.zeros((), bool)
        impl = data._impl
        return (jnp.max(impl.nacon) >= self.naconmax) | (impl.nefc >= self.njmax)

    # -- public API --------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        key, sub = jax.random.split(key)
        # Not forwarded, unlike HumanoidBench's reset (mj_forward after setting qpos): a step runs the forward
        # pass first and reads none of the last one's outputs (the integrator, not forward, writes qacc_warmstart),
        # so the first step is the same bit for bit (tests/test_env.py), and reset compiles in seconds, not minutes.
        data, obs, head_pos0 = self._initial(sub)
        zero = jnp.zeros((), jnp.float32)
        return EnvState(data=data, obs=obs, final_obs=obs, reward=zero, terminated=zero, truncated=zero,
                        t=jnp.zeros((), jnp.int32), episode_return=zero, key=key, task=head_pos0,
                        info=self._info())

    def build_warp_kernels(self, device: jax.Device | None = None) -> float:
        """Compile and load the MuJoCo Warp kernels that `step` launches, by one step of one world outside JAX, so
        that the first jitted call finds them built instead of building them one by one; safe to run in a thread
        while XLA compiles (benchmarks/warp_preload.py, docs/BENCHMARKS.md 4.27). Returns its seconds; 0 with 'jax'."""
        if self.impl != "warp":
            return 0.0
        import warp as wp
        from mujoco.mjx.third_party import mujoco_warp as mjw

        start = time.perf_counter()
        with wp.ScopedDevice(warp_device(device)):
            mjw.step(mjw.put_model(self.mj_model), mjw.make_data(self.mj_model, nworld=1, njmax=self.njmax))
            wp.synchronize_device()
        return time.perf_counter() - start

    def physics_step(self, data, action):
        """Map an action in [-1, 1] onto ctrl and run FRAME_SKIP MuJoCo steps."""
        ctrl = self.ctrl_lo + (action + 1.0) * 0.5 * (self.ctrl_hi - self.ctrl_lo)
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, FRAME_SKIP, lambda _, d: mjx.step(self.mx, d), data)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.asarray(action, jnp.float32)
        bad_action = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(bad_action, 0.0, jnp.clip(action, -1.0, 1.0))
        data = self.physics_step(state.data, action)
        obs = jnp.concatenate([data.qpos, data.qvel])
        reward, terms = compute_reward(self.ids, self.geom_size, data, state.task)
        nonfinite = bad_action | ~jnp.all(jnp.isfinite(obs)) | ~jnp.isfinite(reward)
        reward = jnp.where(nonfinite, 0.0, reward)
        terms = {k: jnp.where(nonfinite, 0.0, v) for k, v in terms.items()}
        obs = jnp.where(nonfinite, 0.0, obs)  # never hand a NaN to a replay buffer
        fell, dropped = termination_causes(self.ids, data)
        fell, dropped = fell & ~nonfinite, dropped & ~nonfinite
        terminated = fell | dropped | nonfinite
        t = state.t + 1
        truncated = (t >= EPISODE_LENGTH) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward

        key, sub = jax.random.split(state.key)
        reset_data, reset_obs, reset_head = self._initial(sub)
        info = self._info(episode_return, t, done & (episode_return >= SUCCESS_RETURN), nonfinite,
                          self._overflow(data), fell, dropped, terms)
        return EnvState(
            data=data.where(done, reset_data),
            obs=jnp.where(done, reset_obs, obs),
            final_obs=obs,
            reward=reward,
            terminated=terminated.astype(jnp.float32),
            truncated=truncated.astype(jnp.float32),
            t=jnp.where(done, 0, t),
            episode_return=jnp.where(done, 0.0, episode_return),
            key=key,
            task=jnp.where(done, reset_head, state.task),
            info=info,
        )


# ----------------------------------------------------------------------------------------------
# Batching env states over seeds: the fields jax.vmap never maps
# ----------------------------------------------------------------------------------------------
def vmap_mapped(tree):
    """Per leaf of `tree`: does jax.vmap give it a batch axis? False only for the fields of a vmappable type
    that vmap leaves whole, such as the buffers mujoco.mjx's Warp Data shares among all envs of a batch
    (mujoco.mjx.warp.types.DATA_NON_VMAP); jnp.stack would give those a seed axis that Warp rejects. The
    over_seeds (and so batched) below and evaluation use it to run several seeds in one process."""
    tree = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    out = jax.eval_shape(jax.vmap(lambda _: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree)),
                         jnp.arange(2))
    return jax.tree.map(lambda o, s: o.shape != s.shape, out, tree)


def split_shared(tree):
    """(the leaves of `tree` that jax.vmap maps, a function rebuilding `tree` from such leaves and the rest of
    `tree` as it is now); see vmap_mapped."""
    leaves, treedef = jax.tree.flatten(tree)
    mapped = jax.tree.leaves(vmap_mapped(tree))

    def rebuild(mapped_leaves):
        it = iter(mapped_leaves)
        return jax.tree.unflatten(treedef, [next(it) if k else x for x, k in zip(leaves, mapped)])
    return [x for x, k in zip(leaves, mapped) if k], rebuild


def over_seeds(f):
    """f under jax.vmap over the leading seed axis of every leaf (with one seed: indexed away), for the training
    scripts. MJX's Warp backend flattens seeds x envs into one batch (benchmarks/warp_seeds_check.py); the buffers it
    shares among a batch's envs (vmap_mapped: False) go in as one copy (all seeds hold the same), come back copied."""
    def g(*args):
        n = jax.tree.leaves(args)[0].shape[0]
        if n == 1:
            return jax.tree.map(lambda x: x[None], f(*jax.tree.map(lambda x: x[0], args)))
        out = jax.vmap(f)(*jax.tree.map(lambda x, mapped: x if mapped else x[0], args, vmap_mapped(args)))
        return jax.tree.map(lambda x, mapped: x if mapped else jnp.broadcast_to(x, (n, *x.shape)), out,
                            vmap_mapped(out))
    g.__name__ = g.__qualname__ = f.__name__  # the program's name in JAX's compile events: compile_report
    return g


@functools.cache
def batched(fns, devices: int = 1):
    """A training script's make_train result `fns`: its init, chunk and evaluate over a leading seed axis (over_seeds),
    jitted, cached per `fns`; on several local devices, jax.shard_map runs each device's own seeds, with no
    communication (hence check_vma off)."""
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:devices]), "seeds")

    def split(f):
        return over_seeds(f) if devices == 1 else jax.shard_map(
            over_seeds(f), mesh=mesh, in_specs=jax.P("seeds"), out_specs=jax.P("seeds"), check_vma=False)
    donate = () if jax.default_backend() == "cpu" else (0,)  # donation saves a copy of the state on GPU
    return jax.jit(split(fns.init)), jax.jit(split(fns.chunk), donate_argnums=donate), jax.jit(split(fns.evaluate))


_COMPILES: list = []  # (end time, event, seconds, program) of every compile step and compile-cache read since import
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, *_, fun_name="", **__: _COMPILES.append((time.time(), event, seconds, fun_name))
    if event.startswith(("/jax/core/compile/", "/jax/compilation_cache/cache_retrieval")) else None)
_COMPILE_STEPS = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
                  "backend_compile_duration": "XLA"}


def compile_report(since: float, programs=("init", "chunk", "evaluate")) -> tuple[float, int, str]:
    """JAX's compiles that ended after `since` (time.time()), for the scripts' start-up lines: (their seconds, the
    programs the persistent cache served, 'chunk 180 s (trace 6 s, lower 4 s, XLA 170 s), ...' per program named in
    `programs` and the others summed). Only jitted top-level programs count: a nested jit's tracing is inside its
    caller's. A cache hit replaces XLA's compile by the read (JAX records the read inside the compile step)."""
    steps, lowered, hit = {}, {}, False
    for end, event, seconds, name in _COMPILES:
        if end < since:
            continue
        if event.endswith("cache_retrieval_time_sec"):
            hit = True
            continue
        step = _COMPILE_STEPS.get(event.rsplit("/", 1)[-1])
        if step == "XLA" and hit:
            step, hit = "from the cache", False
        if step:
            name = name[4:-1] if name.startswith("jit(") else name
            parts = steps.setdefault(name, {})
            parts[step] = parts.get(step, 0.0) + seconds
            lowered[name] = lowered.get(name, 0) + (step == "lower")  # one per program (eager ops recur by name)
    top = {name: parts for name, parts in steps.items() if lowered[name]}  # what was lowered: jitted top-level
    seconds = {name: sum(parts.values()) for name, parts in top.items()}
    named = [f"{name} {seconds[name]:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in top[name].items()) + ")"
             for name in programs if name in top]
    rest = [name for name in top if name not in programs]
    n = sum(lowered[name] for name in rest)
    named += [f"{n} small program{'s' * (n > 1)} {sum(seconds[name] for name in rest):.0f} s"] if rest else []
    return sum(seconds.values()), sum("from the cache" in parts for parts in top.values()), ", ".join(named)


# ----------------------------------------------------------------------------------------------
# What the training scripts log: episode statistics of the training envs, and evaluation
# ----------------------------------------------------------------------------------------------
EVAL_KEYS = ("eval/episodic_return", "eval/episodic_length", "eval/success_rate")


def episode_stats(env_state) -> dict:
    """Sums over the envs of one batched env step: returns and lengths of the episodes that ended, their number,
    how many of them ended by each termination cause, the env steps flagged info['nonfinite'] (the env reset them),
    and the mean of every reward term. episode_metrics turns a chunk's stacked stats into its metrics."""
    info = env_state.info
    done = (env_state.terminated + env_state.truncated) > 0
    return {
        "return_sum": jnp.sum(jnp.where(done, info["episode_return"], 0.0)),
        "length_sum": jnp.sum(jnp.where(done, info["episode_length"], 0.0)),
        "episodes": jnp.sum(done),
        **{f"{cause}_sum": jnp.sum(done & (info[cause] > 0)) for cause in TERMINATION_CAUSES},
        "nonfinite_env_steps": jnp.sum(info["nonfinite"] > 0),
        **{f"reward_terms/{k}": jnp.mean(v) for k, v in info["terms"].items()},
    }


def episode_metrics(stats: dict) -> dict:
    """charts/* and reward_terms/* of stacked episode_stats (a leading axis of env steps): the mean return and length
    of the episodes that ended (NaN if none did), their number, the fraction that ended by each termination cause,
    the non-finite env steps, and every reward term's mean."""
    episodes = jnp.sum(stats["episodes"])
    per_episode = jnp.where(episodes > 0, episodes, jnp.nan)
    return {
        "charts/episodic_return": jnp.sum(stats["return_sum"]) / per_episode,
        "charts/episodic_length": jnp.sum(stats["length_sum"]) / per_episode,
        "charts/episodes": episodes.astype(jnp.float32),
        **{f"charts/{cause}_fraction": jnp.sum(stats[f"{cause}_sum"]) / per_episode for cause in TERMINATION_CAUSES},
        "charts/nonfinite_env_steps": jnp.sum(stats["nonfinite_env_steps"]).astype(jnp.float32),
        **{k: jnp.mean(v) for k, v in stats.items() if k.startswith("reward_terms/")},
    }


def evaluate_policy(eval_env, policy, key: jax.Array, num_episodes: int, max_steps: int = 0) -> dict:
    """EVAL_KEYS of num_episodes parallel episodes of at most max_steps steps (0: the env's episode length) with
    policy(obs, key) -> action; only each env's first episode counts. Steps until all of them have ended."""
    max_steps = max_steps or eval_env.episode_length
    k_reset, k_noise = jax.random.split(key)

    def body(carry, k):
        env_leaves, ret, length, success, finished = carry
        env_state = with_shared(env_leaves)
        env_state = jax.vmap(eval_env.step)(env_state, policy(env_state.obs, k))
        live = ~finished
        done = (env_state.terminated + env_state.truncated) > 0
        ret = ret + jnp.where(live, env_state.reward, 0.0)
        success = jnp.where(live & done, env_state.info["success"] > 0, success)
        return (split_shared(env_state)[0], ret, length + live, success, finished | done), None

    env_state = jax.vmap(eval_env.reset)(jax.random.split(k_reset, num_episodes))
    # Under a vmap over seeds the loop's predicate differs per seed, so jax.lax.while_loop batches its whole
    # carry; the buffers that MJX's Warp Data shares among envs must not gain a seed axis (vmap_mapped), so
    # they stay out of the carry: scratch space and constants, which every step rewrites or only reads.
    env_leaves, with_shared = split_shared(env_state)
    zeros = jnp.zeros(num_episodes)
    carry = (env_leaves, zeros, zeros, jnp.zeros(num_episodes, bool), jnp.zeros(num_episodes, bool))
    keys = jax.random.split(k_noise, max_steps)
    # Stop once every env's first episode has ended: MJX steps are latency-bound at a few envs, and early
    # in training episodes last tens of steps, not max_steps.
    _, (_, ret, length, success, finished) = jax.lax.while_loop(
        lambda c: (c[0] < max_steps) & ~jnp.all(c[1][-1]),
        lambda c: (c[0] + 1, body(c[1], keys[c[0]])[0]), (jnp.zeros((), jnp.int32), carry))
    success = jnp.where(finished, success, ret >= SUCCESS_RETURN)  # rewards are >= 0 on g1-window-v0
    return dict(zip(EVAL_KEYS, (jnp.mean(ret), jnp.mean(length), jnp.mean(success.astype(jnp.float32)))))


# ----------------------------------------------------------------------------------------------
# Command line: random baseline and throughput benchmark
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Args:
    episodes: int = 100
    """Random baseline: number of parallel episodes (one per env)."""
    num_envs: int = 8192
    """--bench: number of parallel envs."""
    bench: bool = False
    """Measure steady-state env steps per second instead of running the random baseline."""
    bench_steps: int = 100
    """--bench: env steps per env in the timed loop (after a compile-and-warm-up call)."""
    zero_action: bool = False
    """Random baseline: act with zeros instead of uniform random actions."""
    seed: int = 0
    """PRNG seed."""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    """Simulator settings."""


def random_rollout_fn(env: G1WindowEnv, num_steps: int, zero_action: bool = False):
    """A jitted function running num_steps batched steps with random (or zero) actions."""

    def body(carry, _):
        state, key = carry
        key, sub = jax.random.split(key)
        n = state.obs.shape[0]
        action = jnp.zeros((n, ACTION_SIZE)) if zero_action else jax.random.uniform(
            sub, (n, ACTION_SIZE), minval=-1.0, maxval=1.0)
        state = jax.vmap(env.step)(state, action)
        done = jnp.maximum(state.terminated, state.truncated)
        return (state, key), (done, state.info["episode_return"], state.info["episode_length"],
                              state.info["nonfinite"], state.info["overflow"])

    @jax.jit
    def rollout(state, key):
        return jax.lax.scan(body, (state, key), None, length=num_steps)

    return rollout


def run_random_baseline(args: Args) -> dict:
    env = G1WindowEnv(args.env, num_envs=args.episodes)
    key = jax.random.PRNGKey(args.seed)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, args.episodes))
    chunk = 50
    rollout = random_rollout_fn(env, chunk, args.zero_action)
    first = np.full(args.episodes, False)
    ret, length = np.zeros(args.episodes), np.zeros(args.episodes)
    nonfinite = overflow = 0.0
    for _ in range(-(-EPISODE_LENGTH // chunk)):
        (state, key), (done, r, n, nf, of) = rollout(state, key)
        done, r, n = np.asarray(done) > 0, np.asarray(r), np.asarray(n)
        nonfinite, overflow = nonfinite + float(np.sum(nf)), overflow + float(np.sum(of))
        for i in range(chunk):
            new = done[i] & ~first
            ret[new], length[new] = r[i][new], n[i][new]
            first |= new
        if first.all():
            break
    result = dict(episodes=args.episodes, impl=env.impl, return_mean=float(ret.mean()), return_std=float(ret.std()),
                  length_mean=float(length.mean()), length_std=float(length.std()),
                  success_rate=float(np.mean(ret >= SUCCESS_RETURN)), nonfinite=nonfinite, overflow=overflow)
    return result


def run_bench(args: Args) -> dict:
    env = G1WindowEnv(args.env, num_envs=args.num_envs)
    key = jax.random.PRNGKey(args.seed)
    keys = jax.random.split(key, args.num_envs)
    t0 = time.perf_counter()
    reset = jax.jit(jax.vmap(env.reset)).lower(keys).compile()
    reset_compile_s = time.perf_counter() - t0
    state = reset(keys)
    # what a forward pass in reset (HumanoidBench's mj_forward, left out here) would add to its compile
    t0 = time.perf_counter()
    jax.jit(jax.vmap(functools.partial(mjx.forward, env.mx))).lower(state.data).compile()
    forward_compile_s = time.perf_counter() - t0
    rollout = random_rollout_fn(env, args.bench_steps)
    t0 = time.perf_counter()
    compiled = rollout.lower(state, key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    (state, key), out = compiled(state, key)  # first call: Warp builds its kernels here
    jax.block_until_ready(out)
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    (state, key), out = compiled(state, key)
    jax.block_until_ready(out)
    run_s = time.perf_counter() - t0
    return dict(impl=env.impl, num_envs=args.num_envs, reset_compile_s=reset_compile_s,
                forward_compile_s=forward_compile_s, compile_s=compile_s, first_call_s=first_s,
                steps_per_s=args.num_envs * args.bench_steps / run_s, overflow=float(np.sum(out[4])),
                nonfinite=float(np.sum(out[3])), device=str(jax.devices()[0]))


if __name__ == "__main__":
    import tyro

    args = tyro.cli(Args)
    if args.bench:
        r = run_bench(args)
        print(f"impl={r['impl']} envs={r['num_envs']} device={r['device']}: reset compile {r['reset_compile_s']:.1f} s "
              f"(a forward pass would add {r['forward_compile_s']:.1f} s), compile {r['compile_s']:.1f} s, "
              f"first call {r['first_call_s']:.1f} s, {r['steps_per_s']:,.0f} env steps/s "
              f"(overflow {r['overflow']:.0f}, nonfinite {r['nonfinite']:.0f})")
    else:
        r = run_random_baseline(args)
        kind = "zero" if args.zero_action else "uniform-random"
        print(f"{kind} actions, {r['episodes']} episodes (impl={r['impl']}): return {r['return_mean']:.2f} ± "
              f"{r['return_std']:.2f}, length {r['length_mean']:.1f} ± {r['length_std']:.1f}, "
              f"success rate {r['success_rate']:.2f}, nonfinite resets {r['nonfinite']:.0f}")
