"""Reacher3D: dm_control's dynamics, success per substep, sensor-only geometry, input checks."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from envs.reacher import Reacher3D

# dm_control's reacher arm with only its inertia geoms (suite/reacher.xml, target and decor dropped).
DM_CAPSULES_XML = """
<mujoco>
  <option timestep="0.02"><flag contact="disable"/></option>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01"/>
    <motor gear=".05" ctrlrange="-1 1" ctrllimited="true"/>
  </default>
  <worldbody>
    <body name="arm" pos="0 0 .01">
      <geom name="arm" type="capsule" fromto="0 0 0 0.12 0 0" size=".01"/>
      <joint name="shoulder"/>
      <body name="hand" pos=".12 0 0">
        <geom name="hand" type="capsule" fromto="0 0 0 0.1 0 0" size=".01"/>
        <joint name="wrist" limited="true" range="-160 160"/>
        <body name="finger" pos=".12 0 0">
          <geom name="finger" type="sphere" size=".01"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder"/>
    <motor name="wrist" joint="wrist"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    return Reacher3D()


def _body(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def test_attributes_and_mount(scene):
    assert (scene.name, scene.action_dim, scene.state_dim) == ("reacher", 2, 4)
    assert (scene.target_dim, scene.max_episode_steps) == (6, 200)
    np.testing.assert_allclose(scene.mount.eye, (0.4010, 0.4010, 0.5671), atol=1e-4)
    assert scene.mount.fovy_deg == pytest.approx(47.156, abs=1e-3)
    assert scene.mount.max_range == 4.0 and scene.mount.camera is None


def test_model_options(scene):
    m = scene.model
    assert m.opt.timestep == 0.02
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    np.testing.assert_array_equal(m.dof_damping, [0.01, 0.01])
    np.testing.assert_array_equal(m.actuator_gear[:, 0], [0.05, 0.05])
    np.testing.assert_array_equal(m.actuator_ctrlrange, [[-1, 1], [-1, 1]])
    assert list(m.jnt_limited) == [0, 1]
    np.testing.assert_allclose(m.jnt_range[1], np.radians([-160, 160]))


def test_state_round_trip_is_exact(scene):
    state = np.array([2.5, -1.3, 0.123456789, -7.654321])
    scene.set_state(state)
    got = scene.get_state()
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, state)
    # and a restored state determines the future, whatever came before
    scene.step(np.array([0.3, -0.8]))
    after_a = scene.get_state()
    other = Reacher3D()
    other.step(np.array([1.0, 1.0]))
    other.set_state(state)
    other.step(np.array([0.3, -0.8]))
    np.testing.assert_array_equal(other.get_state(), after_a)


def _mass_matrix(model, data):
    """The dense joint-space inertia M(q) column by column (mj_mulM is stable across MuJoCo versions)."""
    mass, res = np.zeros((model.nv, model.nv)), np.zeros(model.nv)
    for j, e in enumerate(np.eye(model.nv)):
        mujoco.mj_mulM(model, data, res, e)
        mass[:, j] = res
    return mass


def _euler_substep(model, qpos, qvel, ctrl):
    """One MuJoCo Euler step by hand: damping implicit (M + h D), as mj_Euler does by default."""
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, d)
    mass = _mass_matrix(model, d)
    h, damping = model.opt.timestep, model.dof_damping
    force = model.actuator_gear[:, 0] * ctrl - damping * qvel - d.qfrc_bias
    qacc = np.linalg.solve(mass + h * np.diag(damping), force)
    qvel_new = qvel + h * qacc
    return qpos + h * qvel_new, qvel_new


@pytest.mark.parametrize("action", [np.zeros(2), np.array([0.7, -0.4])])
def test_two_euler_substeps_match_hand_computation(scene, action):
    qpos, qvel = np.array([0.4, 0.9]), np.array([1.5, -2.0])
    scene.set_state(np.concatenate([qpos, qvel]))
    scene.step(action)
    for _ in range(2):
        qpos, qvel = _euler_substep(scene.model, qpos, qvel, action)
    np.testing.assert_allclose(scene.get_state(), np.concatenate([qpos, qvel]), rtol=1e-10, atol=1e-12)


def test_damping_decays_velocity(scene):
    scene.set_state(np.array([0.0, 0.5, 2.0, 0.0]))
    energies = []
    for _ in range(50):
        d = mujoco.MjData(scene.model)
        s = scene.get_state()
        d.qpos[:], d.qvel[:] = s[:2], s[2:]
        mujoco.mj_forward(scene.model, d)
        mass = _mass_matrix(scene.model, d)
        energies.append(0.5 * s[2:] @ mass @ s[2:])
        scene.step(np.zeros(2))
    assert all(b < a for a, b in zip(energies, energies[1:]))


def test_wrist_limit_holds(scene):
    for sign in (1.0, -1.0):
        scene.set_state(np.zeros(4))
        worst = 0.0
        for _ in range(200):
            scene.step(np.array([0.0, sign]))
            worst = max(worst, abs(scene.get_state()[1]))
        # MuJoCo's soft limit (dm_control's default solref) lets the motor press in by a few degrees
        assert worst <= np.radians(160.0 + 8.0)
        assert abs(scene.get_state()[1]) > np.radians(150.0)


def test_positive_action_turns_shoulder_positive(scene):
    scene.set_state(np.zeros(4))
    scene.step(np.array([1.0, 0.0]))
    s = scene.get_state()
    assert s[0] > 0 and s[2] > 0


def test_action_is_clipped(scene):
    scene.set_state(np.zeros(4))
    scene.step(np.array([5.0, -3.0]))
    big = scene.get_state()
    scene.set_state(np.zeros(4))
    scene.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(scene.get_state(), big)


@pytest.mark.parametrize("state, reason", [
    ([1e11, 0.0, 0.0, 0.0], r"qpos\[0\] = 1e\+11 is beyond MuJoCo's limit"),
    ([0.0, 0.0, 0.0, -2e10], r"qvel\[1\] = -2e\+10 is beyond MuJoCo's limit"),
    ([0.0, 0.0, 1e9, 0.0], r"forward dynamics give qacc\[0\] = .* beyond MuJoCo's limit"),
])
def test_states_mujoco_would_reset_are_refused(scene, state, reason):
    kept = np.array([0.2, -0.3, 0.1, 0.4])
    scene.set_state(kept)
    with pytest.raises(ValueError, match=reason):
        scene.set_state(np.array(state))
    np.testing.assert_array_equal(scene.get_state(), kept)  # the refusal left the physics alone


def test_a_step_that_diverges_raises_instead_of_resetting(scene):
    # Accepted (the first forward pass is finite), but the first substep's velocity makes the second
    # one's acceleration huge, on which MuJoCo would reset the arm to rest at zero and carry on.
    scene.reset_to(np.array([0.0, 0.0, 1e6, 0.0]), np.array([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="diverged during the step .* in qacc"):
        scene.step(np.zeros(2))
    scene.reset_to(np.array([0.0, 0.0, 1e6, 0.0]), np.array([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="diverged"):  # and again: a repeat is not missed
        scene.step(np.zeros(2))
    scene.reset_to(np.zeros(4), np.array([1.0, 1.0, 0.0, 0.0]))
    assert scene.step(np.array([1.0, 0.0])) is False  # a valid state steps as before


def test_success_after_first_substep_counts(scene):
    start = np.array([0.0, 0.3, 10.0, 0.0])  # ~0.2 rad per substep: leaves the 0.05 band at once
    d = mujoco.MjData(scene.model)
    d.qpos[:], d.qvel[:] = start[:2], start[2:]
    mujoco.mj_forward(scene.model, d)
    mujoco.mj_step(scene.model, d)
    goal = np.concatenate([d.qpos, np.zeros(2)])
    scene.reset_to(start, goal)
    assert scene.step(np.zeros(2)) is True
    # the benchmark stops its action repeat there: the state is the first substep's, still at the goal
    np.testing.assert_array_equal(scene.get_state(), np.concatenate([d.qpos, d.qvel]))
    assert scene.success(scene.get_state(), goal)


def test_success_rule(scene):
    goal = np.array([1.0, -1.0, 0.0, 0.0])
    assert scene.success(np.array([1.04, -0.96, 5.0, -5.0]), goal)  # velocities do not matter
    assert not scene.success(np.array([1.06, -1.0, 0.0, 0.0]), goal)
    assert not scene.success(np.array([1.0 + 2 * np.pi, -1.0, 0.0, 0.0]), goal)  # no wrapping
    scene.reset_to(np.array([2.0, 0.0, 0.0, 0.0]), goal)
    assert scene.step(np.zeros(2)) is False


def test_masses_and_inertias_equal_dm_control_capsules(scene):
    ours, ref = scene.model, mujoco.MjModel.from_xml_string(DM_CAPSULES_XML)
    for name in ("arm", "hand", "finger"):
        a, b = _body(ours, name), _body(ref, name)
        assert ours.body_mass[a] == ref.body_mass[b]
        np.testing.assert_array_equal(ours.body_inertia[a], ref.body_inertia[b])
        np.testing.assert_array_equal(ours.body_ipos[a], ref.body_ipos[b])
        np.testing.assert_array_equal(ours.body_iquat[a], ref.body_iquat[b])
    np.testing.assert_array_equal(ours.dof_armature, ref.dof_armature)
    # so the planar dynamics agree step for step (the arm height does not enter)
    d_ours, d_ref = mujoco.MjData(ours), mujoco.MjData(ref)
    rng = np.random.default_rng(0)
    for _ in range(20):
        ctrl = rng.uniform(-1, 1, 2)
        d_ours.ctrl[:] = d_ref.ctrl[:] = ctrl
        mujoco.mj_step(ours, d_ours)
        mujoco.mj_step(ref, d_ref)
    np.testing.assert_allclose(d_ours.qpos, d_ref.qpos, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d_ours.qvel, d_ref.qvel, rtol=1e-12, atol=1e-14)


def test_sensor_sees_only_the_visible_geometry(scene):
    m = scene.model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]
    assert "target" not in names
    for i, name in enumerate(names):
        if name.endswith("_inertia"):
            assert m.geom_group[i] == 3 and m.geom_rgba[i, 3] == 0.0
            assert m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0
        else:
            assert m.geom_group[i] <= 2 and m.geom_rgba[i, 3] == 1.0
    assert set(names) >= {"ground", "root", "link1", "link2", "finger"}
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    assert scene.ground_geoms == (ground,)
    np.testing.assert_array_equal(m.geom_size[ground][:2], [1.0, 1.0])


def test_pose_geometry(scene):
    data = scene.pose(np.zeros(4))
    finger = data.xpos[_body(scene.model, "finger")]
    assert np.hypot(finger[0], finger[1]) == pytest.approx(0.24, abs=1e-12)
    link1 = data.geom_xpos[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, "link1")]
    np.testing.assert_allclose(link1, [0.06, 0.0, 0.05], atol=1e-12)
    top = link1[2] + scene.model.geom_size[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, "link1")][2]
    assert top == pytest.approx(0.08)


def test_pose_never_touches_physics(scene):
    state = np.array([0.2, -0.3, 0.1, 0.4])
    scene.set_state(state)
    scene.pose(np.array([3.0, 2.0, 0.0, 0.0]))
    scene.target_world(np.array([-1.0, 1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(scene.get_state(), state)


def test_target_world(scene):
    points, directions = scene.target_world(np.array([np.pi / 2, -np.pi / 2, 0.0, 0.0]))
    assert points.shape == (2, 3) and directions.shape == (0, 3)
    assert points.size + directions.size == scene.target_dim
    np.testing.assert_allclose(points, [[0.0, 0.12, 0.05], [0.12, 0.12, 0.05]], atol=1e-12)


def test_sample_task(scene):
    a = scene.sample_task(np.random.default_rng(3))
    b = scene.sample_task(np.random.default_rng(3))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    rng = np.random.default_rng(0)
    for _ in range(200):
        for s in scene.sample_task(rng):
            assert s.shape == (4,) and s.dtype == np.float64
            assert -np.pi <= s[0] <= np.pi and abs(s[1]) <= np.radians(160)
            np.testing.assert_array_equal(s[2:], 0.0)


def test_bad_inputs_raise(scene):
    with pytest.raises(ValueError, match="shape"):
        scene.set_state(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        scene.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        scene.step(np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        scene.pose(np.zeros(5))
    with pytest.raises(ValueError, match="goal_state"):
        scene.reset_to(np.zeros(4), np.zeros(2))


def test_render_is_an_image_or_none(scene):
    state = np.array([0.5, 0.5, 0.0, 0.0])
    scene.set_state(state)
    img = scene.render(state)
    if img is not None:
        assert img.shape == (240, 240, 3) and img.dtype == np.uint8
        assert img.std() > 0
    np.testing.assert_array_equal(scene.get_state(), state)
