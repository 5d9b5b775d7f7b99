"""g1_window_env against its slower references: C MuJoCo for the physics, dm_control for the
tolerance, numpy transcriptions of HumanoidBench's reward for the reward terms.

MJX compiles slowly on CPU, so one batched `step` and one batched `reset` are compiled once for
the whole module (fixture `sim`) and every episode-logic test reuses them.
"""

import dataclasses
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

import g1_window_env as E

B = 2  # batch of the shared compiled functions


# ----------------------------------------------------------------------------------------------
# tolerance vs dm_control
# ----------------------------------------------------------------------------------------------
SIGMOIDS = ["gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear", "quadratic", "tanh_squared"]


@pytest.mark.parametrize("sigmoid", SIGMOIDS)
@pytest.mark.parametrize("bounds", [(0.0, 0.0), (-0.5, 0.3), (1.28, float("inf")), (-float("inf"), 0.2), (0.4, 0.4)])
def test_tolerance_matches_dm_control(sigmoid, bounds):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 2, 500), rng.uniform(-3, 3, 500), [bounds[0], bounds[1], 0.0]])
    x = x[np.isfinite(x)]
    for margin in (0.0, 0.1, 0.5, 1.9):
        for value_at_margin in (0.1, 0.5) if sigmoid not in ("linear", "quadratic", "cosine") else (0.0, 0.1):
            want = dm_rewards.tolerance(x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=value_at_margin)
            got = np.asarray(E.tolerance(jnp.asarray(x), bounds=bounds, margin=margin, sigmoid=sigmoid,
                                         value_at_margin=value_at_margin))
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6, err_msg=f"{sigmoid} {bounds} {margin}")


def test_tolerance_rejects_bad_arguments():
    with pytest.raises(ValueError, match="value_at_margin"):
        E.tolerance(0.0, margin=1.0, sigmoid="gaussian", value_at_margin=0.0)
    with pytest.raises(ValueError, match="Unknown sigmoid"):
        E.tolerance(0.0, margin=1.0, sigmoid="nope")
    with pytest.raises(ValueError, match="Lower bound"):
        E.tolerance(0.0, bounds=(1.0, 0.0))


# ----------------------------------------------------------------------------------------------
# A numpy transcription of HumanoidBench's window reward, on C MuJoCo data
# ----------------------------------------------------------------------------------------------
def numpy_reward(m, d, head_pos0):
    tol = dm_rewards.tolerance
    head = d.site("head").xpos
    standing = tol(head[2], bounds=(1.28, float("inf")), margin=1.28 / 4)
    upright = tol(d.body("torso_link").xmat.reshape(3, 3)[2, 2], bounds=(0.9, float("inf")), sigmoid="linear",
                  margin=1.9, value_at_margin=0)
    stand_reward = standing * upright
    small_control = (4 + tol(d.actuator_force, margin=10, value_at_margin=0, sigmoid="quadratic").mean()) / 5
    head_window_distance = tol(np.linalg.norm(head - head_pos0), bounds=(0.4, 0.4), margin=0.1)
    moving_wipe = tol(abs(d.sensor("window_wiping_tool_subtreelinvel").data[2]), bounds=(0.5, 0.5), margin=0.5)
    tool = d.body("window_wiping_tool").xpos
    proximity = min(tol(np.linalg.norm(d.site(h).xpos - tool), bounds=(0, 0.2), margin=0.5)
                    for h in ("left_hand", "right_hand"))
    contact_reward = min(tol(d.site(f"wipe_contact_site_{c}").xpos[0], bounds=(0.92, 0.92), margin=0.4,
                             sigmoid="linear") for c in "abcde")
    pane, wiper = m.geom("window_pane_collision").id, m.geom("window_wipe_collision").id
    contact_filter = float(any({c.geom1, c.geom2} == {pane, wiper} for c in d.contact[: d.ncon]))
    manipulation = 0.2 * stand_reward * small_control * head_window_distance + 0.4 * moving_wipe + 0.4 * proximity
    reward = 0.5 * manipulation + 0.5 * contact_filter * contact_reward
    return dict(standing=standing, upright=upright, stand_reward=stand_reward, small_control=small_control,
                head_window_distance=head_window_distance, moving_wipe_reward=moving_wipe,
                hand_tool_proximity_reward=proximity, window_contact_reward=contact_reward,
                window_contact_filter=contact_filter, manipulation=manipulation, per_timestep_reward=reward)


def as_mjx_like(m, d):
    """The MjData fields compute_reward reads, shaped as in mjx.Data."""
    return types.SimpleNamespace(
        site_xpos=jnp.asarray(d.site_xpos), xpos=jnp.asarray(d.xpos), xmat=jnp.asarray(d.xmat).reshape(-1, 3, 3),
        geom_xpos=jnp.asarray(d.geom_xpos), geom_xmat=jnp.asarray(d.geom_xmat).reshape(-1, 3, 3),
        sensordata=jnp.asarray(d.sensordata), actuator_force=jnp.asarray(d.actuator_force), qpos=jnp.asarray(d.qpos))


@pytest.fixture(scope="module")
def model():
    return E.load_model(E.EnvConfig())


def tool_qpos_adr(m):
    return m.jnt_qposadr[m.joint("free_window_wiping_tool").id]


def wiper_near_pane_states(m, n, seed=0):
    """C MuJoCo states with the wiper box around the pane's front face (x = 0.95)."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    adr = tool_qpos_adr(m)
    ball = m.jnt_qposadr[m.body_jntadr[m.body("window_wiper_sphere").id]]
    for _ in range(n):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        # Tool yawed by -90 deg so its local +y (towards the wiper) points at the window (+x).
        yaw = -np.pi / 2 + rng.normal(0, 0.3)
        tilt = rng.normal(0, 0.3, 2)
        quat = np.zeros(4)
        mujoco.mju_euler2Quat(quat, np.array([tilt[0], tilt[1], yaw]), "xyz")
        d.qpos[adr:adr + 3] = [rng.uniform(0.36, 0.47), rng.uniform(-0.5, 0.5), rng.uniform(0.8, 1.6)]
        d.qpos[adr + 3:adr + 7] = quat
        q = rng.normal(0, 0.3, 4) + np.array([3.0, 0, 0, 0])
        d.qpos[ball:ball + 4] = q / np.linalg.norm(q)
        mujoco.mj_forward(m, d)
        yield d


def test_reward_terms_match_numpy_transcription(model):
    m = model
    ids = E.task_ids(m)
    rng = np.random.default_rng(1)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    head_pos0 = d.site("head").xpos.copy()
    lo, hi = m.actuator_ctrlrange.T
    states = []
    for _ in range(40):  # a falling robot under random torques, the tool dropping
        d.ctrl[:] = lo + (rng.uniform(-1, 1, m.nu) + 1) / 2 * (hi - lo)
        for _ in range(E.FRAME_SKIP):
            mujoco.mj_step(m, d)
        states.append(d)
        got, want = E.compute_reward(ids, jnp.asarray(m.geom_size), as_mjx_like(m, d), jnp.asarray(head_pos0)), \
            numpy_reward(m, d, head_pos0)
        assert set(got[1]) == set(want) == set(E.REWARD_TERMS)
        for k in want:
            np.testing.assert_allclose(float(got[1][k]), want[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(float(got[0]), want["per_timestep_reward"], rtol=1e-5, atol=1e-6)
    # The window terms are only exercised with the wiper on the glass.
    filters = []
    for d in wiper_near_pane_states(m, 200):
        got = E.compute_reward(ids, jnp.asarray(m.geom_size), as_mjx_like(m, d), jnp.asarray(head_pos0))[1]
        want = numpy_reward(m, d, head_pos0)
        for k in want:
            np.testing.assert_allclose(float(got[k]), want[k], rtol=1e-5, atol=1e-6, err_msg=k)
        filters.append(want["window_contact_filter"])
    assert 0.2 < np.mean(filters) < 0.8, "the sampled poses should cover contact and no contact"


def test_box_overlap_matches_c_mujoco_contacts(model):
    m = model
    ids = E.task_ids(m)
    sizes = m.geom_size
    agree = []
    for d in wiper_near_pane_states(m, 400, seed=2):
        c_contact = any({c.geom1, c.geom2} == {ids.pane, ids.wiper} for c in d.contact[: d.ncon])
        ours = bool(E.boxes_overlap(d.geom_xpos[ids.pane], d.geom_xmat[ids.pane].reshape(3, 3), sizes[ids.pane],
                                    d.geom_xpos[ids.wiper], d.geom_xmat[ids.wiper].reshape(3, 3), sizes[ids.wiper]))
        agree.append(c_contact == ours)
    assert all(agree), f"{len(agree) - sum(agree)} of {len(agree)} poses disagree with C MuJoCo's contact list"


def test_boxes_overlap_simple_cases():
    eye = jnp.eye(3)
    h = jnp.array([0.5, 0.5, 0.5])
    assert bool(E.boxes_overlap(jnp.zeros(3), eye, h, jnp.array([0.9, 0, 0]), eye, h))
    assert not bool(E.boxes_overlap(jnp.zeros(3), eye, h, jnp.array([1.1, 0, 0]), eye, h))
    # Rotated by 45 deg about z: the corner reaches 0.5 + 0.5 * sqrt(2) ~= 1.207 along x.
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rot = jnp.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    assert bool(E.boxes_overlap(jnp.zeros(3), eye, h, jnp.array([1.15, 0, 0]), rot, h))
    assert not bool(E.boxes_overlap(jnp.zeros(3), eye, h, jnp.array([1.25, 0, 0]), rot, h))


def test_task_ids_require_the_reference_names():
    spec = mujoco.MjSpec.from_file(str(E.MODEL_PATH))
    spec.geom("window_wipe_collision").name = "renamed"
    with pytest.raises(ValueError, match="window_wipe_collision"):
        E.task_ids(spec.compile())


def test_config_validation():
    with pytest.raises(ValueError, match="impl"):
        E.resolve_impl("cuda")
    with pytest.raises(ValueError, match="solver"):
        E.load_model(E.EnvConfig(solver="pgs"))
    with pytest.raises(ValueError, match="num_envs"):
        E.G1WindowEnv(num_envs=0)
    m = E.load_model(E.EnvConfig.reference())
    assert (m.opt.iterations, m.opt.ls_iterations) == (100, 50)
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert E.load_model(E.EnvConfig()).opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP


# ----------------------------------------------------------------------------------------------
# The MJX environment (shared compiled functions)
# ----------------------------------------------------------------------------------------------
HAND, TOOL = 16, 4  # contact bits of assets/g1_window.xml (see assets/README.md)


def model_without_hand_tool_contacts(path):
    """The project's model with the hand/finger-tool contacts masked out.

    MJX's capsule-capsule collision returns one contact where C MuJoCo returns up to two for
    near-parallel capsules, so a hand touching the tool's handle is where the two simulators
    part ways; the physics comparison leaves exactly those pairs out.
    """
    spec = mujoco.MjSpec.from_file(str(E.MODEL_PATH))
    for g in spec.geoms:
        if g.contype == HAND:
            g.conaffinity &= ~TOOL
        if g.contype == TOOL:
            g.conaffinity &= ~HAND
    path.write_text(spec.to_xml())
    return str(path)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    # HumanoidBench's converged solver settings, so that MJX and C MuJoCo compute the same physics
    # (with 2 Newton iterations the two unconverged solvers differ: see docs/BENCHMARKS.md).
    path = model_without_hand_tool_contacts(tmp_path_factory.mktemp("model") / "g1_window_test.xml")
    config = dataclasses.replace(E.EnvConfig.reference(), impl="jax", model_path=path)
    env = E.G1WindowEnv(config, num_envs=B)
    return types.SimpleNamespace(env=env, reset=jax.jit(jax.vmap(env.reset)), step=jax.jit(jax.vmap(env.step)))


def test_test_model_masks_only_hand_tool_pairs(tmp_path):
    full = E.load_model(E.EnvConfig())
    masked = E.load_model(E.EnvConfig(model_path=model_without_hand_tool_contacts(tmp_path / "m.xml")))
    def pairs(m):
        return {(i, j) for i in range(m.ngeom) for j in range(i + 1, m.ngeom)
                if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i])}
    dropped = pairs(full) - pairs(masked)
    assert pairs(masked) < pairs(full) and len(dropped) == 42
    assert all({full.geom_contype[i], full.geom_contype[j]} == {HAND, TOOL} for i, j in dropped)


def test_sizes(sim):
    assert (sim.env.observation_size, sim.env.action_size) == (E.OBS_SIZE, E.ACTION_SIZE) == (107, 37)
    assert sim.env.mj_model.nq == 55 and sim.env.mj_model.nv == 52


def test_reset_noise_bounds_and_determinism(sim):
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    s1, s2 = sim.reset(keys), sim.reset(keys)
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(s2.obs))
    qpos0 = np.asarray(sim.env.qpos0)
    for k in range(4):
        s = sim.reset(jax.random.split(jax.random.PRNGKey(10 + k), B))
        dq = np.asarray(s.obs[:, :55]) - qpos0
        assert np.all(np.abs(dq) <= E.RESET_NOISE + 1e-6) and np.abs(dq).max() > 0.005
        np.testing.assert_array_equal(np.asarray(s.obs[:, 55:]), 0.0)
        assert np.all(np.asarray(s.t) == 0)
    assert not np.allclose(np.asarray(s1.obs[0]), np.asarray(s1.obs[1])), "envs must get different noise"


def _c_reset(m, qpos):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return d


def test_a_step_does_not_depend_on_a_forward_before_it():
    """Why reset skips HumanoidBench's mj_forward: mj_step runs the forward pass itself and reads none of the
    previous one's outputs (the integrator, not mj_forward, writes qacc_warmstart), so stepping from a
    forwarded and an unforwarded reset gives the same state bit for bit (C MuJoCo, float64, the env's model).
    test_mjx_matches_c_mujoco then checks the MJX side: it steps the env from its unforwarded reset against
    C MuJoCo from a forwarded one (_c_reset)."""
    m = E.load_model(E.EnvConfig())
    rng = np.random.default_rng(0)
    lo, hi = m.actuator_ctrlrange.T
    for _ in range(3):
        qpos = m.key("qpos0").qpos + rng.uniform(-E.RESET_NOISE, E.RESET_NOISE, m.nq)
        forwarded, plain = _c_reset(m, qpos), mujoco.MjData(m)
        plain.qpos[:] = qpos
        assert not np.array_equal(forwarded.xpos, plain.xpos)  # the forward pass did fill the derived fields
        for _ in range(3):
            ctrl = lo + (rng.uniform(-1, 1, m.nu) + 1) / 2 * (hi - lo)
            for d in (forwarded, plain):
                d.ctrl[:] = ctrl
                for _ in range(E.FRAME_SKIP):
                    mujoco.mj_step(m, d)
            for field in ("qpos", "qvel", "qacc_warmstart", "xpos", "sensordata"):
                np.testing.assert_array_equal(getattr(forwarded, field), getattr(plain, field), err_msg=field)
            assert forwarded.ncon == plain.ncon


def test_mjx_matches_c_mujoco(sim):
    """60 env steps (600 MuJoCo steps) of fixed random actions, across auto-resets, MJX vs C MuJoCo
    on the same compiled model (reference solver settings, hand-tool contacts masked: see `sim`).

    MJX runs in float32, C MuJoCo in float64. Episodes last ~13 steps: under random torques the
    robot falls or lets the tool drop below 0.58 m (both happen; the causes must agree too). Over
    every transition, the terminal ones included, the two agree
    within 2e-3 in qpos, 0.1 in qvel (m/s, rad/s; the largest errors are in the light finger
    joints, which move at tens of rad/s under random torques) and 1e-4 in reward, and terminate on
    the same step. Measured on jax 0.10.2 CPU: 6.3e-4, 5.5e-2 and 6e-6.
    """
    env, m = sim.env, sim.env.mj_model
    rng = np.random.default_rng(0)
    state = sim.reset(jax.random.split(jax.random.PRNGKey(0), B))
    c = [_c_reset(m, np.asarray(state.obs[i, :55], np.float64)) for i in range(B)]
    head0 = [c[i].site("head").xpos.copy() for i in range(B)]
    np.testing.assert_allclose(np.asarray(state.task), np.stack(head0), atol=1e-5)
    lo, hi = m.actuator_ctrlrange.T
    err = dict(qpos=0.0, qvel=0.0, reward=0.0)
    dones, causes = 0, np.zeros(2, int)
    for t in range(60):
        action = rng.uniform(-1, 1, (B, m.nu)).astype(np.float32)
        state = sim.step(state, jnp.asarray(action))
        for i in range(B):
            d = c[i]
            d.ctrl[:] = lo + (action[i].astype(np.float64) + 1) / 2 * (hi - lo)
            for _ in range(E.FRAME_SKIP):
                mujoco.mj_step(m, d)
            final = np.asarray(state.final_obs[i])
            r_err = abs(float(state.reward[i]) - numpy_reward(m, d, head0[i])["per_timestep_reward"])
            c_fell, c_dropped = d.qpos[2] < 0.58, d.body("window_wiping_tool").xpos[2] < 0.58
            c_term = c_fell or c_dropped
            assert bool(state.terminated[i]) == c_term, f"env {i} step {t}: termination differs"
            assert (bool(state.info["fell"][i]), bool(state.info["dropped"][i])) == (c_fell, c_dropped), \
                f"env {i} step {t}: termination cause differs"
            causes += np.array([c_fell, c_dropped])
            err["qpos"] = max(err["qpos"], np.abs(final[:55] - d.qpos).max())
            err["qvel"] = max(err["qvel"], np.abs(final[55:] - d.qvel).max())
            err["reward"] = max(err["reward"], r_err)
            if c_term:  # follow MJX's auto-reset
                dones += 1
                c[i] = _c_reset(m, np.asarray(state.obs[i, :55], np.float64))
                head0[i] = c[i].site("head").xpos.copy()
    print("MJX vs C max errors:", err, "episodes ended:", dones, "(fell, dropped):", causes)
    assert dones >= 6 and min(causes) >= 3, (dones, causes)  # measured: 10 episodes, (6, 4)
    assert err["qpos"] < 2e-3 and err["qvel"] < 0.1 and err["reward"] < 1e-4, err


def test_step_outputs_and_auto_reset(sim):
    state = sim.reset(jax.random.split(jax.random.PRNGKey(1), B))
    zero = jnp.zeros((B, E.ACTION_SIZE))
    for t in range(1, 40):
        prev = state
        state = sim.step(state, zero)
        done = np.asarray(state.terminated) + np.asarray(state.truncated)
        assert np.all(np.isfinite(np.asarray(state.obs))) and np.all(np.isfinite(np.asarray(state.reward)))
        assert set(state.info["terms"]) == set(E.REWARD_TERMS)
        for i in range(B):
            if done[i]:
                # The final observation is the pre-reset one; the new observation is a fresh reset.
                assert int(state.t[i]) == 0 and float(state.episode_return[i]) == 0.0
                assert not np.allclose(np.asarray(state.final_obs[i]), np.asarray(state.obs[i]))
                np.testing.assert_allclose(np.asarray(state.obs[i, :55]), np.asarray(sim.env.qpos0), atol=0.0101)
                np.testing.assert_allclose(float(state.info["episode_return"][i]),
                                           float(prev.episode_return[i] + state.reward[i]), rtol=1e-6)
                assert float(state.info["episode_length"][i]) == float(prev.t[i] + 1)
            else:
                np.testing.assert_array_equal(np.asarray(state.final_obs[i]), np.asarray(state.obs[i]))
                assert int(state.t[i]) == int(prev.t[i]) + 1
    # determinism: the same inputs give the same transition, and (its partner, which a step that ignored its
    # inputs would fail) another action gives another one
    again = sim.step(prev, zero)
    np.testing.assert_array_equal(np.asarray(again.obs), np.asarray(state.obs))
    other = sim.step(prev, zero + 0.5)
    assert not np.any(np.all(np.asarray(other.final_obs) == np.asarray(state.final_obs), -1))


def _with_qpos(state, i, adr, value):
    qpos = state.data.qpos.at[i, adr].set(value)
    return state._replace(data=state.data.replace(qpos=qpos))


def test_termination_rules(sim):
    m = sim.env.mj_model
    state = sim.reset(jax.random.split(jax.random.PRNGKey(2), B))
    nxt = sim.step(state, jnp.zeros((B, E.ACTION_SIZE)))
    assert np.all(np.asarray(nxt.terminated) == 0), "a fresh reset must not terminate at once"
    assert not np.any(np.asarray(nxt.info["fell"])) and not np.any(np.asarray(nxt.info["dropped"]))
    low_pelvis = _with_qpos(state, 0, 2, 0.3)                          # env 0: pelvis at 0.3 m
    low_tool = _with_qpos(low_pelvis, 1, tool_qpos_adr(m) + 2, 0.4)    # env 1: tool at 0.4 m
    nxt = sim.step(low_tool, jnp.zeros((B, E.ACTION_SIZE)))
    np.testing.assert_array_equal(np.asarray(nxt.terminated), [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(nxt.truncated), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(nxt.info["fell"]), [1.0, 0.0])     # the cause of each termination
    np.testing.assert_array_equal(np.asarray(nxt.info["dropped"]), [0.0, 1.0])
    assert float(nxt.final_obs[0, 2]) < 0.58 and float(nxt.obs[0, 2]) > 0.7, "final obs kept, then reset"
    assert float(nxt.final_obs[1, tool_qpos_adr(m) + 2]) < 0.58 and float(nxt.final_obs[1, 2]) > 0.58


def test_truncation_at_1000_steps(sim):
    state = sim.reset(jax.random.split(jax.random.PRNGKey(4), B))
    state = state._replace(t=jnp.array([E.EPISODE_LENGTH - 1, E.EPISODE_LENGTH - 2], jnp.int32),
                           episode_return=jnp.array([700.0, 5.0]))
    nxt = sim.step(state, jnp.zeros((B, E.ACTION_SIZE)))
    np.testing.assert_array_equal(np.asarray(nxt.truncated), [1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(nxt.terminated), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(nxt.t), [0, E.EPISODE_LENGTH - 1])
    assert float(nxt.info["episode_length"][0]) == E.EPISODE_LENGTH
    assert float(nxt.info["success"][0]) == 1.0 and float(nxt.info["success"][1]) == 0.0  # return >= 650
    assert not np.allclose(np.asarray(nxt.final_obs[0]), np.asarray(nxt.obs[0]))


def test_nonfinite_action_and_state_are_terminated_and_reset(sim):
    state = sim.reset(jax.random.split(jax.random.PRNGKey(5), B))
    action = jnp.zeros((B, E.ACTION_SIZE)).at[0, 3].set(jnp.nan)      # env 0: NaN action
    qvel = state.data.qvel.at[1, 0].set(jnp.inf)                       # env 1: broken physics state
    state = state._replace(data=state.data.replace(qvel=qvel))
    nxt = sim.step(state, action)
    np.testing.assert_array_equal(np.asarray(nxt.info["nonfinite"]), [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(nxt.terminated), [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(nxt.info["fell"]) + np.asarray(nxt.info["dropped"]), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(nxt.reward), [0.0, 0.0])
    for leaf in jax.tree.leaves((nxt.obs, nxt.final_obs, nxt.reward, nxt.data.qpos, nxt.data.qvel, nxt.info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.asarray(nxt.obs[:, :55]), np.tile(np.asarray(sim.env.qpos0), (B, 1)), atol=0.0101)
    ok = sim.step(nxt, jnp.zeros((B, E.ACTION_SIZE)))
    np.testing.assert_array_equal(np.asarray(ok.info["nonfinite"]), [0.0, 0.0])
