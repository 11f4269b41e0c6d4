"""Cube (OGBench cube-single): state round trip, determinism, ogbench dynamics, success, geometry."""

import mujoco
import numpy as np
import pytest

from envs.cube import Cube


@pytest.fixture(scope="module")
def scene():
    return Cube()


@pytest.fixture(scope="module")
def task(scene):
    return scene.sample_task(np.random.default_rng(7))


def test_attributes(scene):
    assert (scene.name, scene.action_dim, scene.state_dim, scene.target_dim) == ("cube", 5, 41, 3)
    assert scene.max_episode_steps == 200
    assert scene.mount.camera == "front_pixels" and scene.mount.max_range == 20.0
    m = scene.model
    assert (m.nq, m.nv) == (21, 20)
    assert m.opt.timestep == 0.002 and scene.env._n_steps == 25
    assert scene.ground_geoms == (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor"),)


def test_state_round_trip_exact(scene, task):
    start, _ = task
    state = start.copy()
    state[21:] = np.random.default_rng(0).normal(scale=0.1, size=20)
    scene.set_state(state)
    got = scene.get_state()
    assert got.dtype == np.float64 and np.array_equal(got, state)
    assert np.array_equal(scene.env._prev_qpos, state[:21])


def test_sample_task_deterministic(scene):
    a = scene.sample_task(np.random.default_rng(3))
    b = scene.sample_task(np.random.default_rng(3))
    c = scene.sample_task(np.random.default_rng(4))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])
    # the simulator is left at the start
    assert np.array_equal(scene.get_state(), c[0])


def test_sample_task_layout(scene, task):
    start, goal = task
    for s in (start, goal):
        assert s.shape == (41,)
        assert 0.3 <= s[14] <= 0.55 and -0.3 <= s[15] <= 0.3 and s[16] == 0.02
        assert np.isclose(np.linalg.norm(s[17:21]), 1.0)
    assert np.array_equal(start[:14], goal[:14]) and not np.array_equal(start[14:17], goal[14:17])
    assert np.all(start[21:] == 0) and np.all(goal[21:] == 0)


def test_up_action_raises_effector(scene, task):
    start, goal = task
    scene.reset_to(start, goal)
    z0 = scene.effector_pos()[2]
    assert np.isclose(scene.info()["proprio/effector_pos"][2], z0)  # ogbench's own effector reading
    for _ in range(4):
        scene.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0]))  # away from the 0.35 m workspace ceiling
    z_low = scene.effector_pos()[2]
    for _ in range(4):
        scene.step(np.array([0.0, 0.0, 1.0, 0.0, 0.0]))
    assert z_low < z0 - 0.02
    assert scene.effector_pos()[2] > z_low + 0.02


def test_stepping_deterministic(scene, task):
    start, goal = task
    actions = np.random.default_rng(1).uniform(-1, 1, size=(20, 5))

    def rollout():
        scene.reset_to(start, goal)
        out = []
        for a in actions:
            scene.step(a)
            out.append(scene.get_state())
        return np.array(out)

    first = rollout()
    scene.set_state(scene.sample_task(np.random.default_rng(9))[0])  # disturb the simulator in between
    for a in actions[::-1]:
        scene.step(a)
    second = rollout()
    assert np.array_equal(first, second)
    assert not np.array_equal(first[-1], start)


def test_success_rule(scene, task):
    start, goal = task
    for d, ok in ((0.039, True), (0.041, False)):
        s = goal.copy()
        s[14:17] += d * np.array([0.6, 0.8, 0.0])
        assert scene.success(s, goal) is ok
    scene.reset_to(goal, goal)
    assert scene.step(np.zeros(5)) is True  # resting cube at its goal


def test_pose_leaves_physics(scene, task):
    start, goal = task
    scene.reset_to(start, goal)
    before = scene.get_state()
    qacc = scene.env.data.qacc.copy()
    d = scene.pose(goal)
    assert d is not scene.env.data
    assert np.array_equal(scene.get_state(), before) and np.array_equal(scene.env.data.qacc, qacc)
    # the geometry is posed at the goal, marker included, and the sensor camera is placed
    cube = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "object_0")
    marker = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "object_target_0")
    np.testing.assert_allclose(d.xpos[cube], goal[14:17])
    np.testing.assert_allclose(d.xpos[marker], goal[14:17])
    cam = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, "front_pixels")
    np.testing.assert_allclose(d.cam_xpos[cam], (1.053, -0.014, 0.639))


def test_goal_marker_invisible(scene, task):
    start, goal = task
    scene.reset_to(start, goal)
    gid = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, "target_object_0")
    assert scene.model.geom_rgba[gid, 3] < 0.5
    np.testing.assert_array_equal(scene.env.data.mocap_pos[0], goal[14:17])
    scene.step(np.zeros(5))
    assert scene.model.geom_rgba[gid, 3] < 0.5


def test_target_world(scene, task):
    start, _ = task
    points, dirs = scene.target_world(start)
    np.testing.assert_array_equal(points, start[14:17][None])
    assert dirs.shape == (0, 3)


@pytest.mark.parametrize("bad, word", [
    ("state40", "shape"), ("nan_action", "NaN"), ("action4", "shape"),
])
def test_bad_inputs(scene, task, bad, word):
    start, _ = task
    with pytest.raises(ValueError, match=word):
        if bad == "state40":
            scene.set_state(np.zeros(40))
        elif bad == "nan_action":
            scene.step(np.array([0.0, np.nan, 0.0, 0.0, 0.0]))
        else:
            scene.step(np.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        scene.pose(start[:40])


def test_out_of_range_actions_act_as_clipped(scene, task):
    # ogbench itself takes y = 1000 as a 50 m move cut at its workspace bound; every scene clips instead.
    start, goal = task

    def after(action):
        scene.reset_to(start, goal)
        scene.step(np.array(action))
        return scene.get_state()

    assert np.array_equal(after([0.0, 1000.0, -7.0, 3.0, 2.0]), after([0.0, 1.0, -1.0, 1.0, 1.0]))


@pytest.mark.parametrize("where, value, reason", [
    (slice(17, 21), 0.0, r"orientation qpos\[17:21\] .* norm 0; it must be a unit"),
    (slice(17, 21), (2.0, 0.0, 0.0, 0.0), "norm 2; it must be a unit quaternion"),
    (16, -0.5, r"centre qpos\[14:17\] .* is below the floor"),
    (21, 1e11, r"qvel\[0\] = 1e\+11 is beyond MuJoCo's limit"),
    (slice(21, 41), 1e6, "forward dynamics give qacc.* beyond MuJoCo's limit"),
])
def test_states_that_cannot_exist_are_refused(scene, task, where, value, reason):
    start, goal = task
    scene.reset_to(start, goal)
    bad = start.copy()
    bad[where] = value
    with pytest.raises(ValueError, match=reason):
        scene.reset_to(bad, goal)
    assert np.array_equal(scene.get_state(), start)  # the refusal left the physics alone


def test_a_step_that_diverges_raises_instead_of_resetting(scene, task):
    # Accepted (the first forward pass is finite), but within the step's 25 substeps MuJoCo meets a
    # huge acceleration, resets the scene to the model's initial state and would carry on from there.
    start, goal = task
    fast = start.copy()
    fast[21] = 1e3  # the shoulder at 1000 rad/s
    scene.reset_to(fast, goal)
    with pytest.raises(ValueError, match="diverged during the step .* in qacc"):
        scene.step(np.zeros(5))
    scene.reset_to(start, goal)
    scene.step(np.zeros(5))  # a valid state steps as before


def test_render(scene, task):
    img = scene.render(task[0])
    assert img is None or (img.shape[2] == 3 and img.dtype == np.uint8)


def test_export_mjcf(scene, tmp_path):
    path = scene.export_mjcf(tmp_path / "cube.xml")
    m = mujoco.MjModel.from_xml_path(str(path))
    ref = scene.model
    assert (m.nq, m.nv, m.ngeom, m.nmesh) == (ref.nq, ref.nv, ref.ngeom, ref.nmesh)
    # the XML writer keeps 6 significant digits; ogbench's post-compilation PD gains are carried over
    np.testing.assert_allclose(m.actuator_gainprm, ref.actuator_gainprm, rtol=1e-5)
    np.testing.assert_allclose(m.geom_size, ref.geom_size, rtol=1e-5, atol=1e-8)
    assert m.opt.timestep == ref.opt.timestep
